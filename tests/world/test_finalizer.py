"""The world's finalizer child: the same files as finalizing in process, and it never outlives its world."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys

import pytest

from rd2oc_swarm.runs.records import METRICS, TRAJECTORY
from rd2oc_swarm.runs.runlog import finalize
from world.finalizer import Finalizer

from .helpers import drive, small

EXTRA = {"rejected_messages": 3, "late_controls": 0, "overruns": 0, "world_pid": 1, "world_cpu_seconds": 0.5}


def _journal(tmp_path, name):
    run_dir = tmp_path / name
    run_dir.mkdir()
    drive(small("sphere", agents=3, samples=60, steps=8, seed=2), journal_dir=run_dir)
    return run_dir


def _child_gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return False


@pytest.mark.timeout(60)
def test_the_finalizer_writes_what_finalize_in_process_writes(tmp_path):
    here, there = _journal(tmp_path, "here"), _journal(tmp_path, "there")
    want = finalize(here, dict(EXTRA), figure=False)
    fin = Finalizer(there, figure=False)
    os.kill(fin.pid, signal.SIGINT)  # the launcher signals the world's group: the child ignores it
    got, error = fin.finish(dict(EXTRA))
    assert error is None
    assert got == json.loads(json.dumps(want, default=str))
    assert json.loads((there / METRICS).read_text()) == json.loads((here / METRICS).read_text())
    assert (there / TRAJECTORY).read_bytes() == (here / TRAJECTORY).read_bytes()
    assert _child_gone(fin.pid)  # reaped


@pytest.mark.timeout(60)
def test_a_finalizer_let_go_writes_nothing_and_exits(tmp_path):
    run_dir = _journal(tmp_path, "run")
    fin = Finalizer(run_dir, figure=False)
    fin.close()
    assert _child_gone(fin.pid)
    assert not (run_dir / METRICS).exists()


@pytest.mark.timeout(60)
def test_a_finalizer_that_died_leaves_the_files_to_the_world(tmp_path):
    run_dir = _journal(tmp_path, "run")
    fin = Finalizer(run_dir, figure=False)
    os.kill(fin.pid, signal.SIGKILL)
    assert fin.finish(dict(EXTRA)) == (None, None)
    assert _child_gone(fin.pid)
    assert not (run_dir / METRICS).exists()


@pytest.mark.timeout(60)
def test_a_finalize_error_comes_back_as_its_message(tmp_path):
    run_dir = _journal(tmp_path, "run")
    (run_dir / "ticks.msgpack").write_bytes(b"")  # no journal to finalize from
    metrics, error = Finalizer(run_dir, figure=False).finish(dict(EXTRA))
    assert metrics is None
    assert error


@pytest.mark.timeout(60)
def test_the_finalizer_yields_to_everything_in_a_session_of_its_own(tmp_path):
    """Nice 19 in its own session (and that session's nice 19 where the kernel schedules by session):
    it takes only CPU that no other process wants, not the world's share."""
    import time
    from pathlib import Path

    run_dir = _journal(tmp_path, "run")
    fin = Finalizer(run_dir, figure=False)
    try:
        autogroup = Path(f"/proc/{fin.pid}/autogroup")

        def settled() -> bool:  # nice 19 is set first, then the session's (where there is autogroup)
            return os.getpriority(os.PRIO_PROCESS, fin.pid) == 19 and (
                not autogroup.exists() or autogroup.read_text().split()[-1] == "19"
            )

        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and not settled():
            time.sleep(0.02)
        assert settled()
        assert os.getsid(fin.pid) == fin.pid != os.getsid(0)
    finally:
        fin.close()
    assert _child_gone(fin.pid)


@pytest.mark.parametrize("figure", [False, True])
def test_the_preload_imports_matplotlib_only_for_the_figure(figure):
    code = (
        "import sys\n"
        "from world.finalizer import _preload\n"
        f"_preload({figure})\n"
        "print('ot' in sys.modules, 'matplotlib' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.split() == ["True", str(figure)]
