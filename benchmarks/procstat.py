"""Reading ``/proc``: CPU seconds and memory of processes and their threads, and of the whole machine.

:class:`ProcSampler` samples a set of processes on a thread; the figures of
:mod:`benchmarks.swarm` are differences of its samples over a window.
"""

from __future__ import annotations

import itertools
import os
import threading
import time
from pathlib import Path

import numpy as np

_CLK_TCK = os.sysconf("SC_CLK_TCK")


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
