"""deploy/rd2oc-swarm: the CLI of this checkout without the console script."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from benchmarks.watch import free_tcp_endpoint
from rd2oc_swarm.runtime.processes import child_env, pid_runs

pytestmark = pytest.mark.integration

SCRIPT = Path(__file__).resolve().parents[2] / "deploy" / "rd2oc-swarm"


def _env() -> dict[str, str]:
    env = child_env()
    env["PYTHON"] = sys.executable
    env.pop("PYTHONPATH", None)  # the script must find the checkout by itself
    return env


@pytest.mark.timeout(30)
def test_the_script_runs_this_checkouts_cli_from_any_folder(tmp_path):
    r = subprocess.run(
        ["sh", str(SCRIPT), "--help"], capture_output=True, text=True, env=_env(), cwd=tmp_path, timeout=20
    )
    assert r.returncode == 0, r.stderr
    assert "launch" in r.stdout and "simulate" in r.stdout
    bad = subprocess.run(
        ["sh", str(SCRIPT), "no-such-command"], capture_output=True, text=True, env=_env(), cwd=tmp_path, timeout=20
    )
    assert bad.returncode == 2 and "no-such-command" in bad.stderr


@pytest.mark.timeout(120)
def test_a_launch_through_the_script_finishes_with_its_run_folder(tmp_path):
    out = tmp_path / "run"
    proc = subprocess.Popen(["sh", str(SCRIPT), "launch", "--agents", "2", "--steps", "5", "--samples", "60",
                             "--listen", free_tcp_endpoint(), "--swarm", f"deploy{os.getpid()}", "--out", str(out),
                             "--no-plot"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env(), cwd=tmp_path,
                            start_new_session=True)  # fmt: skip
    try:
        stdout, stderr = proc.communicate(timeout=100)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, 9)
            proc.communicate()
    assert proc.returncode == 0, stderr
    assert f"run folder: {out}" in stdout
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["ticks"] == 6 and metrics["agents"] == 2
    pids = json.loads((out / "pids.json").read_text())
    assert not [p for p in [pids["world"], pids["router"], *pids["agents"].values()] if pid_runs(p)]
