"""Lowering a process's CPU priority so that it holds, where the kernel schedules by session.

Where the kernel groups processes by session for scheduling (autogroup:
``/proc/self/autogroup``, on by default in many kernels), a nice value ranks
a process only against the processes of its own session; between sessions,
each session's own nice value counts. So a process that must yield to
others started elsewhere (an agent beside the world, the world's finalizer
beside everything) sets its nice value, and also its session's when the
session is its own.
"""

from __future__ import annotations

import contextlib
import os


def nice_own_session(nice: int) -> bool:
    """Give this process's scheduling group the nice value ``nice``, when the group is its own.

    Only a process that leads its session (``os.getsid(0) == os.getpid()``)
    changes it: one started from a shell leaves the shell's session alone.

    Returns
    -------
    bool
        Whether it was set (False: not its own session, no autogroup in this
        kernel, or not allowed).
    """
    if os.getsid(0) != os.getpid():
        return False
    try:
        with open("/proc/self/autogroup", "w", encoding="ascii") as f:
            f.write(str(nice))
    except OSError:
        return False
    return True


def lower_priority(nice: int, new_session: bool = False) -> None:
    """Add ``nice`` to this process's nice value and, for a session of its own, to the session's.

    Parameters
    ----------
    nice : int
        0-19.
    new_session : bool
        First start a session of its own (``os.setsid``): for a child that
        must yield to every other process, not only to those of its
        parent's session. It then no longer gets the signals sent to its
        parent's process group.
    """
    if new_session:
        with contextlib.suppress(OSError):  # already a process group leader
            os.setsid()
    with contextlib.suppress(OSError):
        os.nice(nice)
    nice_own_session(nice)
