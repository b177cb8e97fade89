"""Three, then four, real htsched replicas behind Debian's nginx, on loopback.

Run by ``deploy/nginx/test.sh`` (from ``scripts/test.sh``), which installs nginx when it is
missing and bounds the run in time. What it checks, with ``deploy/nginx/htsched.conf`` rendered
for the replicas' ports (only the marked replica lines and the ``listen`` line are rewritten):

1. the proxy's own answers: ``POST /v1/sessions`` is refused (400 ``create_by_put``), the list
   and ``/metrics`` are per replica (501), stateless routes reach a replica;
2. 60 sessions created by ``PUT`` through nginx (the Python client) spread over the three
   replicas: each replica's own list holds a part, the parts are disjoint and cover all 60, and
   nginx routes every session to the replica that holds it;
3. one replica killed with SIGKILL: the others' sessions keep answering through nginx, reads and
   writes; the dead one's sessions answer 502 ``replica_unavailable`` (never 404 from another
   replica), and a creation whose id hashes to it is refused, not made elsewhere;
4. restarted on its data directory, its sessions answer again with their whole history;
5. a fourth replica added to the upstreams and nginx reloaded: only ids whose hash moved are
   routed elsewhere, all of them to the new replica (none between the old ones); the moved
   sessions answer 404 through nginx while their old replica still holds them, the others are
   untouched; the moved fraction (of 1,000 probe ids and of the 60 sessions) is near 1/4.

Processes are started in their own process groups and stopped on every exit path.
"""

from __future__ import annotations

import http.client
import json
import os
import pathlib
import re
import shutil
import signal
import socket
import subprocess
import tempfile
import time
from typing import Any, Dict, Iterator, List, Optional, Tuple

import numpy as np
import pytest

import htsched
from htsched.server import ServerProcess, find_binary

HERE = pathlib.Path(__file__).resolve().parent
TEMPLATE = HERE / "htsched.conf"
CONFIG = {"w1": 20, "w2": 40, "h": 10, "min_samples": 2, "hysteresis": 1e-6}
N_SESSIONS = 60
N_PROBES = 1000
TIMEOUT = 10.0  # seconds for any one HTTP request


# -- rendering the template ------------------------------------------------------------------

_BLOCK = re.compile(r"(?ms)^([ \t]*)# (replicas|certificates): begin\n(.*?)^[ \t]*# \2: end\n")
_SERVER = re.compile(r"^\s*server\s+(\S+)(.*);\s*$", re.MULTILINE)


def render(template: str, listen: int, replicas: List[str], certificates: str) -> str:
    """The template with each marked block's server lines replaced by one line per address
    (keeping the parameters of the block's first line) and the listen port set."""
    blocks = 0

    def replace(match: "re.Match[str]") -> str:
        nonlocal blocks
        blocks += 1
        indent, kind, body = match.groups()
        first = _SERVER.search(body)
        assert first, f"no server line in the template's {kind} block"
        params = first.group(2)
        addresses = replicas if kind == "replicas" else [certificates]
        lines = "".join(f"{indent}server {a}{params};\n" for a in addresses)
        return f"{indent}# {kind}: begin\n{lines}{indent}# {kind}: end\n"

    text = _BLOCK.sub(replace, template)
    assert blocks == 3, f"the template should mark 3 server blocks, found {blocks}"
    text, n = re.subn(r"(?m)^(\s*)listen 8080;", rf"\1listen 127.0.0.1:{listen};", text)
    assert n == 1, "the template should have one `listen 8080;` line"
    return text


def test_the_template_renders_for_any_replica_list() -> None:
    text = render(TEMPLATE.read_text(), 9999, ["127.0.0.1:1", "127.0.0.1:2"], "127.0.0.1:1")
    sessions = text.split("upstream htsched_sessions", 1)[1].split("}", 1)[0]
    assert "hash $htsched_session consistent;" in sessions
    assert "server 127.0.0.1:1 max_fails=0;" in sessions and "127.0.0.1:2 max_fails=0" in sessions
    assert "10.0.0." not in text and "listen 127.0.0.1:9999;" in text


