"""``python -m benchmarks.swarm``: the distributed swarm's overhead, real-time behaviour and memory.

Three measurements, in one run, with real processes started through
``rd2oc-swarm launch`` (each in its own process group, on a free TCP port,
readiness by the launcher's ready line, every process ended by pid in the
end):

1. **Lockstep overhead.** ``launch --lockstep`` against ``simulate`` of the
   same scenario (default ``paper``, 16 agents, 200 ticks, seed 0),
   interleaved, ``--repeat`` times each: wall times of the whole commands
   and their ratio (goal at most 1.5), the world's tick-loop time from the
   run journal (so the start-up cost shows separately), and the largest
   position difference between the two runs' ``trajectory.npz``. No probe
   watches these launches (below): an observer's zenoh session and callbacks
   would share the two cores with the swarm whose wall time is measured
   (``docs/benchmarks.md`` has the figures). Their CPU figures are over the tick
   loop as the journal times it, from the launcher's ready line.
2. **Real time.** ``launch --realtime`` (default 32, 64 and 128 agents, 150 ticks at the
   scenario's ``dt``), ``--realtime-repeat`` times one after the other
   (default 3; the goal is judged on the median run's missed share, as the
   lockstep ratio is of medians, and every run's share, latency and steal
   are listed): missed agent-ticks (``misses`` over the agent-ticks
   that expected a control), ticks with any miss, late controls, overruns;
   tick durations and each control's latency from the journal (the world
   records, per agent and tick, its put of the state to the control's
   arrival); with ``--probe``, also the latency seen by a probe (a zenoh
   client on the same router subscribed to the first and last agent's
   state and to every control: for each control of tick ``k``, its arrival
   minus the arrival of tick ``k``'s first state, which the world publishes
   first: an observer that adds its own load, so it is off by default);
   and where the time goes: CPU seconds of the world,
   the agents and the router during the tick loop (``/proc/<pid>/stat``),
   against the loop's wall time and the whole machine's busy time
   (``/proc/stat``), and the share of the world's and agents' CPU by
   thread (the Python main thread against zenoh's runtime threads).
3. **Memory.** VmRSS and VmHWM (``/proc/<pid>/status``) and PSS
   (``/proc/<pid>/smaps_rollup``) of every agent, the world, the router and
   the launcher, sampled every ``--interval`` seconds while each swarm runs.
   MB are 10**6 bytes.

Both commands run with :func:`rd2oc_swarm.runtime.processes.child_env` (one BLAS
thread per process) and ``--no-plot``. The journal's latency is the
world's view, from its put of the state to its zenoh callback receiving the
control (both router hops and the agent's work, not the world's own queue
before it handles the control); the probe's includes its own hop from the
router instead. ``--json``
prints one JSON line instead of the table.
"""

from __future__ import annotations

import argparse
import contextlib
import itertools
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from rd2oc_swarm.runtime.processes import (
    child_env,
    pid_runs,
    stop_foreign,
    stop_processes,
)

from .launch_figures import (
    GOAL_MISSED_PCT,
    GOAL_RATIO,
    STARVED_STEAL_PCT,
    format_table,
    launch_summary,
    median_run,
    run_brief,
)
from .procstat import ProcSampler, machine_cpu
from .tickprobe import TickProbe
from .watch import free_tcp_endpoint

_counter = itertools.count()


class BenchError(RuntimeError):
    """A run of the benchmark failed (a command exited non-zero or ran past its timeout)."""


# ------------------------------------------------------------------ running the commands
class _Lines:
    """Collects a text pipe's lines on a thread."""

    def __init__(self, stream: Any) -> None:
        self.lines: list[str] = []
        self._thread = threading.Thread(target=self._read, args=(stream,), daemon=True)
        self._thread.start()

    def _read(self, stream: Any) -> None:
        for line in stream:
            self.lines.append(line.rstrip("\n"))

    def find(self, pred: Callable[[str], bool]) -> str | None:
        return next((s for s in list(self.lines) if pred(s)), None)

    def tail(self, n: int = 20) -> str:
        return "\n".join(self.lines[-n:])


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "rd2oc_swarm.cli", *args]


def scenario_args(scenario: str, agents: int, steps: int, seed: int, samples: int | None) -> list[str]:
    args = ["--scenario", scenario, "--agents", str(agents), "--steps", str(steps), "--seed", str(seed)]
    return args + (["--samples", str(samples)] if samples else [])


