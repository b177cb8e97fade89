"""HTTP transport: a pool of keep-alive ``http.client`` connections with timeouts and retries.

Retry policy (the one place it is implemented):

* A request is retried, with exponential back-off (``backoff * 2**attempt`` seconds plus a
  little jitter, or the server's ``Retry-After`` when it sent one), only when

  - the connection could not be made (refused, unreachable, connect timeout) — nothing was sent;
  - a buffered body could not be written completely and no answer came (the server cannot have
    read a whole request, so it applied nothing);
  - the server answered 429 or 503, which refuse a request whole;
  - and, for *idempotent* requests only (GET, DELETE), the connection was reset or closed after
    the request was sent but before any byte of the answer arrived.

* Non-idempotent requests (creating a session, posting transitions or snapshots, submitting a
  certificate) are never resent once the request has been written: if the connection drops
  then, :class:`~htsched.errors.ConnectionFailed` is raised with ``sent=True`` — the request
  may or may not have been applied.

* Any other 4xx and 5xx is raised at once; timeouts are never retried after sending.

A pooled connection is checked before reuse (a closed socket is readable with EOF), so a
connection the server closed while idle is replaced instead of failing a non-idempotent request.
"""

from __future__ import annotations

import email.utils
import http.client
import json
import random
import select
import socket
import threading
import time
import urllib.parse
from dataclasses import dataclass
from typing import Any, Callable, Dict, Iterable, List, Mapping, Optional, Tuple, Union

from . import __version__
from .errors import ConnectionFailed, HtschedError, error_for_status

USER_AGENT = f"htsched-python/{__version__}"

#: statuses that refuse a request whole and are worth retrying after a pause
RETRY_STATUSES = frozenset({429, 503})

#: longest pause the client honours from a ``Retry-After`` header, in seconds
MAX_RETRY_AFTER = 60.0

Headers = Mapping[str, str]


@dataclass
class Response:
    """A fully read answer."""

    status: int
    headers: http.client.HTTPMessage
    data: bytes

    def json(self) -> Any:
        """The body parsed as JSON (``None`` for an empty body)."""
        if not self.data:
            return None
        return json.loads(self.data)

    def text(self) -> str:
        """The body decoded as UTF-8."""
        return self.data.decode("utf-8", errors="replace")


def parse_retry_after(value: Optional[str]) -> Optional[float]:
    """Seconds to wait from a ``Retry-After`` header (delta-seconds or an HTTP date)."""
    if not value:
        return None
    value = value.strip()
    try:
        return max(0.0, float(value))
    except ValueError:
        pass
    try:
        when = email.utils.parsedate_to_datetime(value)
    except (TypeError, ValueError):
        return None
    if when is None:
        return None
    return max(0.0, when.timestamp() - time.time())


def _is_dropped(conn: http.client.HTTPConnection) -> bool:
    """True when an idle pooled connection was closed by the peer (readable means EOF here)."""
    sock = conn.sock
    if sock is None:
        return True
    try:
        readable, _, _ = select.select([sock], [], [], 0)
    except (OSError, ValueError):
        return True
    return bool(readable)


class _Phase:
    CONNECT = "connect"
    SEND = "send"
    RESPONSE = "response"


