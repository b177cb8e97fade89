"""The htsched client: :class:`Client` (service-wide resources) and :class:`Session` (one learner).

Every method returns plain Python data (dicts and lists parsed from the server's JSON) or numpy
arrays, and raises a subclass of :class:`~htsched.errors.HtschedError` on a refusal. See
``_http`` for the retry policy and ``_encode`` for how numpy values are sent.
"""

from __future__ import annotations

import http.client
import json
import os
import pathlib
import socket
import sys
import time
import urllib.parse
import warnings
from typing import (
    IO,
    Any,
    Callable,
    Dict,
    Iterable,
    Iterator,
    List,
    Mapping,
    Optional,
    Sequence,
    Union,
)

import numpy as np

from . import _encode, _protobuf, binpath
from ._http import Transport
from .errors import ConnectionFailed, HtschedError, InvalidInput, NotFound, ServerError, Unprocessable

__all__ = ["Client", "Session", "CertificateResult", "DEFAULT_URL"]

#: Where ``htsched serve`` listens without flags. ``HTSCHED_URL`` overrides it for ``Client()``.
DEFAULT_URL = "http://127.0.0.1:8080"

ArrayLike = Any
PathLike = Union[str, "os.PathLike[str]"]


def _quote(segment: str) -> str:
    return urllib.parse.quote(str(segment), safe="")


def _check_on_invalid(on_invalid: str) -> None:
    if on_invalid not in ("raise", "skip"):
        raise ValueError(f'on_invalid must be "raise" or "skip", got {on_invalid!r}')


class CertificateResult(dict):  # type: ignore[type-arg]
    """A finished certificate: a plain ``dict`` (SPEC §2.3) with two attributes.

    Attributes:
        id: the job id (for :meth:`Client.save_report`), or ``None`` when the server answered a
            ``wait=True`` submission at once (it then names no job).
        job: the job as ``GET /v1/certificates/{id}`` last showed it, without ``result``
            (status, timings), or ``None`` likewise.
    """

    id: Optional[str]
    job: Optional[Dict[str, Any]]

    def __init__(
        self,
        certificate: Mapping[str, Any],
        id: Optional[str] = None,
        job: Optional[Dict[str, Any]] = None,
    ) -> None:
        super().__init__(certificate)
        self.id = id
        self.job = job


class _ProgressBar:
    """A one-line text progress bar on a stream (redrawn with ``\\r`` on a terminal)."""

    WIDTH = 30

    def __init__(self, label: str, stream: Optional[IO[str]] = None) -> None:
        self.label = label
        self.stream = stream if stream is not None else sys.stderr
        isatty = getattr(self.stream, "isatty", None)
        self.tty = bool(isatty and isatty())
        self.started = time.monotonic()
        self.last_line: Optional[str] = None
        self.last_decile = -1
        self.last_status: Optional[str] = None

    def update(self, fraction: float, status: str) -> None:
        fraction = min(1.0, max(0.0, float(fraction)))
        filled = int(round(fraction * self.WIDTH))
        bar = "=" * filled + (">" if filled < self.WIDTH else "") + " " * (self.WIDTH - filled - 1)
        bar = bar[: self.WIDTH]
        elapsed = time.monotonic() - self.started
        line = f"{self.label} [{bar}] {fraction * 100:3.0f}% {status} {elapsed:.1f}s"
        if self.tty:
            if line != self.last_line:
                self.stream.write("\r" + line)
                self.stream.flush()
        else:
            decile = int(fraction * 10)
            if decile != self.last_decile or status != self.last_status:
                self.stream.write(line + "\n")
                self.stream.flush()
            self.last_decile = decile
        self.last_status = status
        self.last_line = line

    def close(self) -> None:
        if self.tty and self.last_line is not None:
            self.stream.write("\n")
            self.stream.flush()


