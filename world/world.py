"""The world process: the swarm's clock, physics and radio, over Zenoh.

``python -m world --swarm S --out DIR [--scenario NAME | --config FILE] ...``

One zenoh client session. The world

- answers each agent's setup query on ``rd2oc/<S>/world/setup`` (scenario,
  target samples, its ``alpha`` and capacity);
- watches ``rd2oc/<S>/alive/*`` (liveliness, with history): an agent takes
  part in the ticks while its token exists; when the token goes (crash,
  kill, hang past its lease) it is dropped at once, and taken back when the
  token returns;
- runs the ticks (:class:`~world.core.WorldCore` does the arithmetic): per
  tick it publishes each agent's state on ``rd2oc/<S>/agent/<id>/state``,
  collects the controls on ``.../control``, integrates, routes each delta to
  the agents within range, and appends the tick to the run journal;
- serves ``rd2oc/<S>/admin/{status,add,kill,stop}``;
- holds the token ``rd2oc/<S>/world/alive`` (agents watch it);
- at the end writes ``metrics.json``, ``trajectory.npz`` and
  ``trajectories.png`` from the journal, through a child forked before its
  session that has imported what that needs during the ticks, at nice 19,
  and computed most of the W2 metric's ground cost ahead
  (:mod:`world.finalizer`).

Modes
-----
``--lockstep`` (default): a tick waits for every agent taking part, up to
``--tick-timeout`` (1 s, below the agents' 2 s lease): a missing control is ``u = 0``
and a miss. With a seed and no faults, the run reproduces ``simulate``.

``--realtime``: ticks follow the wall clock every ``dt``; the controls that
arrived during a tick are applied at its end, one that arrives after its
tick ended is a miss for that tick and is applied at the next (projected
onto the tangent plane at the agent's new position; its delta goes into the
agent's mirror but is not relayed, docs/swarm.md), and a tick the world
itself could not finish in time (an overrun) shifts the next one.

Every message received is validated (:mod:`rd2oc_swarm.wire.messages`); one that
fails is dropped and counted (``rejected_messages`` in the status). Callbacks
only queue what arrives; all the world's state lives in the main thread.

Signed messages
---------------
With ``--key-file MASTER`` (the swarm's master key, :mod:`rd2oc_swarm.wire.auth`)
every message between the world and agent ``i`` is signed with agent
``i``'s key (docs/protocol.md, "Signed messages"): the world accepts only
setup queries and controls whose MAC verifies with that key, signs every
state and setup reply it sends to ``i``, and counts whatever fails. Agents
it spawns get their own key file (``<run folder>/keys/agent-<i>.key``).
"""

from __future__ import annotations

import contextlib
import os
import queue
import secrets
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from rd2oc_swarm.errors import ConfigError, ProtocolError, Rd2ocError
from rd2oc_swarm.runs.runlog import Journal, JournalWriter, finalize, last_team
from rd2oc_swarm.runtime.events import EventQueue
from rd2oc_swarm.runtime.processes import (
    quiet_gc,
)
from rd2oc_swarm.scenario import Scenario
from rd2oc_swarm.wire import auth, bus, keys, messages

from .children import Children
from .core import Body, Control, Inbox, TickResult, WorldCore
from .faults import Drops
from .finalizer import Finalizer
from .queries import Queries
from .recorder import end_record, header_record, tick_record
from .resume import resume_core

#: Most events (messages, tokens, queries) queued for the main loop; beyond it they are dropped and counted.
EVENT_QUEUE = 100_000
#: Seconds a tick still waits for the control of an agent whose token just went.
LEAVE_GRACE = 0.2


