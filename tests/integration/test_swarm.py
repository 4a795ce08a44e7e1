"""The distributed swarm end to end: launch, equivalence with simulate, runtime add/kill, Ctrl-C, stop.

Small scenarios (3-4 agents, few samples) so the whole file runs in well
under a minute on 2 cores. Every wait is bounded and polls a status reply,
a printed line or a process exit; every process is ended by pid in the end.
"""

from __future__ import annotations

import json
import os
import re
import signal

import numpy as np
import pytest

from rd2oc_swarm.runs.records import load_run
from rd2oc_swarm.runs.runlog import read_journal
from rd2oc_swarm.runtime.processes import agent_command, spawn, stop_processes
from rd2oc_swarm.scenario import named_scenario
from rd2oc_swarm.sim import run

from .harness import wait_until

pytestmark = pytest.mark.integration


@pytest.mark.timeout(180)
def test_lockstep_launch_reproduces_simulate(launched):
    # a generous tick timeout: on a loaded machine a slow tick must not become a miss
    args = [
        "--scenario",
        "paper",
        "--agents",
        "4",
        "--samples",
        "120",
        "--steps",
        "100",
        "--seed",
        "0",
        "--lockstep",
        "--tick-timeout",
        "20",
    ]
    sw = launched(*args)
    assert sw.wait_exit(150) == 0, sw.err.text() + sw.logs()
    assert sw.out.has(lambda s: s == f"run folder: {sw.run_dir}")
    for name in ("metrics.json", "trajectory.npz", "trajectories.png", "ticks.msgpack"):
        assert (sw.run_dir / name).is_file(), name
    metrics, arrays = load_run(sw.run_dir)
    ref = run(named_scenario("paper").with_overrides(agents=4, samples=120, steps=100, seed=0))
    assert arrays["positions"].shape == ref.positions.shape == (101, 4, 3)
    assert metrics["misses"] == 0, "a tick timed out: not a fault-free run"
    per_tick = np.abs(arrays["positions"] - ref.positions).max(axis=(1, 2))
    assert per_tick.max() <= 1e-9, f"worst tick {int(per_tick.argmax())}: {per_tick.max():.3g}"
    np.testing.assert_allclose(arrays["coverage"], ref.coverage, rtol=0, atol=1e-12)
    assert metrics["misses"] == 0 and metrics["complete"] and metrics["rejected_messages"] == 0
    assert not sw.running()


@pytest.mark.timeout(180)
def test_add_and_kill_at_runtime_then_ctrl_c_ends_everything(launched):
    sw = launched(
        "--scenario", "sphere", "--agents", "3", "--samples", "80", "--steps", "100000", "--realtime", "--no-plot"
    )
    sw.wait_ready()
    status = sw.wait_status(lambda s: s["tick"] >= 3, 30, "a few ticks")
    near = sw.agent(status, 0)["x"]
    done = sw.cli("add", "--count", "1", "--at", ",".join(f"{c:.6f}" for c in near))
    assert done.returncode == 0, done.stderr
    new = int(done.stdout.split()[-1])
    assert new == 3

    # joins within a few seconds, and learns what the others consumed from them
    sw.wait_status(lambda s: any(a["id"] == new and a["alive"] for a in s["agents"]), 30, "the new agent alive")

    def learned(s):
        led = next((x for x in s.get("ledgers", []) if x["id"] == new), None)
        return led is not None and led["known"] is not None and led["known"] > led["own"] + 1e-12

    sw.wait_status(learned, 30, "the new agent to learn the team's consumption")
    new_pid = sw.agent(sw.status(), new)["pid"]
    assert new_pid > 0 and new_pid not in sw.pids()["agents"].values()  # started by the world

    killed = sw.cli("kill", "1")
    assert killed.returncode == 0 and "killed agents 1" in killed.stdout, killed.stderr
    sw.wait_status(lambda s: not sw.agent(s, 1)["alive"], 10, "agent 1 gone")
    victim = sw.pids()["agents"]["1"]
    wait_until(lambda: not sw.running() or victim not in sw.running(), 15, "agent 1's process to end")
    unknown = sw.cli("kill", "77")
    assert unknown.returncode == 1 and "unknown agents 77" in unknown.stderr

    os.killpg(sw.proc.pid, signal.SIGINT)  # Ctrl-C in the launcher's terminal
    assert sw.wait_exit(90) == 130
    assert not sw.running()
    metrics = json.loads((sw.run_dir / "metrics.json").read_text())
    assert metrics["ids"] == [0, 1, 2, 3] and not metrics["complete"]
    events = [e for t in read_journal(sw.run_dir).ticks for e in t["events"]]
    assert {"event": "kill", "id": 1} in events
    assert any(e["event"] == "join" and e["id"] == new for e in events)


