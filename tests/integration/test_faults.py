"""Faults that need their own set-up: garbage on every key, lost messages, and the world killed under its agents."""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import subprocess
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest

from benchmarks.watch import free_tcp_endpoint
from rd2oc_swarm.coverage.delta import Delta, Versions
from rd2oc_swarm.errors import ProtocolError
from rd2oc_swarm.runs.plot import plot_trajectories
from rd2oc_swarm.runs.records import load_run
from rd2oc_swarm.runs.runlog import load_any, read_journal
from rd2oc_swarm.runtime.admin import AdminError, query_status
from rd2oc_swarm.runtime.processes import (
    agent_command,
    python_module,
    spawn,
    stop_processes,
)
from rd2oc_swarm.runtime.router import READY_PREFIX
from rd2oc_swarm.scenario import named_scenario
from rd2oc_swarm.sim import run
from rd2oc_swarm.wire import bus, deltas, keys, messages
from world.faults import DROP_ENV, SEED_ENV

from .harness import Launched, swarm_name, wait_until

pytestmark = pytest.mark.integration


def _garbage(swarm: str, agent_id: int) -> list[bytes]:
    """Payloads that must all fail validation, as a state and as a control: noise, wrong envelopes, bad values,
    truncations, and a well-formed message of the previous schema."""
    f8 = lambda v: np.asarray(v, dtype="<f8").tobytes()
    i8 = lambda v: np.asarray(v, dtype="<i8").tobytes()
    good_state = messages.encode_state(
        swarm, agent_id, 1, 0.1, np.array([0.0, 0.0, 1.0]), np.zeros(3), False, [], None, deltas.EMPTY_DELTA
    )
    obj = msgpack.unpackb(good_state, raw=False)
    rng = np.random.default_rng(agent_id)
    out = [
        b"",
        b"\x00",
        b"\xc1\xc1",
        rng.bytes(64),
        msgpack.packb([1, 2, 3]),
        msgpack.packb("hello"),
        good_state[: len(good_state) // 2],
    ]
    for change in (
        {"schema": 99},
        {"schema": messages.SCHEMA_VERSION - 1},
        {"swarm": "elsewhere"},
        {"id": 2**31},
        {"tick": -5},
        {"x": f8([float("nan"), 0.0, 1.0])},
        {"x": f8([1e308, -1e308, 1e308])},
        {"x": {"dtype": "|O", "shape": [3], "data": b"xxx"}},
        {"x": f8([0.0, 1.0])},
        {"v": b"\x00" * 7},
        {"inbox": "nope"},
        {"inbox": {"parts": i8([0, 1, 0, 1]), "idx": b"", "val": b"", "stamp": b""}},
        {"heard": i8([2, 1])},
    ):
        bad = dict(obj)
        bad.update(change)
        out.append(msgpack.packb(bad, use_bin_type=True))
    # a control whose fields are broken: an infinite acceleration, a delta entry beyond the samples
    control = msgpack.unpackb(
        messages.encode_control(swarm, agent_id, 0, np.zeros(3), Delta.empty(), Versions.of({}), done=False, pid=1),
        raw=False,
    )
    out.append(msgpack.packb({**control, "u": f8([float("inf"), 0.0, 0.0])}, use_bin_type=True))
    out.append(
        msgpack.packb(
            {
                **control,
                "delta": {"parts": i8([agent_id, 1, 0, 1, 1]), "idx": i8([10**6]), "val": f8([0.1]), "stamp": i8([1])},
            },
            use_bin_type=True,
        )
    )
    # schema 2's messages (arrays as lists, the ledger-delta map), well-formed in their day
    old = {"schema": 2, "swarm": swarm, "id": agent_id, "tick": 1}
    out.append(
        msgpack.packb(
            {
                **old,
                "t": 0.1,
                "x": [0.0, 0.0, 1.0],
                "v": [0.0, 0.0, 0.0],
                "final": False,
                "inbox": {"n": 80, "senders": [], "agents": {}},
            },
            use_bin_type=True,
        )
    )
    out.append(
        msgpack.packb(
            {**old, "u": [0.0, 0.0, 0.0], "delta": {"n": 80, "agents": {}}, "done": False, "pid": 1}, use_bin_type=True
        )
    )
    return out


def test_every_garbage_payload_fails_validation_as_a_state_and_as_a_control():
    """The premise of the test below, checked in process: an agent refuses each payload as a state (counted),
    and each fails to decode as a control."""
    from agent.agent import AgentCore
    from world.core import WorldCore

    from ..world.helpers import SWARM, setup_for

    core = WorldCore(named_scenario("sphere").with_overrides(agents=3, samples=80, steps=400, seed=5))
    for i in (0, 1, 2, 999):
        agent = AgentCore(SWARM, i, setup_for(core, i))
        garbage = _garbage(SWARM, i)
        for payload in garbage:
            assert agent.handle(payload) == (None, False)
            with pytest.raises(ProtocolError):
                messages.decode_control(payload, SWARM, i, 3, 80)
        assert agent.rejected == len(garbage) and agent.last_tick == -1


@pytest.mark.timeout(180)
def test_garbage_on_every_key_is_counted_and_moves_nothing(tmp_path):
    args = [
        "--scenario",
        "sphere",
        "--agents",
        "3",
        "--samples",
        "80",
        "--steps",
        "400",
        "--seed",
        "5",
        "--tick-timeout",
        "20",
    ]
    sw = Launched(tmp_path, *args, "--no-plot")
    try:
        sw.wait_ready()
        s, sent_world = sw.session, 0
        token = None
        for i in (0, 1, 2, 999):
            for payload in _garbage(sw.swarm, i):
                s.put(keys.state_key(sw.swarm, i), payload)
                s.put(keys.control_key(sw.swarm, i), payload)
                sent_world += 1
        for payload in _garbage(sw.swarm, 0)[:5]:
            s.put(f"rd2oc/{sw.swarm}/agent/not-an-id/control", payload)
            s.put(f"rd2oc/{sw.swarm}/agent/007/control", payload)
            sent_world += 2
            for verb in ("setup", *keys.ADMIN_VERBS):
                key = keys.setup_key(sw.swarm) if verb == "setup" else keys.admin_key(sw.swarm, verb)
                if verb == "status" and payload == b"":
                    continue  # an empty status query is valid
                replies = list(s.get(key, payload=payload, timeout=2.0))
                assert replies and all(r.err is not None for r in replies), verb
                sent_world += 1
        token = s.liveliness().declare_token(f"rd2oc/{sw.swarm}/alive/garbage")
        sent_world += 1
        status = sw.wait_status(lambda st: st["rejected_messages"] >= sent_world, 20, "every garbage message counted")
        assert all(a["alive"] for a in status["agents"])
        assert sw.wait_exit(120) == 0, sw.err.text() + sw.logs()
    finally:
        with contextlib.suppress(Exception):
            token.undeclare()
        assert not sw.close()
    assert "crashed" not in sw.err.text()
    metrics, arrays = load_run(sw.run_dir)
    assert metrics["rejected_messages"] >= sent_world
    assert metrics["misses"] == 0, "a tick timed out"
    ref = run(named_scenario("sphere").with_overrides(agents=3, samples=80, steps=400, seed=5))
    np.testing.assert_allclose(arrays["positions"], ref.positions, rtol=0, atol=1e-9)  # nothing moved
    for i in range(3):
        log = (sw.run_dir / "logs" / f"agent-{i}.log").read_text()
        assert "rejected a state message" in log and "final tick 400: done" in log


def _world(swarm: str, ep: str, out: Path, steps: int, log: Path, agents: int = 2) -> subprocess.Popen:
    """A world process by hand: ``agents`` agents of ``sphere`` with 60 samples, on router ``ep``."""
    cmd = ["world", "--swarm", swarm, "--connect", ep, "--out", str(out), "--scenario", "sphere", "--agents",
           str(agents), "--samples", "60", "--steps", str(steps), "--no-plot"]  # fmt: skip
    return spawn(python_module(*cmd), log)


def _wait_for_tick(ep: str, swarm: str, tick: int) -> None:
    """Until the world of ``swarm`` on router ``ep`` reports tick ``tick`` or later (60 s at most)."""
    with bus.open_session(bus.zenoh_config("client", connect=[ep]), wait_s=5) as session:

        def ticking() -> bool:
            with contextlib.suppress(AdminError):
                return query_status(session, swarm, timeout=1.0)["tick"] >= tick
            return False

        wait_until(ticking, 60, f"the run to reach tick {tick}")


@pytest.mark.timeout(120)
def test_agents_exit_cleanly_when_the_world_is_killed_and_the_cut_run_plots(tmp_path):
    ep, swarm, run_dir = free_tcp_endpoint(), swarm_name(), tmp_path / "run"
    logs = tmp_path / "logs"
    router = spawn(python_module("rd2oc_swarm.runtime.router", "--listen", ep), logs / "router.log")
    procs = [router]
    try:
        wait_until(
            lambda: router.poll() is None and READY_PREFIX.encode() in (logs / "router.log").read_bytes(),
            30,
            "the router",
        )
        world = _world(swarm, ep, run_dir, 100000, logs / "world.log", agents=3)
        agents = [
            spawn(agent_command(swarm, i, [ep], extra=["--world-timeout", "2"]), logs / f"agent-{i}.log")
            for i in range(3)
        ]
        procs += [world, *agents]
        _wait_for_tick(ep, swarm, 10)
        world.send_signal(signal.SIGKILL)
        world.wait(timeout=10)
        t_kill = time.monotonic()
        for a in agents:
            assert a.wait(timeout=20) == 0
        assert time.monotonic() - t_kill < 15
        for i in range(3):
            log = (logs / f"agent-{i}.log").read_text()
            assert "the world's token is gone" in log and "no world for 2 s: exiting" in log
    finally:
        stop_processes([p for p in procs if p.poll() is None], timeouts=(3.0, 3.0, 3.0))
    metrics, arrays = load_any(run_dir)  # no metrics.json: rebuilt from the journal
    assert not metrics["complete"] and metrics["ticks"] >= 10
    assert arrays["positions"].shape[0] == metrics["ticks"]
    plot_trajectories(arrays, metrics, tmp_path / "cut.png")
    assert (tmp_path / "cut.png").stat().st_size > 0
    assert all(p.poll() is not None for p in procs)


@pytest.mark.timeout(240)
def test_lost_states_and_controls_delay_mass_but_lose_none(launched, tmp_path):
    """A realtime run whose world drops a tenth of its states and controls (the test hook of world.faults):
    at the end the world's account of what each agent consumed is the agent's own, and so the coverage."""
    agents = 16
    config = tmp_path / "sparse.toml"  # contacts come and go; some agents hear nobody for a while
    config.write_text(
        '[manifold]\nkind = "ellipsoid"\naxes = [3.0, 2.0, 1.5]\n[target]\nkind = "uniform"\nsamples = 400\n'
        "[agents]\nstart = [3.0, 0.0, 0.0]\nspread = 0.6\ncapacity = 400\n[comm]\nrange = 0.3\n"
    )
    sw = launched(
        "--config", str(config), "--realtime", "--agents", str(agents), "--steps", "60", "--no-plot",
        env={DROP_ENV: "0.1", SEED_ENV: "7"},
    )  # fmt: skip
    assert sw.wait_exit(200) == 0, sw.err.text() + sw.logs()
    metrics = json.loads((sw.run_dir / "metrics.json").read_text())
    assert metrics["dropped_messages"] > 0.05 * agents * 60  # about a tenth of 2 x 16 x 60
    assert metrics["misses"] > 0
    own = {}
    for i in range(agents):
        text = (sw.run_dir / "logs" / f"agent-{i}.log").read_text()
        found = re.search(r"final tick \d+: done \(cpu [\d.]+ s, consumed ([^)]+)\)", text)
        assert found, text
        own[str(i)] = float(found.group(1))
    assert sum(own.values()) > 0.1
    assert metrics["consumed_by_agent"] == own  # the same row, summed the same way: bit for bit
    metrics_run, arrays = load_run(sw.run_dir)
    beta0 = arrays["beta0"]
    assert (
        metrics["coverage_progress"] <= sum(own.values()) / float(beta0.sum()) + 1e-12
    )  # mass taken twice counts once


@pytest.mark.timeout(240)
def test_a_sigkilled_world_is_resumed_and_the_run_is_still_the_simulation(launched):
    """The launcher starts the world again from its journal; the agents, which waited, go on: one journal,
    each tick once, and the lockstep run still reproduces `simulate`."""
    args = ["--scenario", "paper", "--agents", "4", "--samples", "120", "--steps", "400", "--seed", "0", "--no-plot",
            "--lockstep", "--tick-timeout", "20"]  # fmt: skip
    sw = launched(*args)
    sw.wait_ready()
    wait_until(lambda: (sw.status() or {}).get("tick", 0) >= 40, 60, "tick 40")
    world_pid = sw.status()["world_pid"]
    os.kill(world_pid, signal.SIGKILL)
    assert sw.wait_exit(180) == 0, sw.err.text() + sw.logs()
    assert "resuming the run from its journal" in sw.err.text()
    journal = read_journal(sw.run_dir)
    assert [r["tick"] for r in journal.ticks] == list(range(401)) and journal.end is not None
    metrics, arrays = load_run(sw.run_dir)
    ref = run(named_scenario("paper").with_overrides(agents=4, samples=120, steps=400, seed=0))
    assert arrays["positions"].shape == ref.positions.shape
    per_tick = np.abs(arrays["positions"] - ref.positions).max(axis=(1, 2))
    assert per_tick.max() <= 1e-9, f"worst tick {int(per_tick.argmax())}: {per_tick.max():.3g}"
    np.testing.assert_allclose(arrays["coverage"], ref.coverage, rtol=0, atol=1e-12)
    assert metrics["complete"] and metrics["ticks"] == 401


@pytest.mark.timeout(240)
def test_a_new_world_makes_the_agents_of_another_run_exit_and_finishes_its_own(tmp_path):
    """A world SIGKILLed by hand is not resumed; a new world on the same router and swarm is another run:
    the old run's agents, which waited for their world, are refused and exit; the new run finishes with
    its own agents, writes its files, and plots."""
    ep, swarm, logs = free_tcp_endpoint(), swarm_name(), tmp_path / "logs"
    router = spawn(python_module("rd2oc_swarm.runtime.router", "--listen", ep), logs / "router.log")
    procs = [router]
    try:
        wait_until(lambda: READY_PREFIX.encode() in (logs / "router.log").read_bytes(), 30, "the router")
        old = _world(swarm, ep, tmp_path / "old", 100000, logs / "old-world.log")
        old_agents = [spawn(agent_command(swarm, i, [ep], extra=["--world-timeout", "60"]), logs / f"old-{i}.log")
                      for i in range(2)]  # fmt: skip
        procs += [old, *old_agents]
        _wait_for_tick(ep, swarm, 5)
        old.send_signal(signal.SIGKILL)
        old.wait(timeout=10)
        new = _world(swarm, ep, tmp_path / "new", 30, logs / "new-world.log")
        procs.append(new)
        for a in old_agents:
            assert a.wait(timeout=60) == 0  # refused by the new world, well before their 60 s
        for i in range(2):
            assert "took part in run" in (logs / f"old-{i}.log").read_text()
        new_agents = [spawn(agent_command(swarm, i, [ep]), logs / f"new-{i}.log") for i in range(2)]
        procs += new_agents
        assert new.wait(timeout=120) == 0, (logs / "new-world.log").read_text()
        for a in new_agents:
            assert a.wait(timeout=20) == 0
    finally:
        stop_processes([p for p in procs if p.poll() is None], timeouts=(3.0, 3.0, 3.0))
    metrics, arrays = load_run(tmp_path / "new")
    assert metrics["complete"] and metrics["ticks"] == 31 and sorted(metrics["ids"]) == [0, 1]
    plot_trajectories(arrays, metrics, tmp_path / "new.png")
    assert (tmp_path / "new.png").stat().st_size > 0


@pytest.mark.timeout(240)
def test_a_sigkilled_realtime_world_is_resumed_and_the_run_goes_on(launched):
    """In real time as well: the launcher resumes the world, the agents go on, one journal holds every tick
    once, and the run completes."""
    args = ["--scenario", "sphere", "--agents", "4", "--samples", "60", "--steps", "120", "--no-plot", "--realtime"]
    sw = launched(*args)
    sw.wait_ready()
    sw.wait_status(lambda s: s["tick"] >= 30, 30, "thirty ticks")
    os.kill(sw.status()["world_pid"], signal.SIGKILL)
    sw.wait_status(lambda s: s["tick"] > 32 and all(a["alive"] for a in s["agents"]), 30, "the run going on")
    assert sw.wait_exit(120) == 0, sw.err.text() + sw.logs()
    assert "resuming the run from its journal" in sw.err.text()
    journal = read_journal(sw.run_dir)
    assert [r["tick"] for r in journal.ticks] == list(range(121)) and journal.end["complete"]
    metrics = json.loads((sw.run_dir / "metrics.json").read_text())
    assert metrics["ticks"] == 121 and metrics["complete"] and metrics["coverage_progress"] > 0