def run_simulate(scenario_args: Sequence[str], out: Path, timeout: float) -> dict[str, Any]:
    """``rd2oc-swarm simulate`` in its own process group: wall time, in-process time, positions.

    Raises
    ------
    BenchError
        If it exits non-zero or runs past ``timeout`` seconds (it is then killed).
    """
    cmd = _cli("simulate", *scenario_args, "--out", str(out), "--quiet", "--no-plot")
    t0 = time.monotonic()
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True, env=child_env()
    )
    try:
        _, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        raise BenchError(f"simulate ran past {timeout:g} s") from None
    finally:
        if proc.poll() is None:
            stop_processes([proc], timeouts=(2.0, 2.0, 2.0))
            proc.communicate()
    wall = time.monotonic() - t0
    if proc.returncode != 0:
        raise BenchError(f"simulate exited {proc.returncode}: {err[-2000:]}")
    metrics = json.loads((out / "metrics.json").read_text())
    with np.load(out / "trajectory.npz") as npz:
        positions = npz["positions"]
    return {"wall_s": wall, "loop_s": float(metrics["wall_seconds"]), "positions": positions, "command": cmd}


def _read_pids(run_dir: Path) -> dict[str, Any] | None:
    try:
        return json.loads((run_dir / "pids.json").read_text())
    except (OSError, ValueError):
        return None


def pid_words(pids: dict[str, Any]) -> dict[int, tuple[str, ...]]:
    words: dict[int, tuple[str, ...]] = {}
    if not pids:
        return words
    words[int(pids["router"])] = ("rd2oc_swarm.runtime.router",)
    words[int(pids["world"])] = ("world",)
    for i, pid in pids.get("agents", {}).items():
        words[int(pid)] = ("agent", "--id", str(i))
    return words


def _poll(pred: Callable[[], Any], deadline: float, interval: float = 0.05) -> Any:
    while True:
        value = pred()
        if value or time.monotonic() >= deadline:
            return value
        time.sleep(interval)


