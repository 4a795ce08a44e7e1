"""The finalizer's head start on the W2 metric: it follows the journal while the ticks run.

Most of the finalizer's time after the last tick goes to the W2 metric's
ground cost (:class:`rd2oc_swarm.coverage.ground_cost.GroundCost`): the exact
geodesic distances from the bins the agents visited to the target samples.
A visited bin stays visited, so these can be computed while the run goes
on. :class:`Prefetcher` is a thread of the finalizer child that reads the
journal as the world appends it (the header gives the manifold and the
samples, each tick record the agents' positions), bins the new positions
and calls :meth:`GroundCost.prefetch` for the bins not seen yet, a few at
a time.

The metric comes out exactly as without it: ``prefetch`` only computes
early what ``node_distances`` would compute (the tests compare the values
bit for bit). The thread runs under ``SCHED_IDLE`` where the system allows
it: any other runnable thread takes the CPU from it at once, so it uses
only what the swarm leaves idle. Anything that goes wrong in it (no
journal yet, a record it cannot read) only ends the head start: the
finalizer then computes everything itself, as before.
"""

from __future__ import annotations

import os
import threading
from pathlib import Path
from typing import Any

import numpy as np

#: Bins prefetched per call (the thread checks whether to stop between calls).
BATCH = 8
#: Seconds between looks at the journal when nothing new was in it.
POLL_S = 0.05


def idle_policy_for_this_thread() -> bool:
    """Put the calling thread under ``SCHED_IDLE`` (Linux); False where that is not possible."""
    policy = getattr(os, "SCHED_IDLE", None)
    if policy is None:
        return False
    try:
        os.sched_setscheduler(0, policy, os.sched_param(0))  # pid 0: the calling thread
    except OSError:
        return False
    return True


class Prefetcher:
    """A thread that prefetches the W2 ground cost of the bins a running swarm visits.

    Parameters
    ----------
    run_dir : Path
        The run folder whose ``ticks.msgpack`` the world is writing.

    Attributes
    ----------
    ground : GroundCost or None
        Built from the journal's header once it could be read; use it only
        after :meth:`stop` returned True.
    bins_done : int
        Bins prefetched so far.
    bins_seen : int
        Bins visited in the ticks read so far.
    error : str or None
        Why the head start ended early, if it did.
    """

    def __init__(self, run_dir: Path) -> None:
        self.run_dir = Path(run_dir)
        self.ground: Any = None
        self.bins_done = 0
        self.bins_seen = 0
        self.error: str | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="prefetch", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self, timeout: float = 10.0) -> bool:
        """Stop after the batch in hand; True if the thread ended (then :attr:`ground` is safe to use)."""
        self._stop.set()
        self._thread.join(timeout)
        return not self._thread.is_alive()

    def _run(self) -> None:
        idle_policy_for_this_thread()
        try:
            self._follow()
        except Exception as exc:
            self.error = f"{type(exc).__name__}: {exc}"

    def _follow(self) -> None:
        from rd2oc_swarm.coverage.ground_cost import GroundCost
        from rd2oc_swarm.runs.runlog import JournalFollower, unpack_array
        from rd2oc_swarm.scenario import parse_scenario

        with JournalFollower(self.run_dir) as journal:
            while (records := journal.read()) is None:
                if self._stop.wait(POLL_S):
                    return
            seen: np.ndarray | None = None
            pending: list[int] = []
            while not self._stop.is_set():
                for record in records:
                    kind = record.get("kind") if isinstance(record, dict) else None
                    if kind == "header" and self.ground is None:
                        scenario = parse_scenario(record["scenario"], origin="journal")
                        self.ground = GroundCost(scenario.build_manifold(), unpack_array(record["samples"], "samples"))
                        seen = np.zeros(self.ground.nodes.shape[0], dtype=bool)
                    elif kind == "tick" and seen is not None and int(record.get("tick", 0)) >= 1:
                        x = unpack_array(record["x"], "x")
                        if x.size:
                            bins = np.unique(self.ground.node_index(x))
                            new = bins[~seen[bins]]
                            seen[new] = True
                            self.bins_seen += int(new.size)
                            pending.extend(new.tolist())
                if pending and not self._stop.is_set():
                    batch, pending = pending[:BATCH], pending[BATCH:]
                    self.bins_done += self.ground.prefetch(np.array(batch, dtype=np.intp))
                elif not journal.bytes_read:
                    self._stop.wait(POLL_S)
                records = journal.read()
