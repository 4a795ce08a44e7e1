"""The world's finalizer: a child that writes the run folder's final files once the journal is closed.

Writing ``metrics.json``, ``trajectory.npz`` and ``trajectories.png``
(:func:`rd2oc_swarm.runs.runlog.finalize`) needs POT, matplotlib and the metrics
code, which take a while to import. The world forks a :class:`Finalizer`
before it opens its zenoh session (a fork of a process that holds a session
hangs); the child lowers its priority to nice 19,
imports all that while the ticks run (on CPU the world and the agents leave
idle), and waits, following the journal meanwhile to compute ahead most of
the W2 metric's ground cost (:mod:`world.prefetch`, a thread under
``SCHED_IDLE``). When the run is over the world closes the journal and
sends the child its extra metrics; the child writes the files and answers
with the metrics, or with the error. If the child is gone or fails, the world
writes the files itself (:meth:`Finalizer.finish` returns None).

The child runs in a session of its own at nice 19 (:func:`rd2oc_swarm.runtime.processes.lower_priority`),
ignores SIGINT and SIGTERM (the world decides when the run ends), exits
when the world closes its pipe without a request (the world ended without
finishing), and dies with the world (its lifeline:
:func:`~rd2oc_swarm.runtime.processes.die_with_parent`). It never touches
zenoh.

Why it exists, with the figures: ``docs/benchmarks.md``.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import sys
import traceback
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from rd2oc_swarm.runtime.processes import LIFELINE_ENV, LIFELINE_SIGNAL, die_with_parent, lower_priority

#: Nice value of the finalizer child: it uses only CPU that nothing else wants.
FINALIZER_NICE = 19
#: Seconds the child waits for the prefetch thread's batch in hand before going on without its ground.
STOP_WAIT_S = 2.0


def _preload(figure: bool) -> None:
    """Import what :func:`rd2oc_swarm.runs.runlog.finalize` needs (matplotlib only for the figure)."""
    import ot  # noqa: F401 -- the exact transport of the W2 metric

    from rd2oc_swarm import sim  # noqa: F401
    from rd2oc_swarm.coverage import metrics  # noqa: F401
    from rd2oc_swarm.runs import plot, runlog  # noqa: F401

    if figure:
        plot._pyplot()


def _read_all(fd: int) -> bytes:
    chunks = []
    while True:
        chunk = os.read(fd, 1 << 16)
        if not chunk:
            return b"".join(chunks)
        chunks.append(chunk)


def _child(run_dir: Path, figure: bool, requests: int, answers: int) -> int:
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, signal.SIG_IGN)
    signal.signal(LIFELINE_SIGNAL, signal.SIG_DFL)  # ends it at once if the world dies (armed just below)
    os.environ[LIFELINE_ENV] = str(os.getppid())
    die_with_parent()
    # A session of its own, at nice 19 (where the kernel schedules by session, a nice value inside the
    # world's session would only rank it against the world: it would take the world's share when the world waits).
    lower_priority(FINALIZER_NICE, new_session=True)
    try:
        # What the prefetch thread runs, imported here first: no two threads import at once.
        from rd2oc_swarm import scenario  # noqa: F401
        from rd2oc_swarm.coverage import metrics
        from rd2oc_swarm.runs import runlog  # noqa: F401

        from .prefetch import Prefetcher
    except Exception:
        traceback.print_exc()
        return 1
    # The head start before the rest of the imports: its thread computes (mostly in C, without the
    # GIL) while this one imports POT and matplotlib.
    prefetcher = Prefetcher(run_dir)
    prefetcher.start()
    try:
        _preload(figure)
    except Exception:
        traceback.print_exc()
        prefetcher.stop(STOP_WAIT_S)
        return 1
    raw = _read_all(requests)
    # A batch still in hand after STOP_WAIT_S (no CPU for it: a machine busy with something else) is left behind.
    ground = prefetcher.ground if prefetcher.stop(STOP_WAIT_S) and prefetcher.error is None else None
    if not raw:
        return 0
    ended = f" (ended early: {prefetcher.error})" if prefetcher.error else ""
    print(
        f"rd2oc-world finalizer: W2 ground cost computed ahead for {prefetcher.bins_done} of the "
        f"{prefetcher.bins_seen} bins visited{ended}",
        file=sys.stderr,
        flush=True,
    )
    from rd2oc_swarm.errors import Rd2ocError
    from rd2oc_swarm.runs.runlog import finalize

    try:
        metrics = finalize(run_dir, json.loads(raw), figure=figure, ground=ground)
        answer = {"metrics": metrics}
    except Rd2ocError as exc:
        answer = {"error": str(exc)}
    os.write(answers, json.dumps(answer, default=str).encode())
    return 0


class Finalizer:
    """A forked child that writes the run folder's final files (see the module docstring).

    Parameters
    ----------
    run_dir : Path
    figure : bool
        Also write ``trajectories.png``.
    close : sequence of int
        File descriptors the child closes at once (the journal the world
        writes: the child must not hold the world's lock on it).

    Raises
    ------
    OSError
        If the pipes or the fork fail (the caller then writes the files itself).
    """

    def __init__(self, run_dir: Path, figure: bool, close: Sequence[int] = ()) -> None:
        req_r, req_w = os.pipe()
        ans_r, ans_w = os.pipe()
        sys.stdout.flush()
        sys.stderr.flush()
        pid = os.fork()
        if pid == 0:  # the child
            code = 1
            try:
                os.close(req_w)
                os.close(ans_r)
                for fd in close:
                    os.close(fd)
                code = _child(Path(run_dir), figure, req_r, ans_w)
            finally:
                with contextlib.suppress(Exception):
                    sys.stdout.flush()
                    sys.stderr.flush()
                os._exit(code)
        os.close(req_r)
        os.close(ans_w)
        self.pid = pid
        self._requests: int | None = req_w
        self._answers: int | None = ans_r

    def finish(self, extra: dict[str, Any]) -> tuple[dict[str, Any] | None, str | None]:
        """Ask the child to write the files; wait for it.

        Returns
        -------
        metrics : dict or None
            What it wrote (None: it did not; write the files here).
        error : str or None
            Its error (:class:`~rd2oc_swarm.errors.Rd2ocError` message) if finalizing failed there.
        """
        try:
            assert self._requests is not None
            os.write(self._requests, json.dumps(extra).encode())
            os.close(self._requests)
            self._requests = None
            assert self._answers is not None
            raw = _read_all(self._answers)  # until the child closes its end: answered, or gone
        except OSError:
            raw = b""
        finally:
            self.close()
        try:
            answer = json.loads(raw) if raw else {}
        except ValueError:
            answer = {}
        if "metrics" in answer:
            return answer["metrics"], None
        return None, answer.get("error")

    def close(self, kill: bool = False) -> None:
        """Let the child go (it exits on its own if no request was sent) and reap it.

        ``kill``: end it with SIGKILL first (an aborted run: nothing is left
        to wait for, and its idle-priority work may not run for a while).
        """
        if kill and self._answers is not None:
            with contextlib.suppress(OSError):
                os.kill(self.pid, signal.SIGKILL)
        if self._requests is not None:
            with contextlib.suppress(OSError):
                os.close(self._requests)
            self._requests = None
        if self._answers is not None:
            with contextlib.suppress(OSError):
                os.close(self._answers)
            self._answers = None
            with contextlib.suppress(ChildProcessError):
                os.waitpid(self.pid, 0)
