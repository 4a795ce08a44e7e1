"""``python -m benchmarks.stall``: what a realtime swarm loses when the host takes the cores away.

On a shared virtual machine the host now and then runs something else on
both cores at once (the guest sees it as steal time): every process of the
swarm stops, the wall clock does not. This benchmark does that on purpose,
at the grain of whole processes: one ``launch --realtime`` (default
``paper``, 32 agents, 150 ticks), and from tick ``--at`` on, the router,
the world and every agent (the processes of the run's ``pids.json``) are
stopped together with SIGSTOP for ``--freeze`` ms and continued with
SIGCONT, ``--count`` times, one every ``--period`` ms. Whatever happens,
every process is continued before the benchmark goes on.

It reports the misses tick by tick and where they fall against the
stalled stretch (the ticks in flight from the first SIGSTOP to the last
SIGCONT): before it, inside it and the two ticks after it, and later (a
swarm that recovers has none later); the world's overruns (a tick it
could not finish in time shifts the next one), late controls, and the
control latency outside the stretch. ``--json`` prints one JSON line.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from rd2oc_swarm.runs.runlog import JournalFollower
from rd2oc_swarm.runtime.processes import pid_runs

from .launch_figures import miss_figures, percentiles
from .swarm import (
    BenchError,
    launch_problem,
    pid_words,
    run_folders,
    run_launch,
    scenario_args,
)

#: Ticks after the last SIGCONT still counted as the stall's (the tick in flight, and the next one's catch-up).
AFTER_TICKS = 2


class TickCounter:
    """Counts the tick records of a run journal as it grows, reading only the new bytes.

    Parameters
    ----------
    run_dir : Path
        The run folder (its journal may not exist yet).
    """

    def __init__(self, run_dir: Path) -> None:
        self._journal = JournalFollower(run_dir, chunk=None)
        self.ticks = 0

    def count(self) -> int:
        """Tick records written so far (a record still being written is not counted)."""
        records = self._journal.read() or []
        self.ticks += sum(1 for r in records if isinstance(r, dict) and r.get("kind") == "tick")
        return self.ticks

    def close(self) -> None:
        self._journal.close()


def _signal_all(pids: Sequence[int], sig: signal.Signals) -> None:
    for pid in pids:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, sig)


def freeze_swarm(
    pids: dict[str, Any], run_dir: Path, deadline: float, at: int, freeze_s: float, period_s: float, count: int
) -> dict[str, Any]:
    """Wait for tick ``at``, then stop the router, the world and the agents ``count`` times.

    Returns
    -------
    dict
        ``pids`` (those stopped), ``first_tick`` (the tick in flight at the
        first SIGSTOP), ``last_tick`` (in flight at the last SIGCONT), and
        ``stopped_s``, each stop's length as measured here.

    Raises
    ------
    BenchError
        If the run ends or the deadline passes before tick ``at``.
    """
    words = pid_words(pids)  # a pid is signalled only while it still runs what the run folder says
    world = int(pids["world"])
    counter = TickCounter(run_dir)
    stopped: list[float] = []
    signalled: set[int] = set()
    try:
        while counter.count() < at:
            if time.monotonic() > deadline:
                raise BenchError(f"the run did not reach tick {at} in time")
            if not pid_runs(world, *words[world]):
                raise BenchError(f"the world ended before tick {at}")
            time.sleep(0.01)
        first = counter.count()
        t0 = time.monotonic()
        try:
            for k in range(count):
                while time.monotonic() < t0 + k * period_s:
                    time.sleep(0.0005)
                targets = [pid for pid, w in words.items() if pid_runs(pid, *w)]
                s0 = time.monotonic()
                signalled.update(targets)
                _signal_all(targets, signal.SIGSTOP)
                time.sleep(freeze_s)
                _signal_all(targets, signal.SIGCONT)
                stopped.append(time.monotonic() - s0)
        finally:
            _signal_all(sorted(signalled), signal.SIGCONT)
        last = counter.count()
    finally:
        counter.close()
    return {"pids": sorted(signalled), "first_tick": first, "last_tick": last, "stopped_s": stopped}


def stall_figures(run: dict[str, Any], first: int, last: int) -> dict[str, Any]:
    """Misses before, inside (to ``AFTER_TICKS`` after ``last``) and after the stalled stretch; latency outside it."""
    misses = run["misses"][:-1]  # the final tick is waited for in every mode
    per_tick = misses.sum(axis=1)
    end = last + AFTER_TICKS
    lat = run.get("latency")
    outside = None
    if lat is not None:
        ticks = np.arange(lat.shape[0] - 1)
        keep = (ticks < first) | (ticks > end)
        values = lat[:-1][keep]
        outside = percentiles(values[np.isfinite(values)] * 1e3)
    missed_ticks = np.flatnonzero(per_tick)
    return {
        "stretch_ticks": [first, end],
        "misses_before": int(per_tick[:first].sum()),
        "misses_inside": int(per_tick[first : end + 1].sum()),
        "misses_after": int(per_tick[end + 1 :].sum()),
        "last_missed_tick": int(missed_ticks[-1]) if missed_ticks.size else None,
        "latency_outside_ms": outside,
    }


def stall_bench(args: argparse.Namespace, base: Path) -> dict[str, Any]:
    """One realtime launch, frozen as ``args`` says."""
    sc = scenario_args(args.scenario, args.agents, args.steps, args.seed, args.samples)

    def during(pids: dict[str, Any], run_dir: Path, deadline: float) -> dict[str, Any]:
        return freeze_swarm(pids, run_dir, deadline, args.at, args.freeze / 1e3, args.period / 1e3, args.count)

    run = run_launch(
        "realtime",
        sc,
        args.agents,
        base / "realtime",
        args.timeout,
        args.tick_timeout,
        args.ready_timeout,
        args.interval,
        False,
        during=during,
    )
    frozen = run["during"]
    stopped = frozen["stopped_s"]
    return {
        "scenario": args.scenario,
        "agents": args.agents,
        "steps": args.steps,
        "dt": float(run["metrics"]["dt"]),
        "freeze_ms": args.freeze,
        "period_ms": args.period,
        "count": args.count,
        "stopped_ms": {"min": 1e3 * min(stopped), "max": 1e3 * max(stopped), "total": 1e3 * sum(stopped)},
        "first_tick": frozen["first_tick"],
        "last_tick": frozen["last_tick"],
        "misses": miss_figures(run),
        "stall": stall_figures(run, frozen["first_tick"], frozen["last_tick"]),
        "max_tick_gap_s": float(np.diff(np.concatenate([[0.0], run["journal_walls"]])).max()),
        "leftover_pids": run["leftover"],
        "command": " ".join(run["command"][2:]),
    }


def format_table(r: dict[str, Any]) -> str:
    """The figures as text."""
    m, s = r["misses"], r["stall"]
    lat = s["latency_outside_ms"]
    lines = [
        f"stall: {r['scenario']}, {r['agents']} agents x {r['steps']} ticks at dt {r['dt']:g} s, realtime",
        "  router, world and agents stopped together "
        + (
            f"once for {r['freeze_ms']:g} ms"
            if r["count"] == 1
            else f"{r['count']} times for {r['freeze_ms']:g} ms, one every {r['period_ms']:g} ms"
        )
        + f", from tick {r['first_tick']} (measured stops {r['stopped_ms']['min']:.1f}-"
        f"{r['stopped_ms']['max']:.1f} ms, {r['stopped_ms']['total']:.0f} ms in all); the last ended in tick "
        f"{r['last_tick']}",
        f"  misses {m['misses']} of {m['agent_ticks']} agent-ticks ({m['missed_pct']:.2f} %): before the stretch "
        f"{s['misses_before']}, in ticks {s['stretch_ticks'][0]}-{s['stretch_ticks'][1]} {s['misses_inside']}, "
        f"later {s['misses_after']}; overruns {m['overruns']}, late controls {m['late_controls']}",
    ]
    if m["missed_ticks"]:
        lines.append("  ticks with misses (tick: agents): " + ", ".join(f"{k}: {n}" for k, n in m["missed_ticks"]))
    if lat:
        lines.append(
            f"  control latency outside the stretch (journal): p50 {lat['p50']:.1f}  p99 {lat['p99']:.1f}  "
            f"max {lat['max']:.1f} ms"
        )
    lines.append(f"  longest tick (journal): {1e3 * r['max_tick_gap_s']:.0f} ms")
    return "\n".join(lines)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m benchmarks.stall", description=__doc__.splitlines()[0])
    add = p.add_argument
    add("--scenario", default="paper", metavar="NAME", help="named scenario (default paper)")
    add("--seed", type=int, default=0, metavar="S", help="seed (default 0)")
    add("--samples", type=int, default=None, metavar="N", help="override the scenario's target samples")
    add("--agents", type=int, default=32, metavar="N", help="agents (default 32)")
    add("--steps", type=int, default=150, metavar="K", help="ticks (default 150)")
    add("--at", type=int, default=50, metavar="K", help="first stop once tick K is recorded (default 50)")
    add("--freeze", type=float, default=150.0, metavar="MS", help="length of each stop, ms (default 150)")
    add(
        "--period",
        type=float,
        default=100.0,
        metavar="MS",
        help="from one stop's start to the next's, ms (default 100)",
    )
    add("--count", type=int, default=1, metavar="N", help="stops (default 1)")
    add("--tick-timeout", type=float, default=10.0, metavar="S", help="launch --tick-timeout (default 10)")
    add("--ready-timeout", type=float, default=300.0, metavar="S", help="launch --ready-timeout (default 300)")
    add("--timeout", type=float, default=900.0, metavar="S", help="seconds the launch may run (default 900)")
    add("--interval", type=float, default=0.5, metavar="S", help="seconds between /proc samples (default 0.5)")
    add("--keep", metavar="DIR", default=None, help="keep the run folder under DIR (must not exist or be empty)")
    add("--json", action="store_true", help="one JSON line instead of the table")
    return p


def _check(args: argparse.Namespace) -> str | None:
    problem = launch_problem(args, ("agents", "steps", "count"))
    if problem:
        return problem
    if not 0 <= args.at < args.steps:
        return f"--at: expected a tick in [0, {args.steps}) (--steps {args.steps}), got {args.at}"
    for name in ("freeze", "period"):
        if not 0 < getattr(args, name) < float("inf"):
            return f"--{name}: expected a positive number of ms, got {getattr(args, name)}"
    if args.count > 1 and args.period <= args.freeze:
        return f"--period: expected more than --freeze ({args.freeze:g} ms) when --count > 1, got {args.period:g}"
    return None


def main(argv: Sequence[str] | None = None) -> int:
    """Run the benchmark; returns the exit code (0 done, 1 the run failed, 2 bad arguments)."""
    args = _parser().parse_args(argv)
    problem = _check(args)
    if problem:
        print(f"python -m benchmarks.stall: error: {problem}", file=sys.stderr)
        return 2
    with run_folders(args.keep, "rd2oc-bench-stall-") as base:
        try:
            result = stall_bench(args, base)
        except BenchError as exc:
            print(f"python -m benchmarks.stall: {exc}", file=sys.stderr)
            return 1
    print(json.dumps(result) if args.json else format_table(result), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
