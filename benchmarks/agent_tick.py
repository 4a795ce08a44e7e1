"""``python -m benchmarks.agent_tick``: where an agent's CPU goes in a tick, and how it grows with the team.

Replays the swarm's ticks in one process with the real codecs and no
network: the world's core (:class:`world.core.WorldCore`) makes each
agent's state payload as the world does, an :class:`agent.agent.AgentCore`
handles it phase by phase (the calls of :meth:`AgentCore.handle`, each
timed with ``time.thread_time``), and the world decodes the control and
steps. For each team size (default 16, 32, 64 and 128 agents of the
``paper`` scenario, 100 ticks) it prints the CPU microseconds per
agent-tick of each phase:

- ``decode``: the state decoded and checked (its inbox, report, ``x``, ``v``);
- ``merge``: Stage C, the inbox merged into the ledger;
- ``consume``: the agent's own consumption and Stage B at its new position;
- ``plan``: Stage A and the LQR;
- ``outgoing``: the delta to send;
- ``encode``: the control's payload;

beside the inbox's parts (mean and most) and entries (mean), and the state
payload's size (median, mean, largest): relayed rows make a few ticks'
states much larger than the rest; and the control payload's mean size.

``--evict MB`` writes that much memory between two agents' turns, so each
agent starts with cold caches, as in a swarm of processes sharing the
cores (0, the default: hot caches). ``--json`` prints one JSON line.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from rd2oc_swarm.argtypes import positive_int
from rd2oc_swarm.errors import ConfigError
from rd2oc_swarm.scenario import DEFAULT_SCENARIO, named_scenario
from rd2oc_swarm.wire import messages

PHASES = ("decode", "merge", "consume", "plan", "outgoing", "encode")
SWARM = "bench"


def handle_timed(core: Any, payload: bytes, spent: dict[str, float], clock: Callable[[], float]) -> bytes:
    """:meth:`agent.agent.AgentCore.handle` of an unsigned state, adding each phase's time to ``spent``.

    Returns the same control payload as ``core.handle(payload)[0]``.
    """
    t0 = clock()
    state = core.decode(payload)
    if state is None:
        raise RuntimeError(f"agent {core.agent_id} refused its state: {core.last_error}")
    t1 = clock()
    c = core.controller
    c.incoming(state.inbox, check=False)
    t2 = clock()
    if state.tick > 0:
        c.consume(state.x, check=False)
    t3 = clock()
    u = np.zeros(core.n) if state.final else c.plan(state.x, state.v, check=False).u
    t4 = clock()
    delta = c.outgoing(state.since, state.kept)
    t5 = clock()
    out = core.control_payload(state.tick, u, delta, bool(state.final))
    t6 = clock()
    for name, a, b in zip(PHASES, (t0, t1, t2, t3, t4, t5), (t1, t2, t3, t4, t5, t6), strict=True):
        spent[name] += b - a
    return out


def replay(
    scenario_name: str, agents: int, steps: int, evict_mb: float = 0.0, timed: bool = True
) -> tuple[dict[str, Any], list[bytes]]:
    """Run ``steps`` ticks of ``agents`` agents in process; the figures and every control payload, in order.

    With ``timed=False`` the agents run :meth:`AgentCore.handle` itself (the
    reference the timed replay must match).
    """
    from agent.agent import AgentCore
    from world.core import Control, WorldCore

    sc = named_scenario(scenario_name).with_overrides(agents=agents, steps=steps)
    world = WorldCore(sc)
    cores = {}
    n_samples = int(world.samples.shape[0])
    for i in range(agents):
        body = world.bodies[i]
        reply = messages.setup_message(SWARM, i, sc.source, world.samples, world.beta0, body.alpha, body.capacity, 0)
        cores[i] = AgentCore(SWARM, i, messages.decode_setup(messages.encode(reply), SWARM, i), pid=1)
        body.set_up = body.alive = True
    scratch = np.zeros(int(evict_mb * 1e6) // 8) if evict_mb > 0 else None
    spent = dict.fromkeys(PHASES, 0.0)
    parts: list[int] = []
    entries: list[int] = []
    sizes: list[int] = []
    control_sizes: list[int] = []
    controls_out: list[bytes] = []
    for k in range(steps + 1):
        final = k >= steps
        ids = world.active_ids()
        inboxes = world.open_tick(ids)
        controls = {}
        for i in ids:
            body, inbox = world.bodies[i], inboxes[i]
            payload = messages.encode_state(
                SWARM, i, k, k * world.dt, body.x, body.v, final, inbox.heard, inbox.since, inbox.delta, inbox.kept
            )
            if scratch is not None:
                scratch[::8] += 1.0  # one write per cache line
            if timed:
                out = handle_timed(cores[i], payload, spent, time.thread_time)
            else:
                got, _ = cores[i].handle(payload)
                assert got is not None
                out = got
            controls_out.append(out)
            msg = messages.decode_control(out, SWARM, i, world.n, n_samples)
            controls[i] = Control(np.array(msg.u), msg.delta, msg.wire, msg.held)
            parts.append(len(inbox.delta.parts) // 40)  # 5 int64 per part
            entries.append(len(inbox.delta.idx) // 8)
            sizes.append(len(payload))
            control_sizes.append(len(out))
        world.step(ids, controls, set(), final=final)
    turns = len(sizes)
    per_us = {name: 1e6 * spent[name] / turns for name in PHASES}
    figures = {
        "agents": agents,
        "ticks": steps + 1,
        "samples": n_samples,
        "evict_mb": evict_mb,
        "phase_us": per_us,
        "handle_us": sum(per_us.values()),
        "inbox_parts": float(np.mean(parts)),
        "inbox_parts_max": int(np.max(parts)),
        "inbox_entries": float(np.mean(entries)),
        "state_bytes": float(np.mean(sizes)),
        "state_bytes_p50": float(np.median(sizes)),
        "state_bytes_max": int(np.max(sizes)),
        "control_bytes": float(np.mean(control_sizes)),
    }
    return figures, controls_out


def format_table(rows: Sequence[dict[str, Any]]) -> str:
    """The figures as text, one line per team size."""
    head = "  ".join(f"{p:>8}" for p in PHASES)
    lines = [
        f"CPU us per agent-tick, by phase ({rows[0]['ticks'] - 1} ticks, {rows[0]['samples']} samples, "
        f"evict {rows[0]['evict_mb']:g} MB between agents)",
        f"  agents  {head}     total   inbox parts (max) / entries   state bytes p50 / mean / max   control bytes",
    ]
    for r in rows:
        cells = "  ".join(f"{r['phase_us'][p]:8.1f}" for p in PHASES)
        lines.append(
            f"  {r['agents']:>6}  {cells}  {r['handle_us']:8.1f}   {r['inbox_parts']:8.1f} ({r['inbox_parts_max']})"
            f" / {r['inbox_entries']:.1f}   {r['state_bytes_p50']:.0f} / {r['state_bytes']:.0f} / {r['state_bytes_max']}"
            f"   {r['control_bytes']:.0f}"
        )
    return "\n".join(lines)


def _sizes(text: str) -> list[int]:
    try:
        out = [int(t) for t in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated agent counts, got {text!r}") from None
    if not out or min(out) < 1:
        raise argparse.ArgumentTypeError(f"expected positive agent counts, got {text!r}")
    return out


def _megabytes(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected megabytes, got {text!r}") from None
    if not 0.0 <= value <= 4096.0:
        raise argparse.ArgumentTypeError(f"expected megabytes in [0, 4096], got {text!r}")
    return value


def main(argv: Sequence[str] | None = None) -> int:
    """Run the benchmark; returns the exit code."""
    p = argparse.ArgumentParser(prog="python -m benchmarks.agent_tick", description=__doc__.splitlines()[0])
    p.add_argument("--scenario", default=DEFAULT_SCENARIO, metavar="NAME", help="scenario (default %(default)s)")
    p.add_argument("--agents", type=_sizes, default=[16, 32, 64, 128], metavar="N[,N...]", help="team sizes")
    p.add_argument("--steps", type=positive_int, default=100, metavar="K", help="ticks per size (default 100)")
    p.add_argument("--evict", type=_megabytes, default=0.0, metavar="MB", help="memory written between agents")
    p.add_argument("--json", action="store_true", help="one JSON line")
    args = p.parse_args(argv)
    try:
        named_scenario(args.scenario)
    except (ValueError, ConfigError) as exc:
        print(f"{p.prog}: error: {exc}", file=sys.stderr)
        return 2
    rows = []
    for agents in args.agents:
        rows.append(replay(args.scenario, agents, args.steps, args.evict)[0])
    print(json.dumps({"scenario": args.scenario, "rows": rows}) if args.json else format_table(rows), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
