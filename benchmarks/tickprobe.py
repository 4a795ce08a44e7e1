"""A zenoh client beside a running swarm that notes when states and controls pass the router."""

from __future__ import annotations

import contextlib
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from .launch_figures import percentiles


class TickProbe:
    """A zenoh client beside the swarm: when each tick's states and each control pass the router.

    Subscribes to the states of agents ``state_ids`` (the world publishes
    in increasing id, so the lowest id's state is the tick's first) and to
    every agent's control. Messages are only read for their ``tick`` and
    ``id`` (a probe, not a participant: nothing it reads is acted on).

    Parameters
    ----------
    endpoint : str
        The router's endpoint.
    swarm : str
    state_ids : Sequence[int]
    """

    def __init__(self, endpoint: str, swarm: str, state_ids: Sequence[int]) -> None:
        from rd2oc_swarm.wire import bus, keys
        from rd2oc_swarm.wire.bus import NO_SHM

        self.states: dict[int, dict[int, float]] = {i: {} for i in state_ids}
        self.controls: list[tuple[int, int, float]] = []
        self.state_bytes: list[int] = []
        self.control_bytes: list[int] = []
        conf = bus.zenoh_config("client", connect=[endpoint], overrides=NO_SHM)
        self.session = bus.open_with_retry(conf, wait_s=10.0)
        self._subs = [self.session.declare_subscriber(keys.state_key(swarm, i), self._on_state) for i in state_ids]
        self._subs.append(self.session.declare_subscriber(keys.control_prefix(swarm), self._on_control))

    @staticmethod
    def _tick_and_id(sample: Any) -> tuple[int, int, int] | None:
        import msgpack

        raw = sample.payload.to_bytes()
        try:
            obj = msgpack.unpackb(raw, raw=False)
            tick, agent_id = obj["tick"], obj["id"]
        except Exception:
            return None
        if not (isinstance(tick, int) and isinstance(agent_id, int)):
            return None
        return tick, agent_id, len(raw)

    def _on_state(self, sample: Any) -> None:
        t = time.monotonic()
        got = self._tick_and_id(sample)
        if got is not None and got[1] in self.states:
            self.states[got[1]].setdefault(got[0], t)
            self.state_bytes.append(got[2])

    def _on_control(self, sample: Any) -> None:
        t = time.monotonic()
        got = self._tick_and_id(sample)
        if got is not None:
            self.controls.append((got[1], got[0], t))
            self.control_bytes.append(got[2])

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.session.close()

    def figures(self, first_id: int, last_id: int, dt: float) -> dict[str, Any]:
        """Latency of each control after its tick's first state, publish spread, message sizes."""
        first = self.states.get(first_id, {})
        last = self.states.get(last_id, {})
        lat = [t - first[k] for _, k, t in self.controls if k in first]
        spread = [last[k] - first[k] for k in first if k in last]
        return {
            "ticks_seen": len(first),
            "controls_seen": len(self.controls),
            "latency_ms": percentiles(np.array(lat) * 1e3),
            "within_dt_pct": 100.0 * float(np.mean(np.array(lat) <= dt)) if lat else None,
            "publish_spread_ms": percentiles(np.array(spread) * 1e3),
            "state_kb_mean": float(np.mean(self.state_bytes)) / 1e3 if self.state_bytes else None,
            "control_kb_mean": float(np.mean(self.control_bytes)) / 1e3 if self.control_bytes else None,
            "first_tick_at": first.get(min(first)) if first else None,
            "last_control_at": max(t for _, _, t in self.controls) if self.controls else None,
        }
