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
   (6 launches each, alternating: median wall 8.74 s with a probe, 8.59 s
   without; tick loops 4.80 and 4.60 s). Their CPU figures are over the tick
   loop as the journal times it, from the launcher's ready line.
2. **Real time.** ``launch --realtime`` (default 32 agents, 150 ticks at the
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
prints one JSON line instead of the table. Also runs as
``python -m benchmarks.swarm``.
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

from .watch import free_tcp_endpoint

#: The goals of issue 4.
GOAL_RATIO = 1.5
GOAL_MISSED_PCT = 1.0
#: Steal time (% of the CPU time) above which the host starved this virtual machine: the figures say little.
STARVED_STEAL_PCT = 5.0
GOAL_AGENT_MB = 60.0

_CLK_TCK = os.sysconf("SC_CLK_TCK")
_counter = itertools.count()


class BenchError(RuntimeError):
    """A run of the benchmark failed (a command exited non-zero or ran past its timeout)."""


# ------------------------------------------------------------------ /proc
def read_proc(pid: int) -> dict[str, float] | None:
    """One sample of process ``pid``: CPU seconds and memory in kB; None if it is gone.

    Returns
    -------
    dict or None
        ``cpu_s`` (user + system), ``start`` (start time in clock ticks, to
        tell a reused pid), ``rss_kb``, ``hwm_kb``, ``anon_kb``, ``file_kb``.
    """
    try:
        stat = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        status = Path(f"/proc/{pid}/status").read_text()
    except (OSError, IndexError):
        return None
    if stat[0] == "Z":
        return None
    out = {"cpu_s": (int(stat[11]) + int(stat[12])) / _CLK_TCK, "start": float(stat[19])}
    names = {"VmRSS:": "rss_kb", "VmHWM:": "hwm_kb", "RssAnon:": "anon_kb", "RssFile:": "file_kb"}
    for line in status.splitlines():
        parts = line.split()
        if parts and parts[0] in names:
            out[names[parts[0]]] = float(parts[1])
    return out if "rss_kb" in out else None


def read_pss_kb(pid: int) -> float | None:
    """Proportional set size of ``pid`` in kB (shared pages divided among their users), or None."""
    try:
        for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
            if line.startswith("Pss:"):
                return float(line.split()[1])
    except (OSError, IndexError, ValueError):
        pass
    return None


def read_threads(pid: int) -> dict[str, float] | None:
    """CPU seconds of ``pid``'s threads by name, trailing digits dropped (``rx-3`` -> ``rx``); None if gone.

    The main thread carries the executable's name (``python``); zenoh's
    runtime threads are ``rx``, ``tx``, ``app``, ``net``, ``acc``, and the
    subscriber callbacks run on ``rx``.
    """
    out: dict[str, float] = {}
    try:
        tasks = list(Path(f"/proc/{pid}/task").iterdir())
    except OSError:
        return None
    for task in tasks:
        try:
            name = (task / "comm").read_text().strip().rstrip("0123456789-") or "?"
            f = (task / "stat").read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        out[name] = out.get(name, 0.0) + (int(f[11]) + int(f[12])) / _CLK_TCK
    return out


def machine_cpu() -> tuple[float, float, float]:
    """``(busy, total, steal)`` CPU seconds of the whole machine since boot (``/proc/stat``).

    ``steal`` is the time a virtual machine's CPUs were ready but its host ran
    something else; it is part of ``busy``.
    """
    fields = [float(v) for v in Path("/proc/stat").read_text().splitlines()[0].split()[1:9]]
    total = sum(fields)
    return (total - fields[3] - fields[4]) / _CLK_TCK, total / _CLK_TCK, fields[7] / _CLK_TCK


class ProcSampler:
    """Samples ``/proc`` for a set of processes on a thread, every ``interval`` seconds.

    Parameters
    ----------
    interval : float
        Seconds between samples.
    pss_every : int
        Read PSS and the per-thread CPU every this many samples (they walk
        the process's mappings and threads).
    """

    def __init__(self, interval: float = 0.5, pss_every: int = 4) -> None:
        self.interval = interval
        self.pss_every = pss_every
        self.roles: dict[int, str] = {}
        self.series: dict[int, list[tuple[float, dict[str, float]]]] = {}
        self.threads: dict[int, list[tuple[float, dict[str, float]]]] = {}
        self.pss: dict[int, float] = {}
        self.machine: list[tuple[float, float, float, float]] = []
        self._lock = threading.Lock()
        self._sampling = threading.Lock()  # one sample at a time: the thread's, or a caller's (sample_now)
        self._rounds = itertools.count()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def add(self, pid: int, role: str) -> None:
        """Watch ``pid`` under ``role`` (``launcher``, ``router``, ``world``, ``agent``)."""
        with self._lock:
            self.roles.setdefault(pid, role)
            self.series.setdefault(pid, [])

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        """Stop sampling, with one last sample (a run shorter than ``interval`` still has two)."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5.0)
        self.sample_now()

    def sample_now(self) -> None:
        """Take a sample at once (e.g. of processes just added: a short run may end before the next round)."""
        self.sample(next(self._rounds))

    def sample(self, round_no: int = 0) -> None:
        """Take one sample of every process and of the machine (PSS and threads every ``pss_every`` rounds)."""
        with self._sampling:
            self._sample(round_no)

    def _sample(self, round_no: int) -> None:
        now = time.monotonic()
        with self._lock:
            pids = list(self.roles)
        for pid in pids:
            s = read_proc(pid)
            if s is None:
                continue
            series = self.series[pid]
            if series and series[0][1]["start"] != s["start"]:
                continue  # the pid was reused by another process
            series.append((now, s))
            if round_no % self.pss_every == 0:
                pss = read_pss_kb(pid)
                if pss is not None:
                    self.pss[pid] = max(self.pss.get(pid, 0.0), pss)
                threads = read_threads(pid)
                if threads is not None:
                    self.threads.setdefault(pid, []).append((now, threads))
        self.machine.append((now, *machine_cpu()))

    def _run(self) -> None:
        for round_no in self._rounds:
            self.sample(round_no)
            if self._stop.wait(self.interval):
                return

    def cpu_between(self, pid: int, t0: float, t1: float) -> float:
        """CPU seconds ``pid`` used in ``[t0, t1]`` (linear between samples; its last one after it exited)."""
        series = self.series.get(pid) or []
        if not series:
            return 0.0
        ts = np.array([t for t, _ in series])
        cpu = np.array([s["cpu_s"] for _, s in series])
        return float(np.interp(t1, ts, cpu) - np.interp(t0, ts, cpu))

    def thread_cpu_between(self, pid: int, t0: float, t1: float) -> dict[str, float]:
        """CPU seconds of ``pid``'s threads by name between its first and last thread sample in ``[t0, t1]``."""
        inside = [(t, th) for t, th in self.threads.get(pid, []) if t0 <= t <= t1]
        if len(inside) < 2:
            return {}
        first, last = inside[0][1], inside[-1][1]
        return {name: cpu - first.get(name, 0.0) for name, cpu in last.items()}

    def machine_between(self, t0: float, t1: float) -> tuple[float, float, float]:
        """``(busy, total, steal)`` CPU seconds of the machine in ``[t0, t1]`` (see :func:`machine_cpu`)."""
        if len(self.machine) < 2:
            return 0.0, 0.0, 0.0
        m = np.array(self.machine)
        busy, total, steal = (
            float(np.interp(t1, m[:, 0], m[:, k]) - np.interp(t0, m[:, 0], m[:, k])) for k in (1, 2, 3)
        )
        return busy, total, steal

    def memory(self, pid: int) -> dict[str, float] | None:
        """Peak VmRSS, last VmHWM, RssAnon and RssFile at the peak, peak PSS, in MB; None if never sampled."""
        series = self.series.get(pid) or []
        if not series:
            return None
        peak = max(series, key=lambda ts: ts[1]["rss_kb"])[1]
        kb = 1024 / 1e6
        out = {
            "rss_mb": peak["rss_kb"] * kb,
            "hwm_mb": max(s.get("hwm_kb", 0.0) for _, s in series) * kb,
            "anon_mb": peak.get("anon_kb", float("nan")) * kb,
            "file_mb": peak.get("file_kb", float("nan")) * kb,
            "samples": len(series),
        }
        if pid in self.pss:
            out["pss_mb"] = self.pss[pid] * kb
        return out


# ------------------------------------------------------------------ the probe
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


def percentiles(values: np.ndarray) -> dict[str, float] | None:
    """``p50``, ``p90``, ``p99``, ``max``, ``n`` of ``values``; None when empty."""
    values = np.asarray(values, dtype=float)
    if values.size == 0:
        return None
    p50, p90, p99 = np.percentile(values, [50, 90, 99])
    return {"p50": float(p50), "p90": float(p90), "p99": float(p99), "max": float(values.max()), "n": int(values.size)}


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


def _scenario_args(scenario: str, agents: int, steps: int, seed: int, samples: int | None) -> list[str]:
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


def _pid_words(pids: dict[str, Any]) -> dict[int, tuple[str, ...]]:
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
    extra: Sequence[str] = (),
    during: Callable[[dict[str, Any], Path, float], Any] | None = None,
) -> dict[str, Any]:
    """One ``rd2oc-swarm launch`` with ``/proc`` sampling and (optionally) the tick probe.

    ``extra``: more ``launch`` options. ``during``:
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
        *extra,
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
        leftover = stop_foreign({p: w for p, w in _pid_words(pids or {}).items() if pid_runs(p, *w)})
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


# ------------------------------------------------------------------ figures of a launch
def _spread(values: list[float]) -> dict[str, float] | None:
    if not values:
        return None
    return {"min": min(values), "median": statistics.median(values), "max": max(values), "n": len(values)}


def memory_figures(run: dict[str, Any]) -> dict[str, Any]:
    """Per role: agents' min/median/max of each memory figure; the world's, router's, launcher's."""
    sampler: ProcSampler = run["sampler"]
    by_role: dict[str, list[dict[str, float]]] = {}
    for pid, role in sampler.roles.items():
        mem = sampler.memory(pid)
        if mem is not None:
            by_role.setdefault(role, []).append(mem)
    out: dict[str, Any] = {}
    agents = by_role.get("agent", [])
    out["agents"] = {
        key: _spread([m[key] for m in agents if key in m])
        for key in ("rss_mb", "hwm_mb", "anon_mb", "file_mb", "pss_mb")
    }
    out["agents"]["sampled"] = len(agents)
    for role in ("world", "router", "launcher"):
        mems = by_role.get(role)
        out[role] = mems[0] if mems else None
    out["goal_agent_mb"] = GOAL_AGENT_MB
    peak = out["agents"]["hwm_mb"]
    out["agent_goal_met"] = None if peak is None else peak["max"] <= GOAL_AGENT_MB
    return out


def cpu_figures(run: dict[str, Any]) -> dict[str, Any]:
    """CPU seconds of world, agents, router over the tick loop's window, and the machine's busy share."""
    sampler: ProcSampler = run["sampler"]
    w0, w1, how = run["window"]
    span = max(w1 - w0, 1e-9)
    per_role: dict[str, float] = {}
    agent_cpu: list[float] = []
    for pid, role in sampler.roles.items():
        c = sampler.cpu_between(pid, w0, w1)
        per_role[role] = per_role.get(role, 0.0) + c
        if role == "agent":
            agent_cpu.append(c)
    busy, total, steal = sampler.machine_between(w0, w1)
    ticks = int(run["metrics"].get("ticks", len(run["journal_walls"])))
    ours = sum(per_role.values())
    threads: dict[str, dict[str, float]] = {}
    for pid, role in sampler.roles.items():
        for name, cpu in sampler.thread_cpu_between(pid, w0, w1).items():
            threads.setdefault(role, {})[name] = threads.get(role, {}).get(name, 0.0) + cpu
    thread_share = {
        role: {name: 100.0 * cpu / sum(by.values()) for name, cpu in sorted(by.items(), key=lambda kv: -kv[1])
               if cpu > 0}
        for role, by in threads.items() if role in ("world", "agent") and sum(by.values()) > 0
    }  # fmt: skip
    agent_ticks = max(ticks * len(agent_cpu), 1)
    return {
        "window_s": span,
        "window": how,
        "cores": os.cpu_count(),
        # CPU per agent-tick, ms: each role's CPU over the window divided by ticks x agents
        "per_agent_tick_ms": {
            "agents": 1e3 * per_role.get("agent", 0.0) / agent_ticks,
            "world": 1e3 * per_role.get("world", 0.0) / agent_ticks,
            "router": 1e3 * per_role.get("router", 0.0) / agent_ticks,
            "swarm": 1e3
            * (per_role.get("agent", 0.0) + per_role.get("world", 0.0) + per_role.get("router", 0.0))
            / agent_ticks,
        },
        "world_s": per_role.get("world", 0.0),
        "world_ms_per_tick": 1e3 * per_role.get("world", 0.0) / max(ticks, 1),
        "agents_s": per_role.get("agent", 0.0),
        "agent_ms_per_tick": 1e3 * statistics.mean(agent_cpu) / max(ticks, 1) if agent_cpu else None,
        "router_s": per_role.get("router", 0.0),
        "launcher_s": per_role.get("launcher", 0.0),
        "swarm_cores_used": ours / span,
        "machine_busy_pct": 100.0 * busy / total if total > 0 else None,
        # CPU time the virtual machine's host took (part of busy): a run with much of it says little
        "steal_pct": 100.0 * steal / total if total > 0 else None,
        "others_cores_used": max(busy - ours, 0.0) / span if total > 0 else None,
        "world_cpu_seconds_metric": run["metrics"].get("world_cpu_seconds"),
        "thread_share_pct": thread_share,
    }


def tick_figures(run: dict[str, Any]) -> dict[str, Any]:
    """Tick durations from the journal (difference of consecutive ``wall``), ms."""
    walls = np.array(run["journal_walls"])
    durations = np.diff(np.concatenate([[0.0], walls])) * 1e3
    return {"tick_ms": percentiles(durations), "loop_s": run["loop_s"], "ticks": int(walls.size)}


#: Most ticks with misses listed by :func:`miss_figures`.
MISSED_TICKS = 50


def miss_figures(run: dict[str, Any]) -> dict[str, Any]:
    """Misses over the agent-ticks that expected a control (every present agent, ticks 0..K-1)."""
    m = run["metrics"]
    present, misses = run["present"], run["misses"]
    due = int(present[:-1].sum())
    ticks = max(present.shape[0] - 1, 1)
    n_miss = int(m.get("misses", int(misses.sum())))
    return {
        "agents_present": int(present.any(axis=0).sum()),
        "agent_ticks": due,
        "agent_ticks_with_final": int(present.sum()),
        "misses": n_miss,
        "missed_pct": 100.0 * n_miss / due if due else None,
        "ticks_with_miss_pct": 100.0 * float(misses[:-1].any(axis=1).sum()) / ticks,
        # [tick, agents that missed it]: whether misses cluster (a costly tick) or spread out
        "missed_ticks": [
            [int(k), int(misses[k].sum())] for k in np.flatnonzero(misses[:-1].any(axis=1))[:MISSED_TICKS]
        ],
        "late_controls": m.get("late_controls"),
        "overruns": m.get("overruns"),
        "rejected_messages": m.get("rejected_messages"),
        "complete": m.get("complete"),
    }


def latency_figures(run: dict[str, Any]) -> dict[str, Any] | None:
    """Control latency as the world recorded it (state put to control received, on-time controls only), ms."""
    lat = run.get("latency")
    if lat is None:
        return None
    values = lat[np.isfinite(lat)]
    return {"latency_ms": percentiles(values * 1e3), "recorded": int(values.size)}


def _launch_summary(run: dict[str, Any]) -> dict[str, Any]:
    return {
        "mode": run["metrics"].get("mode"),
        "wall_s": run["wall_s"],
        "ready_s": run["ready_s"],
        "ticks": tick_figures(run),
        "misses": miss_figures(run),
        "latency": latency_figures(run),
        "probe": run["probe"],
        "cpu": cpu_figures(run),
        "memory": memory_figures(run),
        "pids": run["pids"],
        "leftover_pids": run["leftover"],
        "command": " ".join(run["command"][2:]),
    }


# ------------------------------------------------------------------ the two benchmarks
def lockstep_bench(args: argparse.Namespace, base: Path) -> dict[str, Any]:
    """``launch --lockstep`` against ``simulate``, interleaved ``args.repeat`` times."""
    sc = _scenario_args(args.scenario, args.lockstep_agents, args.lockstep_steps, args.seed, args.samples)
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
                    _launch_extra(args),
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
        "last_launch": _launch_summary(launches[-1]),
    }


def median_run(missed_pct: Sequence[float | None]) -> int:
    """The index of the median run by missed share; for an even count the worse of the two middle ones.

    A run without a share (no agent-tick expected a control) ranks as the
    worst. Ties keep the runs' order.
    """
    if not missed_pct:
        raise ValueError("median_run: no runs")
    order = sorted(range(len(missed_pct)), key=lambda r: (missed_pct[r] is None, missed_pct[r] or 0.0))
    return order[len(order) // 2]


def _run_brief(s: dict[str, Any]) -> dict[str, Any]:
    """One realtime run's figures that the verdict and the table compare across runs."""
    m, c, lat = s["misses"], s["cpu"], (s["latency"] or {}).get("latency_ms") or {}
    steal = c["steal_pct"]
    return {
        "missed_pct": m["missed_pct"],
        "misses": m["misses"],
        "ticks_with_miss_pct": m["ticks_with_miss_pct"],
        "first_missed_tick": m["missed_ticks"][0][0] if m["missed_ticks"] else None,
        "missed_ticks": m["missed_ticks"],
        "latency_p50_ms": lat.get("p50"),
        "latency_p99_ms": lat.get("p99"),
        "steal_pct": steal,
        "starved": steal is not None and steal > STARVED_STEAL_PCT,
        "agent_ms_per_tick": c["agent_ms_per_tick"],
        "world_ms_per_tick": c["world_ms_per_tick"],
        "per_agent_tick_ms": c["per_agent_tick_ms"],
        "overruns": m["overruns"],
        "tick_ms": s["ticks"]["tick_ms"],
        "agent_hwm_mb_max": (s["memory"]["agents"].get("hwm_mb") or {}).get("max"),
        "goal_met": m["missed_pct"] is not None and m["missed_pct"] < GOAL_MISSED_PCT,
    }