def run_launch(
    mode: str,
    scenario_args: Sequence[str],
    agents: int,
    run_dir: Path,
    timeout: float,
    tick_timeout: float,
    ready_timeout: float,
    interval: float,
    probe: bool,
    during: Callable[[dict[str, Any], Path, float], Any] | None = None,
) -> dict[str, Any]:
    """One ``rd2oc-swarm launch`` with ``/proc`` sampling and (optionally) the tick probe.

    ``during``:
    called once the swarm is ready, with the run's ``pids.json`` as it is
    then, the run folder and the deadline (monotonic); what it returns is
    the result's ``during`` (:mod:`benchmarks.stall` freezes the
    swarm from there).

    Returns
    -------
    dict
        ``wall_s`` (start to exit), ``ready_s`` (start to the ready line),
        ``code``, ``pids``, ``metrics``, ``journal_walls`` (each tick's
        ``wall``), ``loop_s``, ``positions``, ``present``, ``misses``,
        the sampler and the probe's figures, ``window`` (monotonic times
        of the tick loop), ``leftover`` (pids that had to be ended after
        the launcher), ``during`` (what ``during`` returned, or None).

    Raises
    ------
    BenchError
        If the launcher exits non-zero or runs past ``timeout`` seconds.
    """
    from rd2oc_swarm.runs.runlog import read_journal
    from rd2oc_swarm.wire.bus import BusError

    endpoint = free_tcp_endpoint()
    swarm = f"bench{os.getpid()}x{next(_counter)}"
    cmd = _cli(
        "launch",
        *scenario_args,
        "--swarm",
        swarm,
        "--listen",
        endpoint,
        "--out",
        str(run_dir),
        f"--{mode}",
        "--no-plot",
        "--tick-timeout",
        f"{tick_timeout:g}",
        "--ready-timeout",
        f"{ready_timeout:g}",
    )
    sampler = ProcSampler(interval)
    tick_probe: TickProbe | None = None
    pids: dict[str, Any] | None = None
    t0 = time.monotonic()
    deadline = t0 + timeout
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True, env=child_env()
    )
    out, err = _Lines(proc.stdout), _Lines(proc.stderr)
    leftover: list[int] = []
    try:
        sampler.add(proc.pid, "launcher")
        sampler.start()
        got = _poll(lambda: _read_pids(run_dir) or proc.poll() is not None, deadline)
        if not isinstance(got, dict):
            raise BenchError(f"launch wrote no pids.json (exit {proc.poll()}): {err.tail()}")
        pids = got
        sampler.add(int(pids["router"]), "router")
        sampler.add(int(pids["world"]), "world")
        for pid in pids["agents"].values():
            sampler.add(int(pid), "agent")
        sampler.sample_now()  # forked agents of a short run can be gone before the thread's next round
        if probe:
            try:
                tick_probe = TickProbe(endpoint, swarm, sorted({0, agents - 1}))
            except BusError as exc:
                raise BenchError(f"the probe could not connect to {endpoint}: {exc}") from None
        ready = _poll(
            lambda: out.find(lambda s: s.startswith("swarm ") and " ready: " in s) or proc.poll() is not None, deadline
        )
        t_ready = time.monotonic()
        if not isinstance(ready, str):
            raise BenchError(f"launch not ready (exit {proc.poll()}): {err.tail()}")
        during_result = None if during is None else during(_read_pids(run_dir) or pids, run_dir, deadline)
        try:
            code = proc.wait(timeout=max(deadline - time.monotonic(), 0.0))
        except subprocess.TimeoutExpired:
            raise BenchError(f"launch ran past {timeout:g} s") from None
        t_exit = time.monotonic()
        if code != 0:
            raise BenchError(f"launch exited {code}: {err.tail()}")
    finally:
        if tick_probe is not None:
            tick_probe.close()
        if proc.poll() is None:
            stop_processes([proc], timeouts=(60.0, 5.0, 2.0))
        leftover = stop_foreign({p: w for p, w in pid_words(pids or {}).items() if pid_runs(p, *w)})
        sampler.stop()
    metrics = json.loads((run_dir / "metrics.json").read_text())
    journal = read_journal(run_dir)
    walls = [float(t["wall"]) for t in journal.ticks]
    with np.load(run_dir / "trajectory.npz") as npz:
        positions, present, misses = npz["positions"], npz["present"], npz["misses"]
        latency = npz["control_latency"] if "control_latency" in npz.files else None
    probe_figs = tick_probe.figures(0, agents - 1, float(metrics["dt"])) if tick_probe is not None else None
    loop_s = float(journal.end["wall"]) if journal.end else walls[-1]
    w0, w1, how = t_ready, min(t_ready + loop_s, t_exit), "ready line + journal's loop"
    if probe_figs and probe_figs["first_tick_at"] is not None and probe_figs["last_control_at"] is not None:
        w0, w1, how = probe_figs["first_tick_at"], probe_figs["last_control_at"], "probe"
    return {
        "command": cmd,
        "wall_s": t_exit - t0,
        "ready_s": t_ready - t0,
        "code": code,
        "pids": pids,
        "metrics": metrics,
        "journal_walls": walls,
        "loop_s": loop_s,
        "positions": positions,
        "present": present,
        "misses": misses,
        "latency": latency,
        "sampler": sampler,
        "probe": probe_figs,
        "window": (w0, w1, how),
        "leftover": leftover,
        "during": during_result,
    }


# ------------------------------------------------------------------ the two benchmarks
def lockstep_bench(args: argparse.Namespace, base: Path) -> dict[str, Any]:
    """``launch --lockstep`` against ``simulate``, interleaved ``args.repeat`` times."""
    sc = scenario_args(args.scenario, args.lockstep_agents, args.lockstep_steps, args.seed, args.samples)
    sims, launches, diffs = [], [], []
    for r in range(args.repeat):
        order = ("simulate", "launch") if r % 2 == 0 else ("launch", "simulate")
        got: dict[str, dict[str, Any]] = {}
        for what in order:
            if what == "simulate":
                got[what] = run_simulate(sc, base / f"simulate-{r}", args.timeout)
            else:
                got[what] = run_launch(
                    "lockstep",
                    sc,
                    args.lockstep_agents,
                    base / f"lockstep-{r}",
                    args.timeout,
                    args.tick_timeout,
                    args.ready_timeout,
                    args.interval,
                    False,
                )
        a, b = got["launch"]["positions"], got["simulate"]["positions"]
        diffs.append(float(np.abs(a - b).max()) if a.shape == b.shape else None)
        sims.append(got["simulate"])
        launches.append(got["launch"])
    sim_wall = statistics.median(s["wall_s"] for s in sims)
    sim_loop = statistics.median(s["loop_s"] for s in sims)
    launch_wall = statistics.median(x["wall_s"] for x in launches)
    launch_loop = statistics.median(x["loop_s"] for x in launches)
    return {
        "scenario": args.scenario,
        "agents": args.lockstep_agents,
        "steps": args.lockstep_steps,
        "seed": args.seed,
        "samples": args.samples,
        "repeat": args.repeat,
        "simulate_wall_s": [s["wall_s"] for s in sims],
        "simulate_loop_s": [s["loop_s"] for s in sims],
        "launch_wall_s": [x["wall_s"] for x in launches],
        "launch_ready_s": [x["ready_s"] for x in launches],
        "launch_loop_s": [x["loop_s"] for x in launches],
        "launch_misses": [int(x["metrics"].get("misses", 0)) for x in launches],
        "ratio_wall": launch_wall / sim_wall,
        "ratio_loop": launch_loop / sim_loop,
        "goal_ratio": GOAL_RATIO,
        "goal_met": launch_wall / sim_wall <= GOAL_RATIO,
        "max_abs_position_diff": diffs,
        "simulate_command": " ".join(sims[-1]["command"][2:]),
        "last_launch": launch_summary(launches[-1]),
    }


