"""Typed exceptions of the htsched client.

The server answers every refusal with the body ``{"error": {"code", "message", "field"?, ...}}``
and a fitting status. :func:`error_for_status` turns such an answer into the subclass of
:class:`HtschedError` that matches the status, so a trainer can catch exactly what it can handle::

    try:
        session.post_transitions(s=s, a=a, r=r, s_next=s_next)
    except htsched.Conflict as e:        # 409: a step below the session's step
        ...
    except htsched.Unprocessable as e:   # 422: bad values; e.field names the JSON path ("r[3]")
        ...
"""

from __future__ import annotations

import json
from typing import Any, Dict, Optional, Type

__all__ = [
    "HtschedError",
    "BadRequest",
    "NotFound",
    "Conflict",
    "PayloadTooLarge",
    "UnsupportedMediaType",
    "Unprocessable",
    "InvalidInput",
    "RateLimited",
    "ServiceUnavailable",
    "ServerError",
    "ConnectionFailed",
    "error_for_status",
]


class HtschedError(Exception):
    """Base class of every error raised by the client.

    Attributes:
        status: the HTTP status (``None`` when no response was received).
        code: the server's stable machine code (``"invalid_input"``, ``"step_conflict"``, ...).
        message: the human-readable message.
        field: the JSON path at fault (``"r[3]"``, ``"config.w2"``) when the server named one.
        body: the parsed JSON error body (a dict), or the raw text when it was not JSON, or
            ``None`` when there was no response.
    """

    def __init__(
        self,
        message: str,
        *,
        status: Optional[int] = None,
        code: Optional[str] = None,
        field: Optional[str] = None,
        body: Any = None,
        method: Optional[str] = None,
        url: Optional[str] = None,
    ) -> None:
        super().__init__(message)
        self.status = status
        self.code = code
        self.message = message
        self.field = field
        self.body = body
        self.method = method
        self.url = url

    @property
    def detail(self) -> Dict[str, Any]:
        """The ``error`` object of the body (``{}`` when there is none).

        NDJSON refusals carry ``line``, ``applied_lines`` and ``applied_transitions`` here.
        """
        if isinstance(self.body, dict) and isinstance(self.body.get("error"), dict):
            return self.body["error"]
        return {}

    @property
    def line(self) -> Optional[int]:
        """For an NDJSON stream: the 1-based line that failed (else ``None``)."""
        return self.detail.get("line")

    @property
    def applied_lines(self) -> Optional[int]:
        """For an NDJSON stream: the non-empty lines applied before the failure (they stay)."""
        return self.detail.get("applied_lines")

    @property
    def applied_transitions(self) -> Optional[int]:
        """For an NDJSON stream: transitions applied before the failure (they stay)."""
        return self.detail.get("applied_transitions")

    def __str__(self) -> str:
        parts = []
        if self.status is not None:
            parts.append(str(self.status))
        if self.code:
            parts.append(self.code)
        head = " ".join(parts)
        text = f"{head}: {self.message}" if head else self.message
        if self.field and f"`{self.field}`" not in self.message:
            text += f" (field `{self.field}`)"
        return text

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(status={self.status!r}, code={self.code!r}, "
            f"field={self.field!r}, message={self.message!r})"
        )


class BadRequest(HtschedError):
    """400: malformed JSON, a bad config (``invalid_config``) or a bad query."""


class NotFound(HtschedError):
    """404: unknown session, certificate or route."""


class Conflict(HtschedError):
    """409: the session id exists, a step below the session's step, or a report not ready."""


class PayloadTooLarge(HtschedError):
    """413: the body (or an NDJSON line) is larger than the server's ``limits.max_body_bytes``."""


class UnsupportedMediaType(HtschedError):
    """415: the content type is not accepted (the client always sends the right one)."""


class Unprocessable(HtschedError):
    """422: well-formed JSON with bad values (non-finite, ragged, out of range, wrong shape)."""


