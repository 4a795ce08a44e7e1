"""A swarm across real network separation: three network namespaces joined by veth pairs.

The hub namespace runs a router and the world, each of two leaf namespaces a
router (joined to the hub's over its veth link) and two agents, each piece
started with ``rd2oc-swarm launch --pieces`` and the per-host router configs
of ``deploy/hosts/`` (see :mod:`tests.integration.netns`). Skipped, with the
reason, where namespaces cannot be made (not root, no ``ip``).
"""

from __future__ import annotations

import sys

import numpy as np
import pytest

from rd2oc_swarm.runs.records import load_run
from rd2oc_swarm.scenario import named_scenario
from rd2oc_swarm.sim import run

from .harness import wait_until
from .netns import HostSwarm, agent, star

pytestmark = pytest.mark.integration

B, C = (0, 1), (2, 3)  # the agents of leaf 0 ("host B") and leaf 1 ("host C")


@pytest.fixture
def hosts():
    yield from star(2)


@pytest.fixture
def swarm_over(hosts, tmp_path):
    made: list[HostSwarm] = []

    def start(*args, **kwargs) -> HostSwarm:
        sw = HostSwarm(hosts, tmp_path, *args, **kwargs)
        made.append(sw)
        return sw

    yield start
    for sw in made:
        forced = sw.close()
        assert not forced, f"launchers that had to be killed: {forced}"
    assert not hosts.pids(), "processes left running inside the namespaces"


@pytest.mark.timeout(120)
def test_lockstep_mission_across_hosts_reproduces_simulate(swarm_over):
    scenario = ["--scenario", "paper", "--agents", "4", "--samples", "120", "--steps", "40", "--seed", "0"]
    # a generous tick timeout: on a loaded machine a slow tick must not become a miss
    sw = swarm_over(scenario, [B, C], hub_args=["--tick-timeout", "20"])
    codes = sw.wait_exit(100)
    assert codes == [0, 0, 0], sw.text()
    assert all(x.out.has(lambda s: " ready: " in s) for x in sw.launchers)
    assert sw.leaves[0].out.has(lambda s: s.startswith("agents 0-1 ended, all with exit code 0")), sw.text()
    metrics, arrays = load_run(sw.run_dir)
    ref = run(named_scenario("paper").with_overrides(agents=4, samples=120, steps=40, seed=0))
    assert metrics["misses"] == 0 and metrics["complete"] and metrics["rejected_messages"] == 0, metrics
    assert arrays["positions"].shape == ref.positions.shape == (41, 4, 3)
    per_tick = np.abs(arrays["positions"] - ref.positions).max(axis=(1, 2))
    assert per_tick.max() <= 1e-9, f"worst tick {int(per_tick.argmax())}: {per_tick.max():.3g}"


@pytest.mark.timeout(150)
def test_cut_link_stalls_that_hosts_agents_and_they_rejoin(swarm_over, hosts):
    scenario = ["--scenario", "paper", "--agents", "4", "--samples", "400", "--steps", "100000", "--seed", "1"]
    # agents wait far longer for a world gone behind a cut than the cut lasts
    sw = swarm_over(scenario, [B, C], leaf_args=["--world-timeout", "90"])
    sw.wait_ready()
    before = sw.wait_status(lambda s: s["tick"] >= 5 and all(a["alive"] for a in s["agents"]) and len(s["agents"]) == 4,
                            60, "all four agents ticking")  # fmt: skip
    assert all(agent(before, i)["misses"] == 0 for i in B + C)

    hosts.set_link(0, up=False)  # host B loses its network
    try:
        cut = sw.wait_status(lambda s: not any(agent(s, i)["alive"] for i in B), 20, "host B's agents dropped")
        # the ticks waited for them (misses) until the router-router lease ended
        assert all(agent(cut, i)["misses"] >= 1 for i in B), cut["agents"]
        assert all(agent(cut, i)["alive"] for i in C), cut["agents"]
        # the tick during which their tokens went still counts them (a miss, one coasting step); from the
        # next one on they are out, and stay where they are
        out = sw.wait_status(lambda s: s["tick"] >= cut["tick"] + 2, 30, "ticks after host B's agents dropped")
        later = sw.wait_status(lambda s: s["tick"] >= out["tick"] + 20, 30, "ticks going on with host C's agents")
        assert all(agent(later, i)["alive"] and agent(later, i)["misses"] == 0 for i in C), later["agents"]
        assert all(not agent(later, i)["alive"] and agent(later, i)["x"] == agent(out, i)["x"] for i in B), (
            f"host B's agents moved while cut off: {[agent(out, i) for i in B]}, then {[agent(later, i) for i in B]}"
        )
        assert all(agent(later, i)["misses"] == agent(out, i)["misses"] for i in B), "misses counted while out"
    finally:
        hosts.set_link(0, up=True)

    back = sw.wait_status(lambda s: all(agent(s, i)["alive"] for i in B), 30, "host B's agents back")
    # the first tick or two after the token returns may still miss (the agent asks the world
    # whether this is still its run before it answers again); from then on, none
    settled = sw.wait_status(lambda s: s["tick"] >= back["tick"] + 3, 30, "a few ticks with host B back")
    missed = {i: agent(settled, i)["misses"] for i in B}
    after = sw.wait_status(lambda s: s["tick"] >= settled["tick"] + 20, 30, "ticks with host B back")
    # present for 20 more ticks without a single new miss: their controls arrive again
    assert all(agent(after, i)["alive"] and agent(after, i)["misses"] == missed[i] for i in B), after["agents"]
    assert any(agent(after, i)["x"] != agent(settled, i)["x"] for i in B), "host B's agents do not move again"

    sw.stop()
    codes = sw.wait_exit(60)
    assert codes == [0, 0, 0], sw.text()
    metrics, _ = load_run(sw.run_dir)
    assert metrics["end_reason"] == "stop" and metrics["rejected_messages"] == 0


@pytest.mark.timeout(30)
def test_star_ends_what_runs_inside_and_removes_its_namespaces():
    import subprocess

    from benchmarks.namespaces import Star, ip, remove_stale, unavailable_reason

    reason = unavailable_reason()
    if reason is not None:
        pytest.skip(reason)
    with Star(1) as s:
        names = s.namespaces
        listed = ip("netns", "list").stdout
        assert all(n in listed for n in names)
        link = s.links[0]
        probe = [sys.executable, "-c", f"import socket; socket.create_connection(('{link.hub_addr}', 9), timeout=2)"]
        reached = subprocess.run(s.command(link.leaf, probe), capture_output=True, text=True, timeout=20)
        assert "ConnectionRefusedError" in reached.stderr, reached.stderr  # the hub answered (no listener)
        s.set_link(0, up=False)
        cut = subprocess.run(s.command(link.leaf, probe), capture_output=True, text=True, timeout=20)
        assert "ConnectionRefusedError" not in cut.stderr and cut.returncode != 0, cut.stderr
        sleeper = subprocess.Popen(s.command(s.hub, ["sleep", "60"]), start_new_session=True)
        # `ip netns exec` enters the namespace, then execs: wait for it to be there
        wait_until(lambda: sleeper.pid in s.pids(), 10, "the sleeper inside the hub namespace")
    assert sleeper.wait(timeout=10) != 0
    listed = ip("netns", "list").stdout
    assert not any(n in listed for n in names)

    # a star whose creator died: removed by the next run
    dead = f"r2o{np.base_repr(2**22 + 1, 36).lower()}-0h"  # above any pid this kernel hands out
    ip("netns", "add", dead)
    try:
        assert dead in remove_stale()
    finally:
        ip("netns", "del", dead, check=False)