def realtime_bench(args: argparse.Namespace, base: Path, agents: int) -> dict[str, Any]:
    """``args.realtime_repeat`` ``launch --realtime`` runs of ``agents`` agents, one after the other.

    The verdict is on the median run's missed share (:func:`median_run`),
    as the lockstep ratio is of medians: on a shared host one run can fall
    on a stretch where the host takes the cores away. The median run's
    figures come in full, every run's in ``runs``.
    """
    sc = scenario_args(args.scenario, agents, args.realtime_steps, args.seed, args.samples)
    summaries, dts, nominal = [], [], []
    for r in range(args.realtime_repeat):
        run = run_launch(
            "realtime",
            sc,
            agents,
            base / f"realtime-{agents}-{r}",
            args.timeout,
            args.tick_timeout,
            args.ready_timeout,
            args.interval,
            args.probe,
        )
        summaries.append(launch_summary(run))
        dts.append(float(run["metrics"]["dt"]))
        nominal.append(dts[-1] * len(run["journal_walls"]))
    briefs = [run_brief(s) for s in summaries]
    mid = median_run([b["missed_pct"] for b in briefs])
    summary = dict(summaries[mid])
    missed = briefs[mid]["missed_pct"]
    summary.update({
        "scenario": args.scenario,
        "agents": agents,
        "steps": args.realtime_steps,
        "dt": dts[mid],
        "nominal_loop_s": nominal[mid],
        "repeat": args.realtime_repeat,
        "median_run": mid,
        "runs": briefs,
        "missed_pct_median": missed,
        "runs_meeting_goal": sum(b["goal_met"] for b in briefs),
        "agent_goal_met_all_runs": all(s["memory"]["agent_goal_met"] for s in summaries),
        "goal_missed_pct": GOAL_MISSED_PCT,
        "goal_met": missed is not None and missed < GOAL_MISSED_PCT,
    })  # fmt: skip
    return summary


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m benchmarks.swarm", description=__doc__.splitlines()[0])
    add = p.add_argument
    add("--scenario", default="paper", metavar="NAME", help="named scenario (default paper)")
    add("--seed", type=int, default=0, metavar="S", help="seed (default 0)")
    add("--samples", type=int, default=None, metavar="N", help="override the scenario's target samples")
    add("--lockstep-agents", type=int, default=16, metavar="N", help="agents of the lockstep run (default 16)")
    add("--lockstep-steps", type=int, default=200, metavar="K", help="ticks of the lockstep run (default 200)")
    add(
        "--repeat",
        type=int,
        default=3,
        metavar="N",
        help="lockstep and simulate runs each, interleaved; the ratio is of their medians (default 3: "
        "one pair moves by +-20 %% on a shared machine)",
    )
    add(
        "--realtime-agents",
        type=_counts,
        default=[32, 64, 128],
        metavar="N[,N...]",
        help="agents of the realtime runs, one size after the other (default 32,64,128)",
    )
    add("--realtime-steps", type=int, default=150, metavar="K", help="ticks of the realtime run (default 150)")
    add(
        "--realtime-repeat",
        type=int,
        default=3,
        metavar="N",
        help="realtime runs, one after the other; the goal is judged on the median run's missed share, every run "
        "is reported (default 3: one run can fall on a stretch where the host takes the cores away)",
    )
    add("--skip-lockstep", action="store_true", help="no lockstep/simulate runs")
    add("--skip-realtime", action="store_true", help="no realtime run")
    add(
        "--tick-timeout",
        type=float,
        default=10.0,
        metavar="S",
        help="launch --tick-timeout (default 10: on a loaded machine a slow tick must not become a miss)",
    )
    add("--ready-timeout", type=float, default=300.0, metavar="S", help="launch --ready-timeout (default 300)")
    add("--timeout", type=float, default=900.0, metavar="S", help="seconds each command may run (default 900)")
    add("--interval", type=float, default=0.5, metavar="S", help="seconds between /proc samples (default 0.5)")
    add(
        "--probe",
        action="store_true",
        help="a zenoh probe beside the realtime run: latency after each tick's first "
        "state as seen on the router, publish spread, message sizes (it adds load; the lockstep launches never have one)",
    )
    add("--keep", metavar="DIR", default=None, help="keep the run folders under DIR (must not exist or be empty)")
    add("--json", action="store_true", help="one JSON line instead of the table")
    return p