@pytest.mark.timeout(180)
def test_sigkill_and_sigstop_of_agents_then_stop(launched):
    sw = launched("--scenario", "sphere", "--agents", "4", "--samples", "60", "--steps", "100000", "--no-plot")
    sw.wait_ready()
    agents = sw.pids()["agents"]

    # SIGKILL: dropped within a second, the ticks go on, the launcher reports it
    t0 = sw.wait_status(lambda s: s["tick"] >= 5, 30, "a few ticks")["tick"]
    os.kill(agents["2"], signal.SIGKILL)
    gone = sw.wait_status(lambda s: not sw.agent(s, 2)["alive"], 1.5, "agent 2 dropped")
    sw.wait_status(lambda s: s["tick"] > gone["tick"] + 20, 15, "ticks after the kill")
    wait_until(lambda: sw.err.has(lambda x: "agent 2" in x and "crashed" in x), 10, "the crash report")
    assert gone["tick"] >= t0

    # SIGSTOP: the world stops waiting after the lease, counts misses, takes it back after SIGCONT
    os.kill(agents["1"], signal.SIGSTOP)
    try:
        hung = sw.wait_status(lambda s: not sw.agent(s, 1)["alive"], 15, "agent 1 dropped after its lease")
        assert sw.agent(hung, 1)["misses"] >= 1
        sw.wait_status(lambda s: s["tick"] > hung["tick"] + 20, 15, "ticks without agent 1")
    finally:
        os.kill(agents["1"], signal.SIGCONT)
    back = sw.wait_status(lambda s: sw.agent(s, 1)["alive"], 20, "agent 1 back")
    misses = sw.agent(back, 1)["misses"]
    later = sw.wait_status(lambda s: s["tick"] > back["tick"] + 20, 15, "ticks with agent 1 back")
    assert sw.agent(later, 1)["alive"] and sw.agent(later, 1)["misses"] == misses
    assert sw.agent(later, 1)["x"] != sw.agent(back, 1)["x"]  # it moves again

    stopped = sw.cli("stop", "--wait", "60")
    assert stopped.returncode == 0, stopped.stderr
    assert sw.wait_exit(60) == 0, sw.err.text()
    assert not sw.running()
    metrics = json.loads((sw.run_dir / "metrics.json").read_text())
    assert metrics["end_reason"] == "stop" and metrics["misses"] >= 1


@pytest.mark.timeout(180)
def test_an_agent_process_started_again_goes_on_from_its_own_row(launched, tmp_path):
    """SIGKILL an agent and start a new process under its id (communication range 0, so only the world
    can give it its past): it begins from its row as the world holds it, so its own consumption at the
    end is the world's account of it, and what it believes left includes what its first process took."""
    config = tmp_path / "alone.toml"
    config.write_text('[manifold]\nkind = "sphere"\n[target]\nkind = "uniform"\nsamples = 60\n[comm]\nrange = 0.0\n')
    sw = launched("--config", str(config), "--agents", "3", "--steps", "100000", "--no-plot")
    sw.wait_ready()
    before = sw.wait_status(lambda s: s["tick"] >= 20, 30, "twenty ticks")
    os.kill(sw.pids()["agents"]["2"], signal.SIGKILL)
    gone = sw.wait_status(lambda s: not sw.agent(s, 2)["alive"], 5, "agent 2 dropped")
    own_before = next(g["own"] for g in gone["ledgers"] if g["id"] == 2)
    assert own_before > 0 and gone["tick"] > before["tick"] - 1
    log = tmp_path / "agent-2-again.log"
    again = spawn(agent_command(sw.swarm, 2, [sw.endpoint]), log)
    try:
        back = sw.wait_status(lambda s: sw.agent(s, 2)["alive"], 30, "agent 2 back")
        sw.wait_status(lambda s: s["tick"] > back["tick"] + 20, 15, "ticks with agent 2 back")
        stopped = sw.cli("stop", "--wait", "60")
        assert stopped.returncode == 0, stopped.stderr
        assert sw.wait_exit(60) == 0, sw.err.text()
        assert again.wait(timeout=20) == 0
    finally:
        stop_processes([again])
    found = re.search(r"final tick \d+: done \(cpu [\d.]+ s, consumed ([^)]+)\)", log.read_text())
    assert found, log.read_text()
    metrics = json.loads((sw.run_dir / "metrics.json").read_text())
    own = float(found.group(1))
    assert own > own_before  # its row holds both processes' consumption ...
    assert metrics["consumed_by_agent"]["2"] == own  # ... as the world holds it, bit for bit
