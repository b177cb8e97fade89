"""The evaluation suite end to end: `python -m evals.run --quick` through the real server, and
the held-out tabular tasks (`--config evals/config-heldout.json`) the same way.

About a minute and a quarter here with the debug server (scripts/test.sh sets HTSCHED_BIN to
it). The targets are measurements and are not asserted, except what the policy guarantees by
construction: no run diverges, and `tracking` sits exactly at base on the deterministic
stationary cliff. The stationary ring gets a loose regression bound.
"""

from __future__ import annotations

import json
import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[2]


def test_the_quick_suite_runs_every_task_and_method_through_the_server(tmp_path):
    out = tmp_path / "quick"
    done = subprocess.run(
        [sys.executable, "-m", "evals.run", "--quick", "--out", str(out)],
        cwd=ROOT, capture_output=True, text=True, timeout=900,
    )
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    doc = json.loads((out / "results.json").read_text())
    assert doc["quick"] is True
    assert doc["deep_note"] is None, doc["deep_note"]
    assert doc["server"] and doc["server"]["healthz"]["status"] == "ok", "no server answered"
    assert not set(doc["seeds"]["tuning"]) & set(doc["seeds"]["test"])

    methods = ["static_hindsight", "static_stationary"] + [
        f"{m}@{b}" for m in doc["config"]["schedule_methods"] for b in doc["config"]["bases"]
    ]
    tasks = doc["tables"]
    assert {"ring_length", "ring_stationary", "cliff", "planning", "cartpole", "acrobot"} <= set(tasks)
    for name, table in tasks.items():
        for method in methods:
            row = table[method]
            assert "na" not in row, (name, method, row.get("na"))
            assert row["n"] >= 1 and row["errors"] == 0, (name, method, row)
            assert row["diverged"] == 0, (name, method)

    # The stationary cliff's rewards and moves are deterministic: no key ever shows drift or
    # noise, so the schedule is the base learner's by construction.
    for base in doc["config"]["bases"]:
        row = tasks["cliff_stationary"][f"tracking@{base}"]
        assert row["changes_per_100_ticks"] == 0, (base, row["changes_per_100_ticks"])
        assert row["rel_own"] == 0, (base, row["rel_own"])
    # The stationary ring's rewards are noisy, so the dead band can be left by chance (the
    # full suite measures 0.75 changes per 100 ticks): a regression bound, not a target.
    for base in doc["config"]["bases"]:
        row = tasks["ring_stationary"][f"tracking@{base}"]
        assert row["changes_per_100_ticks_max"] <= 10, (base, row["changes_per_100_ticks_max"])
        assert abs(row["rel_own"]) <= 0.05, (base, row["rel_own"])

    assert doc["targets"]["tracking"]["d"]["verdict"] == "PASS"
    report = (out / "report.md").read_text()
    assert "## Targets" in report
    for name in tasks:
        assert (out / f"{name}.png").stat().st_size > 10_000, name


def test_the_held_out_tabular_tasks_run_through_the_server(tmp_path):
    """evals/config-heldout.json in quick mode: every held-out tabular task and method gives a
    result through the server, and none diverges (their figures are measurements, README)."""
    out = tmp_path / "heldout"
    done = subprocess.run(
        [sys.executable, "-m", "evals.run", "--quick", "--config", "evals/config-heldout.json",
         "--only", "ring,cliff", "--out", str(out)],
        cwd=ROOT, capture_output=True, text=True, timeout=900,
    )
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    doc = json.loads((out / "results.json").read_text())
    assert doc["server"] and doc["server"]["healthz"]["status"] == "ok", "no server answered"
    assert not set(doc["seeds"]["tuning"]) & set(doc["seeds"]["test"])
    main_test_seeds = json.loads((ROOT / "evals" / "config.json").read_text())["seeds"]["test"]
    assert not set(doc["seeds"]["test"]) & set(main_test_seeds)
    tasks = doc["tables"]
    assert set(tasks) == {"ring_transition", "ring_scaled", "ring_scaled_stationary", "ring_big",
                          "windy", "windy_stationary", "cliff_calm", "cliff_slippery_stationary"}
    methods = ["static_hindsight", "static_stationary"] + [
        f"{m}@{b}" for m in doc["config"]["schedule_methods"] for b in doc["config"]["bases"]
    ]
    for name, table in tasks.items():
        for method in methods:
            row = table[method]
            assert "na" not in row, (name, method, row.get("na"))
            assert row["n"] >= 1 and row["errors"] == 0 and row["diverged"] == 0, (name, method, row)
