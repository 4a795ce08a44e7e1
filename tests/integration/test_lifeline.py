"""A launcher that dies by SIGKILL takes its whole process tree with it (the lifeline, ``die_with_parent``).

The tree is read from ``/proc`` while the swarm runs (every descendant of
the launcher, with its start time, so that a reused pid is never taken for
one of them); after the SIGKILL each of them must be gone within 3 s, and
the run's journal must read back with the ticks run so far.
"""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

import pytest

from rd2oc_swarm.runs.runlog import read_journal

from .harness import wait_until

pytestmark = pytest.mark.integration


def _stat(pid: int) -> tuple[int, int] | None:
    """``(parent pid, start time)`` of a live, non-zombie process, else None."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return None if fields[0] == "Z" else (int(fields[1]), int(fields[19]))


def descendants(root: int) -> dict[int, int]:
    """Every live descendant of ``root``: pid -> start time."""
    parent_of = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit() and (st := _stat(int(entry))) is not None:
            parent_of[int(entry)] = st
    out: dict[int, int] = {}
    frontier = [root]
    while frontier:
        p = frontier.pop()
        for child, (ppid, start) in parent_of.items():
            if ppid == p and child not in out:
                out[child] = start
                frontier.append(child)
    return out


def still_running(tree: dict[int, int]) -> list[int]:
    return [pid for pid, start in tree.items() if (st := _stat(pid)) is not None and st[1] == start]


@pytest.mark.timeout(120)
@pytest.mark.parametrize("mode", ["--realtime", "--lockstep"])
def test_a_sigkilled_launcher_leaves_no_process_and_a_journal_that_reads_back(launched, mode):
    sw = launched("--scenario", "sphere", "--agents", "3", "--samples", "60", "--steps", "100000", mode, "--no-plot")
    sw.wait_ready()
    sw.wait_status(lambda s: s["tick"] >= 5, 30, "a few ticks")
    pids = sw.pids()
    tree = descendants(sw.proc.pid)
    started = {pids["router"], pids["world"], pids["starter"], *pids["agents"].values()}
    assert started <= set(tree), f"the run's processes {sorted(started)} are not all below the launcher: {sorted(tree)}"

    os.kill(sw.proc.pid, signal.SIGKILL)
    killed = time.monotonic()
    sw.proc.wait(timeout=10)
    wait_until(lambda: not still_running(tree), 3.0, f"every process of the run to end (left: {still_running(tree)})")
    assert time.monotonic() - killed <= 3.0

    journal = read_journal(sw.run_dir)
    assert len(journal.ticks) >= 5
    assert [t["tick"] for t in journal.ticks] == list(range(len(journal.ticks)))
    assert journal.end is not None and journal.end["reason"].startswith("SIGHUP: its parent")
    assert not journal.end["complete"]


@pytest.mark.timeout(180)
def test_launch_resume_goes_on_with_a_run_whose_launcher_was_sigkilled(launched, tmp_path):
    sw = launched("--scenario", "sphere", "--agents", "3", "--samples", "60", "--steps", "600", "--no-plot")
    sw.wait_ready()
    sw.wait_status(lambda s: s["tick"] >= 20, 30, "twenty ticks")
    tree = descendants(sw.proc.pid)
    os.kill(sw.proc.pid, signal.SIGKILL)
    sw.proc.wait(timeout=10)
    wait_until(lambda: not still_running(tree), 10.0, "every process of the run to end")
    cut = read_journal(sw.run_dir)
    assert not cut.end["complete"] and cut.ticks[-1]["tick"] < 600
    again = launched("--resume", str(sw.run_dir))
    assert again.wait_exit(150) == 0, again.err.text() + again.logs()
    journal = read_journal(sw.run_dir)  # one journal for both halves, each tick once, one end
    assert [t["tick"] for t in journal.ticks] == list(range(601)) and not journal.damaged
    assert journal.end["complete"] and journal.ticks[len(cut.ticks)]["x"] is not None
    metrics = json.loads((sw.run_dir / "metrics.json").read_text())
    assert metrics["ticks"] == 601 and metrics["complete"]
    assert again.out.has(lambda s: s.startswith("run finished: 601 ticks"))


@pytest.mark.timeout(120)
def test_stop_ends_every_process_the_launcher_started_the_router_included(launched):
    sw = launched("--scenario", "sphere", "--agents", "2", "--samples", "60", "--steps", "100000", "--no-plot")
    sw.wait_ready()
    sw.wait_status(lambda s: s["tick"] >= 3, 30, "a few ticks")
    tree = descendants(sw.proc.pid)
    assert sw.pids()["router"] in tree
    done = sw.cli("stop", "--wait", "30")
    assert done.returncode == 0, done.stderr
    assert sw.wait_exit(60) == 0, sw.err.text()
    wait_until(lambda: not still_running(tree), 10.0, f"every process of the run to end (left: {still_running(tree)})")
    end = read_journal(sw.run_dir).end
    assert end is not None and end["reason"] == "stop"


@pytest.mark.timeout(120)
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_the_journal_names_the_signal_the_launcher_got(launched, sig):
    sw = launched("--scenario", "sphere", "--agents", "2", "--samples", "60", "--steps", "100000", "--no-plot")
    sw.wait_ready()
    sw.wait_status(lambda s: s["tick"] >= 3, 30, "a few ticks")
    os.kill(sw.proc.pid, sig)
    assert sw.wait_exit(60) == 130, sw.err.text()
    end = read_journal(sw.run_dir).end
    assert end is not None and end["reason"] == signal.Signals(sig).name
    assert (sw.run_dir / "metrics.json").is_file()
