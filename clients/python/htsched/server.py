"""Run a real ``htsched serve`` process for tests, notebooks and local experiments.

::

    from htsched.server import ServerProcess

    with ServerProcess() as srv:             # a free port on 127.0.0.1
        c = srv.client()                     # or htsched.Client(srv.url)
        s = c.create_session()
        ...
    print(srv.log_text())                    # the server's log, also after it stopped

The binary is, in order: the ``binary`` argument, ``$HTSCHED_BIN``, the newer of
``<repo>/target/release/htsched`` and ``<repo>/target/debug/htsched`` (the repository is found by
walking up from this file and from the working directory to a ``Cargo.toml`` whose package is
named ``htsched``), and ``htsched`` on ``PATH``.

The server is started with ``serve --bind 127.0.0.1:0``: the kernel picks a free port (no race
with other processes), and the address is read from the server's ``htsched listening`` log
line, or, should the log filter hide it, from the process's listening socket in ``/proc``
(Linux). Start-up waits for ``/healthz`` to answer; :meth:`ServerProcess.stop` sends SIGTERM
(a graceful shutdown) and kills the process if it has not exited after ``stop_timeout``.
"""

from __future__ import annotations

import atexit
import os
import pathlib
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from typing import IO, Any, List, Mapping, Optional, Sequence, Union

from .client import Client

__all__ = ["ServerProcess", "find_binary", "find_repo_root"]

_NAME_RE = re.compile(r'^\s*name\s*=\s*"htsched"\s*$', re.MULTILINE)
_ADDR_RE = re.compile(r"""\baddr\b["']?\s*[=:]\s*["']?(\[[0-9A-Fa-f:.]+\]:\d+|[0-9A-Za-z.\-]+:\d+)""")


def _is_htsched_manifest(path: pathlib.Path) -> bool:
    try:
        text = path.read_text(encoding="utf-8")
    except OSError:
        return False
    try:
        import tomllib  # Python 3.11+

        package = tomllib.loads(text).get("package", {})
        return package.get("name") == "htsched"
    except ImportError:
        section = text.split("[package]", 1)
        return len(section) == 2 and bool(_NAME_RE.search(section[1].split("\n[", 1)[0]))
    except Exception:
        return False


def find_repo_root(*starts: Union[str, os.PathLike]) -> Optional[pathlib.Path]:
    """The nearest directory above any of ``starts`` (default: this file and the working
    directory) with a ``Cargo.toml`` whose package is ``htsched``, or ``None``."""
    if not starts:
        starts = (pathlib.Path(__file__).resolve().parent, pathlib.Path.cwd())
    for start in starts:
        here = pathlib.Path(start).resolve()
        for directory in (here, *here.parents):
            manifest = directory / "Cargo.toml"
            if manifest.is_file() and _is_htsched_manifest(manifest):
                return directory
    return None


def find_binary(binary: Optional[Union[str, os.PathLike]] = None) -> str:
    """Locate the ``htsched`` executable (see the module docstring for the order).

    Raises:
        FileNotFoundError: none was found; build one with ``cargo build --release``.
    """
    if binary is not None:
        path = pathlib.Path(binary)
        if not path.is_file():
            found = shutil.which(str(binary))
            if found:
                return found
            raise FileNotFoundError(f"htsched binary not found: {binary}")
        return str(path)
    env = os.environ.get("HTSCHED_BIN")
    if env:
        if not pathlib.Path(env).is_file():
            raise FileNotFoundError(f"HTSCHED_BIN points to a missing file: {env}")
        return env
    root = find_repo_root()
    if root is not None:
        exe = "htsched.exe" if sys.platform == "win32" else "htsched"
        candidates = [root / "target" / profile / exe for profile in ("release", "debug")]
        existing = [c for c in candidates if c.is_file()]
        if existing:
            return str(max(existing, key=lambda c: c.stat().st_mtime))
    found = shutil.which("htsched")
    if found:
        return found
    hint = f" in {root}" if root is not None else ""
    raise FileNotFoundError(
        "no htsched binary: pass binary=..., set HTSCHED_BIN, run `cargo build --release`"
        f"{hint}, or put htsched on PATH"
    )