def realtime_bench(args: argparse.Namespace, base: Path, agents: int) -> dict[str, Any]:
    """``args.realtime_repeat`` ``launch --realtime`` runs of ``agents`` agents, one after the other.

    The verdict is on the median run's missed share (:func:`median_run`),
    as the lockstep ratio is of medians: on a shared host one run can fall
    on a stretch where the host takes the cores away. The median run's
    figures come in full, every run's in ``runs``.
    """
    sc = _scenario_args(args.scenario, agents, args.realtime_steps, args.seed, args.samples)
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
            _launch_extra(args),
        )
        summaries.append(_launch_summary(run))
        dts.append(float(run["metrics"]["dt"]))
        nominal.append(dts[-1] * len(run["journal_walls"]))
    briefs = [_run_brief(s) for s in summaries]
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


# ------------------------------------------------------------------ output
def _f(value: Any, fmt: str = ".2f") -> str:
    if value is None:
        return "-"
    return format(value, fmt) if isinstance(value, (int, float)) else str(value)


def _pct(p: dict[str, float] | None, unit: str) -> str:
    if not p:
        return "-"
    return f"p50 {p['p50']:.1f}  p90 {p['p90']:.1f}  p99 {p['p99']:.1f}  max {p['max']:.1f} {unit} (n {p['n']})"