# -- processes -------------------------------------------------------------------------------


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Nginx:
    """Debian's nginx in the foreground, with its own prefix, pid, logs and temp paths."""

    def __init__(self, root: pathlib.Path, port: int) -> None:
        self.root = root
        self.port = port
        self.root.mkdir(parents=True, exist_ok=True)
        # Workers drop root for an unprivileged user (when run as root) and must reach the
        # temp paths under this directory.
        os.chmod(self.root, 0o755)
        self.conf = self.root / "nginx.conf"
        self.process: Optional[subprocess.Popen] = None  # type: ignore[type-arg]

    def write(self, replicas: List[str], certificates: str) -> None:
        site = render(TEMPLATE.read_text(), self.port, replicas, certificates)
        (self.root / "htsched.conf").write_text(site)
        r = self.root
        user = ""
        if os.geteuid() == 0:
            user = "user www-data;" if _user_exists("www-data") else "user nobody nogroup;"
        self.conf.write_text(
            f"""{user}
daemon off;
worker_processes 1;
pid {r}/nginx.pid;
error_log {r}/error.log info;
events {{ worker_connections 512; }}
http {{
    access_log {r}/access.log;
    client_body_temp_path {r}/client_body;
    proxy_temp_path {r}/proxy;
    fastcgi_temp_path {r}/fastcgi;
    uwsgi_temp_path {r}/uwsgi;
    scgi_temp_path {r}/scgi;
    include {r}/htsched.conf;
}}
"""
        )

    def command(self, *extra: str) -> List[str]:
        nginx = shutil.which("nginx") or "/usr/sbin/nginx"
        return [nginx, "-p", str(self.root), "-c", str(self.conf), "-e", str(self.root / "error.log"), *extra]

    def check(self) -> None:
        out = subprocess.run(self.command("-t"), capture_output=True, text=True, timeout=30)
        assert out.returncode == 0, f"nginx -t refused the rendered config:\n{out.stderr}"

    def start(self) -> None:
        self.check()
        self.process = subprocess.Popen(
            self.command(),
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=open(self.root / "stderr.log", "ab"),
            start_new_session=True,
        )
        wait_until(lambda: request("GET", self.url("/healthz"))[0] == 200, "nginx answers /healthz", self)

    def reload(self) -> None:
        self.check()
        assert self.process is not None and self.process.poll() is None
        self.process.send_signal(signal.SIGHUP)

    def url(self, path: str) -> str:
        return f"http://127.0.0.1:{self.port}{path}"

    def workers(self) -> List[int]:
        """The master's child processes (its workers, old ones included during a reload)."""
        assert self.process is not None
        pid = self.process.pid
        try:
            with open(f"/proc/{pid}/task/{pid}/children", encoding="ascii") as handle:
                return [int(p) for p in handle.read().split()]
        except OSError:
            out = subprocess.run(["ps", "-o", "pid=", "--ppid", str(pid)], capture_output=True, text=True)
            return [int(p) for p in out.stdout.split()]

    def log_tail(self) -> str:
        try:
            return "\n".join((self.root / "error.log").read_text().splitlines()[-20:])
        except OSError:
            return ""

    def stop(self) -> None:
        if self.process is None or self.process.poll() is not None:
            return
        try:
            os.killpg(self.process.pid, signal.SIGTERM)
            self.process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.killpg(self.process.pid, signal.SIGKILL)
            self.process.wait(timeout=10)
        except ProcessLookupError:
            pass


def _user_exists(name: str) -> bool:
    import pwd

    try:
        pwd.getpwnam(name)
        return True
    except KeyError:
        return False


class Replica:
    """One ``htsched serve`` on a fixed loopback port with its own data directory."""

    def __init__(self, name: str, root: pathlib.Path) -> None:
        self.name = name
        self.port = free_port()
        self.address = f"127.0.0.1:{self.port}"
        self.data_dir = root / name
        self.server = ServerProcess(
            binary=find_binary(),
            args=["--bind", self.address, "--data-dir", str(self.data_dir)],
            env={"HTSCHED_LOG__FILTER": "htsched=info"},
            startup_timeout=60.0,
        )

    def start(self) -> None:
        self.server.start()

    def kill(self) -> None:
        """SIGKILL: no graceful shutdown, no final snapshot."""
        process = self.server.process
        assert process is not None and process.poll() is None
        process.send_signal(signal.SIGKILL)
        process.wait(timeout=10)

    def ids(self) -> List[str]:
        status, _, body = request("GET", f"http://{self.address}/v1/sessions")
        assert status == 200, body
        return [row["id"] for row in body["sessions"]]

    def stop(self) -> None:
        self.server._cleanup()


