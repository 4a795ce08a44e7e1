"""The agent's method side (AgentCore) and its import budget."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import agent.agent as agent_module
from agent.agent import AgentCore
from benchmarks.watch import free_tcp_endpoint
from rd2oc_swarm.errors import ConfigError
from rd2oc_swarm.runtime.processes import child_env, stop_processes
from rd2oc_swarm.wire import protocol
from world.core import WorldCore

from ..world.helpers import SWARM, setup_for, small, state_payload


@pytest.fixture(scope="module")
def world():
    return WorldCore(small("sphere", agents=2, samples=60, steps=10))


def _agent(world, i=0):
    return AgentCore(SWARM, i, setup_for(world, i), pid=4242)


def _untouched(agent, world):
    np.testing.assert_array_equal(agent.controller.belief, world.beta0)
    assert agent.controller.steps == 0


@settings(max_examples=200, deadline=None)
@given(payload=st.binary(max_size=300))
def test_random_bytes_are_dropped_and_counted(world, payload):
    agent = _agent(world)
    assert agent.handle([payload]) == (None, False)
    assert agent.rejected == 1
    _untouched(agent, world)


def _state(world, **changes):
    b = world.bodies[0]
    fields = dict(swarm=SWARM, id=0, tick=0, t=0.0, x=b.x, v=b.v, inbox=(), final=False)
    fields.update(changes)
    obj = msgpack.unpackb(protocol.encode_state(protocol.StateMsg(**{k: fields[k] for k in
                          ("swarm", "id", "tick", "t", "x", "v", "inbox", "final")})), raw=False)
    return obj


@pytest.mark.parametrize(
    "mutate",
    [
        lambda o: o.update(swarm="other"),
        lambda o: o.update(schema=protocol.SCHEMA_VERSION + 1),
        lambda o: o.update(id=1),
        lambda o: o.update(x=[float("nan"), 0.0, 1.0]),
        lambda o: o.update(x=[0.0, 0.0, 2.0]),  # off the sphere
        lambda o: o.update(v=[0.0, 0.0, 1.0]),  # normal, not tangent, at the pole region
        lambda o: o.update(x=[1e308, 1e308, 1e308]),
        lambda o: o.update(tick=-1),
        lambda o: o.update(tick=2**63),
        lambda o: o.update(inbox={**o["inbox"], "held": "nope"}),
        lambda o: o.update(inbox=[{"from": 1, "delta": {"n": 5, "agents": []}}]),  # schema 1's inbox
        lambda o: o.pop("x"),
    ],
)
def test_invalid_states_are_dropped_and_counted(world, mutate):
    obj = _state(world)
    obj["x"], obj["v"] = [0.0, 0.0, 1.0], [0.1, 0.0, 0.0]
    mutate(obj)
    agent = _agent(world)
    assert agent.handle([msgpack.packb(obj, use_bin_type=True)]) == (None, False)
    assert agent.rejected == 1
    _untouched(agent, world)


def test_time_must_move_forward(world):
    agent = _agent(world)
    first, _ = agent.handle([state_payload(world, 0, [], False)])
    assert first is not None and first.tick == 0 and first.pid == 4242
    again, _ = agent.handle([state_payload(world, 0, [], False)])
    assert again is None and agent.stale == 1


def test_queued_states_are_merged_and_only_the_newest_is_planned(world):
    agent = _agent(world)
    w = WorldCore(world.scenario)
    w.place(0)
    payloads = []
    for k in range(3):
        w.tick = k
        payloads.append(state_payload(w, 0, [], False))
    control, final = agent.handle(payloads)
    assert control.tick == 2 and not final
    assert agent.controller.steps == 1


def test_states_beyond_the_queue_bound_are_dropped_and_counted(monkeypatch):
    monkeypatch.setattr(agent_module, "STATE_QUEUE", 2)
    proc = agent_module.AgentProcess(SWARM, 0, conf=None, setup_timeout=1.0, world_timeout=1.0)
    for k in range(4):
        proc._put(("state", bytes([k])))
    assert proc.events.qsize() == 2 and proc.dropped == 2
    assert [proc.events.get_nowait() for _ in range(2)] == [("state", b"\x00"), ("state", b"\x01")]


def test_the_final_state_consumes_and_ends(world):
    agent = _agent(world)
    agent.handle([state_payload(world, 0, [], False)])
    w = WorldCore(world.scenario)
    w.place(0)
    w.tick = 1
    control, final = agent.handle([state_payload(w, 0, [], True)])
    assert final and control.done and control.tick == 1
    np.testing.assert_array_equal(control.u, 0.0)
    assert agent.controller.belief.sum() < world.beta0.sum()  # it consumed at the final position


def test_an_unusable_setup_is_a_config_error(world):
    setup = setup_for(world, 0)
    bad = protocol.SetupMsg(swarm=SWARM, id=0, scenario={"manifold": {"kind": "torus"}}, samples=setup.samples,
                            beta0=setup.beta0, alpha=setup.alpha, capacity=setup.capacity)
    with pytest.raises(ConfigError, match="manifold.kind"):
        AgentCore(SWARM, 0, bad)
    zero = protocol.SetupMsg(swarm=SWARM, id=0, scenario=setup.scenario, samples=setup.samples, beta0=setup.beta0,
                             alpha=setup.alpha, capacity=0)
    with pytest.raises(ConfigError, match="capacity"):
        AgentCore(SWARM, 0, zero)


def test_the_agent_imports_neither_scipy_nor_matplotlib_nor_pot():
    code = (
        "import sys, agent.agent, agent.__main__; "
        "print(sorted({m.split('.')[0] for m in sys.modules} & {'scipy', 'matplotlib', 'ot'}))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert out.stdout.strip() == "[]"


@pytest.mark.parametrize("value", ["-1", "20", "x"])
def test_bad_niceness_is_a_usage_error(value):
    r = subprocess.run([sys.executable, "-m", "agent", "--id", "0", "--nice", value], capture_output=True, text=True,
                       timeout=60, env=child_env())
    assert r.returncode == 2
    assert "--nice: expected an integer in [0, 19]" in r.stderr


@pytest.mark.timeout(60)
def test_niceness_is_applied_to_the_agent_process(tmp_path):
    """An agent started with --nice 3 runs 3 above its parent's nice value (no world: it gives up after its timeout)."""
    endpoint = free_tcp_endpoint()
    proc = subprocess.Popen([sys.executable, "-m", "agent", "--id", "0", "--nice", "3", "--setup-timeout", "20",
                             "--connect", endpoint], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True, env=child_env(), start_new_session=True)
    try:
        want = os.getpriority(os.PRIO_PROCESS, 0) + 3
        deadline = time.monotonic() + 30
        seen = None
        while time.monotonic() < deadline and proc.poll() is None:
            seen = os.getpriority(os.PRIO_PROCESS, proc.pid)
            if seen == want:
                break
            time.sleep(0.05)
        assert seen == want
        # alone in its session: where the kernel schedules by session (autogroup), the session gets it too
        autogroup = Path(f"/proc/{proc.pid}/autogroup")
        if autogroup.exists():
            assert autogroup.read_text().split()[-1] == "3"
    finally:
        stop_processes([proc])


@pytest.mark.timeout(60)
def test_an_agent_in_its_shells_session_leaves_the_sessions_nice_value_alone():
    """Started without a session of its own (as from a shell), --nice renices only the agent."""
    autogroup = Path("/proc/self/autogroup")
    if not autogroup.exists():
        pytest.skip("no autogroup in this kernel")
    before = autogroup.read_text()
    endpoint = free_tcp_endpoint()
    proc = subprocess.Popen([sys.executable, "-m", "agent", "--id", "0", "--nice", "4", "--setup-timeout", "2",
                             "--connect", endpoint], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            env=child_env())
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and os.getpriority(os.PRIO_PROCESS, proc.pid) != os.getpriority(os.PRIO_PROCESS, 0) + 4:
            time.sleep(0.05)
        assert Path(f"/proc/{proc.pid}/autogroup").read_text() == before  # this test's session, unchanged
    finally:
        proc.terminate()  # not a process group leader: by pid
        proc.wait(timeout=20)
    assert autogroup.read_text() == before
