"""The agent starter (``python -m agent.starter``) and ``launch``'s forked agents.

Agents "to be" get a router endpoint where nothing listens and
``--setup-timeout 1``: they exit 3 (no world) a second or so after they
start, which is all the starter's own tests need. Every wait polls a line,
a status reply or a process exit against a deadline; every process is ended
by pid in the end.
"""

from __future__ import annotations

import contextlib
import json
import os
import queue
import signal
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from benchmarks.watch import free_tcp_endpoint
from rd2oc_swarm.runs.records import load_run
from rd2oc_swarm.runtime.processes import (
    child_env,
    pid_runs,
    python_module,
    signal_group,
)
from rd2oc_swarm.runtime.starter import AgentStarter, ForkedAgent
from rd2oc_swarm.scenario import named_scenario
from rd2oc_swarm.sim import run

from .harness import wait_until

pytestmark = pytest.mark.integration


def doomed_agent(i: int, endpoint: str) -> list[str]:
    """An agent's arguments that make it exit 3 (no world) about a second after it starts."""
    return ["--swarm", "starter-test", "--id", str(i), "--connect", endpoint, "--setup-timeout", "1"]


def proc_state(pid: int) -> tuple[str, int] | None:
    """(state letter, parent pid) of ``pid``, None if it does not exist."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return fields[0], int(fields[1])


class RawStarter:
    """The starter as a plain child process, its answers read line by line on a thread."""

    def __init__(self, tmp_path: Path) -> None:
        self.log = tmp_path / "starter.log"
        with open(self.log, "ab") as log:
            self.proc = subprocess.Popen(
                python_module("agent.starter"),
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                stderr=log,
                env=child_env(),
                start_new_session=True,
                text=True,
            )
        self.lines: queue.Queue[dict[str, Any] | None] = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()
        self.children: list[int] = []

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.put(json.loads(line))
        self.lines.put(None)

    def send(self, line: str) -> None:
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()

    def next(self, timeout: float = 30.0) -> dict[str, Any]:
        try:
            msg = self.lines.get(timeout=timeout)
        except queue.Empty:
            raise AssertionError(f"no line from the starter within {timeout:g} s: {self.log.read_text()}") from None
        assert msg is not None, f"the starter closed its stdout: {self.log.read_text()}"
        return msg

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self.proc.stdin.close()
        if self.proc.poll() is None:
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.proc.wait(timeout=10)
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait()
        for pid in self.children:
            if pid_runs(pid, "agent"):
                os.kill(pid, signal.SIGKILL)


@pytest.fixture
def raw_starter(tmp_path):
    s = RawStarter(tmp_path)
    yield s
    s.close()


@pytest.mark.timeout(60)
def test_starter_forks_agents_reports_exits_and_reaps_only_when_asked(raw_starter, tmp_path):
    s = raw_starter
    assert s.next() == {"ready": s.proc.pid}
    endpoint = free_tcp_endpoint()
    pids = {}
    for i in (3, 4):
        s.send(json.dumps({"start": doomed_agent(i, endpoint), "log": str(tmp_path / f"agent-{i}.log")}))
        pid = s.next()["pid"]
        s.children.append(pid)
        pids[pid] = i
        # the command line spawn would have run, in its own session and process group, a child of the starter
        title = Path(f"/proc/{pid}/cmdline").read_bytes().rstrip(b"\0").decode()
        assert title == " ".join(python_module("agent", *doomed_agent(i, endpoint)))
        assert pid_runs(pid, "agent", "--id", str(i)) and not pid_runs(pid, "agent", "--id", "9")
        assert os.getsid(pid) == os.getpgid(pid) == pid
        assert proc_state(pid)[1] == s.proc.pid

    # bad requests get an error naming the problem, and the starter goes on serving
    s.send("not json")
    assert "not JSON" in s.next()["error"]
    s.send(json.dumps({"start": "python -m agent", "log": "x.log"}))
    assert "list of strings" in s.next()["error"]
    s.send(json.dumps({"start": [], "log": "x.log", "nice": 5}))
    assert "unknown key(s) 'nice'" in s.next()["error"]
    s.send(json.dumps({"start": ["x" * 100] * 12_000, "log": "x.log"}))
    assert "request line longer than" in s.next()["error"]
    s.send(json.dumps({"reap": 1}))
    assert "pid 1 is not a child of this starter whose exit was reported" in s.next()["error"]

    # each exit is reported once, with the agent's code; the child stays a zombie until it is reaped
    exits = [s.next(), s.next()]
    assert sorted(e["exit"] for e in exits) == sorted(pids) and all(e["code"] == 3 for e in exits)
    for pid in pids:
        assert proc_state(pid)[0] == "Z" and not pid_runs(pid, "agent")
        s.send(json.dumps({"reap": pid}))
        assert s.next() == {"reaped": pid}
        state = proc_state(pid)
        assert state is None or state[1] != s.proc.pid  # freed (or the pid already reused by another process)
    assert "rd2oc-agent" in (tmp_path / "agent-3.log").read_text()  # the agent's own output went to its log

    s.proc.stdin.close()
    assert s.proc.wait(timeout=10) == 0
    assert s.lines.get(timeout=5) is None


@pytest.mark.timeout(60)
def test_closing_the_starters_stdin_waits_for_its_children_and_reaps_them(raw_starter, tmp_path):
    s = raw_starter
    assert "ready" in s.next()
    s.send(json.dumps({"start": doomed_agent(1, free_tcp_endpoint()), "log": str(tmp_path / "agent-1.log")}))
    pid = s.next()["pid"]
    s.children.append(pid)
    s.proc.stdin.close()  # while the agent still runs (it waits a second for a world)
    assert s.proc.wait(timeout=30) == 0
    state = proc_state(pid)
    assert state is None or state[1] != s.proc.pid
    assert "rd2oc-agent" in (tmp_path / "agent-1.log").read_text()


@pytest.mark.timeout(60)
def test_forked_agent_answers_like_popen(tmp_path):
    starter = AgentStarter(tmp_path / "starter.log")
    agents: list[ForkedAgent] = []
    try:
        assert starter.wait_ready(30), starter.failure()
        endpoint = free_tcp_endpoint()
        doomed = starter.start(doomed_agent(5, endpoint), tmp_path / "agent-5.log")
        victim = starter.start(doomed_agent(6, endpoint), tmp_path / "agent-6.log")
        agents += [doomed, victim]
        assert doomed.args == python_module("agent", *doomed_agent(5, endpoint))
        assert doomed.poll() is None and doomed.returncode is None
        with pytest.raises(subprocess.TimeoutExpired):
            doomed.wait(timeout=0)
        assert signal_group(victim, signal.SIGKILL)
        assert victim.wait(timeout=20) == -signal.SIGKILL
        assert doomed.wait(timeout=30) == 3 == doomed.returncode
        for a in agents:  # polled, hence reaped: gone, and never signalled again
            wait_until(lambda a=a: (proc_state(a.pid) or ("", 0))[1] != starter.pid, 10, f"pid {a.pid} reaped")
            assert not signal_group(a, signal.SIGTERM)
            a.send_signal(signal.SIGTERM)  # a no-op, as Popen's after exit
        with pytest.raises(Exception, match="is not a child of this starter"):
            starter.request({"reap": doomed.pid})
    finally:
        for a in agents:
            if pid_runs(a.pid, *a.words):
                os.kill(a.pid, signal.SIGKILL)
        assert starter.close() == 0


@pytest.mark.timeout(30)
def test_a_starter_that_fails_is_reported_not_ready(tmp_path):
    starter = AgentStarter(tmp_path / "starter.log", cmd=[sys.executable, "-c", "import sys; sys.exit(5)"])
    try:
        assert not starter.wait_ready(20)
        wait_until(lambda: starter.poll() is not None, 10, "the failed starter to exit")
        assert "exited: exit code 5" in starter.failure()
    finally:
        starter.close(timeout=1)


# ------------------------------------------------------------------ through launch
@pytest.mark.timeout(120)
def test_launch_reproduces_simulate_and_leaves_no_starter(launched):
    sw = launched(
        "--scenario",
        "paper",
        "--agents",
        "4",
        "--samples",
        "120",
        "--steps",
        "30",
        "--seed",
        "0",
        "--lockstep",
        "--tick-timeout",
        "20",
        "--no-plot",
    )
    assert sw.wait_exit(100) == 0, sw.err.text() + sw.logs()
    starter = sw.pids()["starter"]
    assert starter and not pid_runs(starter, "agent.starter")
    assert not sw.err.text(), sw.err.text()
    metrics, arrays = load_run(sw.run_dir)
    ref = run(named_scenario("paper").with_overrides(agents=4, samples=120, steps=30, seed=0))
    assert metrics["misses"] == 0, "a tick timed out: not a fault-free run"
    assert np.abs(arrays["positions"] - ref.positions).max() <= 1e-9


@pytest.mark.timeout(120)
def test_launch_fails_cleanly_when_the_starter_cannot_start(launched, tmp_path, monkeypatch):
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "setproctitle.py").write_text("raise ImportError('setproctitle is broken on purpose')\n")
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(broken), *filter(None, [os.environ.get("PYTHONPATH")])]))
    sw = launched("--scenario", "sphere", "--agents", "3", "--samples", "60", "--steps", "20", "--no-plot")
    assert sw.wait_exit(100) == 1, sw.err.text() + sw.logs()
    assert sw.err.has(lambda x: "the agent starter" in x and "exited: exit code 1" in x), sw.err.text()
    assert "setproctitle is broken on purpose" in (sw.run_dir / "logs" / "starter.log").read_text()
    assert not sw.running()


@pytest.mark.timeout(120)
def test_launch_forks_agents_and_ends_the_run_when_the_starter_is_killed(launched):
    sw = launched("--scenario", "sphere", "--agents", "3", "--samples", "60", "--steps", "100000", "--no-plot")
    sw.wait_ready()
    pids = sw.pids()
    starter = pids["starter"]
    assert starter and pid_runs(starter, "agent.starter")
    for i, pid in pids["agents"].items():  # the default start: forked by the starter, under its own command line
        assert proc_state(pid)[1] == starter and pid_runs(pid, "agent", "--id", i)
    sw.wait_status(lambda s: s["tick"] >= 3, 30, "a few ticks")

    os.kill(starter, signal.SIGKILL)
    assert sw.wait_exit(90) == 1, sw.err.text()
    assert sw.err.has(lambda x: f"agent starter (pid {starter}) died while its agents ran: killed by SIGKILL" in x), (
        sw.err.text()
    )
    assert not sw.running()
    assert not [pid for i, pid in pids["agents"].items() if pid_runs(pid, "agent", "--id", i)]
    assert (sw.run_dir / "metrics.json").is_file()  # the world still ran its final tick and wrote the run folder
