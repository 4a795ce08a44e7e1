"""The world's journal records: what one tick writes to ``ticks.msgpack``.

The format itself (arrays, reading back, final files) is
:mod:`rd2oc_swarm.runs.runlog`; this module turns the world's objects into its
records, so the journal can be built and checked without a network.
"""

from __future__ import annotations

import math
import os
import time
from typing import Any

import numpy as np

from rd2oc_swarm.runs.runlog import pack_array
from rd2oc_swarm.wire.deltas import wire_delta, wire_versions

from .core import Control, TickResult, WorldCore


def header_record(core: WorldCore, swarm: str, mode: str, run_id: str = "") -> dict[str, Any]:
    """The journal's header fields: scenario, target, mode, swarm, pid, start time, the run's id."""
    return {
        "swarm": swarm,
        "mode": mode,
        "scenario": core.scenario.source,
        "samples": pack_array(core.samples),
        "beta0": pack_array(core.beta0),
        "world_pid": os.getpid(),
        "started": time.time(),
        "run": run_id,
    }


def tick_record(
    core: WorldCore,
    result: TickResult,
    events: list[dict[str, Any]],
    wall: float,
    rejected_messages: int = 0,
    latency: list[float | None] | None = None,
) -> dict[str, Any]:
    """One tick's record (see :mod:`rd2oc_swarm.runs.runlog`).

    ``events`` gets a ``join`` event (with ``alpha`` and ``capacity``) for
    every agent whose first tick this is. ``latency``: per agent of
    ``result.ids``, seconds from the world sending its state to receiving
    its control for this tick, None where none came in time (recorded as
    NaN; the field is left out when not given).
    """
    events = list(events)
    for i in result.ids:
        b = core.bodies[i]
        if b.joined_at == result.tick:
            events.append({"event": "join", "id": i, "alpha": b.alpha, "capacity": b.capacity})
    record = {
        "kind": "tick",
        "tick": result.tick,
        "t": result.tick * core.dt,
        "wall": wall,
        "ids": result.ids,
        "x": pack_array(result.x),
        "v": pack_array(result.v),
        "u": None if result.u is None else pack_array(result.u),
        "missed": result.missed,
        "left": result.left,
        "heard": pack_array(result.heard, "<i8"),
        "events": events,
        "coverage": result.coverage,
        "belief_idx": pack_array(result.belief_idx, "<i8"),
        "belief_val": pack_array(result.belief_val),
        "delta_entries": result.delta_entries,
        "rejected_messages": rejected_messages,
        "controls": [_control_record(i, c) for i, c in sorted(result.controls.items()) if c.delta is not None],
    }
    if latency is not None:
        record["latency"] = pack_array(np.array([math.nan if t is None else t for t in latency], dtype=np.float64))
    return record


def _control_record(agent_id: int, c: Control) -> dict[str, Any]:
    """What a resumed world needs of one control: its delta (as relayed), report and whether it was relayed."""
    w = c.wire if c.wire is not None else wire_delta(c.delta)
    held = wire_versions(c.held)
    return {
        "id": agent_id,
        "relay": c.relay and c.wire is not None,
        "delta": [w.parts, w.idx, w.val, w.stamp],
        "held": None if c.held is None else [held.ids, held.versions],
    }


def end_record(core: WorldCore, reason: str, complete: bool, wall: float, rejected_messages: int = 0) -> dict[str, Any]:
    """The journal's last record, written when the run ends normally."""
    return {
        "kind": "end",
        "tick": core.tick,
        "reason": reason,
        "complete": complete,
        "wall": wall,
        "rejected_messages": rejected_messages,
    }
