"""Each example in examples/python runs with --short and prints its summary line."""

from __future__ import annotations

import importlib.util
import os
import pathlib
import subprocess
import sys

import pytest

from htsched.server import ServerProcess

EXAMPLES = pathlib.Path(__file__).resolve().parents[3] / "examples" / "python"


@pytest.mark.parametrize("script, marks", [
    ("tabular_qlearning.py", []),
    ("torch_dqn.py", ["torch", "gymnasium"]),
    ("sb3_dqn.py", ["stable_baselines3", "gymnasium"]),
])
def test_example_runs_short(server: ServerProcess, script: str, marks: list) -> None:
    for module in marks:
        if importlib.util.find_spec(module) is None:
            pytest.skip(f"{script} needs {module}, which is not installed")
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    # the shared test server (--url) saves starting one per example
    proc = subprocess.run([sys.executable, str(EXAMPLES / script), "--short", "--url", server.url],
                          capture_output=True, text=True, timeout=120, env=env)
    assert proc.returncode == 0, f"{script} failed:\n{proc.stdout}\n{proc.stderr}"
    lines = proc.stdout.splitlines()
    done = [line for line in lines if line.startswith("done: ")]
    assert done, f"{script} printed no summary line:\n{proc.stdout}"
    assert "failures 0" in done[-1] or script == "tabular_qlearning.py"
    if script == "tabular_qlearning.py":
        assert any("drift z~" in line for line in lines), proc.stdout
        assert "with drift detected" in done[-1]


def test_tabular_example_starts_its_own_server() -> None:
    """Without --url an example starts its own server (ServerProcess) and stops it."""
    proc = subprocess.run([sys.executable, str(EXAMPLES / "tabular_qlearning.py"), "--short",
                           "--steps", "3000", "--period", "1500"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.splitlines()[0].startswith("session ")
    assert proc.stdout.splitlines()[-1].startswith("done: 3000 steps")
