"""htsched.torch.HTScheduler against the real server (and a scripted fake for the refusals)."""

from __future__ import annotations

import warnings
from typing import Any, Dict

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import htsched  # noqa: E402
from htsched.server import ServerProcess  # noqa: E402
from htsched.torch import HTScheduler, ServiceOutageWarning, polyak_update  # noqa: E402

ETA0, NU0, LAM0 = 0.01, 0.05, 1e-3


def vector_config(**extra: Any) -> Dict[str, Any]:
    cfg = {
        "preset": "paper", "w1": 20, "w2": 40, "h": 10, "min_samples": 2, "hysteresis": 1e-6,
        "eta0": ETA0, "eta_min": ETA0 / 100, "eta_max": ETA0 * 100,
        "nu0": NU0, "nu_min": NU0 / 100, "nu_max": 1.0,
        "lambda0": LAM0, "lambda_max": LAM0 * 100,
        "features": {"vector": {"dim": 2, "keying": {"grid": 1.0}}},
    }
    cfg.update(extra)
    return cfg


class Holder:
    """Stands for a DQN agent: HTScheduler sets ``nu`` and ``lam``."""

    def __init__(self, nu: float, lam: float) -> None:
        self.nu = nu
        self.lam = lam


def tiny_model():
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(2, 8), torch.nn.ReLU(), torch.nn.Linear(8, 2))
    target = torch.nn.Sequential(torch.nn.Linear(2, 8), torch.nn.ReLU(), torch.nn.Linear(8, 2))
    target.load_state_dict(net.state_dict())
    opt = torch.optim.SGD([
        {"params": net[0].parameters(), "lr": ETA0},
        {"params": net[2].parameters(), "lr": ETA0 / 10},
    ], lr=ETA0)
    return net, target, opt


