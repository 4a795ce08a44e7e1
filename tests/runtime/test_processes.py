"""Process utilities: the lifeline armed only for a parent that asked, and lowering a process's priority."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from rd2oc_swarm.runtime.processes import LIFELINE_ENV, child_env


def _run(code: str, env: dict[str, str]) -> str:
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, env=env)
    assert done.returncode == 0, done.stderr
    return done.stdout.strip()


def test_child_env_names_this_process_as_the_parent():
    assert child_env()[LIFELINE_ENV] == str(os.getpid())


def test_the_lifeline_is_armed_for_the_parent_that_asked_and_only_for_it():
    code = (
        "import ctypes, os, signal; from rd2oc_swarm.runtime.processes import die_with_parent, LIFELINE_SIGNAL\n"
        "armed = die_with_parent()\n"
        "sig = ctypes.c_int(); ctypes.CDLL(None).prctl(2, ctypes.byref(sig), 0, 0, 0)\n"  # PR_GET_PDEATHSIG
        "print(armed, sig.value == int(LIFELINE_SIGNAL))"
    )
    assert _run(code, child_env()) == "True True"  # this test process is its parent: armed
    other = child_env({LIFELINE_ENV: str(os.getppid())})  # a live process that is not its parent
    assert _run(code, other) == "False False"
    env = child_env()
    del env[LIFELINE_ENV]
    assert _run(code, env) == "False False"


def test_lower_priority_raises_the_nice_value_capped_at_19_and_gives_its_own_session_the_same():
    code = (
        "import os, pathlib; from rd2oc_swarm.runtime.processes import lower_priority\n"
        "lower_priority(3, new_session=True)\n"
        "g = pathlib.Path('/proc/self/autogroup')\n"
        "print(os.getpriority(os.PRIO_PROCESS, 0), os.getsid(0) == os.getpid(),"
        " g.read_text().split()[-1] if g.exists() else 'none')"
    )
    nice, leader, group = _run(code, child_env()).split()
    assert int(nice) == min(os.getpriority(os.PRIO_PROCESS, 0) + 3, 19)
    assert leader == "True"
    if group != "none":
        assert group == "3"


def test_lower_priority_in_a_shared_session_leaves_the_session_alone():
    autogroup = Path("/proc/self/autogroup")
    if not autogroup.exists():
        pytest.skip("no autogroup in this kernel")
    before = autogroup.read_text()
    code = (
        "import os, pathlib; from rd2oc_swarm.runtime.processes import lower_priority\n"
        "lower_priority(4)\n"
        "print(os.getpriority(os.PRIO_PROCESS, 0), pathlib.Path('/proc/self/autogroup').read_text().strip())"
    )
    nice, *group = _run(code, child_env()).split(maxsplit=1)
    assert int(nice) == min(os.getpriority(os.PRIO_PROCESS, 0) + 4, 19)
    assert autogroup.read_text() == before  # this test's session, unchanged
