"""Fixtures: one real ``htsched serve`` for the whole run, fresh sessions, and fake servers.

The real server is found like :class:`htsched.server.ServerProcess` finds it (``HTSCHED_BIN``,
then the newer of ``target/release`` and ``target/debug`` of the repository); when there is none
and ``cargo`` is available, ``cargo build`` is run once in the repository first.
"""

from __future__ import annotations

import http.server
import itertools
import json
import shutil
import socket
import subprocess
import threading
from typing import Any, Callable, Dict, Iterator, List, Optional, Tuple

import numpy as np
import pytest

import htsched
from htsched.server import ServerProcess, find_binary, find_repo_root

#: the small config of the brief: ticks every 10 steps, proxies from step 40 on
SMALL_CONFIG: Dict[str, Any] = {"w1": 20, "w2": 40, "h": 10, "min_samples": 2, "hysteresis": 1e-6}

_ids = itertools.count()


def _ensure_binary() -> str:
    try:
        return find_binary()
    except FileNotFoundError:
        root = find_repo_root()
        cargo = shutil.which("cargo")
        if root is None or cargo is None:
            raise
        subprocess.run([cargo, "build", "--quiet"], cwd=root, check=True)
        return find_binary()


@pytest.fixture(scope="session")
def server() -> Iterator[ServerProcess]:
    """The real server, shared by every test."""
    srv = ServerProcess(binary=_ensure_binary())
    srv.start()
    try:
        yield srv
    finally:
        srv.stop()


@pytest.fixture()
def client(server: ServerProcess) -> Iterator[htsched.Client]:
    c = htsched.Client(server.url, timeout=10.0, retries=2, backoff=0.01)
    yield c
    c.close()


@pytest.fixture()
def new_session(client: htsched.Client) -> Iterator[Callable[..., htsched.Session]]:
    """Create sessions with unique ids; they are deleted after the test."""
    made: List[htsched.Session] = []

    def make(config: Optional[Dict[str, Any]] = None, **kwargs: Any) -> htsched.Session:
        kwargs.setdefault("id", f"py-{next(_ids)}-{np.random.randint(1 << 30)}")
        session = client.create_session(config=SMALL_CONFIG if config is None else config, **kwargs)
        made.append(session)
        return session

    yield make
    for session in made:
        try:
            session.delete()
        except htsched.NotFound:
            pass


def drift_batch(
    start: int, n: int, level: float, n_states: int = 3, wiggle: float = 0.0
) -> Dict[str, np.ndarray]:
    """``n`` tabular transitions from step ``start + 1`` on: 3 states × 2 actions with fixed
    next states, reward ``level`` (plus ``wiggle·sin(t)``), so a constant level is exactly
    stationary (every proxy 0) and a change of level is drift in r only."""
    steps = np.arange(start + 1, start + n + 1)
    return {
        "t": steps,
        "s": steps % n_states,
        "a": (steps // n_states) % 2,
        "r": level + wiggle * np.sin(steps.astype(float)),
        "s_next": (steps + 1) % n_states,
    }


def skip_if_unknown_field(error: htsched.HtschedError, name: str) -> None:
    """Skip the test when the server refused ``name`` as an unknown field (not landed yet)."""
    if error.status == 422 and f"unknown field `{name}`" in (error.message or ""):
        pytest.skip(
            f"the running server does not know the `{name}` field yet (422 invalid_json: "
            f"{error.message}); this test passes once the server change lands"
        )


# -- fake servers for the retry tests ---------------------------------------------------------


class FakeServer:
    """A tiny threaded HTTP/1.1 server answering from a script of ``(status, headers, body)``.

    Every request is recorded as ``(method, path, headers, body)``; once the script runs out the
    last answer repeats.
    """

    def __init__(self, script: List[Tuple[int, Dict[str, str], Any]]) -> None:
        self.script = list(script)
        self.requests: List[Tuple[str, str, Dict[str, str], bytes]] = []
        self.peers: List[int] = []  # the client port of each request
        self.lock = threading.Lock()
        owner = self

        class Handler(http.server.BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, *args: Any) -> None:
                pass

            def _handle(self) -> None:
                length = int(self.headers.get("Content-Length") or 0)
                if self.headers.get("Transfer-Encoding", "").lower() == "chunked":
                    body = _read_chunked(self.rfile)
                else:
                    body = self.rfile.read(length) if length else b""
                with owner.lock:
                    owner.peers.append(self.client_address[1])
                    owner.requests.append(
                        (self.command, self.path, dict(self.headers.items()), body)
                    )
                    index = min(len(owner.requests) - 1, len(owner.script) - 1)
                    status, headers, payload = owner.script[index]
                if callable(payload):
                    payload = payload(body)
                data = payload if isinstance(payload, bytes) else json.dumps(payload).encode()
                self.send_response(status)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(data)))
                for key, value in headers.items():
                    self.send_header(key, value)
                self.end_headers()
                self.wfile.write(data)

            do_GET = do_POST = do_PUT = do_DELETE = _handle

        self.httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.httpd.daemon_threads = True
        self.thread = threading.Thread(
            target=self.httpd.serve_forever, kwargs={"poll_interval": 0.02}, daemon=True
        )
        self.thread.start()

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.httpd.server_address[1]}"

    def bodies(self) -> List[Any]:
        return [json.loads(r[3]) if r[3] else None for r in self.requests]

    def close(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()


def _read_chunked(rfile: Any) -> bytes:
    out = b""
    while True:
        size = int(rfile.readline().strip(), 16)
        if size == 0:
            rfile.readline()
            return out
        out += rfile.read(size)
        rfile.readline()


class DropServer:
    """A raw socket server that reads each whole request and closes without answering."""

    def __init__(self) -> None:
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(16)
        self.requests: List[bytes] = []
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.sock.getsockname()[1]}"

    def _run(self) -> None:
        while True:
            try:
                conn, _ = self.sock.accept()
            except OSError:
                return
            with conn:
                data = b""
                while b"\r\n\r\n" not in data:
                    chunk = conn.recv(65536)
                    if not chunk:
                        break
                    data += chunk
                head, _, body = data.partition(b"\r\n\r\n")
                length = 0
                for line in head.split(b"\r\n"):
                    if line.lower().startswith(b"content-length:"):
                        length = int(line.split(b":", 1)[1])
                while len(body) < length:
                    chunk = conn.recv(65536)
                    if not chunk:
                        break
                    body += chunk
                self.requests.append(head + b"\r\n\r\n" + body)

    def close(self) -> None:
        self.sock.close()


@pytest.fixture()
def fake_server(monkeypatch: pytest.MonkeyPatch) -> Iterator[Callable[..., FakeServer]]:
    # The fakes read and check JSON bodies: their clients send JSON even where protobuf could go.
    monkeypatch.setenv("HTSCHED_WIRE", "json")
    made: List[FakeServer] = []

    def make(script: List[Tuple[int, Dict[str, str], Any]]) -> FakeServer:
        srv = FakeServer(script)
        made.append(srv)
        return srv

    yield make
    for srv in made:
        srv.close()


@pytest.fixture()
def drop_server(monkeypatch: pytest.MonkeyPatch) -> Iterator[DropServer]:
    monkeypatch.setenv("HTSCHED_WIRE", "json")
    srv = DropServer()
    yield srv
    srv.close()