def train_loop(sched: HTScheduler, net, target, opt, steps: int, start: int = 0,
               drift_at: int = 100) -> None:
    """A tiny TD-like loop: 4 states on a grid, reward jumps at ``drift_at`` (drift in r)."""
    rng = np.random.default_rng(0)
    for t in range(start + 1, start + steps + 1):
        s = np.array([t % 2, (t // 2) % 2], dtype=float)
        s2 = np.array([(t + 1) % 2, ((t + 1) // 2) % 2], dtype=float)
        a = int(t % 2)
        r = (0.0 if t < drift_at else 5.0) + 0.01 * rng.standard_normal()
        x = torch.as_tensor(s, dtype=torch.float32)
        with torch.no_grad():
            y = r + 0.9 * target(torch.as_tensor(s2, dtype=torch.float32)).max()
        loss = (net(x)[a] - y) ** 2 + sched.lam * sum((p ** 2).sum() for p in net.parameters())
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.polyak_update(target, net)
        sched.observe(state=s, a=a, r=r, phi_next=s2, t=t)
        sched.step(snapshot=lambda batch: net(torch.as_tensor(batch["state"], dtype=torch.float32)))


def test_multiplier_mode_scales_each_group_and_sets_nu_and_lambda(new_session):
    sess = new_session(vector_config())
    net, target, opt = tiny_model()
    holder = Holder(NU0, LAM0)
    sched = HTScheduler(opt, sess, mode="multiplier", polyak=holder, regularizer=holder,
                        update_every=10)
    assert sched.get_last_lr() == [ETA0, ETA0 / 10]
    assert sched.nu == NU0 and sched.lam == LAM0 and sched.version == 0
    train_loop(sched, net, target, opt, 300)
    server = sess.schedule()
    m = server["multipliers"]
    assert server["version"] > 0, "the drift in r should have moved the schedule"
    assert m["eta"] < 1.0  # the paper's η falls with drift
    assert sched.version == server["version"]
    assert sched.get_last_lr() == pytest.approx([ETA0 * m["eta"], ETA0 / 10 * m["eta"]])
    assert [g["lr"] for g in opt.param_groups] == pytest.approx(sched.get_last_lr())
    assert sched.nu == pytest.approx(NU0 * m["nu"]) and holder.nu == sched.nu
    assert sched.lam == pytest.approx(LAM0 * m["lambda"]) and holder.lam == sched.lam
    assert sched.lam > LAM0  # λ grows with drift
    assert sched.failures == 0 and sched.sent == 300
    assert sess.detail()["transitions_total"] == 300
    assert len(sched.trace["step"]) >= 30 and sched.trace["step"][-1] == 300


def test_absolute_mode_uses_the_schedule_values(new_session):
    sess = new_session(vector_config())
    net, target, opt = tiny_model()
    sched = HTScheduler(opt, sess, mode="absolute", update_every=25)
    train_loop(sched, net, target, opt, 200)
    server = sess.schedule()
    assert sched.get_last_lr() == pytest.approx([server["eta"], server["eta"]])
    assert sched.nu == pytest.approx(server["nu"])
    assert sched.lam == pytest.approx(server["lambda"])


def test_apply_keeps_the_other_parameters_at_base(new_session):
    sess = new_session(vector_config())
    net, target, opt = tiny_model()
    holder = Holder(NU0, LAM0)
    sched = HTScheduler(opt, sess, polyak=holder, regularizer=holder, update_every=10,
                        apply=["eta"])
    train_loop(sched, net, target, opt, 300)
    m = sess.schedule()["multipliers"]
    assert m["lambda"] > 1.0
    assert sched.get_last_lr()[0] == pytest.approx(ETA0 * m["eta"])
    assert holder.nu == NU0 and holder.lam == LAM0


def test_snapshots_reach_the_server(new_session):
    sess = new_session(vector_config())
    net, target, opt = tiny_model()
    sched = HTScheduler(opt, sess, update_every=10, nu0=NU0)
    train_loop(sched, net, target, opt, 60)
    detail = sess.detail()
    counters = detail.get("counters", detail)
    total = counters.get("snapshots_total", detail.get("snapshots_total"))
    if total is not None:
        assert total >= 6
    assert sess.schedule()["proxies"]["raw"]["gap"] is not None


def test_state_dict_round_trip(new_session):
    sess = new_session(vector_config())
    net, target, opt = tiny_model()
    holder = Holder(NU0, LAM0)
    sched = HTScheduler(opt, sess, polyak=holder, regularizer=holder, update_every=10)
    train_loop(sched, net, target, opt, 200)
    state = sched.state_dict()
    net2, target2, opt2 = tiny_model()
    holder2 = Holder(NU0, LAM0)
    sched2 = HTScheduler(opt2, None, polyak=holder2, regularizer=holder2)
    sched2.load_state_dict(state)
    assert sched2.get_last_lr() == sched.get_last_lr()
    assert [g["lr"] for g in opt2.param_groups] == [g["lr"] for g in opt.param_groups]
    assert holder2.nu == holder.nu and holder2.lam == holder.lam
    assert sched2.t == 200 and sched2.version == sched.version


def test_no_session_is_a_constant_schedule():
    net, target, opt = tiny_model()
    holder = Holder(NU0, LAM0)
    sched = HTScheduler(opt, None, polyak=holder, regularizer=holder)
    for t in range(1, 50):
        sched.observe(state=[0.0, 1.0], a=0, r=1.0, phi_next=[1.0, 0.0], t=t)
        assert sched.step() is None
    assert sched.get_last_lr() == [ETA0, ETA0 / 10] and sched.nu == NU0 and sched.lam == LAM0
    assert sched.buffered == 0


def test_polyak_update_is_exact():
    a = torch.nn.Linear(3, 2)
    b = torch.nn.Linear(3, 2)
    before = [p.detach().clone() for p in a.parameters()]
    polyak_update(a, b, 0.25)
    for p0, pa, pb in zip(before, a.parameters(), b.parameters()):
        assert torch.allclose(pa, 0.75 * p0 + 0.25 * pb)
    polyak_update(a, b, 1.0)
    for pa, pb in zip(a.parameters(), b.parameters()):
        assert torch.equal(pa, pb)
    with pytest.raises(ValueError):
        polyak_update(a, torch.nn.Linear(3, 2, bias=False), 0.5)


def test_outage_keeps_the_last_good_schedule_and_warns_once():
    srv = ServerProcess().start()
    client = htsched.Client(srv.url, timeout=2.0, retries=0)
    sess = client.create_session(config=vector_config())
    net, target, opt = tiny_model()
    holder = Holder(NU0, LAM0)
    sched = HTScheduler(opt, sess, polyak=holder, regularizer=holder, update_every=10)
    train_loop(sched, net, target, opt, 200)
    good_lr, good_nu, good_version = sched.get_last_lr(), sched.nu, sched.version
    assert good_version > 0
    srv.stop()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        train_loop(sched, net, target, opt, 400, start=200)
    outage = [w for w in caught if issubclass(w.category, ServiceOutageWarning)]
    assert len(outage) == 1, [str(w.message) for w in caught]
    assert "unreachable" in str(outage[0].message)
    # back-off: 400 steps at update_every 10 would be 40 attempts without it
    assert 2 <= sched.failures < 15
    assert sched.outages == 1
    assert sched.dropped > 0
    assert sched.get_last_lr() == good_lr and sched.nu == good_nu
    assert sched.version == good_version
    assert [g["lr"] for g in opt.param_groups] == good_lr
    client.close()


def _schedule(version: int, eta_mult: float) -> Dict[str, Any]:
    return {"version": version, "eta": ETA0 * eta_mult, "nu": NU0, "lambda": LAM0,
            "multipliers": {"eta": eta_mult, "nu": 1.0, "lambda": 1.0}}


def test_a_server_without_the_snapshot_field_gets_separate_snapshots(fake_server):
    refuse = (422, {}, {"error": {"code": "invalid_json", "field": "snapshot",
                                  "message": "invalid JSON value: unknown field `snapshot`"}})
    ok = (200, {}, {"accepted": 5, "schedule": _schedule(1, 0.5)})
    snap_ok = (200, {}, {"gap": 0.1, "kink": False, "schedule": _schedule(2, 0.25)})
    fake = fake_server([refuse, ok, snap_ok, ok, snap_ok])
    sess = htsched.Client(fake.url, timeout=2.0, retries=0).session("x")
    net, target, opt = tiny_model()
    sched = HTScheduler(opt, sess, update_every=5, fetch_initial=False, nu0=NU0)
    for t in range(1, 11):
        sched.observe(state=[0.0, 1.0], a=0, r=1.0, phi_next=[1.0, 0.0], t=t)
        sched.step(snapshot=np.array([[1.0, 0.5]]))
    paths = [(m, p) for m, p, _, _ in fake.requests]
    assert paths == [("POST", "/v1/sessions/x/transitions")] * 2 + \
        [("POST", "/v1/sessions/x/q-snapshots"), ("POST", "/v1/sessions/x/transitions"),
         ("POST", "/v1/sessions/x/q-snapshots")]
    bodies = fake.bodies()
    assert "snapshot" in bodies[0] and "snapshot" not in bodies[1]
    assert bodies[2]["t"] == 5 and bodies[2]["q"] == [[1.0, 0.5]]
    assert "snapshot" not in bodies[3] and bodies[4]["t"] == 10
    assert not sched.combined_snapshots
    assert sched.get_last_lr() == pytest.approx([ETA0 * 0.25, ETA0 / 10 * 0.25])


def test_5xx_is_an_outage_and_other_refusals_raise(fake_server):
    fake = fake_server([(500, {}, {"error": {"code": "internal", "message": "boom"}}),
                        (500, {}, {"error": {"code": "internal", "message": "boom"}}),
                        (200, {}, {"accepted": 5, "schedule": _schedule(1, 2.0)}),
                        (409, {}, {"error": {"code": "step_conflict", "field": "t[0]",
                                             "message": "step below the session's step"}})])
    sess = htsched.Client(fake.url, timeout=2.0, retries=0).session("x")
    net, target, opt = tiny_model()
    sched = HTScheduler(opt, sess, update_every=1, fetch_initial=False)
    with pytest.warns(ServiceOutageWarning):
        sched.observe(state=[0.0, 1.0], a=0, r=1.0, phi_next=[1.0, 0.0])
        sched.step()
    assert sched.failures == 1 and sched.get_last_lr() == [ETA0, ETA0 / 10]
    # back-off: the next attempt waits for 2 buffered transitions
    sched.observe(state=[0.0, 1.0], a=0, r=1.0, phi_next=[1.0, 0.0])
    sched.step()
    assert len(fake.requests) == 1
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # still the same outage: no second warning
        sched.observe(state=[0.0, 1.0], a=0, r=1.0, phi_next=[1.0, 0.0])
        sched.step()
    assert sched.failures == 2 and len(fake.requests) == 2
    for _ in range(4):
        sched.observe(state=[0.0, 1.0], a=0, r=1.0, phi_next=[1.0, 0.0])
    sched.step()
    assert sched.get_last_lr() == pytest.approx([2 * ETA0, 2 * ETA0 / 10])
    sched.observe(state=[0.0, 1.0], a=0, r=1.0, phi_next=[1.0, 0.0])
    with pytest.raises(htsched.Conflict):
        sched.step()