class Client:
    """A connection to one htsched server.

    Holds a small pool of keep-alive HTTP connections (``http.client``; safe to share between
    threads, each request takes its own connection), the timeouts and the retry policy::

        c = Client("http://127.0.0.1:8080", timeout=30.0, retries=3, backoff=0.2)
        s = c.create_session(config={"preset": "robust", "w1": 200, "w2": 400, "h": 100})
        out = s.post_transitions(s=states, a=actions, r=rewards, s_next=next_states)
        eta = out["schedule"]["eta"]

    Args:
        base_url: the server, e.g. ``"http://127.0.0.1:8080"`` (default: ``$HTSCHED_URL``, else
            :data:`DEFAULT_URL`). A path prefix (behind a proxy) is kept.
        timeout: seconds for connecting and for every socket read and write (``None``: wait
            forever). Long-polls add their wait to it.
        retries: how many times a retryable failure is retried: connection errors before any
            answer, and 429/503 answers (honouring ``Retry-After``). See :mod:`htsched._http`.
        backoff: first pause between attempts in seconds; it doubles at every retry.
        headers: extra headers for every request (an auth header for a proxy, say).
        max_idle: idle keep-alive connections kept in the pool.
        keepalive_expiry: seconds after which an idle connection is not reused.
        wire: how transition batches and Q snapshots are encoded (default: ``$HTSCHED_WIRE``,
            else ``"auto"``): ``"auto"`` protobuf (``application/x-protobuf``) when the ``protobuf`` package is importable,
            else JSON; ``"json"``; or ``"protobuf"`` (raises ``ImportError`` without the
            package). Answers are JSON either way. A batch protobuf cannot carry as the JSON
            would (an empty column, a column of mixed values) is sent as JSON, so the server's
            answer, and its error, is the same.
    """

    def __init__(
        self,
        base_url: Optional[str] = None,
        timeout: Optional[float] = 30.0,
        retries: int = 3,
        backoff: float = 0.2,
        *,
        headers: Optional[Mapping[str, str]] = None,
        max_idle: int = 4,
        keepalive_expiry: float = 10.0,
        wire: Optional[str] = None,
    ) -> None:
        if wire is None:
            wire = os.environ.get("HTSCHED_WIRE", "auto")
        if wire not in ("auto", "json", "protobuf"):
            raise ValueError(f'wire must be "auto", "json" or "protobuf", not {wire!r}')
        if wire == "protobuf" and not _protobuf.available():
            raise ImportError(
                'wire="protobuf" needs the `protobuf` package (pip install "htsched[protobuf]")'
            )
        self.wire = "protobuf" if wire == "protobuf" or (
            wire == "auto" and _protobuf.available()
        ) else "json"
        if base_url is None:
            base_url = os.environ.get("HTSCHED_URL", DEFAULT_URL)
        self._transport = Transport(
            base_url,
            timeout=timeout,
            retries=retries,
            backoff=backoff,
            max_idle=max_idle,
            keepalive_expiry=keepalive_expiry,
            headers=headers,
        )

    # -- plumbing -------------------------------------------------------------------------

    @property
    def base_url(self) -> str:
        """The server's base URL."""
        return self._transport.base_url

    @property
    def timeout(self) -> Optional[float]:
        """The socket timeout in seconds."""
        return self._transport.timeout

    @property
    def retries(self) -> int:
        """How many times retryable failures are retried."""
        return self._transport.retries

    @property
    def backoff(self) -> float:
        """The first back-off pause in seconds."""
        return self._transport.backoff

    def close(self) -> None:
        """Close the pooled connections. The client may still be used (it reconnects)."""
        self._transport.close()
        self._transport._closed = False

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Client({self.base_url!r})"

    def _get_json(self, path: str, query: Optional[Mapping[str, Any]] = None, **kw: Any) -> Any:
        return self._transport.request("GET", path, query=query, **kw).json()

    def _post_json(
        self,
        path: str,
        body: Any,
        *,
        query: Optional[Mapping[str, Any]] = None,
        idempotent: bool = False,
        **kw: Any,
    ) -> Any:
        data = _encode.dumps(body) if body is not None else None
        response = self._transport.request(
            "POST",
            path,
            query=query,
            body=data,
            content_type="application/json",
            idempotent=idempotent,
            **kw,
        )
        return response.json()

    def _post_ingest(self, path: str, body: Dict[str, Any], encode: Any) -> Any:
        """POST an ingest body as protobuf when :attr:`wire` says so and it can be, else JSON."""
        if self.wire == "protobuf":
            try:
                data = encode(body)
            except (KeyError, TypeError, ValueError, OverflowError):
                data = None
            if data is not None:
                response = self._transport.request(
                    "POST", path, body=data, content_type=_protobuf.CONTENT_TYPE
                )
                return response.json()
        return self._post_json(path, body)

    # -- operations -----------------------------------------------------------------------

    def healthz(self) -> Dict[str, Any]:
        """``GET /healthz``: ``{status: "ok", version}`` when the process answers."""
        return self._get_json("/healthz")

    def readyz(self) -> Dict[str, Any]:
        """``GET /readyz``: ``{status: "ready", sessions}`` when the service accepts work."""
        return self._get_json("/readyz")

    def metrics(self) -> str:
        """``GET /metrics``: the Prometheus text exposition."""
        return self._transport.request("GET", "/metrics", headers={"Accept": "text/plain"}).text()

    def openapi(self) -> Dict[str, Any]:
        """``GET /v1/openapi.json``: the OpenAPI document of every route."""
        return self._get_json("/v1/openapi.json")

    def wait_until_healthy(self, timeout: float = 30.0, interval: float = 0.05) -> Dict[str, Any]:
        """Poll ``/healthz`` until it answers (ignoring connection errors) or ``timeout`` passes.

        Raises:
            ConnectionFailed: the server did not answer within ``timeout`` seconds.
        """
        deadline = time.monotonic() + timeout
        probe = Transport(self.base_url, timeout=min(2.0, timeout), retries=0)
        last: Optional[BaseException] = None
        try:
            while True:
                try:
                    return probe.request("GET", "/healthz").json()
                except (ConnectionFailed, HtschedError) as exc:
                    last = exc
                if time.monotonic() >= deadline:
                    raise ConnectionFailed(
                        f"{self.base_url} did not answer /healthz within {timeout} s: {last}",
                        cause=last,
                    )
                time.sleep(interval)
        finally:
            probe.close()

    # -- sessions -------------------------------------------------------------------------

    def create_session(
        self,
        config: Optional[Mapping[str, Any]] = None,
        id: Optional[str] = None,
        labels: Optional[Mapping[str, str]] = None,
        *,
        put: Optional[bool] = None,
    ) -> "Session":
        """Create a session (one learner): ``PUT /v1/sessions/{id}`` when an id is given,
        ``POST /v1/sessions`` otherwise. Both answer the same.

        Args:
            config: any fields of SPEC §1.1 (``{"preset": "robust", "w1": 200, ...}``); omitted
                fields take the server's defaults. The resolved config is ``session.config``.
            id: the session id (default: the server picks one). Behind a proxy that shards
                sessions by id (``deploy/nginx``, ``deploy/k8s``) name it: only the path of a
                ``PUT`` can be routed, and the proxy refuses ``POST /v1/sessions``.
            labels: free-form string labels.
            put: ``None`` (default): ``PUT`` when ``id`` is given, else ``POST``; ``True``:
                always ``PUT`` (``id`` is then required); ``False``: always ``POST``, with the
                id in the body (servers older than ``PUT /v1/sessions/{id}``).

        Returns:
            a :class:`Session` whose ``created`` is the full 201 answer
            ``{id, config, labels, schedule, derived_bounds}``.

        Raises:
            Conflict: ``session_exists``, the id is taken.
            BadRequest: ``invalid_config``; ``field`` names the config field (``config.w2``),
                or ``id`` for an id outside 1–128 characters of ``[A-Za-z0-9._-]``.
            RateLimited: the server's session cap (after the retries).
            ValueError: ``put=True`` without an ``id``.

        Not resent after the request was written, ``PUT`` included (a resent creation that had
        been applied would answer 409): a dropped connection raises :class:`ConnectionFailed`;
        look the id up with :meth:`get_session`.
        """
        if put is None:
            put = id is not None
        if put and id is None:
            raise ValueError("create_session(put=True) needs an id: the PUT path names the session")
        body: Dict[str, Any] = {}
        if id is not None and not put:
            body["id"] = id
        if config is not None:
            body["config"] = dict(config)
        if labels is not None:
            body["labels"] = dict(labels)
        if put:
            assert id is not None
            response = self._transport.request(
                "PUT",
                f"/v1/sessions/{_quote(id)}",
                body=_encode.dumps(body),
                content_type="application/json",
                idempotent=False,
            )
            created = response.json()
        else:
            created = self._post_json("/v1/sessions", body)
        return Session(self, created["id"], created=created)

    def session(self, id: str) -> "Session":
        """A handle on an existing session (no request is made)."""
        return Session(self, id)

    def list_sessions(self) -> List[Dict[str, Any]]:
        """``GET /v1/sessions``: ``[{id, step, regime, version, last_activity_ms}]`` sorted by id."""
        return list(self._get_json("/v1/sessions")["sessions"])

    def get_session(self, id: str) -> Dict[str, Any]:
        """``GET /v1/sessions/{id}``: config, labels, counters, window fill, memory, schedule.

        Raises:
            NotFound: unknown session.
        """
        return self._get_json(f"/v1/sessions/{_quote(id)}")

    def delete_session(self, id: str) -> None:
        """``DELETE /v1/sessions/{id}``: remove it and its metric series.

        Raises:
            NotFound: unknown session.
        """
        self._transport.request("DELETE", f"/v1/sessions/{_quote(id)}")

    # -- certificates ---------------------------------------------------------------------

    def ring_example(self, regime: str = "length", n: int = 20, **params: Any) -> Dict[str, Any]:
        """``GET /v1/examples/ring``: the paper's ring path (App. F) as certificate input.

        Args:
            regime: ``"length"``, ``"curvature"`` or ``"kink"``.
            n: states on the ring (3–400).
            **params: other query parameters, e.g. ``k=101`` knots along τ (2–201).
        """
        query: Dict[str, Any] = {"regime": regime, "n": n}
        query.update(params)
        return self._get_json("/v1/examples/ring", query=query)

    def submit_certificate(self, path: Union[Mapping[str, Any], bytes], binary: bool = False) -> str:
        """``POST /v1/certificates``: queue a certificate job and return its id.

        Args:
            path: the path of tabular MDPs (SPEC §2.1): ``{gamma, n_states, n_actions, metric?,
                path, options?}``; numpy arrays are accepted anywhere. ``bytes`` are sent as
                an already encoded binary path (:mod:`htsched.binpath`).
            binary: send the path as a binary path (raw float64 arrays beside a JSON header,
                :func:`htsched.binpath.encode_path`) rather than JSON: for large kernels, which
                the server reads in a fraction of the time (and under its own body limit,
                ``certify.max_binary_body_bytes``).

        Raises:
            BadRequest: malformed JSON. Unprocessable: an invalid path (``field`` names it).
            PayloadTooLarge: the body is over the server's limit.
            RateLimited: the pool is full (after the retries).
        """
        if binary or isinstance(path, (bytes, bytearray)):
            answer = self._transport.request(
                "POST",
                "/v1/certificates",
                body=_path_bytes(path),
                content_type=binpath.MEDIA_TYPE,
                idempotent=False,
            ).json()
        else:
            answer = self._post_json("/v1/certificates", path)
        return str(answer["id"])

    def certificate(self, id: str) -> Dict[str, Any]:
        """``GET /v1/certificates/{id}``: ``{id, status, progress, submitted_ms, ..., result?}``.

        Raises:
            NotFound: unknown job (never submitted, deleted, or dropped after newer jobs).
        """
        return self._get_json(f"/v1/certificates/{_quote(id)}")

    def delete_certificate(self, id: str) -> None:
        """``DELETE /v1/certificates/{id}``: remove (and cancel) the job.

        Raises:
            NotFound: unknown job.
        """
        self._transport.request("DELETE", f"/v1/certificates/{_quote(id)}")

    def report(self, id: str) -> str:
        """``GET /v1/certificates/{id}/report``: the self-contained HTML report.

        Raises:
            Conflict: ``certificate_not_done`` or ``certificate_failed``. NotFound: unknown job.
        """
        response = self._transport.request(
            "GET", f"/v1/certificates/{_quote(id)}/report", headers={"Accept": "text/html"}
        )
        return response.text()

    def save_report(self, id: str, filename: PathLike) -> pathlib.Path:
        """Write the HTML report of a finished job to ``filename`` and return its path."""
        html = self.report(id)
        target = pathlib.Path(filename)
        target.write_text(html, encoding="utf-8")
        return target

    def wait_certificate(
        self,
        id: str,
        *,
        progress: bool = True,
        poll_interval: float = 0.2,
        timeout: Optional[float] = None,
        stream: Optional[IO[str]] = None,
    ) -> CertificateResult:
        """Poll a job until it is done and return its certificate.

        Args:
            progress: draw a text progress bar on ``stream`` (default standard error).
            poll_interval: the longest pause between polls, in seconds (the first polls are
                quicker).
            timeout: give up after this many seconds (``TimeoutError``); the job goes on.

        Raises:
            Unprocessable: the job failed on its input (``invalid_input``, ``unsupported``).
            ServerError: the job failed in the engine (``numerical``, ``internal``).
            NotFound: the job was deleted meanwhile.
        """
        deadline = None if timeout is None else time.monotonic() + timeout
        bar = _ProgressBar(f"certificate {id[:8]}", stream) if progress else None
        pause = min(0.02, poll_interval)
        try:
            while True:
                job = self.certificate(id)
                status = str(job.get("status"))
                if bar is not None:
                    bar.update(float(job.get("progress") or 0.0), status)
                if status == "done":
                    result = job.pop("result", None)
                    if result is None:
                        raise ServerError(
                            f"certificate job `{id}` is done but carries no result",
                            status=None,
                            code="internal",
                            body=job,
                        )
                    return CertificateResult(result, id=id, job=job)
                if status == "failed":
                    raise _job_failure(id, job)
                if deadline is not None and time.monotonic() >= deadline:
                    raise TimeoutError(
                        f"certificate job `{id}` is still {status} after {timeout} s "
                        f"({float(job.get('progress') or 0) * 100:.0f}%); it goes on"
                    )
                time.sleep(pause)
                pause = min(poll_interval, pause * 2)
        finally:
            if bar is not None:
                bar.close()

    def certify(
        self,
        path: Union[Mapping[str, Any], bytes],
        wait: bool = False,
        progress: bool = True,
        *,
        binary: bool = False,
        poll_interval: float = 0.2,
        timeout: Optional[float] = None,
        stream: Optional[IO[str]] = None,
    ) -> CertificateResult:
        """Certify a path: submit it, poll the job and return the finished certificate.

        Args:
            path: the path input (SPEC §2.1), or an encoded binary path (``bytes``).
            binary: send it as a binary path (see :meth:`submit_certificate`); the certificate
                is the same as for JSON.
            wait: ask the server to answer a small path at once (``?wait=true``); the answer then
                names no job, so the result's ``id`` is ``None`` (no report can be fetched). A
                path too large to wait for is polled as usual.
            progress: show a text progress bar on standard error (or ``stream``) while polling.
            poll_interval, timeout: see :meth:`wait_certificate`.

        Returns:
            the certificate (a dict; ``.id`` is the job id for :meth:`save_report`).
        """
        query = {"wait": "true"} if wait else None
        read_timeout: Any = "default"
        if wait and self.timeout is not None:
            read_timeout = self.timeout + 25.0  # the server waits up to 20 s
        as_binary = binary or isinstance(path, (bytes, bytearray))
        response = self._transport.request(
            "POST",
            "/v1/certificates",
            query=query,
            body=_path_bytes(path) if as_binary else _encode.dumps(path),
            content_type=binpath.MEDIA_TYPE if as_binary else "application/json",
            idempotent=False,
            read_timeout=read_timeout,
        )
        answer = response.json()
        if response.status == 200:
            if progress:
                bar = _ProgressBar("certificate", stream)
                bar.update(1.0, "done")
                bar.close()
            return CertificateResult(answer, id=None, job=None)
        return self.wait_certificate(
            str(answer["id"]),
            progress=progress,
            poll_interval=poll_interval,
            timeout=timeout,
            stream=stream,
        )