def _listening_addresses(pid: int) -> List[str]:
    """TCP addresses the process ``pid`` listens on, read from ``/proc`` (Linux only)."""
    try:
        fds = os.listdir(f"/proc/{pid}/fd")
    except OSError:
        return []
    inodes = set()
    for fd in fds:
        try:
            target = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    found: List[str] = []
    for table, v6 in (("/proc/net/tcp", False), ("/proc/net/tcp6", True)):
        try:
            with open(table, encoding="ascii") as handle:
                lines = handle.readlines()[1:]
        except OSError:
            continue
        for line in lines:
            parts = line.split()
            if len(parts) < 10 or parts[3] != "0A" or parts[9] not in inodes:
                continue
            host_hex, port_hex = parts[1].split(":")
            port = int(port_hex, 16)
            if v6:
                found.append(f"[::1]:{port}" if host_hex.endswith("01000000") else f"[::]:{port}")
            else:
                octets = [str(int(host_hex[i : i + 2], 16)) for i in range(6, -1, -2)]
                found.append(f"{'.'.join(octets)}:{port}")
    return found


class ServerProcess:
    """An ``htsched serve`` child process on a free local port.

    Args:
        binary: the executable (default: see :func:`find_binary`).
        args: extra arguments after ``serve`` (e.g. ``["--data-dir", "/tmp/x"]``). A
            ``--bind`` here replaces the default ``--bind 127.0.0.1:0``.
        env: environment variables added to (and overriding) the current environment, e.g.
            ``{"HTSCHED_LIMITS__MAX_SESSIONS": "5"}``.
        config_toml: the text of a TOML config file, written to a temporary file and passed
            with ``--config`` (a ``pathlib.Path`` is passed as it is).
        host: the interface to bind (default ``127.0.0.1``).
        startup_timeout: seconds to wait for ``/healthz``.
        stop_timeout: seconds to wait after SIGTERM before killing.

    Attributes:
        url: ``http://host:port`` once started. log_path: the log file (stdout and stderr).
    """

    def __init__(
        self,
        binary: Optional[Union[str, os.PathLike]] = None,
        args: Sequence[str] = (),
        env: Optional[Mapping[str, str]] = None,
        config_toml: Optional[Union[str, pathlib.Path]] = None,
        *,
        host: str = "127.0.0.1",
        startup_timeout: float = 30.0,
        stop_timeout: float = 10.0,
    ) -> None:
        self.binary = binary
        self.args = list(args)
        self.env = dict(env or {})
        self.config_toml = config_toml
        self.host = host
        self.startup_timeout = startup_timeout
        self.stop_timeout = stop_timeout
        self.process: Optional[subprocess.Popen] = None  # type: ignore[type-arg]
        self.address: Optional[str] = None
        self._dir = pathlib.Path(tempfile.mkdtemp(prefix="htsched-server-"))
        self.log_path = self._dir / "htsched.log"
        self._log: Optional[IO[bytes]] = None
        atexit.register(self._cleanup)

    # -- life cycle -----------------------------------------------------------------------

    def start(self) -> "ServerProcess":
        """Start the server and wait until ``/healthz`` answers.

        Raises:
            FileNotFoundError: no binary. RuntimeError: the process exited during start-up.
            TimeoutError: no healthy answer within ``startup_timeout`` (the process is stopped).
        """
        if self.process is not None and self.process.poll() is None:
            return self
        exe = find_binary(self.binary)
        command = [exe, "serve"]
        if self.config_toml is not None:
            if isinstance(self.config_toml, pathlib.Path):
                config_path = self.config_toml
            else:
                config_path = self._dir / "htsched.toml"
                config_path.write_text(self.config_toml, encoding="utf-8")
            command += ["--config", str(config_path)]
        if not any(a == "--bind" or a.startswith("--bind=") for a in self.args):
            command += ["--bind", f"{self.host}:0"]
        command += self.args
        environment = dict(os.environ)
        environment.update(self.env)
        self._log = open(self.log_path, "ab")
        self.command = command
        self.process = subprocess.Popen(
            command,
            stdin=subprocess.DEVNULL,
            stdout=self._log,
            stderr=subprocess.STDOUT,
            env=environment,
        )
        deadline = time.monotonic() + self.startup_timeout
        try:
            self.address = self._wait_for_address(deadline)
            client = Client(self.url, timeout=2.0, retries=0)
            try:
                remaining = max(0.1, deadline - time.monotonic())
                client.wait_until_healthy(timeout=remaining)
            finally:
                client.close()
        except BaseException:
            self.stop()
            raise
        return self

    def _wait_for_address(self, deadline: float) -> str:
        assert self.process is not None
        while True:
            code = self.process.poll()
            if code is not None:
                raise RuntimeError(
                    f"htsched exited with status {code} during start-up "
                    f"({' '.join(self.command)}); log:\n{self.log_text()}"
                )
            address = self._address_from_log() or self._address_from_proc()
            if address:
                return address
            if time.monotonic() >= deadline:
                raise TimeoutError(
                    f"htsched did not report a listening address within "
                    f"{self.startup_timeout} s; log:\n{self.log_text()}"
                )
            time.sleep(0.02)

    def _address_from_log(self) -> Optional[str]:
        for line in self.log_text().splitlines():
            if "htsched listening" in line:
                match = _ADDR_RE.search(line)
                if match:
                    return match.group(1)
        return None

    def _address_from_proc(self) -> Optional[str]:
        assert self.process is not None
        addresses = _listening_addresses(self.process.pid)
        return addresses[0] if addresses else None

    def stop(self) -> Optional[int]:
        """SIGTERM, wait up to ``stop_timeout`` s, then kill. Returns the exit status."""
        process = self.process
        if process is None:
            return None
        if process.poll() is None:
            try:
                process.send_signal(signal.SIGTERM)
                process.wait(timeout=self.stop_timeout)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
            except OSError:
                pass
        if self._log is not None:
            self._log.close()
            self._log = None
        return process.returncode

    def _cleanup(self) -> None:
        self.stop()
        shutil.rmtree(self._dir, ignore_errors=True)

    def __enter__(self) -> "ServerProcess":
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.stop()

    # -- information ----------------------------------------------------------------------

    @property
    def running(self) -> bool:
        """True while the process runs."""
        return self.process is not None and self.process.poll() is None

    @property
    def pid(self) -> Optional[int]:
        """The process id (``None`` before start)."""
        return self.process.pid if self.process is not None else None

    @property
    def port(self) -> int:
        """The port the server listens on."""
        if self.address is None:
            raise RuntimeError("the server is not started")
        return int(self.address.rsplit(":", 1)[1])

    @property
    def url(self) -> str:
        """``http://host:port`` of the running server."""
        if self.address is None:
            raise RuntimeError("the server is not started")
        host = self.address.rsplit(":", 1)[0]
        if host in ("0.0.0.0", "[::]"):
            host = "127.0.0.1" if host == "0.0.0.0" else "[::1]"
        return f"http://{host}:{self.port}"

    def client(self, **kwargs: Any) -> Client:
        """A :class:`~htsched.Client` for this server (keyword arguments go to it)."""
        return Client(self.url, **kwargs)

    def log_text(self) -> str:
        """Everything the server wrote to stdout and stderr so far."""
        try:
            return self.log_path.read_text(encoding="utf-8", errors="replace")
        except OSError:
            return ""

    def __repr__(self) -> str:
        state = "running" if self.running else "stopped"
        where = self.url if self.address else "-"
        return f"ServerProcess({where}, {state})"