def _memory_lines(mem: dict[str, Any]) -> list[str]:
    a = mem["agents"]
    lines = []
    for key, label in (("rss_mb", "VmRSS peak"), ("hwm_mb", "VmHWM"), ("anon_mb", "RssAnon"), ("pss_mb", "PSS")):
        s = a.get(key)
        if s:
            lines.append(
                f"  agents {label:<10} min {s['min']:.1f}  median {s['median']:.1f}  max {s['max']:.1f} MB"
                f" ({s['n']} agents)"
            )
    for role in ("world", "router", "launcher"):
        m = mem.get(role)
        if m:
            lines.append(
                f"  {role:<8} VmRSS peak {m['rss_mb']:.1f} MB, VmHWM {m['hwm_mb']:.1f} MB"
                + (f", PSS {m['pss_mb']:.1f} MB" if "pss_mb" in m else "")
            )
    met = "met" if mem["agent_goal_met"] else "NOT met"
    lines.append(f"  goal: agents <= {mem['goal_agent_mb']:g} MB (VmHWM): {met}")
    return lines


def _launch_lines(s: dict[str, Any]) -> list[str]:
    c, t, m, p = s["cpu"], s["ticks"], s["misses"], s["probe"]
    lines = [
        f"  launch: {s['wall_s']:.1f} s in all, ready after {s['ready_s']:.1f} s, tick loop {t['loop_s']:.1f} s "
        f"({t['ticks']} ticks)",
        f"  tick durations (journal): {_pct(t['tick_ms'], 'ms')}",
        f"  misses {m['misses']} of {m['agent_ticks']} agent-ticks ({_f(m['missed_pct'])} %), ticks with a miss "
        f"{_f(m['ticks_with_miss_pct'])} %, late controls {m['late_controls']}, overruns {m['overruns']}, "
        f"rejected {m['rejected_messages']}",
    ]
    if m["missed_ticks"]:
        lines.append("  ticks with misses (tick: agents): " + ", ".join(f"{k}: {n}" for k, n in m["missed_ticks"]))
    lat = s.get("latency")
    if lat:
        lines.append(
            f"  control latency, the world's put of a state to its control's arrival (journal): "
            f"{_pct(lat['latency_ms'], 'ms')}; {lat['recorded']} on-time controls"
        )
    if p:
        lines += [
            f"  control latency after the tick's first state (probe): {_pct(p['latency_ms'], 'ms')}; "
            + (f"within dt {_f(p['within_dt_pct'], '.1f')} %; " if s["mode"] == "realtime" else "")
            + f"controls seen {p['controls_seen']} for {m['agent_ticks_with_final']} agent-ticks (final tick included)",
            f"  state publishing spread, first to last agent: {_pct(p['publish_spread_ms'], 'ms')}; "
            f"state {_f(p['state_kb_mean'], '.1f')} kB, control {_f(p['control_kb_mean'], '.1f')} kB (means)",
        ]
    lines += [
        f"  CPU over {c['window_s']:.1f} s of ticks ({c['window']}): world {c['world_s']:.1f} s "
        f"({c['world_ms_per_tick']:.1f} ms/tick), agents {c['agents_s']:.1f} s ({_f(c['agent_ms_per_tick'], '.1f')} "
        f"ms/tick each), router {c['router_s']:.1f} s, launcher {c['launcher_s']:.1f} s",
        f"  cores used: swarm {c['swarm_cores_used']:.2f}, everything else {_f(c['others_cores_used'])} of "
        f"{c['cores']}; machine busy {_f(c['machine_busy_pct'], '.0f')} % (steal {_f(c['steal_pct'], '.1f')} %)",
        *(
            f"  {role} CPU by thread: " + ", ".join(f"{name} {pct:.0f} %" for name, pct in share.items())
            for role, share in c["thread_share_pct"].items()
        ),
        *_memory_lines(s["memory"]),
    ]
    if s["leftover_pids"]:
        lines.append(f"  processes left after the launcher (ended by force): {s['leftover_pids']}")
    return lines