def _path_bytes(path: Union[Mapping[str, Any], bytes]) -> bytes:
    """A binary path: encoded here, or as given."""
    if isinstance(path, (bytes, bytearray)):
        return bytes(path)
    return binpath.encode_path(path)


def _job_failure(id: str, job: Dict[str, Any]) -> HtschedError:
    error = job.get("error") or {}
    code = error.get("code") or "internal"
    message = f"certificate job `{id}` failed: {error.get('message', 'no message')}"
    cls = Unprocessable if code in ("invalid_input", "unsupported") else ServerError
    status = 422 if cls is Unprocessable else 500
    return cls(message, status=status, code=code, field=error.get("field"), body=job)


class _SseEvent:
    __slots__ = ("event", "data", "id")

    def __init__(self, event: str, data: str, id: Optional[str]) -> None:
        self.event = event
        self.data = data
        self.id = id


def _sse_events(
    resp: http.client.HTTPResponse,
    sock_timeout: Callable[[], Optional[float]],
    conn: http.client.HTTPConnection,
) -> Iterator[_SseEvent]:
    """Parse a ``text/event-stream`` body into events (comments and retry lines ignored)."""
    event = ""
    data: List[str] = []
    last_id: Optional[str] = None
    while True:
        timeout = sock_timeout()
        if conn.sock is not None:
            conn.sock.settimeout(timeout)
        raw = resp.readline()
        if not raw:
            return
        line = raw.decode("utf-8", errors="replace").rstrip("\r\n")
        if not line:
            if data:
                yield _SseEvent(event or "message", "\n".join(data), last_id)
            event, data = "", []
            continue
        if line.startswith(":"):
            continue
        name, _, value = line.partition(":")
        if value.startswith(" "):
            value = value[1:]
        if name == "event":
            event = value
        elif name == "data":
            data.append(value)
        elif name == "id":
            last_id = value


