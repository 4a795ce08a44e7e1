"""A swarm spread over network namespaces, for the tests: one namespace per "host".

:func:`star` (a fixture body) makes a :class:`benchmarks.namespaces.Star` (the
hub for the router and the world, leaves for agents) or skips the test with
the reason namespaces cannot be made here (not root, no CAP_SYS_ADMIN, no
``ip``). :class:`HostSwarm` starts one ``rd2oc-swarm launch`` per namespace
with the deployment's per-host router configs (``deploy/hosts/``): on the hub
``--pieces router,world``, on each leaf ``--pieces router,agents`` whose
router joins the hub's. The test itself watches through an observer
session: the hub's router also listens on a unix socket (a filesystem path
is reachable from every network namespace), and the observer asks the
world's status through it. Every wait polls a printed line, a status reply
or a process exit against a deadline. :meth:`HostSwarm.close` ends the
launchers by process group (SIGINT, then SIGKILL), and the star's teardown
kills whatever still runs inside its namespaces and deletes them.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import sys
import tempfile
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import pytest

from benchmarks.namespaces import Star, remove_stale, unavailable_reason
from benchmarks.watch import StatusWatcher
from rd2oc_swarm.runtime.admin import admin_request
from rd2oc_swarm.runtime.processes import child_env
from rd2oc_swarm.wire import messages

from .harness import Lines, swarm_name, wait_until

ROOT = Path(__file__).resolve().parents[2]
HUB_CONFIG = ROOT / "deploy" / "hosts" / "router-world-host.json5"
LEAF_CONFIG = ROOT / "deploy" / "hosts" / "router-agent-host.json5"
PORT = 7447


def star(leaves: int = 2) -> Iterator[Star]:
    """Body of a fixture: a fresh star of namespaces, removed afterwards; skips where impossible."""
    reason = unavailable_reason()
    if reason is not None:
        pytest.skip(reason)
    remove_stale()
    with Star(leaves) as s:
        yield s


class Launcher:
    """One ``rd2oc-swarm launch`` running inside a namespace, its output collected."""

    def __init__(self, name: str, cmd: Sequence[str]) -> None:
        self.name = name
        self.proc = subprocess.Popen(list(cmd), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                     start_new_session=True, env=child_env())  # fmt: skip
        self.out = Lines(self.proc.stdout)
        self.err = Lines(self.proc.stderr)

    def text(self) -> str:
        return f"--- {self.name} (exit {self.proc.poll()})\n{self.out.text()}\n{self.err.text()}"


class HostSwarm:
    """A swarm over ``star``: router + world on the hub, router + agents on each leaf.

    Parameters
    ----------
    star : Star
    tmp_path : Path
        Run folders: ``hub/`` (the world's), ``leaf<i>/`` (each agent host's logs).
    scenario_args : Sequence[str]
        The scenario options, the same on every host.
    ids : Sequence[Sequence[int]]
        ``ids[i]``: the agents of leaf ``i``.
    hub_args, leaf_args : Sequence[str]
        Further ``launch`` options for the hub and for every leaf.
    """

    def __init__(
        self,
        star: Star,
        tmp_path: Path,
        scenario_args: Sequence[str],
        ids: Sequence[Sequence[int]],
        hub_args: Sequence[str] = (),
        leaf_args: Sequence[str] = (),
    ) -> None:
        self.star = star
        self.swarm = swarm_name()
        self.tmp_path = tmp_path
        self.run_dir = tmp_path / "hub"
        # a short path: a unix socket's name is limited to about 100 bytes
        self._sockdir = tempfile.mkdtemp(prefix="r2o")
        self.observer_endpoint = f"unixsock-stream/{self._sockdir}/hub.sock"
        self.launchers: list[Launcher] = []
        self.watch = StatusWatcher(self.observer_endpoint, self.swarm, open_wait_s=20.0, timeout=2.0)
        common = [sys.executable, "-m", "rd2oc_swarm.cli", "launch", "--swarm", self.swarm, *scenario_args]
        self.hub = self._start("hub", star.hub, [
            *common, "--pieces", "router,world", "--router-config", str(HUB_CONFIG),
            "--listen", f"tcp/0.0.0.0:{PORT}", "--listen", self.observer_endpoint,
            "--out", str(self.run_dir), "--no-plot", *hub_args,
        ])  # fmt: skip
        self.leaves = []
        for i, (link, leaf_ids) in enumerate(zip(star.links, ids)):
            self.leaves.append(self._start(f"leaf{i}", link.leaf, [
                *common, "--pieces", "router,agents", "--ids", ",".join(str(a) for a in leaf_ids),
                "--router-config", str(LEAF_CONFIG), "--listen", f"tcp/127.0.0.1:{PORT}",
                "--router-connect", f"tcp/{link.hub_addr}:{PORT}", "--out", str(tmp_path / f"leaf{i}"), *leaf_args,
            ]))  # fmt: skip

    def _start(self, name: str, ns: str, cmd: list[str]) -> Launcher:
        launcher = Launcher(name, self.star.command(ns, cmd))
        self.launchers.append(launcher)
        return launcher

    # ------------------------------------------------------------ watching
    def text(self) -> str:
        """Every launcher's output and the tails of every log, for failure messages."""
        parts = [x.text() for x in self.launchers]
        for f in sorted(self.tmp_path.glob("*/logs/*.log")):
            parts.append(f"--- {f.parent.parent.name}/{f.name}\n{f.read_text(errors='replace')[-2000:]}")
        return "\n".join(parts)

    def wait_ready(self, timeout: float = 90.0) -> None:
        """Wait for every launcher's ready line."""

        def ready() -> bool:
            for x in self.launchers:
                if x.proc.poll() is not None:
                    raise AssertionError(
                        f"{x.name} exited with {x.proc.returncode} before it was ready:\n{self.text()}"
                    )
            return all(x.out.has(lambda s: s.startswith("swarm ") and " ready: " in s) for x in self.launchers)

        wait_until(ready, timeout, "every host's ready line")

    def wait_exit(self, timeout: float) -> list[int]:
        """Wait for every launcher to exit; their exit codes (hub first)."""
        wait_until(lambda: all(x.proc.poll() is not None for x in self.launchers), timeout,
                   f"every launcher to exit:\n{self.text()}")  # fmt: skip
        return [x.proc.returncode for x in self.launchers]

    def status(self) -> dict[str, Any] | None:
        return self.watch.status()

    def wait_status(self, pred: Callable[[dict[str, Any]], bool], timeout: float, what: str) -> dict[str, Any]:
        def check() -> dict[str, Any] | None:
            if self.hub.proc.poll() is not None:
                raise AssertionError(f"the hub's launcher exited while waiting for {what}:\n{self.text()}")
            s = self.status()
            return s if s is not None and pred(s) else None

        try:
            return wait_until(check, timeout, what, interval=0.1)
        except AssertionError as exc:
            raise AssertionError(f"{exc}; the last status: {self.status()}\n{self.text()}") from None

    def stop(self) -> None:
        """Ask the world to end the run (``rd2oc-swarm stop``)."""
        admin_request(
            self.watch.session, self.swarm, "stop", messages.encode(messages.StopRequest(swarm=self.swarm)), timeout=5.0
        )

    # ------------------------------------------------------------ cleanup
    def close(self) -> list[str]:
        """End every launcher (SIGINT to its group, SIGKILL after 60 s); the ones that had to be killed."""
        self.watch.close()
        for x in self.launchers:
            if x.proc.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(x.proc.pid, signal.SIGINT)
        forced = []
        for x in self.launchers:
            try:
                x.proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                forced.append(x.name)
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(x.proc.pid, signal.SIGKILL)
                x.proc.wait()
        shutil.rmtree(self._sockdir, ignore_errors=True)
        return forced


def agent(status: dict[str, Any], i: int) -> dict[str, Any]:
    """Agent ``i``'s entry in a status reply."""
    return next(a for a in status["agents"] if a["id"] == i)
