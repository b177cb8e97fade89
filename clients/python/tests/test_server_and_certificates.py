"""ServerProcess (discovery, config, limits) and certificates against the real server."""

from __future__ import annotations

import os

import numpy as np
import pytest

import htsched
from htsched.server import ServerProcess, find_binary


@pytest.fixture(scope="module")
def small_server(server):
    """A second server with tiny limits: 2 sessions (config file) and 4 KB bodies (env)."""
    srv = ServerProcess(
        binary=find_binary(),
        env={"HTSCHED_LIMITS__MAX_BODY_BYTES": "4096"},
        config_toml="[limits]\nmax_sessions = 2\n",
    )
    with srv:
        yield srv


def test_the_server_reports_where_it_listens(server):
    assert server.running and server.port > 0
    assert server.url == f"http://127.0.0.1:{server.port}"
    assert "htsched listening" in server.log_text()


def test_limits_from_env_and_config_file(small_server):
    c = small_server.client(retries=0)
    a = c.create_session()
    b = c.create_session()
    try:
        with pytest.raises(htsched.RateLimited) as info:
            c.create_session()
        assert info.value.code == "limit_exceeded" and info.value.field == "max_sessions"
        n = 1000
        with pytest.raises(htsched.PayloadTooLarge) as info:
            a.post_transitions(s=np.zeros(n, int), a=np.zeros(n, int), r=np.zeros(n), s_next=np.zeros(n, int))
        assert info.value.status == 413 and info.value.code == "body_too_large"
        with pytest.raises(htsched.PayloadTooLarge) as info:
            a.stream_transitions([{"s": [0] * n, "a": [0] * n, "r": [0.0] * n, "s_next": [0] * n}])
        assert info.value.code == "line_too_large" and info.value.applied_lines == 0
        assert a.detail()["transitions_total"] == 0
    finally:
        a.delete()
        b.delete()


def test_a_rate_limited_create_is_retried_with_back_off(small_server):
    c = small_server.client(retries=2, backoff=0.01)
    pauses = []
    c._transport._sleep = pauses.append
    made = [c.create_session(), c.create_session()]
    try:
        with pytest.raises(htsched.RateLimited):
            c.create_session()
        assert len(pauses) == 2
    finally:
        for s in made:
            s.delete()


def test_binary_discovery(tmp_path, monkeypatch):
    with pytest.raises(FileNotFoundError):
        find_binary(tmp_path / "missing")
    monkeypatch.setenv("HTSCHED_BIN", str(tmp_path / "missing"))
    with pytest.raises(FileNotFoundError):
        find_binary()
    monkeypatch.setenv("HTSCHED_BIN", find_binary(None) if False else "")
    monkeypatch.delenv("HTSCHED_BIN")
    found = find_binary()
    assert os.access(found, os.X_OK) and os.path.basename(found) == "htsched"
    monkeypatch.setenv("HTSCHED_BIN", found)
    assert find_binary() == found


def test_a_server_that_cannot_start_says_why():
    srv = ServerProcess(binary=find_binary(), args=["--no-such-flag"])
    with pytest.raises(RuntimeError, match="exited"):
        srv.start()
    assert "no-such-flag" in srv.log_text()


def test_stop_is_graceful(server):
    srv = ServerProcess(binary=find_binary())
    with srv:
        assert srv.client().healthz()["status"] == "ok"
    assert not srv.running and srv.process.returncode == 0


# -- certificates -------------------------------------------------------------------------------