_SMOOTHED = ("pl", "curv", "kink")
_INT_FIELDS = {"tick", "version", "step", "next_tick", "depth", "budget"}
_BOOL_FIELDS = {"applied", "warming_up"}
#: the columns of :meth:`Session.history_arrays`, in order, with their dtypes
HISTORY_COLUMNS = (
    "tick",
    "applied",
    "version",
    "step",
    "next_tick",
    "eta",
    "nu",
    "lambda",
    "depth",
    "budget",
    "multiplier_eta",
    "multiplier_nu",
    "multiplier_lambda",
    "pl",
    "curv",
    "kink",
    "raw_dr",
    "raw_dp",
    "raw_pl",
    "raw_curv",
    "raw_gap",
    "raw_kink",
    "geometric_load",
    "warming_up",
    "gap_age",
)


def _flatten(entry: Mapping[str, Any], prefix: str = "") -> Dict[str, Any]:
    out: Dict[str, Any] = {}
    for key, value in entry.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out.update(_flatten(value, name + "_"))
        else:
            out[name] = value
    return out


def _column_name(flat: str) -> str:
    if flat.startswith("proxies_smoothed_"):
        return flat[len("proxies_smoothed_") :]
    if flat.startswith("proxies_raw_"):
        return "raw_" + flat[len("proxies_raw_") :]
    if flat.startswith("proxies_"):  # another proxy group (e.g. a newer server's `drift`)
        return flat[len("proxies_") :]
    if flat.startswith("multipliers_"):
        return "multiplier_" + flat[len("multipliers_") :]
    return flat