def format_table(result: dict[str, Any]) -> str:
    """The figures as text, one section per benchmark."""
    h = result["host"]
    lines = [
        f"host: {h['cpus']} CPUs, load average before {h['loadavg_before']}, after {h.get('loadavg_after')}, "
        f"steal {_f(h.get('steal_pct'), '.1f')} % of the CPU time while it ran; "
        f"this benchmark's own CPU {_f(h.get('bench_cpu_s'), '.1f')} s"
    ]
    if h.get("starved"):
        lines.append(
            f"  warning: the host took more than {STARVED_STEAL_PCT:g} % of this machine's CPU time (steal): "
            "the swarm ran on less than its cores, and the goals' figures say little"
        )
    lo = result.get("lockstep")
    if lo:
        lines += [
            "",
            f"lockstep overhead: {lo['scenario']}, {lo['agents']} agents x {lo['steps']} ticks, seed {lo['seed']}, "
            f"{lo['repeat']} run(s) each, interleaved",
            f"  simulate wall {', '.join(f'{v:.1f}' for v in lo['simulate_wall_s'])} s "
            f"(in-process loop {', '.join(f'{v:.1f}' for v in lo['simulate_loop_s'])} s)",
            f"  launch wall {', '.join(f'{v:.1f}' for v in lo['launch_wall_s'])} s "
            f"(ready after {', '.join(f'{v:.1f}' for v in lo['launch_ready_s'])} s, "
            f"tick loop {', '.join(f'{v:.1f}' for v in lo['launch_loop_s'])} s)",
            f"  ratio launch/simulate: wall {lo['ratio_wall']:.2f}x, loops {lo['ratio_loop']:.2f}x "
            f"(goal <= {lo['goal_ratio']:g}x: {'met' if lo['goal_met'] else 'NOT met'})",
            f"  positions, max |launch - simulate|: {', '.join(_f(d, '.3g') for d in lo['max_abs_position_diff'])}",
            *_launch_lines(lo["last_launch"]),
        ]
    sizes = result.get("realtime") or []
    if sizes:
        lines += [
            "",
            f"realtime: {sizes[0]['scenario']}, {sizes[0]['steps']} ticks at dt {sizes[0]['dt']:g} s, "
            f"{sizes[0]['repeat']} run(s) per size; the median run of each size:",
            "  agents  missed %  (each run)           overruns  tick spacing p50 / p90 / p99 / max ms   "
            "CPU ms per agent-tick: agents + world + router = swarm",
        ]
        for rt in sizes:
            b = rt["runs"][rt["median_run"]]
            t, c = b["tick_ms"] or {}, b["per_agent_tick_ms"]
            each = " / ".join(_f(r["missed_pct"]) for r in rt["runs"])
            lines.append(
                f"  {rt['agents']:>6}  {_f(rt['missed_pct_median']):>8}  ({each}){'':<{max(0, 20 - len(each))}} "
                f"{b['overruns']:>8}  {_f(t.get('p50'), '.1f')} / {_f(t.get('p90'), '.1f')} / "
                f"{_f(t.get('p99'), '.1f')} / {_f(t.get('max'), '.1f')}{'':<12} "
                f"{c['agents']:.3f} + {c['world']:.3f} + {c['router']:.3f} = {c['swarm']:.3f}"
            )
    for rt in sizes:
        lines += [
            "",
            f"realtime: {rt['scenario']}, {rt['agents']} agents x {rt['steps']} ticks at dt {rt['dt']:g} s "
            f"(nominal {rt['nominal_loop_s']:.1f} s), {rt['repeat']} run(s) one after the other",
            *(
                f"  run {r + 1}: missed {_f(b['missed_pct'])} % ({b['misses']} agent-ticks"
                + (f", from tick {b['first_missed_tick']}" if b["first_missed_tick"] is not None else "")
                + f"), latency p50 {_f(b['latency_p50_ms'], '.1f')} / p99 {_f(b['latency_p99_ms'], '.1f')} ms, "
                f"agents' VmHWM max {_f(b['agent_hwm_mb_max'], '.1f')} MB, steal {_f(b['steal_pct'], '.1f')} %"
                + (" (starved)" if b["starved"] else "")
                for r, b in enumerate(rt["runs"])
            ),
            f"  the median run (run {rt['median_run'] + 1}) in detail:",
            *_launch_lines(rt),
            f"  goal: missed < {rt['goal_missed_pct']:g} % in the median run: {'met' if rt['goal_met'] else 'NOT met'} "
            f"({rt['runs_meeting_goal']} of {rt['repeat']} runs under it)",
        ]
    return "\n".join(lines)


def _launch_extra(args: argparse.Namespace) -> list[str]:
    return []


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