def test_ring_example_certify_and_report(client, tmp_path, capsys):
    path = client.ring_example("length", n=10, k=11)
    assert path["n_states"] == 10 and path["n_actions"] == 3
    cert = client.certify(path, progress=True)
    assert isinstance(cert, dict) and isinstance(cert, htsched.CertificateResult)
    assert {"meta", "summary", "points", "kinks", "findings"} <= set(cert)
    summary = cert["summary"]
    assert summary["true_drift"] <= summary["resolvent_bound"] * (1 + 1e-9)
    err = capsys.readouterr().err
    assert "certificate" in err and "100%" in err and "done" in err
    job = client.certificate(cert.id)
    assert job["status"] == "done" and job["progress"] == 1.0 and job["result"] == dict(cert)
    report = client.save_report(cert.id, tmp_path / "report.html")
    html = report.read_text()
    assert report == tmp_path / "report.html"
    assert html.lstrip().lower().startswith("<!doctype html") and "<svg" in html
    client.delete_certificate(cert.id)
    with pytest.raises(htsched.NotFound):
        client.certificate(cert.id)
    with pytest.raises(htsched.NotFound):
        client.delete_certificate(cert.id)


def test_certify_with_wait_answers_at_once(client, capsys):
    cert = client.certify(client.ring_example("kink", n=8, k=5), wait=True, progress=False)
    assert cert.id is None and "summary" in cert
    assert capsys.readouterr().err == ""


def test_submit_and_poll_by_hand(client):
    job_id = client.submit_certificate(client.ring_example("curvature", n=8, k=5))
    cert = client.wait_certificate(job_id, progress=False, timeout=30)
    assert cert.id == job_id and cert.job["status"] == "done" and "result" not in cert.job


def test_an_invalid_path_is_a_422_naming_the_field(client):
    path = client.ring_example("length", n=6, k=3)
    path["path"]["knots"][1]["transitions"][2][1] = [0.9] + [0.0] * 5
    with pytest.raises(htsched.Unprocessable) as info:
        client.submit_certificate(path)
    assert info.value.code == "invalid_input"
    assert info.value.field == "path.knots[1].transitions[2][1]"


def test_a_bad_example_query_is_a_400(client):
    with pytest.raises(htsched.BadRequest) as info:
        client.ring_example("sideways")
    assert info.value.field == "regime"


@pytest.mark.parametrize(
    "env",
    [
        {"HTSCHED_LOG__JSON": "true"},  # the address is read from a JSON log line
        {"RUST_LOG": "warn"},  # no listening line at all: the address comes from /proc
    ],
    ids=["json-log", "quiet-log"],
)
def test_the_address_is_found_whatever_the_log_format(env):
    if "RUST_LOG" in env and not os.path.isdir("/proc/self/fd"):
        pytest.skip("needs /proc (Linux) when the log hides the listening line")
    with ServerProcess(binary=find_binary(), env=env) as srv:
        assert srv.client().healthz()["status"] == "ok"
        if "RUST_LOG" in env:
            assert "htsched listening" not in srv.log_text()


def test_an_early_refusal_of_a_large_body_is_read_not_lost(small_server):
    # 10 MB: more than the socket buffers hold, so the server answers 413 while the client is
    # still writing; the client reads that answer instead of failing with a broken pipe.
    c = small_server.client(retries=0)
    s = c.create_session()
    try:
        n = 1_000_000
        with pytest.raises(htsched.PayloadTooLarge) as info:
            s.post_transitions(s=np.zeros(n, int), a=np.zeros(n, int), r=np.zeros(n), s_next=np.zeros(n, int))
        assert info.value.code == "body_too_large"
    finally:
        s.delete()


def test_a_stream_stops_sending_at_its_first_bad_line(small_server):
    c = small_server.client(retries=0)
    s = c.create_session()
    produced = []

    def items():
        for i in range(2_000_000):
            produced.append(i)
            yield {"s": 0, "a": 0, "r": "bad" if i == 10 else 0.0, "s_next": 0}

    try:
        with pytest.raises(htsched.Unprocessable) as info:
            s.stream_transitions(items(), chunk_lines=100)
        assert info.value.line == 11 and info.value.applied_lines == 10
        assert len(produced) < 200_000  # the client noticed the answer and stopped
    finally:
        s.delete()