def history_to_arrays(entries: Sequence[Mapping[str, Any]]) -> Dict[str, np.ndarray]:
    """Columns of a history (see :meth:`Session.history_arrays`)."""
    rows = [{_column_name(k): v for k, v in _flatten(e).items()} for e in entries]
    names: List[str] = list(HISTORY_COLUMNS)
    for row in rows:
        for name, value in row.items():
            if name in names or name == "regime":
                continue
            if value is None or (isinstance(value, (int, float)) and not isinstance(value, str)):
                names.append(name)
    arrays: Dict[str, np.ndarray] = {}
    for name in names:
        values = [row.get(name) for row in rows]
        if name in _BOOL_FIELDS or (values and all(isinstance(v, bool) for v in values)):
            arrays[name] = np.array([bool(v) for v in values], dtype=bool)
        elif name in _INT_FIELDS and all(isinstance(v, int) for v in values):
            arrays[name] = np.array(values, dtype=np.int64)
        else:
            if values and all(v is None for v in values) and name not in HISTORY_COLUMNS:
                continue
            if any(isinstance(v, (list, dict, str)) for v in values):
                continue
            arrays[name] = np.array(
                [np.nan if v is None else float(v) for v in values], dtype=np.float64
            )
    arrays["regime"] = np.array([str(row.get("regime", "")) for row in rows], dtype=str)
    return arrays


