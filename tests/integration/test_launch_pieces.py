"""Several ``rd2oc-swarm launch --pieces`` sharing one swarm: each supervises and ends only its own children."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys

import pytest

from benchmarks.watch import free_tcp_endpoint
from rd2oc_swarm.runtime.admin import AdminError, admin_request, query_status
from rd2oc_swarm.runtime.processes import child_env, pid_runs
from rd2oc_swarm.wire import bus, messages

from .harness import Lines, swarm_name, wait_until

pytestmark = pytest.mark.integration


class _Launch:
    def __init__(self, *args: str) -> None:
        self.proc = subprocess.Popen([sys.executable, "-m", "rd2oc_swarm.cli", "launch", *args], stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True, start_new_session=True, env=child_env())  # fmt: skip
        self.out, self.err = Lines(self.proc.stdout), Lines(self.proc.stderr)

    def text(self) -> str:
        return f"(exit {self.proc.poll()})\n{self.out.text()}\n{self.err.text()}"

    def ready(self) -> bool:
        if self.proc.poll() is not None:
            raise AssertionError(f"launch exited before its ready line: {self.text()}")
        return self.out.has(lambda s: s.startswith("swarm ") and " ready: " in s)


def _agent(status, i):
    return next(a for a in status["agents"] if a["id"] == i)


@pytest.mark.timeout(120)
def test_world_host_and_two_agent_launchers_then_ctrl_c_of_one(tmp_path):
    ep, swarm = free_tcp_endpoint(), swarm_name()
    scenario = ["--swarm", swarm, "--scenario", "sphere", "--agents", "3", "--samples", "60", "--steps", "100000"]
    hub = _Launch(*scenario, "--pieces", "router,world", "--listen", ep, "--no-plot", "--out", str(tmp_path / "hub"))
    launches = [hub]
    session = None
    try:
        a = _Launch(*scenario, "--pieces", "agents", "--ids", "0-1", "--connect", ep, "--out", str(tmp_path / "a"))
        b = _Launch(*scenario, "--pieces", "agents", "--ids", "2", "--connect", ep, "--out", str(tmp_path / "b"))
        launches += [a, b]
        wait_until(lambda: all(x.ready() for x in launches), 90, "three ready lines")
        assert a.out.has(lambda s: " ready: 2 agents (ids 0-1), " in s and "(not started here)" in s), a.text()
        b_agent = json.loads((tmp_path / "b" / "pids.json").read_text())["agents"]["2"]
        session = bus.open_with_retry(bus.zenoh_config("client", connect=[ep]), wait_s=10.0)

        def status_where(pred):
            with contextlib.suppress(AdminError):
                s = query_status(session, swarm, timeout=2.0)
                return s if pred(s) else None
            return None

        first = wait_until(lambda: status_where(lambda s: s["tick"] >= 3 and len(s["agents"]) == 3), 30, "ticks")
        assert all(x["alive"] for x in first["agents"])

        os.killpg(b.proc.pid, signal.SIGINT)  # Ctrl-C in host b's terminal
        assert b.proc.wait(timeout=30) == 130, b.text()
        assert not pid_runs(b_agent, "agent", "--id", "2")
        gone = wait_until(lambda: status_where(lambda s: not _agent(s, 2)["alive"]), 15, "agent 2 dropped")
        later = wait_until(lambda: status_where(lambda s: s["tick"] >= gone["tick"] + 10), 30, "ticks without agent 2")
        assert _agent(later, 0)["alive"] and _agent(later, 1)["alive"]
        assert hub.proc.poll() is None and a.proc.poll() is None

        admin_request(session, swarm, "stop", messages.encode(messages.StopRequest(swarm=swarm)), timeout=5.0)
        assert hub.proc.wait(timeout=60) == 0, hub.text()
        assert a.proc.wait(timeout=30) == 0, a.text()
        assert a.out.has(lambda s: s.startswith("agents 0-1 ended, all with exit code 0")), a.text()
        for name in ("hub", "a", "b"):
            pids = json.loads((tmp_path / name / "pids.json").read_text())
            for pid in [pids["router"], pids["world"], *pids["agents"].values()]:
                assert pid is None or not pid_runs(pid), f"{name}: process {pid} still running"
    finally:
        if session is not None:
            session.close()
        for x in launches:
            if x.proc.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(x.proc.pid, signal.SIGINT)
        for x in launches:
            try:
                x.proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                os.killpg(x.proc.pid, signal.SIGKILL)
                x.proc.wait()
        _kill_left(tmp_path)


def _kill_left(tmp_path) -> None:
    """SIGKILL any child a launcher left behind (checked by its command line), by pid."""
    for f in tmp_path.glob("*/pids.json"):
        with contextlib.suppress(OSError, ValueError):
            pids = json.loads(f.read_text())
            words = {pids["router"]: ("rd2oc_swarm.runtime.router",), pids["world"]: ("world",),
                     **{pid: ("agent", "--id", i) for i, pid in pids["agents"].items()}}  # fmt: skip
            for pid, w in words.items():
                if pid is not None and pid_runs(pid, *w):
                    with contextlib.suppress(ProcessLookupError):
                        os.kill(pid, signal.SIGKILL)
