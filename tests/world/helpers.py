"""Driving the world's core and agent cores in one process, through the wire codec."""

from __future__ import annotations

from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np

from agent.agent import AgentCore
from rd2oc_swarm.runs.runlog import JournalWriter
from rd2oc_swarm.scenario import Scenario, named_scenario
from rd2oc_swarm.wire import messages
from world.core import NOTHING_HEARD, Control, Inbox, TickResult, WorldCore
from world.recorder import end_record, header_record, tick_record
from world.resume import resume_core

SWARM = "unit"


def small(name: str, agents: int = 4, samples: int = 100, steps: int = 30, seed: int = 0) -> Scenario:
    """A named scenario, made small."""
    return named_scenario(name).with_overrides(agents=agents, samples=samples, steps=steps, seed=seed)


def setup_for(core: WorldCore, i: int) -> messages.SetupMsg:
    """What the world answers agent ``i``'s setup query, through the codec."""
    b = core.place(i)
    msg = messages.setup_message(
        SWARM, i, core.scenario.source, core.samples, core.beta0, b.alpha, b.capacity, core.tick, core.own_row(i)
    )
    return messages.decode_setup(messages.encode(msg), SWARM, i)


def state_payload(core: WorldCore, i: int, inbox: Inbox = NOTHING_HEARD, final: bool = False) -> bytes:
    """The state the world sends agent ``i`` at its current tick, with ``inbox`` (as ``World`` encodes it)."""
    b = core.bodies[i]
    return messages.encode_state(
        SWARM, i, core.tick, core.tick * core.dt, b.x, b.v, final, inbox.heard, inbox.since, inbox.delta, inbox.kept
    )


def decode_reply(core: WorldCore, i: int, payload: bytes) -> messages.Control:
    """An (unsigned) control of agent ``i``, decoded and validated as the world does."""
    return messages.decode_control(payload, SWARM, i, core.n, int(core.samples.shape[0]))


def world_control(c: messages.Control) -> Control:
    """What the world applies for a decoded control (``World._handle_control``)."""
    return Control(np.array(c.u), c.delta, c.wire, c.held)


def drive(
    scenario: Scenario,
    answer: Callable[[int, int], bool] | None = None,
    journal_dir: Path | None = None,
    seen: Callable[[int, dict[int, Inbox], dict[int, messages.Control]], None] | None = None,
    restart: Callable[[int], Iterable[int]] | None = None,
    retired: dict[int, list[AgentCore]] | None = None,
    world_dies: Callable[[int], int | None] | None = None,
) -> tuple[WorldCore, list[TickResult], dict[int, AgentCore]]:
    """Run a whole lockstep run in process: world core, one AgentCore per agent.

    ``answer(k, i)`` decides whether agent ``i``'s control reaches the world
    at tick ``k`` (default: always). With ``journal_dir`` the journal is
    written there as the world process writes it. ``seen(k, inboxes,
    controls)`` is called each tick with the inboxes sent and the controls
    that reached the world (decoded), before the world steps. ``restart(k)``
    names the agents whose process is replaced by a new one at the start of
    tick ``k`` (from the setup reply, as ``agent.agent`` starts); the old
    cores are appended to ``retired[i]``. If ``world_dies(k)`` is a number
    ``m``, the world dies at tick ``k`` once it has sent the first ``m``
    states (and had their answers; needs ``journal_dir``), and a new core
    resumes from the journal (:func:`world.resume.resume_core`) and runs
    tick ``k`` again.
    """
    core = WorldCore(scenario)
    agents = {}
    for i in range(scenario.agents):
        agents[i] = AgentCore(SWARM, i, setup_for(core, i), pid=1000 + i)
        core.bodies[i].set_up = core.bodies[i].alive = True
    journal = JournalWriter(journal_dir, header_record(core, SWARM, "lockstep")) if journal_dir else None
    results = []
    died = set()
    while core.tick <= scenario.steps:
        k = core.tick
        final = k == scenario.steps
        for i in restart(k) if restart is not None and k not in died else ():
            if retired is not None:
                retired.setdefault(i, []).append(agents[i])
            core.forget_report(i)
            agents[i] = AgentCore(SWARM, i, setup_for(core, i), pid=2000 + 100 * k + i)
        ids = core.active_ids()
        inboxes = core.open_tick(ids)
        decoded = {}
        sent = world_dies(k) if world_dies is not None and k not in died else None
        for i in ids if sent is None else ids[:sent]:
            reply, was_final = agents[i].handle(state_payload(core, i, inboxes[i], final))
            assert reply is not None and was_final == final, agents[i].last_error
            if answer is not None and not answer(k, i):
                continue
            decoded[i] = decode_reply(core, i, reply)
        if seen is not None:
            seen(k, inboxes, decoded)
        if sent is not None:
            assert journal_dir is not None and journal is not None
            died.add(k)
            journal._file.close()  # as a SIGKILL leaves it: the records of the whole ticks
            journal, past = JournalWriter.resume(journal_dir)
            core = resume_core(scenario, past)
            assert core.tick == k
            for i in agents:
                if i in core.bodies and not core.bodies[i].killed:
                    core.bodies[i].set_up = core.bodies[i].alive = True  # they asked again, as the same run
            continue
        result = core.step(ids, {i: world_control(c) for i, c in decoded.items()}, final=final)
        results.append(result)
        if journal is not None:
            journal.append(tick_record(core, result, [], wall=0.01 * k))
        if final:
            break
    if journal is not None:
        journal.append(end_record(core, "steps", True, wall=0.01 * scenario.steps))
        journal.close()
    return core, results, agents