class Transport:
    """A small pool of keep-alive connections to one server, with the retry policy above.

    Args:
        base_url: ``http://host:port`` or ``https://host:port``, optionally with a path prefix.
        timeout: seconds for connecting and for each socket read or write.
        retries: how many times a retryable failure is retried (``0`` = never).
        backoff: base of the exponential back-off, in seconds.
        max_idle: idle connections kept for reuse.
        keepalive_expiry: an idle connection older than this many seconds is not reused (servers
            close idle connections after a while; hyper after 30 s).
        headers: extra headers sent with every request.
        sleep: the function used to wait between attempts (tests replace it).
    """

    def __init__(
        self,
        base_url: str,
        *,
        timeout: Optional[float] = 30.0,
        retries: int = 3,
        backoff: float = 0.2,
        max_idle: int = 4,
        keepalive_expiry: float = 10.0,
        headers: Optional[Headers] = None,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        parsed = urllib.parse.urlsplit(base_url)
        if parsed.scheme not in ("http", "https"):
            raise ValueError(f"base_url must start with http:// or https://, got {base_url!r}")
        if not parsed.hostname:
            raise ValueError(f"base_url has no host: {base_url!r}")
        self.base_url = base_url.rstrip("/")
        self.scheme = parsed.scheme
        self.host = parsed.hostname
        self.port = parsed.port or (443 if parsed.scheme == "https" else 80)
        self.prefix = parsed.path.rstrip("/")
        self.timeout = timeout
        self.retries = max(0, int(retries))
        self.backoff = max(0.0, float(backoff))
        self.max_idle = max(0, int(max_idle))
        self.headers: Dict[str, str] = {"User-Agent": USER_AGENT, "Accept": "application/json"}
        if headers:
            self.headers.update(headers)
        self._sleep = sleep
        self.keepalive_expiry = keepalive_expiry
        self._idle: List[Tuple[http.client.HTTPConnection, float]] = []
        self._lock = threading.Lock()
        self._closed = False

    # -- connections -----------------------------------------------------------------------

    def _new_connection(self) -> http.client.HTTPConnection:
        cls = http.client.HTTPSConnection if self.scheme == "https" else http.client.HTTPConnection
        return cls(self.host, self.port, timeout=self.timeout)

    def _acquire(self) -> http.client.HTTPConnection:
        now = time.monotonic()
        stale: List[http.client.HTTPConnection] = []
        found: Optional[http.client.HTTPConnection] = None
        with self._lock:
            while self._idle:
                conn, since = self._idle.pop()
                if now - since <= self.keepalive_expiry and not _is_dropped(conn):
                    found = conn
                    break
                stale.append(conn)
        for conn in stale:
            conn.close()
        return found if found is not None else self._new_connection()

    def _release(self, conn: http.client.HTTPConnection) -> None:
        with self._lock:
            if not self._closed and len(self._idle) < self.max_idle and conn.sock is not None:
                self._idle.append((conn, time.monotonic()))
                return
        conn.close()

    def close(self) -> None:
        """Close every idle connection (connections in use close when their request ends)."""
        with self._lock:
            self._closed = True
            idle, self._idle = self._idle, []
        for conn, _ in idle:
            conn.close()

    def url(self, path: str, query: Optional[Mapping[str, Any]] = None) -> str:
        """The request target for ``path`` (with the base URL's prefix) and ``query``."""
        target = self.prefix + path
        if query:
            items = [(k, _query_value(v)) for k, v in query.items() if v is not None]
            if items:
                target += "?" + urllib.parse.urlencode(items)
        return target

    def _connect(self, conn: http.client.HTTPConnection, read_timeout: Optional[float]) -> None:
        if conn.sock is None:
            conn.connect()
        assert conn.sock is not None
        conn.sock.settimeout(read_timeout)

    # -- retry bookkeeping ----------------------------------------------------------------

    def _pause(self, attempt: int, retry_after: Optional[float]) -> None:
        if retry_after is not None:
            delay = min(retry_after, MAX_RETRY_AFTER)
        else:
            delay = self.backoff * (2**attempt)
            delay += random.uniform(0, delay * 0.1)
        self._sleep(max(0.0, delay))

    # -- buffered requests ----------------------------------------------------------------

    def request(
        self,
        method: str,
        path: str,
        *,
        query: Optional[Mapping[str, Any]] = None,
        body: Optional[bytes] = None,
        content_type: Optional[str] = None,
        idempotent: Optional[bool] = None,
        read_timeout: Union[float, None, str] = "default",
        headers: Optional[Headers] = None,
        raise_for_status: bool = True,
    ) -> Response:
        """Send one request (retrying per the policy) and read the whole answer.

        Args:
            idempotent: whether the request may be resent after it was written (default: GET,
                HEAD, DELETE, PUT and OPTIONS are, POST is not).
            read_timeout: socket timeout once connected (``"default"``: the client's timeout;
                ``None``: wait forever).
            raise_for_status: raise the typed :class:`HtschedError` for a status ≥ 400.
        """
        if idempotent is None:
            idempotent = method.upper() in ("GET", "HEAD", "DELETE", "PUT", "OPTIONS")
        timeout = self.timeout if read_timeout == "default" else read_timeout
        target = self.url(path, query)
        all_headers = dict(self.headers)
        if headers:
            all_headers.update(headers)
        if body is not None:
            all_headers["Content-Type"] = content_type or "application/json"
            all_headers["Content-Length"] = str(len(body))
        elif method.upper() in ("POST", "PUT", "PATCH"):
            all_headers["Content-Length"] = "0"
        attempt = 0
        while True:
            conn = self._acquire()
            phase = _Phase.CONNECT
            try:
                self._connect(conn, timeout)  # type: ignore[arg-type]
                phase = _Phase.SEND
                try:
                    conn.request(method, target, body=body, headers=all_headers)
                except (OSError, http.client.HTTPException):
                    # The server may have answered early (e.g. 413) and closed: read it.
                    resp = self._response_after_send_error(conn)
                    if resp is None:
                        raise
                    phase = _Phase.RESPONSE  # an answer came: the request is not resent
                else:
                    phase = _Phase.RESPONSE
                    resp = conn.getresponse()
                data = resp.read()
            except (OSError, http.client.HTTPException) as exc:
                conn.close()
                timed_out = isinstance(exc, (socket.timeout, TimeoutError))
                if phase == _Phase.CONNECT:
                    retryable = True
                elif phase == _Phase.SEND:
                    retryable = not timed_out
                else:
                    retryable = idempotent and not timed_out
                if retryable and attempt < self.retries:
                    self._pause(attempt, None)
                    attempt += 1
                    continue
                raise self._connection_failed(
                    exc, phase, method, target, timed_out, attempt
                ) from exc
            if resp.will_close or resp.status >= 400:
                # A refusal may come before the body was read; the server then closes the
                # connection a moment later, so it is not reused.
                conn.close()
            else:
                self._release(conn)
            response = Response(resp.status, resp.headers, data)
            if response.status >= 400:
                retry_after = parse_retry_after(resp.headers.get("Retry-After"))
                if response.status in RETRY_STATUSES and attempt < self.retries:
                    self._pause(attempt, retry_after)
                    attempt += 1
                    continue
                if raise_for_status:
                    raise error_for_status(
                        response.status,
                        data,
                        method=method,
                        url=self.base_url + target,
                        retry_after=retry_after,
                        reason=resp.reason,
                    )
            return response

    def _response_after_send_error(
        self, conn: http.client.HTTPConnection
    ) -> Optional[http.client.HTTPResponse]:
        """After a failed write, try to read an answer the server may already have sent."""
        try:
            if conn.sock is not None:
                conn.sock.settimeout(min(self.timeout or 2.0, 2.0))
            return conn.getresponse()
        except (OSError, http.client.HTTPException):
            return None

    def _connection_failed(
        self,
        exc: BaseException,
        phase: str,
        method: str,
        target: str,
        timed_out: bool,
        attempt: int,
    ) -> ConnectionFailed:
        url = self.base_url + target
        tries = f" after {attempt + 1} attempt(s)" if attempt else ""
        if phase == _Phase.CONNECT:
            what = f"cannot connect to {self.host}:{self.port}"
        elif phase == _Phase.SEND:
            what = "the connection failed while sending the request"
        elif timed_out:
            what = "no answer within the timeout after the request was sent"
        else:
            what = "the connection dropped after the request was sent, before any answer"
        if phase == _Phase.RESPONSE and method.upper() == "POST":
            what += "; it may or may not have been applied, and it was not resent"
        message = f"{method} {url}: {what}{tries} ({type(exc).__name__}: {exc})"
        failed = ConnectionFailed(
            message,
            sent=phase != _Phase.CONNECT,
            timed_out=timed_out,
            cause=exc,
            method=method,
            url=url,
        )
        failed.__cause__ = exc
        return failed

    # -- streamed request bodies (NDJSON) -------------------------------------------------

    def send_chunked(
        self,
        method: str,
        path: str,
        chunks: Iterable[bytes],
        *,
        content_type: str,
        query: Optional[Mapping[str, Any]] = None,
        read_timeout: Union[float, None, str] = "default",
        on_chunk: Optional[Callable[[], None]] = None,
    ) -> Response:
        """Send ``chunks`` as a chunked request body and read the answer.

        Only the connection itself is retried (nothing sent yet): a stream is consumed as it is
        sent and its lines are applied as they arrive, so it is never resent. Between chunks the
        socket is checked for an early answer (the server ends a stream at its first bad line);
        then sending stops and that answer is read.
        """
        timeout = self.timeout if read_timeout == "default" else read_timeout
        target = self.url(path, query)
        attempt = 0
        while True:
            conn = self._acquire()
            try:
                self._connect(conn, timeout)  # type: ignore[arg-type]
                break
            except OSError as exc:
                conn.close()
                if attempt < self.retries:
                    self._pause(attempt, None)
                    attempt += 1
                    continue
                raise self._connection_failed(
                    exc, _Phase.CONNECT, method, target, isinstance(exc, socket.timeout), attempt
                ) from exc
        early = False
        try:
            try:
                conn.putrequest(method, target, skip_accept_encoding=True)
                for name, value in self.headers.items():
                    conn.putheader(name, value)
                conn.putheader("Content-Type", content_type)
                conn.putheader("Transfer-Encoding", "chunked")
                conn.endheaders()
                for chunk in chunks:
                    if not chunk:
                        continue
                    conn.send(b"%x\r\n%s\r\n" % (len(chunk), chunk))
                    if on_chunk is not None:
                        on_chunk()
                    if _is_dropped(conn):  # readable: an early answer (or EOF)
                        early = True
                        break
                if not early:
                    conn.send(b"0\r\n\r\n")
            except (OSError, http.client.HTTPException) as exc:
                resp = self._response_after_send_error(conn)
                if resp is None:
                    conn.close()
                    raise self._connection_failed(
                        exc, _Phase.SEND, method, target, False, attempt
                    ) from exc
                early = True
            else:
                try:
                    resp = conn.getresponse()
                except (OSError, http.client.HTTPException) as exc:
                    conn.close()
                    raise self._connection_failed(
                        exc,
                        _Phase.RESPONSE,
                        method,
                        target,
                        isinstance(exc, (socket.timeout, TimeoutError)),
                        attempt,
                    ) from exc
            try:
                data = resp.read()
            except (OSError, http.client.HTTPException) as exc:
                conn.close()
                raise self._connection_failed(
                    exc, _Phase.RESPONSE, method, target, False, attempt
                ) from exc
        except BaseException:
            conn.close()
            raise
        if early or resp.will_close or resp.status >= 400:
            conn.close()
        else:
            self._release(conn)
        if resp.status >= 400:
            raise error_for_status(
                resp.status,
                data,
                method=method,
                url=self.base_url + target,
                retry_after=parse_retry_after(resp.headers.get("Retry-After")),
                reason=resp.reason,
            )
        return Response(resp.status, resp.headers, data)

    # -- streamed answers (SSE) -----------------------------------------------------------

    def open_stream(
        self,
        path: str,
        *,
        query: Optional[Mapping[str, Any]] = None,
        read_timeout: Optional[float] = None,
        headers: Optional[Headers] = None,
    ) -> Tuple[http.client.HTTPConnection, http.client.HTTPResponse]:
        """GET ``path`` and return the open connection and response for the caller to read.

        Connection failures and 429/503 are retried as for any GET; other errors are raised.
        The connection is not pooled: close it when done.
        """
        target = self.url(path, query)
        all_headers = dict(self.headers)
        if headers:
            all_headers.update(headers)
        attempt = 0
        while True:
            conn = self._new_connection()
            phase = _Phase.CONNECT
            try:
                self._connect(conn, self.timeout)
                phase = _Phase.SEND
                conn.request("GET", target, headers=all_headers)
                phase = _Phase.RESPONSE
                resp = conn.getresponse()
            except (OSError, http.client.HTTPException) as exc:
                conn.close()
                timed_out = isinstance(exc, (socket.timeout, TimeoutError))
                if attempt < self.retries and not timed_out:
                    self._pause(attempt, None)
                    attempt += 1
                    continue
                raise self._connection_failed(
                    exc, phase, "GET", target, timed_out, attempt
                ) from exc
            if resp.status >= 400:
                data = resp.read()
                conn.close()
                retry_after = parse_retry_after(resp.headers.get("Retry-After"))
                if resp.status in RETRY_STATUSES and attempt < self.retries:
                    self._pause(attempt, retry_after)
                    attempt += 1
                    continue
                raise error_for_status(
                    resp.status,
                    data,
                    method="GET",
                    url=self.base_url + target,
                    retry_after=retry_after,
                    reason=resp.reason,
                )
            if conn.sock is not None:
                conn.sock.settimeout(read_timeout)
            return conn, resp


def _query_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    return str(value)


def is_htsched_error(exc: BaseException) -> bool:
    """True for exceptions raised by this client."""
    return isinstance(exc, HtschedError)
