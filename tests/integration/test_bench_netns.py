"""``python -m benchmarks.netns``: a tiny configuration end to end, its JSON, nothing left behind.

The benchmark runs as a child in its own process group; its figures are
checked for consistency, never for size (no timed assertions).
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys

import pytest

from benchmarks import netns as bench
from benchmarks.namespaces import ip, unavailable_reason
from rd2oc_swarm.runtime.processes import child_env

pytestmark = pytest.mark.integration

AGENTS, STEPS = 2, 12


@pytest.mark.timeout(150)
def test_tiny_bench_prints_consistent_figures_and_cleans_up():
    reason = unavailable_reason()
    if reason is not None:
        pytest.skip(reason)
    cmd = [sys.executable, "-m", "benchmarks.netns", "--agents", str(AGENTS), "--steps", str(STEPS),
           "--samples", "60", "--startup-agents", str(AGENTS), "--delay-ms", "1", "--json"]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                            env=child_env())  # fmt: skip
    try:
        out, err = proc.communicate(timeout=130)
    finally:
        if proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGINT)
            proc.wait(timeout=60)
    assert proc.returncode == 0, err
    result = json.loads(out)
    kinds = [r["kind"] for r in result["ticks"]]
    assert kinds[:3] == list(bench.ARMS)
    for r in result["ticks"]:
        t = r["tick_ms"]
        assert r["ticks"] == t["n"] == STEPS + 1 and r["complete"] and r["misses"] == 0
        assert 0 < t["p50"] <= t["p90"] <= t["p99"] <= t["max"]
        assert 0 < r["ticks_counted"] <= STEPS + 1 and r["bytes_counted"] > 0
        assert r["bytes_per_agent_tick"] == pytest.approx(r["bytes_counted"] / r["hops"] / r["ticks_counted"] / AGENTS)
        assert r["max_abs_dx_vs_loopback"] == 0.0  # lockstep: the same run wherever the agents are
    # the delayed run is there, or skipped with netem's reason
    assert len(kinds) == 4 or any("netem" in s for s in result["skipped"])
    assert [r["kind"] for r in result["startup"]] == ["loopback", "netns"]
    assert all(r["ready_s"] > 0 and r["agents"] == AGENTS for r in result["startup"])
    prefix = f"r2o{bench_pid_b36(proc.pid)}-"
    assert prefix not in ip("netns", "list").stdout, "namespaces left behind"


def bench_pid_b36(pid: int) -> str:
    import numpy as np

    return np.base_repr(pid, 36).lower()


def test_bad_sizes_are_usage_errors(capsys):
    assert bench.main(["--agents", "1"]) == 2
    assert "at least 2 (one per agent host)" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        bench.main(["--steps", "0"])
    assert exc.value.code == 2


def test_without_namespaces_it_says_why(monkeypatch, capsys):
    monkeypatch.setattr(bench, "unavailable_reason", lambda: "creating network namespaces needs root")
    assert bench.main([]) == 1
    assert "cannot run here: creating network namespaces needs root" in capsys.readouterr().err