def request(
    method: str, url: str, body: Any = None, timeout: float = TIMEOUT
) -> Tuple[int, Dict[str, str], Any]:
    """One request on a fresh connection (so a reloaded nginx's new workers take it): status,
    headers (lower-cased), and the JSON body (or the text)."""
    rest = url.split("://", 1)[1]
    hostport, _, path = rest.partition("/")
    host, port = hostport.rsplit(":", 1)
    conn = http.client.HTTPConnection(host, int(port), timeout=timeout)
    try:
        headers = {"Connection": "close"}
        data = None
        if body is not None:
            data = json.dumps(body).encode()
            headers["Content-Type"] = "application/json"
        conn.request(method, "/" + path, body=data, headers=headers)
        response = conn.getresponse()
        raw = response.read()
        got = {k.lower(): v for k, v in response.getheaders()}
        try:
            parsed: Any = json.loads(raw)
        except ValueError:
            parsed = raw.decode(errors="replace")
        return response.status, got, parsed
    except OSError:
        return 0, {}, None
    finally:
        conn.close()


def wait_until(predicate: Any, what: str, nginx: Optional[Nginx] = None, seconds: float = 30.0) -> None:
    deadline = time.monotonic() + seconds
    while not predicate():
        if time.monotonic() > deadline:
            tail = f"\nnginx error.log:\n{nginx.log_tail()}" if nginx else ""
            raise AssertionError(f"timed out after {seconds} s waiting until {what}{tail}")
        time.sleep(0.05)


def route(nginx: Nginx, sid: str) -> Tuple[int, str, Any]:
    """Where nginx sends session `sid`: (status, the replica's address, body) of its schedule."""
    status, headers, body = request("GET", nginx.url(f"/v1/sessions/{sid}/schedule"))
    return status, headers.get("x-htsched-upstream", ""), body