def _counts(text: str) -> list[int]:
    """``--realtime-agents``: one or more agent counts, comma-separated (checked by :func:`launch_problem`)."""
    try:
        return [int(t) for t in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected agent counts like 32,64,128, got {text!r}") from None


def launch_problem(args: argparse.Namespace, counts: Sequence[str]) -> str | None:
    """What is wrong with the options every launch benchmark has, or None.

    ``counts``: the names of its options that must be positive integers;
    besides them ``--samples`` (if given), the seconds options
    (``--tick-timeout``, ``--ready-timeout``, ``--timeout``, ``--interval``)
    and ``--keep`` (a folder that does not exist or is empty).
    """
    for name in counts:
        for value in getattr(args, name) if isinstance(getattr(args, name), list) else [getattr(args, name)]:
            if value < 1:
                return f"--{name.replace('_', '-')}: expected a positive integer, got {value}"
    if args.samples is not None and args.samples < 1:
        return f"--samples: expected a positive integer, got {args.samples}"
    for name in ("tick_timeout", "ready_timeout", "timeout", "interval"):
        if not 0 < getattr(args, name) < float("inf"):
            return f"--{name.replace('_', '-')}: expected a positive number of seconds, got {getattr(args, name)}"
    if args.keep is not None and Path(args.keep).exists() and any(Path(args.keep).iterdir()):
        return f"--keep: {args.keep} is not empty"
    return None


@contextlib.contextmanager
def run_folders(keep: str | None, prefix: str) -> Iterator[Path]:
    """The folder the runs go in: ``keep`` (made if missing, kept), or a temporary one removed afterwards."""
    if keep:
        base = Path(keep)
        base.mkdir(parents=True, exist_ok=True)
        yield base
    else:
        with tempfile.TemporaryDirectory(prefix=prefix) as tmp:
            yield Path(tmp)


def _check(args: argparse.Namespace) -> str | None:
    return launch_problem(
        args, ("lockstep_agents", "lockstep_steps", "realtime_agents", "realtime_steps", "repeat", "realtime_repeat")
    )


def main(argv: Sequence[str] | None = None) -> int:
    """Run the benchmark; returns the exit code (0 done, 1 a run failed, 2 bad arguments)."""
    args = _parser().parse_args(argv)
    problem = _check(args)
    if problem:
        print(f"python -m benchmarks.swarm: error: {problem}", file=sys.stderr)
        return 2
    load = [round(v, 2) for v in os.getloadavg()]
    result: dict[str, Any] = {"host": {"cpus": os.cpu_count(), "loadavg_before": load}}
    _, total0, steal0 = machine_cpu()
    with run_folders(args.keep, "rd2oc-bench-swarm-") as base:
        try:
            if not args.skip_lockstep:
                result["lockstep"] = lockstep_bench(args, base)
            if not args.skip_realtime:
                result["realtime"] = [realtime_bench(args, base, n) for n in args.realtime_agents]
        except BenchError as exc:
            print(f"python -m benchmarks.swarm: {exc}", file=sys.stderr)
            return 1
    result["host"]["loadavg_after"] = [round(v, 2) for v in os.getloadavg()]
    result["host"]["bench_cpu_s"] = time.process_time()
    _, total1, steal1 = machine_cpu()
    steal = 100.0 * (steal1 - steal0) / (total1 - total0) if total1 > total0 else None
    result["host"]["steal_pct"] = steal
    result["host"]["starved"] = steal is not None and steal > STARVED_STEAL_PCT
    print(json.dumps(result) if args.json else format_table(result), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
