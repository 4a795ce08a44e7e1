"""Starting a swarm from the tests: the real command line, bounded waits, no process left behind.

Every wait polls a condition (a line printed, a status reply, a process
exit) against a deadline; nothing sleeps blindly. :meth:`Launched.close`
ends the launcher by process group and then any process of the run still
running (checked by its command line), and reports what it had to kill.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from benchmarks.watch import free_tcp_endpoint
from rd2oc_swarm.runtime.admin import AdminError, query_status
from rd2oc_swarm.runtime.processes import child_env, pid_runs
from rd2oc_swarm.wire import bus

_counter = itertools.count()


def cli_module() -> str:
    """``rd2oc_swarm.cli`` once it has the swarm commands, else ``rd2oc_swarm.cli_swarm``."""
    import argparse

    from rd2oc_swarm import cli

    for action in cli.build_parser()._actions:
        if isinstance(action, argparse._SubParsersAction) and "launch" in action.choices:
            return "rd2oc_swarm.cli"
    return "rd2oc_swarm.cli_swarm"


def swarm_name() -> str:
    return f"it{os.getpid()}x{next(_counter)}"


def run_pids(root: Path) -> dict[int, tuple[str, ...]]:
    """Every process named in the ``pids.json`` of the run folders under ``root``, with the words of its command line."""
    out: dict[int, tuple[str, ...]] = {}
    for f in root.glob("*/pids.json"):
        with contextlib.suppress(OSError, ValueError):
            p = json.loads(f.read_text())
            out[p["router"]] = ("rd2oc_swarm.runtime.router",)
            out[p["world"]] = ("world",)
            out[p["launcher"]] = ("launch",)
            for i, pid in p["agents"].items():
                out[pid] = ("agent", "--id", str(i))
    return out


def run_benchmark(args: list[str], runs: Path, timeout: float) -> tuple[int, str, str, dict[int, Any]]:
    """``python ARGS`` (a benchmark writing its run folders under ``runs``) as a child in its own process group.

    Returns ``(exit code, stdout, stderr, left)``: whatever happened, every
    process named in the run folders' ``pids.json`` is first continued
    (a benchmark killed while it held the swarm stopped must not leave it
    so) and then ended by pid; ``left`` is what had to be ended.
    """
    from rd2oc_swarm.runtime.processes import stop_foreign

    proc = subprocess.Popen(
        [sys.executable, *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
        env=child_env(),
    )
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        out, err = "", f"the benchmark ran past {timeout:g} s"
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()
        pids = run_pids(runs)
        for pid, words in pids.items():
            if pid_runs(pid, *words):
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGCONT)
        left = stop_foreign(pids, timeouts=(5.0, 3.0, 2.0))
    return proc.returncode, out, err, left


class Lines:
    """Collects a pipe's lines on a thread."""

    def __init__(self, stream: Any) -> None:
        self.lines: list[str] = []
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._read, args=(stream,), daemon=True)
        self._thread.start()

    def _read(self, stream: Any) -> None:
        for line in stream:
            with self._lock:
                self.lines.append(line.rstrip("\n"))

    def text(self) -> str:
        with self._lock:
            return "\n".join(self.lines)

    def has(self, pred: Callable[[str], bool]) -> bool:
        with self._lock:
            return any(pred(x) for x in self.lines)


