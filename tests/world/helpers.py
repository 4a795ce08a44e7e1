"""Driving the world's core and agent cores in one process, through the wire codec."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from agent.agent import AgentCore
from rd2oc_swarm.runs.runlog import JournalWriter
from rd2oc_swarm.scenario import Scenario, named_scenario
from rd2oc_swarm.wire import protocol
from world.core import Control, TickResult, WorldCore
from world.recorder import end_record, header_record, tick_record

SWARM = "unit"


def small(name: str, agents: int = 4, samples: int = 100, steps: int = 30, seed: int = 0) -> Scenario:
    """A named scenario, made small."""
    return named_scenario(name).with_overrides(agents=agents, samples=samples, steps=steps, seed=seed)


def setup_for(core: WorldCore, i: int) -> protocol.SetupMsg:
    """What the world answers agent ``i``'s setup query, through the codec."""
    b = core.place(i)
    msg = protocol.SetupMsg(swarm=SWARM, id=i, scenario=core.scenario.source, samples=core.samples,
                            beta0=core.beta0, alpha=b.alpha, capacity=b.capacity, tick=core.tick)
    return protocol.decode_setup(protocol.encode_setup(msg), SWARM, i)


def state_payload(core: WorldCore, i: int, inbox: list, final: bool) -> bytes:
    b = core.bodies[i]
    return protocol.encode_state(protocol.StateMsg(swarm=SWARM, id=i, tick=core.tick, t=core.tick * core.dt,
                                                   x=b.x, v=b.v, inbox=tuple(inbox), final=final))


def drive(
    scenario: Scenario,
    answer: Callable[[int, int], bool] | None = None,
    journal_dir: Path | None = None,
) -> tuple[WorldCore, list[TickResult], dict[int, AgentCore]]:
    """Run a whole lockstep run in process: world core, one AgentCore per agent.

    ``answer(k, i)`` decides whether agent ``i``'s control reaches the world
    at tick ``k`` (default: always). With ``journal_dir`` the journal is
    written there as the world process writes it.
    """
    core = WorldCore(scenario)
    agents = {}
    for i in range(scenario.agents):
        agents[i] = AgentCore(SWARM, i, setup_for(core, i), pid=1000 + i)
        core.bodies[i].set_up = core.bodies[i].alive = True
    journal = JournalWriter(journal_dir, header_record(core, SWARM, "lockstep")) if journal_dir else None
    results = []
    for k in range(scenario.steps + 1):
        final = k == scenario.steps
        ids = core.active_ids()
        inboxes = {i: core.take_inbox(i) for i in ids}
        controls = {}
        for i in ids:
            reply, _ = agents[i].handle([state_payload(core, i, inboxes[i], final)])
            if answer is not None and not answer(k, i):
                continue
            c = protocol.decode_control(protocol.encode_control(reply), SWARM, i, core.n, n_samples=core.samples.shape[0])
            controls[i] = Control(np.array(c.u), c.delta)
        result = core.step(ids, inboxes, controls, final=final)
        results.append(result)
        if journal is not None:
            journal.append(tick_record(core, result, [], wall=0.01 * k))
    if journal is not None:
        journal.append(end_record(core, "steps", True, wall=0.01 * scenario.steps))
        journal.close()
    return core, results, agents