class World(Queries, Children):
    """One run of the world (see the module docstring).

    Parameters
    ----------
    scenario : Scenario
    swarm : str
    run_dir : Path
        An existing empty folder (or one holding only ``logs/``).
    conf : zenoh.Config
        The world's own session configuration (client of the router).
    mode : str
        ``lockstep`` or ``realtime``.
    agent_connect : Sequence[str]
        Endpoints the agents the world spawns connect to.
    zenoh_config : str or None
        Passed on to spawned agents.
    zenoh_set : Sequence[tuple[str, str]]
        Passed on to spawned agents.
    tick_timeout : float
        Lockstep: seconds a tick waits for controls; both modes: for the final tick's.
    start_timeout : float
        Seconds to wait for the scenario's team before tick 0.
    idle_timeout : float
        Seconds without any agent before the run ends.
    figure : bool
        Draw ``trajectories.png`` at the end.
    spawn_agents : bool
        Start agent processes for ``add`` requests.
    keyring : auth.Keyring or None
        The swarm's keys: sign and require signed messages (None: unsigned, the default).
    use_finalizer : bool
        Fork a :class:`~world.finalizer.Finalizer` to write the final files
        (``rd2oc-world`` does; False, the default, writes them in process: a
        process that may hold zenoh sessions of its own must not fork).
    """

    def __init__(
        self,
        scenario: Scenario,
        swarm: str,
        run_dir: Path,
        conf: Any,
        mode: str = "lockstep",
        agent_connect: Sequence[str] = (),
        zenoh_config: str | None = None,
        zenoh_set: Sequence[tuple[str, str]] = (),
        tick_timeout: float = 1.0,
        start_timeout: float = 60.0,
        idle_timeout: float = 60.0,
        figure: bool = True,
        spawn_agents: bool = True,
        keyring: auth.Keyring | None = None,
        use_finalizer: bool = False,
        drops: Drops | None = None,
        resumed: tuple[JournalWriter, Journal] | None = None,
    ) -> None:
        if mode not in messages.MODES:
            raise ConfigError(f"mode: expected one of {list(messages.MODES)}, got {mode!r}")
        self.swarm = keys.validate_swarm(swarm)
        self.resumed = resumed
        self.core = WorldCore(scenario) if resumed is None else resume_core(scenario, resumed[1])
        self.scenario = scenario
        self.run_dir = Path(run_dir)
        self.conf = conf
        self.mode = mode
        self.agent_connect = list(agent_connect)
        self.zenoh_config = zenoh_config
        self.zenoh_set = list(zenoh_set)
        self.tick_timeout = tick_timeout
        self.start_timeout = start_timeout
        self.idle_timeout = idle_timeout
        self.figure = figure
        self.spawn_agents = spawn_agents
        if keyring is not None and keyring.swarm != self.swarm:
            raise ConfigError(f"keyring: made for swarm {keyring.swarm!r}, not {self.swarm!r}")
        self.keyring = keyring
        self.use_finalizer = use_finalizer
        self.drops = drops
        self.run_id = secrets.token_hex(16) if resumed is None else str(resumed[1].header.get("run", ""))
        self._finalizer: Finalizer | None = None
        self._key_files: list[Path] = []
        self.steps = scenario.steps
        self.n = self.core.n
        self.n_samples = int(self.core.samples.shape[0])
        self.events = EventQueue()
        self.rejected = 0
        self.late = 0
        self.overruns = 0
        self.phase = "waiting"
        self.tokens: set[int] = set()
        self.stop_requested: str | None = None
        self.abort = False
        self.orphaned = False  # its parent died: end at once, the journal only
        self.children: dict[int, subprocess.Popen] = {}
        self.publishers: dict[int, Any] = {}
        self.kill_checks: list[tuple[float, int]] = []
        # the tick in flight
        self.awaiting: set[int] = set()
        self.controls: dict[int, Control] = {}
        self.left: set[int] = set()
        self.tick_events: list[dict[str, Any]] = []
        self._late_deltas: dict[int, Any] = {}
        self.leaving: dict[int, float] = {}
        self._sent_at: dict[int, float] = {}  # when each agent's state went out (monotonic s)
        self.latency: dict[int, float] = {}  # state sent -> its on-time control received (s)
        self._reported: set[int] = set()
        self.session: Any = None
        self.journal: JournalWriter | None = None
        self.t_start = time.monotonic()
        self._log_budget = 50

    # ================================================================ logging
    def log(self, text: str) -> None:
        print(f"rd2oc-world[{self.swarm}]: {text}", file=sys.stderr, flush=True)

    def reject(self, what: str, exc: Exception | str) -> None:
        self.rejected += 1
        if self._log_budget > 0 or self.rejected % 1000 == 0:
            self._log_budget -= 1
            self.log(f"rejected {what}: {str(exc)[:200]} (total {self.rejected})")

    @property
    def rejected_messages(self) -> int:
        return self.rejected + self.events.dropped

    # ================================================================ callbacks (zenoh threads)
    def _put(self, event: tuple) -> None:
        self.events.put(event, EVENT_QUEUE)

    def _on_control(self, sample: Any) -> None:
        self._put(("control", str(sample.key_expr), sample.payload.to_bytes(), time.monotonic()))

    def _on_alive(self, sample: Any) -> None:
        import zenoh

        self._put(("alive", str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT))

    def _on_query(self, verb: str):
        def handler(query: Any) -> None:
            self._put(("query", verb, query))

        return handler

    # ================================================================ main
    def run(self) -> int:
        """Run until the last tick, a stop request or a signal; write the run folder.

        Returns
        -------
        int
            0 after a normal end (last tick, stop, first SIGINT/SIGTERM); 1
            after an abort (second signal), when no agent ever joined, when
            the world's parent died (the journal is kept, no final files), or
            when the final files could not be written.
        """
        import zenoh

        if self.resumed is None:
            self.journal = JournalWriter(self.run_dir, header_record(self.core, self.swarm, self.mode, self.run_id))
        else:
            self.journal = self.resumed[0]
            self.log(f"resuming the run in {self.run_dir} at tick {self.core.tick} (run {self.run_id})")
        if self.use_finalizer:
            try:  # forked now, before the session: see world.finalizer
                self._finalizer = Finalizer(self.run_dir, self.figure, close=[self.journal.fileno()])
            except OSError as exc:
                self.log(f"no finalizer process ({exc}): the final files are written here")
        try:
            return self._run(zenoh)
        finally:
            if self._finalizer is not None:
                self._finalizer.close(kill=self.abort)
                self._finalizer = None

    def _run(self, zenoh: Any) -> int:
        code, reason, complete = 1, "error", False
        try:
            with bus.open_session(self.conf, wait_s=10.0) as session:
                self.session = session
                sw = self.swarm
                # keep every declaration referenced: a dropped token or queryable is undeclared
                self._declared = [
                    session.declare_subscriber(keys.control_prefix(sw), self._on_control),
                    session.liveliness().declare_subscriber(keys.alive_prefix(sw), self._on_alive, history=True),
                    session.declare_queryable(keys.setup_key(sw), self._on_query("setup")),
                    *(session.declare_queryable(keys.admin_key(sw, v), self._on_query(v)) for v in keys.ADMIN_VERBS),
                    session.liveliness().declare_token(keys.world_alive_key(sw)),
                ]
                self._zenoh = zenoh
                self.log(f"ready: pid {os.getpid()}, {self.mode}, {self.steps} steps, run folder {self.run_dir}")
                try:
                    if not self._wait_for_team():
                        reason = "no agents"
                        return 1
                    self.phase = "running"
                    quiet_gc()
                    wall_before = (
                        float(self.resumed[1].ticks[-1]["wall"]) if self.resumed and self.resumed[1].ticks else 0.0
                    )
                    self.t_start = time.monotonic() - wall_before
                    reason, complete = self._loop()
                    code = 1 if self.abort else 0
                finally:
                    self.phase = "finished"
                    self._end_children()
                    self._write_end(reason, complete)
        finally:
            self.journal.close()
        if self.orphaned:
            self.log(f"{self.stop_requested}: the journal holds every tick; `rd2oc-swarm plot {self.run_dir}` draws it")
            return 1
        try:
            t0 = time.monotonic()
            metrics, error = None, None
            if self._finalizer is not None:
                metrics, error = self._finalizer.finish(self._extra_metrics())
                self._finalizer = None
                if error is not None:
                    raise Rd2ocError(error)
            if metrics is None:
                metrics = finalize(self.run_dir, self._extra_metrics(), figure=self.figure)
            self.log(f"final files written in {time.monotonic() - t0:.2f} s")
            self.log(
                f"run folder written: {self.run_dir} (coverage {metrics['coverage_progress']:.4f}, "
                f"ticks {metrics['ticks']}, misses {metrics['misses']}, rejected {metrics['rejected_messages']})"
            )
        except Rd2ocError as exc:
            self.log(f"could not write the final files: {exc}")
            return 1
        return code

    def _extra_metrics(self) -> dict[str, Any]:
        return {
            "rejected_messages": self.rejected_messages,
            "late_controls": self.late,
            "overruns": self.overruns,
            "world_pid": os.getpid(),
            "world_cpu_seconds": time.process_time(),
            "consumed_by_agent": {str(b.id): float(b.consumed.sum()) for b in self.core.bodies.values() if b.set_up},
            "dropped_messages": 0 if self.drops is None else self.drops.dropped,
        }

    def _write_end(self, reason: str, complete: bool) -> None:
        assert self.journal is not None
        self.journal.append(
            end_record(self.core, reason, complete, time.monotonic() - self.t_start, self.rejected_messages)
        )

    # ================================================================ event handling
    def pump(self, timeout: float) -> None:
        """Wait up to ``timeout`` seconds for one event, then handle every event queued."""
        try:
            ev = self.events.get(timeout=max(min(timeout, 0.1), 0.0)) if timeout > 0 else self.events.get_nowait()
        except queue.Empty:
            ev = None
        if ev is not None:
            self._handle(ev)
            self.drain()
        self._housekeeping()

    def drain(self) -> None:
        """Handle every event queued now, without waiting."""
        while True:
            try:
                ev = self.events.get_nowait()
            except queue.Empty:
                return
            self._handle(ev)

    def _handle(self, ev: tuple) -> None:
        kind = ev[0]
        if kind == "control" and self.drops is not None and self.phase == "running" and self.drops.drop():
            return
        try:
            if kind == "control":
                self._handle_control(ev[1], ev[2], ev[3] if len(ev) > 3 else None)  # (kind, key, payload, arrived)
            elif kind == "alive":
                self._handle_alive(ev[1], ev[2])
            elif kind == "query":
                self._handle_query(ev[1], ev[2])
        except ProtocolError as exc:
            self.reject(kind, exc)

    def _handle_control(self, key: str, payload: bytes, arrived: float | None = None) -> None:
        agent_id = keys.parse_agent_id(key, self.swarm)
        if not key.endswith("/control"):
            raise ProtocolError(f"key {key!r:.80}: not a control key")
        body = self.core.bodies.get(agent_id)
        if body is None or not body.set_up:
            raise ProtocolError(f"control from agent {agent_id}, which has not asked for its setup")
        if self.keyring is not None:
            _, payload = messages.decode_signed(payload, "control", self.swarm, self.keyring.agent, agent_id)
        msg = messages.decode_control(payload, self.swarm, agent_id, self.n, self.n_samples)
        tick = self.core.tick
        if msg.tick > tick:
            raise ProtocolError(f"control.tick: {msg.tick} is ahead of the world's tick {tick}")
        if body.killed:
            return
        body.pid = msg.pid
        body.done = msg.done
        body.rejected = msg.rejected
        if msg.known is not None:
            body.known = msg.known
        if msg.tick == tick and agent_id in self.awaiting:
            u = np.array(msg.u)
            try:
                self.core.manifold.check_tangent(body.x, u, "u")
            except ValueError as exc:
                raise ProtocolError(f"control.u of agent {agent_id}: {exc}") from None
            self.controls[agent_id] = Control(u, msg.delta, msg.wire, msg.held)
            self.awaiting.discard(agent_id)
            sent = self._sent_at.get(agent_id)
            if arrived is not None and sent is not None:
                self.latency[agent_id] = max(arrived - sent, 0.0)
            self.leaving.pop(agent_id, None)
            return
        self.late += 1
        if self.mode == "realtime" and msg.tick < tick and agent_id not in self.controls:
            u = self.core.manifold.to_tangent(body.x, np.array(msg.u), check=False)
            body.late_u = u
            self._late_deltas[agent_id] = msg.delta

    def _handle_alive(self, key: str, present: bool) -> None:
        agent_id = keys.parse_agent_id(key, self.swarm)
        if "/alive/" not in key:
            raise ProtocolError(f"key {key!r:.80}: not a liveliness key")
        body = self.core.bodies.get(agent_id)
        if present:
            self.tokens.add(agent_id)
            if body is not None and body.set_up and not body.killed and not body.alive:
                body.alive = True
                self.tick_events.append({"event": "back" if body.joined_at is not None else "ready", "id": agent_id})
                self.log(f"agent {agent_id} is {'back' if body.joined_at is not None else 'ready'}")
        else:
            self.tokens.discard(agent_id)
            if body is not None and body.alive:
                body.alive = False
                self.tick_events.append({"event": "leave", "id": agent_id})
                if self.phase != "finishing":
                    self.log(f"agent {agent_id} left (liveliness token gone) at tick {self.core.tick}")
                if agent_id in self.awaiting:
                    # its control may still be queued behind the token's deletion (other callback thread)
                    self.leaving[agent_id] = time.monotonic() + LEAVE_GRACE

    # ---------------------------------------------------------------- queries
    def _handle_query(self, verb: str, query: Any) -> None:
        payload = query.payload.to_bytes() if query.payload is not None else b""
        key = keys.setup_key(self.swarm) if verb == "setup" else keys.admin_key(self.swarm, verb)
        try:
            reply = getattr(self, f"_q_{verb}")(payload)
        except ProtocolError as exc:
            self.reject(f"{verb} query", exc)
            self._reply_err(query, str(exc))
        except ConfigError as exc:
            self._reply_err(query, str(exc))
        else:
            with contextlib.suppress(Exception):
                query.reply(key, reply)
        finally:
            with contextlib.suppress(Exception):
                query.drop()

    def _reply_err(self, query: Any, message: str) -> None:
        with contextlib.suppress(Exception):
            query.reply_err(messages.error_reply(self.swarm, message))

    # ================================================================ ticks
    def _publisher(self, agent_id: int) -> Any:
        pub = self.publishers.get(agent_id)
        if pub is None:
            pub = self.session.declare_publisher(
                keys.state_key(self.swarm, agent_id),
                congestion_control=self._zenoh.CongestionControl.BLOCK,
                reliability=self._zenoh.Reliability.RELIABLE,
            )
            self.publishers[agent_id] = pub
        return pub

    def _state_payload(self, body: Body, tick: int, inbox: Inbox, final: bool) -> bytes:
        payload = messages.encode_state(
            self.swarm,
            body.id,
            tick,
            tick * self.core.dt,
            body.x,
            body.v,
            final,
            inbox.heard,
            inbox.since,
            inbox.delta,
            inbox.kept,
        )
        return self._sign(payload, "state", body.id)

    def _publish_state(self, body: Body, tick: int, inbox: Inbox, final: bool) -> None:
        self._publisher(body.id).put(self._state_payload(body, tick, inbox, final))

    def _wait_for_team(self) -> bool:
        """Wait for the scenario's agents before tick 0 (resumed: those of the last tick); False if none came."""
        team = set(range(self.scenario.agents))
        if self.resumed is not None and self.resumed[1].ticks:
            team = set(last_team(self.resumed[1]))
        deadline = time.monotonic() + self.start_timeout
        while time.monotonic() < deadline and not self.abort and self.stop_requested is None:
            self.pump(0.05)
            if team <= set(self.core.active_ids()):
                return True
        if self.core.active_ids():
            missing = sorted(team - set(self.core.active_ids()))
            self.log(f"starting without agents {missing}: not ready after {self.start_timeout:g} s")
            return True
        self.log(f"no agent joined within {self.start_timeout:g} s")
        return False

    def _begin_tick(self, final: bool) -> list[int]:
        ids = self.core.active_ids()
        inboxes = self.core.open_tick(ids)
        self.awaiting = set(ids)
        self.controls = {}
        self.left = set()
        self.leaving = {}
        self._late_deltas = {}
        self.latency = {}
        sent_at = self._sent_at = {}
        tick = self.core.tick
        if self.mode == "lockstep":
            # each state goes out as soon as it is made: the first agents work while the world makes the others
            for i in ids:
                self._send_state(i, self._state_payload(self.core.bodies[i], tick, inboxes[i], final), final)
                sent_at[i] = time.monotonic()
        else:
            # realtime: every payload first, then the puts, so that every agent gets the same share of the tick
            # (agents woken early would take the CPU from the world still making the others' states)
            payloads = [self._state_payload(self.core.bodies[i], tick, inboxes[i], final) for i in ids]
            for i, payload in zip(ids, payloads):
                self._send_state(i, payload, final)
                sent_at[i] = time.monotonic()
        return ids

    def _send_state(self, agent_id: int, payload: bytes, final: bool) -> None:
        """Publish a state, unless it is too large for any decoder (logged) or the test hook drops it."""
        if len(payload) > messages.MAX_PAYLOAD:
            self.log(f"not sent: the state of tick {self.core.tick} for agent {agent_id} is {len(payload)} bytes, "
                     f"above the {messages.MAX_PAYLOAD}-byte limit")  # fmt: skip
            return
        if self.drops is not None and not final and self.drops.drop():
            return
        self._publisher(agent_id).put(payload)

    def _record(self, result: TickResult) -> None:
        assert self.journal is not None
        events, self.tick_events = self.tick_events, []
        self.journal.append(
            tick_record(
                self.core,
                result,
                events,
                time.monotonic() - self.t_start,
                self.rejected_messages,
                latency=[self.latency.get(i) for i in result.ids],
            )
        )

    def _loop(self) -> tuple[str, bool]:
        """The ticks; returns (reason the run ended, whether it reached its last tick)."""
        idle_since: float | None = None
        tick_start = time.monotonic()
        while True:
            if self.abort:
                return self.stop_requested if self.orphaned else "abort", False
            final = self.core.tick >= self.steps or self.stop_requested is not None
            if final:
                self.phase = "finishing"
            if not self.core.active_ids():
                if final:
                    return (self.stop_requested or "steps"), self.core.tick >= self.steps
                idle_since = idle_since or time.monotonic()
                if time.monotonic() - idle_since > self.idle_timeout:
                    self.log(f"no agent for {self.idle_timeout:g} s: ending the run")
                    return "idle", False
                self.pump(0.05)
                tick_start = time.monotonic()
                continue
            idle_since = None
            ids = self._begin_tick(final)
            if self.mode == "lockstep" or final:
                deadline = time.monotonic() + self.tick_timeout
                while self.awaiting and not self.abort and time.monotonic() < deadline:
                    self.pump(deadline - time.monotonic())
            else:
                tick_end = tick_start + self.core.dt
                while not self.abort and time.monotonic() < tick_end:
                    self.pump(tick_end - time.monotonic())
                now = time.monotonic()
                if now > tick_end + 0.5 * self.core.dt:
                    self.overruns += 1
                    tick_start = now
                else:
                    tick_start = tick_end
            if self.abort:
                return self.stop_requested if self.orphaned else "abort", False
            controls = dict(self.controls)
            missed = None
            if self.mode == "realtime" and not final:
                missed = [i for i in ids if i not in controls and i not in self.left]
                for i in missed:
                    b = self.core.bodies[i]
                    if b.late_u is not None:
                        # the mirror takes the late delta; the neighbours do not (see the module docstring)
                        controls[i] = Control(b.late_u, self._late_deltas.get(i), relay=False)
                for i in ids:
                    self.core.bodies[i].late_u = None
            result = self.core.step(ids, controls, self.left, final=final, missed=missed)
            self._record(result)
            if final:
                return (self.stop_requested or "steps"), self.stop_requested is None