def wait_until(pred: Callable[[], Any], timeout: float, what: str, interval: float = 0.05) -> Any:
    """Poll ``pred`` until it returns something truthy; fail naming ``what`` after ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while True:
        value = pred()
        if value:
            return value
        if time.monotonic() >= deadline:
            raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")
        time.sleep(interval)


class Launched:
    """``rd2oc-swarm launch`` as a child of the test, and a zenoh session to talk to it."""

    def __init__(self, tmp_path: Path, *args: str, env: dict[str, str] | None = None) -> None:
        self.endpoint = free_tcp_endpoint()
        self.swarm = swarm_name()
        self.run_dir = tmp_path / "run"
        self.module = cli_module()
        cmd = [
            sys.executable,
            "-m",
            self.module,
            "launch",
            "--swarm",
            self.swarm,
            "--listen",
            self.endpoint,
            *([] if "--resume" in args else ["--out", str(self.run_dir)]),
            *args,
        ]
        self.proc = subprocess.Popen(
            cmd,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            start_new_session=True,
            env={**child_env(), **(env or {})},
        )
        self.out = Lines(self.proc.stdout)
        self.err = Lines(self.proc.stderr)
        self._session: Any = None
        self.seen_pids: dict[int, tuple[str, ...]] = {}

    # ------------------------------------------------------------ waiting
    def wait_ready(self, timeout: float = 90.0) -> None:
        def ready() -> bool:
            if self.proc.poll() is not None:
                raise AssertionError(
                    f"launch exited with {self.proc.returncode}:\n{self.out.text()}\n{self.err.text()}\n{self.logs()}"
                )
            return self.out.has(lambda s: s.startswith("swarm ") and " ready: " in s)

        wait_until(ready, timeout, "the swarm's ready line")
        self._remember_pids()

    def wait_exit(self, timeout: float) -> int:
        try:
            return self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            raise AssertionError(
                f"launch still running after {timeout:g} s:\n{self.err.text()}\n{self.logs()}"
            ) from None

    @property
    def session(self) -> Any:
        if self._session is None:
            conf = bus.zenoh_config("client", connect=[self.endpoint])
            self._session = bus.open_with_retry(conf, wait_s=10.0)
        return self._session

    def status(self, timeout: float = 2.0) -> dict[str, Any] | None:
        try:
            status = query_status(self.session, self.swarm, timeout=timeout)
        except AdminError:
            return None
        for a in status["agents"]:
            if a["pid"]:
                self.seen_pids[a["pid"]] = ("agent", "--id", str(a["id"]))
        return status

    def wait_status(self, pred: Callable[[dict[str, Any]], bool], timeout: float, what: str) -> dict[str, Any]:
        def check() -> dict[str, Any] | None:
            if self.proc.poll() is not None:
                raise AssertionError(
                    f"launch exited with {self.proc.returncode} while waiting for {what}:\n{self.err.text()}"
                )
            s = self.status()
            return s if s is not None and pred(s) else None

        return wait_until(check, timeout, what)

    def agent(self, status: dict[str, Any], i: int) -> dict[str, Any]:
        return next(a for a in status["agents"] if a["id"] == i)

    # ------------------------------------------------------------ commands
    def cli(self, *args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
        cmd = [sys.executable, "-m", self.module, *args, "--swarm", self.swarm, "--connect", self.endpoint]
        return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=child_env())

    def pids(self) -> dict[str, Any]:
        return json.loads((self.run_dir / "pids.json").read_text())

    def _remember_pids(self) -> None:
        with contextlib.suppress(OSError, ValueError):
            p = self.pids()
            self.seen_pids[p["router"]] = ("rd2oc_swarm.runtime.router",)
            self.seen_pids[p["world"]] = ("world",)
            for i, pid in p["agents"].items():
                self.seen_pids[pid] = ("agent", "--id", str(i))

    def running(self) -> list[int]:
        """Processes of this run still running."""
        self._remember_pids()
        return [pid for pid, words in self.seen_pids.items() if pid_runs(pid, *words)]

    def logs(self) -> str:
        out = []
        for f in sorted((self.run_dir / "logs").glob("*.log")) if (self.run_dir / "logs").is_dir() else []:
            out.append(f"--- {f.name}\n{f.read_text(errors='replace')[-3000:]}")
        return "\n".join(out)

    # ------------------------------------------------------------ cleanup
    def close(self) -> list[int]:
        """End everything of this run; the pids that had to be killed by force."""
        if self._session is not None:
            with contextlib.suppress(Exception):
                self._session.close()
            self._session = None
        if self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, signal.SIGINT)
            try:
                self.proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait()
        forced = self.running()
        for pid in forced:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        return forced