class Session:
    """One training session (one learner) on the server.

    Get one from :meth:`Client.create_session` (then ``created`` holds the 201 answer) or
    :meth:`Client.session` (a handle; no request is made).

    Attributes:
        id: the session id.
        created: the full answer of ``POST /v1/sessions`` (``None`` for a handle).
    """

    def __init__(self, client: Client, id: str, *, created: Optional[Dict[str, Any]] = None):
        self.client = client
        self.id = str(id)
        self.created = created
        self._config: Optional[Dict[str, Any]] = created.get("config") if created else None

    def __repr__(self) -> str:
        return f"Session({self.id!r}, url={self.client.base_url!r})"

    def __eq__(self, other: object) -> bool:
        return (
            isinstance(other, Session)
            and other.id == self.id
            and other.client.base_url == self.client.base_url
        )

    def __hash__(self) -> int:
        return hash((self.client.base_url, self.id))

    @property
    def _base(self) -> str:
        return f"/v1/sessions/{_quote(self.id)}"

    @property
    def _transport(self) -> Transport:
        return self.client._transport

    @property
    def config(self) -> Dict[str, Any]:
        """The resolved config (from the creation answer, else fetched once with :meth:`detail`)."""
        if self._config is None:
            self._config = self.detail()["config"]
        return self._config

    # -- resource -------------------------------------------------------------------------

    def detail(self) -> Dict[str, Any]:
        """``GET /v1/sessions/{id}``: config, labels, counters (``transitions_total``,
        ``snapshots_total``, ``ticks_total``, ...), window fill, memory and the schedule."""
        detail = self.client._get_json(self._base)
        self._config = detail.get("config", self._config)
        return detail

    def delete(self) -> None:
        """``DELETE /v1/sessions/{id}``; its schedule streams and long-polls end."""
        self._transport.request("DELETE", self._base)

    # -- ingest ---------------------------------------------------------------------------

    def post_transitions(
        self,
        *,
        s: Optional[ArrayLike] = None,
        a: Optional[ArrayLike] = None,
        r: ArrayLike,
        s_next: Optional[ArrayLike] = None,
        t: Optional[ArrayLike] = None,
        key: Optional[ArrayLike] = None,
        state: Optional[ArrayLike] = None,
        phi_next: Optional[ArrayLike] = None,
        snapshot: Optional[Mapping[str, Any]] = None,
        on_invalid: str = "raise",
    ) -> Dict[str, Any]:
        """``POST /v1/sessions/{id}/transitions``: one columnar batch, validated whole.

        Tabular sessions send ``s``, ``a``, ``r``, ``s_next``; vector sessions ``a``, ``r``,
        ``phi_next`` and ``key`` or ``state``. ``t`` (steps) is optional: omitted, steps
        continue from the session's step. Columns may be numpy arrays or lists; integer
        columns go as JSON integers, float columns as floats (exactly, via ``tolist()``);
        ``None`` columns are left out.

        Args:
            snapshot: optionally the Q snapshot taken at the batch's *last* step, sent in the
                same request as the body field ``snapshot``: ``{"q": B×A array, "weights":
                B-vector (optional)}`` or ``{"candidates": ragged rows, "weights"?}``. The
                server counts it at the tick of that step (needs a server that knows the
                field; older ones refuse it with 422 ``invalid_json``).
            on_invalid: what to do with a snapshot the server would refuse (non-finite values or
                ``|Q| > 1e100``, a diverged learner): ``"raise"`` (default) raises
                :class:`~htsched.errors.InvalidInput` and sends nothing; ``"skip"`` drops the
                snapshot with a ``warnings.warn`` and sends the batch without it.

        Returns:
            ``{accepted, step, ticks, updates, holds, schedule}`` (plus ``snapshot: {gap, kink,
            tick}`` when a snapshot was sent).

        Raises:
            Unprocessable: 422, bad values (ragged or mismatched columns, out-of-range ids,
                decreasing steps, wrong φ dimension); ``field`` names the element.
            Conflict: 409 ``step_conflict``, the first step is below the session's step.
            NotFound: unknown session. PayloadTooLarge: over ``limits.max_body_bytes``.
            InvalidInput: a non-finite float, refused before sending (JSON has no NaN).
            ConnectionFailed: see below.

        Never sent twice. It is retried only when it certainly was not applied: the connection
        failed before the request was written (refused, or a write that did not complete), or
        the server refused it whole with 429/503. If the connection drops *after* the request
        was sent, :class:`~htsched.errors.ConnectionFailed` is raised with ``sent=True`` and
        nothing is retried: the batch may or may not have been applied. To find out, compare
        ``session.detail()["transitions_total"]`` with its value before the call (or resend
        it with explicit ``t`` steps — a batch that was applied is then refused with 409).
        """
        _check_on_invalid(on_invalid)
        body = _encode.batch_body(
            {
                "t": t,
                "s": s,
                "a": a,
                "r": r,
                "s_next": s_next,
                "key": key,
                "state": state,
                "phi_next": phi_next,
            }
        )
        if snapshot is not None:
            encoded = self._snapshot_field(snapshot, on_invalid)
            if encoded is not None:
                body["snapshot"] = encoded
        return self.client._post_ingest(
            f"{self._base}/transitions", body, _protobuf.encode_batch
        )

    def _snapshot_field(
        self, snapshot: Mapping[str, Any], on_invalid: str
    ) -> Optional[Dict[str, Any]]:
        snapshot = dict(snapshot)
        problem, field, encoded = _encode.snapshot_problem(
            snapshot.pop("q", None),
            snapshot.pop("candidates", None),
            snapshot.pop("weights", None),
            prefix="snapshot.",
        )
        if problem is not None:
            self._invalid_snapshot(problem, field, on_invalid, "the batch is sent without it")
            return None
        encoded.update(snapshot)  # other fields are passed through as they are
        return encoded

    def _invalid_snapshot(
        self,
        problem: str,
        field: Optional[str],
        on_invalid: str,
        consequence: str,
        stacklevel: int = 4,
    ) -> None:
        message = f"Q snapshot refused at `{field}`: {problem}"
        if on_invalid == "skip":
            warnings.warn(
                f"htsched session {self.id}: {message}; {consequence}", stacklevel=stacklevel
            )
            return None
        raise InvalidInput(
            message + " (the server refuses it with 422; refused by the client, nothing was sent;"
            ' pass on_invalid="skip" to drop it)',
            status=422,
            code="invalid_input",
            field=field,
        )

    def post_q_snapshot(
        self,
        q: Optional[ArrayLike] = None,
        *,
        candidates: Optional[Sequence[ArrayLike]] = None,
        t: Optional[int] = None,
        weights: Optional[ArrayLike] = None,
        on_invalid: str = "raise",
    ) -> Optional[Dict[str, Any]]:
        """``POST /v1/sessions/{id}/q-snapshots``: Q values of a few states.

        Args:
            q: a B×A matrix (discrete actions), or
            candidates: per state the values of a few candidate actions (ragged rows allowed).
            t: the step of the snapshot (default: the session's step).
            weights: optional per-state weights (B values; needs a server that knows them).
            on_invalid: ``"raise"`` (default) or ``"skip"`` for a snapshot with non-finite
                values or ``|Q| > 1e100``: skipping warns and sends nothing (returns ``None``).

        Returns:
            ``{gap, kink, schedule}`` (newer servers add ``tick``), or ``None`` when skipped.

        Not resent once written (same rule as :meth:`post_transitions`; compare
        ``detail()["snapshots_total"]`` after a :class:`ConnectionFailed`).
        """
        _check_on_invalid(on_invalid)
        problem, field, encoded = _encode.snapshot_problem(q, candidates, weights)
        if problem is not None:
            self._invalid_snapshot(problem, field, on_invalid, "nothing is sent", stacklevel=3)
            return None
        body: Dict[str, Any] = {}
        if t is not None:
            body["t"] = int(t)
        body.update(encoded)
        return self.client._post_ingest(
            f"{self._base}/q-snapshots", body, _protobuf.encode_snapshot
        )

    def stream_transitions(
        self,
        items: Iterable[Mapping[str, Any]],
        chunk_lines: int = 256,
        *,
        flush_interval: float = 0.25,
        on_invalid: str = "raise",
    ) -> Dict[str, Any]:
        """Stream transitions as one NDJSON request body (chunked transfer encoding).

        Each item becomes one line: a columnar batch (a dict whose ``r`` is a sequence or
        array, columns as in :meth:`post_transitions`) or one transition (``{"s": 0, "a": 1,
        "r": 0.5, "s_next": 1}``, scalars). The server applies each line as it arrives, so
        the schedule and its SSE stream are current while the body still streams. The
        iterable is consumed lazily: a generator fed by the training loop works.

        A line may carry its own ``snapshot`` (as in :meth:`post_transitions`; needs a server
        that knows the field).

        Args:
            chunk_lines: lines written per HTTP chunk.
            flush_interval: also write a chunk when this many seconds passed since the last
                one (checked as items arrive), so a slow producer is not held back.
            on_invalid: for a line's snapshot the server would refuse: ``"raise"`` or
                ``"skip"`` (warn and send the line without it), as in :meth:`post_transitions`.

        Returns:
            ``{accepted, step, ticks, updates, holds, lines, schedule}``.

        Raises:
            HtschedError subclass of the first bad line's status; ``e.line``,
            ``e.applied_lines`` and ``e.applied_transitions`` say where it stopped (the lines
            before it stay applied; resume after them).
            InvalidInput: an item with a non-finite value (or a bad snapshot with
            ``on_invalid="raise"``); the stream ends there, the lines sent before it stay applied.
            ConnectionFailed: a stream is never resent, only the connection itself is retried;
            after a drop, ``detail()["transitions_total"]`` tells what was applied.
        """
        _check_on_invalid(on_invalid)
        chunk_lines = max(1, int(chunk_lines))

        def line(item: Mapping[str, Any]) -> bytes:
            fields = dict(item)
            snapshot = fields.pop("snapshot", None)
            obj = _encode.line_object(fields)
            if snapshot is not None:
                encoded = self._snapshot_field(snapshot, on_invalid)
                if encoded is not None:
                    obj["snapshot"] = encoded
            return _encode.dumps(obj) + b"\n"

        def chunks() -> Iterator[bytes]:
            pending: List[bytes] = []
            last = time.monotonic()
            for item in items:
                pending.append(line(item))
                now = time.monotonic()
                if len(pending) >= chunk_lines or now - last >= flush_interval:
                    yield b"".join(pending)
                    pending = []
                    last = now
            if pending:
                yield b"".join(pending)

        response = self._transport.send_chunked(
            "POST",
            f"{self._base}/transitions",
            chunks(),
            content_type="application/x-ndjson",
        )
        return response.json()

    # -- schedule -------------------------------------------------------------------------

    def schedule(
        self, after_version: Optional[int] = None, wait_ms: Optional[int] = None
    ) -> Dict[str, Any]:
        """``GET /v1/sessions/{id}/schedule``: the current schedule.

        With ``after_version=N`` this long-polls: the answer comes as soon as the schedule's
        ``version`` exceeds N (at once if it already does), or after ``wait_ms`` milliseconds
        (default and cap: the server's ``max_long_poll_ms``, 60 s by default) with the current
        schedule — compare ``version`` to tell which.

        Returns:
            ``{version, step, next_tick, eta, nu, lambda, depth, budget, multipliers, proxies:
            {raw, smoothed}, geometric_load, regime, warming_up, gap_age}``.
        """
        query: Dict[str, Any] = {}
        read_timeout: Any = "default"
        if after_version is not None:
            query["after_version"] = int(after_version)
            if self.client.timeout is not None:
                wait_s = (wait_ms / 1000.0) if wait_ms is not None else 3600.0
                read_timeout = self.client.timeout + wait_s
        if wait_ms is not None:
            query["wait_ms"] = int(wait_ms)
        return self.client._get_json(f"{self._base}/schedule", query, read_timeout=read_timeout)

    def follow(self, timeout: Optional[float] = None) -> Iterator[Dict[str, Any]]:
        """Follow ``GET /v1/sessions/{id}/schedule/stream`` (Server-Sent Events).

        Yields the current schedule first, then one schedule per applied update (a batch that
        applies several updates at once is seen as its last one; the history has every tick).
        A dropped connection is reopened (up to ``retries`` times in a row) and versions
        already seen are skipped.

        Args:
            timeout: stop quietly after this many seconds (``None``: until the stream ends,
                when the session is deleted or the server stops, or the caller breaks out).
        """
        deadline = None if timeout is None else time.monotonic() + timeout

        def remaining() -> Optional[float]:
            if deadline is None:
                return None
            return max(0.001, deadline - time.monotonic())

        last_version: Optional[int] = None
        failures = 0
        path = f"{self._base}/schedule/stream"
        while True:
            if deadline is not None and time.monotonic() >= deadline:
                return
            try:
                conn, resp = self._transport.open_stream(
                    path, read_timeout=remaining(), headers={"Accept": "text/event-stream"}
                )
            except NotFound:
                if last_version is not None:
                    return  # deleted while we were reconnecting
                raise
            try:
                for event in _sse_events(resp, remaining, conn):
                    if event.event not in ("schedule", "message"):
                        continue
                    schedule = json.loads(event.data)
                    version = schedule.get("version") if isinstance(schedule, dict) else None
                    if (
                        last_version is not None
                        and isinstance(version, int)
                        and version <= last_version
                    ):
                        continue
                    if isinstance(version, int):
                        last_version = version
                    failures = 0
                    yield schedule
                return  # the server ended the stream
            except (socket.timeout, TimeoutError):
                if deadline is not None and time.monotonic() >= deadline - 0.01:
                    return
                failures += 1
                cause: BaseException = sys.exc_info()[1]  # type: ignore[assignment]
            except (OSError, http.client.HTTPException) as exc:
                failures += 1
                cause = exc
            finally:
                conn.close()
            if failures > self.client.retries:
                raise ConnectionFailed(
                    f"schedule stream of session `{self.id}` dropped {failures} time(s): {cause}",
                    sent=True,
                    cause=cause,
                    method="GET",
                    url=self.client.base_url + path,
                )
            self._transport._pause(failures - 1, None)

    # -- history --------------------------------------------------------------------------

    def history(self) -> List[Dict[str, Any]]:
        """``GET /v1/sessions/{id}/history``: per-tick entries, oldest first (a bounded ring).

        Each entry is the schedule as it stood after a tick plus ``tick`` and ``applied``.
        """
        return list(self.client._get_json(f"{self._base}/history")["entries"])

    def history_csv(self) -> str:
        """``GET /v1/sessions/{id}/history?format=csv``: one flat row per tick, header first."""
        return self._transport.request(
            "GET", f"{self._base}/history", query={"format": "csv"}, headers={"Accept": "text/csv"}
        ).text()

    def history_arrays(self) -> Dict[str, np.ndarray]:
        """The history as columns, one numpy array per field, one element per tick.

        Columns: ``tick``, ``version``, ``step``, ``next_tick``, ``depth``, ``budget`` (int64);
        ``applied``, ``warming_up`` (bool); ``eta``, ``nu``, ``lambda``,
        ``multiplier_{eta,nu,lambda}``, the smoothed proxies ``pl``, ``curv``, ``kink``, the raw
        ones ``raw_{dr,dp,pl,curv,gap,kink}``, ``geometric_load`` and ``gap_age`` (float64, NaN
        where the server sent null); ``regime`` (str); plus any other numeric or boolean field
        a newer server adds, flattened as ``parent_child`` (another proxy group ``proxies.g.x``
        as ``g_x``).
        """
        return history_to_arrays(self.history())
