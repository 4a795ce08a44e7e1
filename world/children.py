"""The agent processes a world starts (for ``add`` requests) and removes (``kill``), and its checks on them.

:class:`Children` is a part of :class:`world.world.World`, like
:class:`world.queries.Queries`: its methods read and change the world's state.
"""

from __future__ import annotations

import contextlib
import os
import signal
import time
from typing import TYPE_CHECKING

from rd2oc_swarm.runtime.processes import agent_command, pid_runs, signal_group, spawn, stop_processes, wait_all

from .core import NOTHING_HEARD, Body

if TYPE_CHECKING:
    from .world import World

#: Seconds an agent process gets to end after the world's last tick before it is signalled.
CHILD_GRACE = 3.0


class Children:
    """The world's agent processes (see the module docstring)."""

    def _spawn_agent(self: World, agent_id: int) -> None:
        extra: list[str] = []
        if self.keyring is not None:
            key_file = self.keyring.write_agent_file(self.run_dir / "keys" / f"agent-{agent_id}.key", agent_id)
            self._key_files.append(key_file)
            extra = ["--key-file", str(key_file)]
        cmd = agent_command(
            self.swarm,
            agent_id,
            self.agent_connect,
            self.zenoh_config,
            self.zenoh_set,
            extra,
        )
        proc = spawn(cmd, self.run_dir / "logs" / f"agent-{agent_id}.log")
        self.children[agent_id] = proc
        self.core.bodies[agent_id].pid = proc.pid

    def _kill(self: World, body: Body) -> None:
        """Remove an agent for good: tell it to finish (a final state), signal it if it does not go."""
        body.killed = True
        self.tick_events.append({"event": "kill", "id": body.id})
        if body.id in self.awaiting:
            self.awaiting.discard(body.id)
            self.left.add(body.id)
        if body.alive:
            self._publish_state(body, self.core.tick, NOTHING_HEARD, final=True)
        body.alive = False
        self.kill_checks.append((time.monotonic() + self.tick_timeout, body.id))
        self.log(f"kill: agent {body.id}")

    def _housekeeping(self: World) -> None:
        if self.leaving:
            now = time.monotonic()
            for i in [i for i, t in self.leaving.items() if t <= now]:
                del self.leaving[i]
                if i in self.awaiting:
                    self.awaiting.discard(i)
                    self.left.add(i)
        if self.kill_checks:
            now = time.monotonic()
            due = [c for c in self.kill_checks if c[0] <= now]
            self.kill_checks = [c for c in self.kill_checks if c[0] > now]
            for _, i in due:
                if i not in self.tokens:
                    continue
                proc = self.children.get(i)
                if proc is not None:
                    signal_group(proc, signal.SIGTERM)
                elif pid_runs(self.core.bodies[i].pid, "agent", "--id", str(i)):
                    with contextlib.suppress(OSError):
                        os.kill(self.core.bodies[i].pid, signal.SIGTERM)
        for i, proc in self.children.items():
            if proc.returncode is None and proc.poll() is not None and i not in self._reported:
                self._reported.add(i)
                if proc.returncode != 0:
                    self.log(f"agent {i} (pid {proc.pid}) crashed: exit code {proc.returncode}; not restarted")

    def _end_children(self: World) -> None:
        live = [p for p in self.children.values() if p.poll() is None]
        if live and (self.orphaned or not wait_all(live, CHILD_GRACE)):
            stop_processes(live, timeouts=(0.5, 0.5, 0.5)) if self.orphaned else stop_processes(live)
        for path in self._key_files:  # the run folder keeps no key once its agents are gone
            path.unlink(missing_ok=True)
        if self._key_files:
            with contextlib.suppress(OSError):  # not empty: the launcher's agents' keys, which it removes
                (self.run_dir / "keys").rmdir()