def batch(step: int, n: int, seed: int) -> Dict[str, Any]:
    rng = np.random.default_rng(seed)
    t = np.arange(step + 1, step + n + 1)
    return {
        "t": t,
        "s": t % 3,
        "a": (t // 3) % 2,
        "r": rng.normal(size=n) + 0.01 * t,
        "s_next": (t + 1) % 3,
    }


# -- the scenario ----------------------------------------------------------------------------


@pytest.fixture()
def workspace() -> Iterator[Dict[str, Any]]:
    root = pathlib.Path(tempfile.mkdtemp(prefix="htsched-shard-"))
    os.chmod(root, 0o755)  # nginx's workers (an unprivileged user when run as root) pass through it
    things: Dict[str, Any] = {"root": root, "replicas": [], "nginx": None}
    try:
        yield things
    finally:
        if things["nginx"] is not None:
            things["nginx"].stop()
        for replica in things["replicas"]:
            replica.stop()
        if os.environ.get("KEEP_TMP"):
            print(f"kept {root}")
        else:
            shutil.rmtree(root, ignore_errors=True)


def test_three_replicas_behind_nginx_shard_survive_a_kill_and_take_a_fourth(workspace) -> None:
    root: pathlib.Path = workspace["root"]
    replicas = [Replica(f"replica-{i}", root) for i in range(3)]
    workspace["replicas"].extend(replicas)
    for replica in replicas:
        replica.start()
    by_address = {r.address: r for r in replicas}
    nginx = Nginx(root / "nginx", free_port())
    workspace["nginx"] = nginx
    nginx.write([r.address for r in replicas], replicas[0].address)
    nginx.start()

    # 1. The proxy's own answers, in the service's error shape.
    status, _, body = request("POST", nginx.url("/v1/sessions"), {"id": "x"})
    assert status == 400 and body["error"]["code"] == "create_by_put", body
    assert "PUT /v1/sessions/{id}" in body["error"]["message"]
    status, _, body = request("GET", nginx.url("/v1/sessions"))
    assert status == 501 and body["error"]["code"] == "per_replica", body
    status, _, body = request("GET", nginx.url("/metrics"))
    assert status == 501 and body["error"]["code"] == "per_replica", body
    status, headers, body = request("GET", nginx.url("/v1/openapi.json"))
    assert status == 200 and "/v1/sessions/{id}" in body["paths"]
    assert headers["x-htsched-upstream"] in by_address

    # Where 1,000 ids that are never created are routed (404 from the replica nginx picked).
    probes = [f"probe-{i:04d}" for i in range(N_PROBES)]
    before: Dict[str, str] = {}
    for pid in probes:
        status, upstream, body = route(nginx, pid)
        assert status == 404 and body["error"]["code"] == "session_not_found", (pid, status, body)
        before[pid] = upstream
    assert set(before.values()) == set(by_address), "every replica gets some ids"

    # 2. Sessions created by PUT through nginx (the Python client) spread over the replicas.
    client = htsched.Client(nginx.url(""), timeout=TIMEOUT, retries=0)
    ids = [f"shard-{i:03d}" for i in range(N_SESSIONS)]
    for i, sid in enumerate(ids):
        created = client.create_session(config=CONFIG, id=sid, labels={"i": str(i)})
        assert created.id == sid
        out = created.post_transitions(**batch(0, 50, seed=i))
        assert out["accepted"] == 50 and out["ticks"] == 5, out
    held = {r.address: set(r.ids()) for r in replicas}
    counts = {by_address[a].name: len(s) for a, s in held.items()}
    print(f"sessions per replica: {counts}")
    assert sum(counts.values()) == N_SESSIONS and set().union(*held.values()) == set(ids), counts
    assert all(n >= 5 for n in counts.values()), f"60 ids should spread over 3 replicas: {counts}"
    owner: Dict[str, str] = {}
    for sid in ids:
        status, upstream, _ = route(nginx, sid)
        assert status == 200 and sid in held[upstream], (sid, upstream)
        owner[sid] = upstream
    histories = {sid: client.session(sid).history() for sid in ids}
    assert all(len(h) == 5 for h in histories.values()), "5 ticks each"

    # 3. SIGKILL one replica: the others' sessions keep answering, the dead one's answer 502.
    victim = replicas[1]
    victim.kill()
    for sid in ids:
        status, upstream, body = route(nginx, sid)
        if owner[sid] == victim.address:
            assert status == 502 and body["error"]["code"] == "replica_unavailable", (sid, body)
            assert upstream == victim.address, "never retried on a replica that lacks it"
        else:
            assert status == 200 and upstream == owner[sid], (sid, status, body)
            out = client.session(sid).post_transitions(**batch(50, 10, seed=100))
            assert out["accepted"] == 10
    orphan = next(p for p in probes if before[p] == victim.address)
    status, _, body = request("PUT", nginx.url(f"/v1/sessions/{orphan}"), {"config": CONFIG})
    assert status == 502 and body["error"]["code"] == "replica_unavailable", body
    for replica in (replicas[0], replicas[2]):
        assert orphan not in replica.ids(), "a creation for the dead replica was not made elsewhere"

    # 4. Restarted on its data directory: its sessions return with their whole history.
    victim.start()
    for sid in ids:
        if owner[sid] != victim.address:
            continue
        status, upstream, _ = route(nginx, sid)
        assert status == 200 and upstream == victim.address, (sid, status)
        assert client.session(sid).history() == histories[sid], f"{sid}: history changed"
        assert client.get_session(sid)["labels"] == {"i": str(int(sid.split("-")[1]))}

    # 5. A fourth replica joins the upstreams; nginx reloads.
    fourth = Replica("replica-3", root)
    workspace["replicas"].append(fourth)
    fourth.start()
    nginx.write([r.address for r in replicas + [fourth]], replicas[0].address)
    nginx.reload()
    wait_until(
        lambda: request("GET", nginx.url("/healthz"))[1].get("x-htsched-upstream") == fourth.address,
        "the reloaded nginx sends a stateless request to the fourth replica",
        nginx,
    )
    # The old worker (old config) has exited, so every probe below meets the new config.
    wait_until(lambda: len(nginx.workers()) == 1, "the old nginx worker exited", nginx)
    after = {pid: route(nginx, pid)[1] for pid in probes}
    moved = [p for p in probes if after[p] != before[p]]
    assert all(after[p] == fourth.address for p in moved), "an id moved between old replicas"
    fraction = len(moved) / N_PROBES
    print(f"probe ids moved by the fourth replica: {len(moved)}/{N_PROBES} = {fraction:.3f}")
    assert 0.12 <= fraction <= 0.40, f"consistent hashing should move ~1/4 of the ids, moved {fraction}"

    moved_sessions = []
    for sid in ids:
        status, upstream, body = route(nginx, sid)
        if upstream == fourth.address:
            moved_sessions.append(sid)
            assert status == 404 and body["error"]["code"] == "session_not_found", (sid, body)
            still, _, _ = request("GET", f"http://{owner[sid]}/v1/sessions/{sid}")
            assert still == 200, f"{sid} is still on its old replica"
        else:
            assert upstream == owner[sid] and status == 200, (sid, upstream, status)
    print(f"sessions moved: {len(moved_sessions)}/{N_SESSIONS}")
    assert 0 < len(moved_sessions) < N_SESSIONS // 2, moved_sessions

    # A moved session is re-created by its client and starts fresh on the new replica.
    sid = moved_sessions[0]
    fresh = client.create_session(config=CONFIG, id=sid)
    assert fresh.detail()["transitions_total"] == 0 and sid in fourth.ids()