class InvalidInput(Unprocessable, ValueError):
    """A value the client refused before sending anything (nothing reached the server).

    Raised for what JSON cannot carry (NaN, infinity) and for a Q snapshot the server would
    refuse with 422 (non-finite or ``|Q| > 1e100``). ``status`` is 422 and ``code``
    ``"invalid_input"``, as the server would answer; ``body`` is ``None``. It is also a
    :class:`ValueError`.
    """


class RateLimited(HtschedError):
    """429: a cap was reached (sessions, certificate queue). Retried with back-off first."""

    @property
    def retry_after(self) -> Optional[float]:
        """Seconds from the ``Retry-After`` header, when the server sent one."""
        return getattr(self, "_retry_after", None)


class ServiceUnavailable(HtschedError):
    """503: the server is stopping or overloaded. Retried with back-off first."""

    @property
    def retry_after(self) -> Optional[float]:
        """Seconds from the ``Retry-After`` header, when the server sent one."""
        return getattr(self, "_retry_after", None)


class ServerError(HtschedError):
    """Any other 5xx: a server bug or an engine failure; the detail is in the server log."""


class ConnectionFailed(HtschedError):
    """No usable response: connection refused, reset, closed or timed out.

    Attributes:
        sent: ``True`` when the request had been sent (wholly or partly) before the failure.
            For a transitions batch or snapshot this means it *may or may not* have been
            applied; the client never resends it. Compare ``session.detail()["transitions_total"]``
            (or ``"snapshots_total"``) with the value before the call to find out.
        timed_out: ``True`` when the failure was a socket timeout.
        cause: the underlying ``OSError`` / ``http.client`` exception.
    """

    def __init__(
        self,
        message: str,
        *,
        sent: bool = False,
        timed_out: bool = False,
        cause: Optional[BaseException] = None,
        method: Optional[str] = None,
        url: Optional[str] = None,
    ) -> None:
        super().__init__(
            message, status=None, code="connection_failed", method=method, url=url
        )
        self.sent = sent
        self.timed_out = timed_out
        self.cause = cause


_BY_STATUS: Dict[int, Type[HtschedError]] = {
    400: BadRequest,
    404: NotFound,
    409: Conflict,
    413: PayloadTooLarge,
    415: UnsupportedMediaType,
    422: Unprocessable,
    429: RateLimited,
    503: ServiceUnavailable,
}


def exception_class(status: int) -> Type[HtschedError]:
    """The exception class for an HTTP status (``HtschedError`` for unlisted 4xx)."""
    if status in _BY_STATUS:
        return _BY_STATUS[status]
    if 500 <= status <= 599:
        return ServerError
    return HtschedError


def error_for_status(
    status: int,
    raw: bytes,
    *,
    method: Optional[str] = None,
    url: Optional[str] = None,
    retry_after: Optional[float] = None,
    reason: str = "",
) -> HtschedError:
    """Build the typed exception for an error answer with status ``status`` and body ``raw``."""
    text = raw.decode("utf-8", errors="replace")
    body: Any = text
    code: Optional[str] = None
    field: Optional[str] = None
    message = ""
    try:
        body = json.loads(text) if text.strip() else None
    except ValueError:
        body = text
    if isinstance(body, dict) and isinstance(body.get("error"), dict):
        err = body["error"]
        code = err.get("code") if isinstance(err.get("code"), str) else None
        message = str(err.get("message", ""))
        field = err.get("field") if isinstance(err.get("field"), str) else None
    if not message:
        snippet = text.strip()[:200]
        message = snippet or reason or f"HTTP {status}"
        if method and url:
            message = f"{method} {url}: {message}"
    cls = exception_class(status)
    error = cls(message, status=status, code=code, field=field, body=body, method=method, url=url)
    if retry_after is not None:
        error._retry_after = retry_after  # type: ignore[attr-defined]
    return error
