"""One agent process: a zenoh session around an unchanged :class:`AgentController`.

``python -m agent --swarm S --id I [--connect EP]``

Start-up, in this order (so that when the world sees the agent's token, the
agent already listens for its states):

1. open a client session (link lease 2 s: a hung agent's token goes in about
   2 s); subscribe to ``rd2oc/<S>/agent/<I>/state`` and to the world's token
   ``rd2oc/<S>/world/alive``;
2. ask ``rd2oc/<S>/world/setup`` for its setup, retrying until the world
   answers or ``--setup-timeout`` passes (exit code 3);
3. rebuild the scenario (``parse_scenario``) and its manifold, and make the
   controller with the world's samples, weights, ``alpha`` and capacity;
4. declare the token ``rd2oc/<S>/alive/<I>``.

Then, for every state (in the simulator's tick order, :mod:`rd2oc_swarm.sim`):
merge the inbox's deltas (increasing sender id), consume at ``x_k`` if
``k > 0``, plan ``u_k`` at ``(x_k, v_k)``, and publish the control with its
outgoing delta. States that queued up while the agent was busy (or stopped)
are merged in order and only the newest is planned for. A state that fails
validation (:mod:`rd2oc_swarm.wire.protocol`, a position off the manifold, a
velocity not tangent) or does not move time forward is dropped and counted.
On the final state the agent consumes, answers, and exits 0.

With ``--key-file FILE`` (its own key, or the swarm's master with a warning;
:mod:`rd2oc_swarm.wire.auth`) the agent signs its setup query and its controls,
and accepts only states and setup replies signed with its key; every
control reports how many states it rejected (``rejected``).

The world gone
--------------
If the world's token disappears the agent waits: if it comes back within
``--world-timeout`` seconds (a world that hung and resumed) the agent asks
its setup again and goes on when the world is still at or past the agent's
last tick; a world at an earlier tick is a new run, and the agent exits 0.
After ``--world-timeout`` seconds without a world it exits 0.

Exit codes: 0 finished (final tick, SIGINT/SIGTERM, world gone); 2 bad
arguments or an unusable setup; 3 no world answered; 4 the world refused
the id (killed in this run).

This module imports neither scipy, matplotlib nor POT, and the agent turns
zenoh's shared-memory transport off (:data:`rd2oc_swarm.wire.bus.NO_SHM`): the agent's memory
budget is about 60 MB.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import queue
import signal
import sys
import time
from collections.abc import Sequence
from types import SimpleNamespace
from typing import Any

import numpy as np

from rd2oc_swarm.argtypes import niceness
from rd2oc_swarm.control.rd2oc import AgentController
from rd2oc_swarm.coverage.inbox import Inbox
from rd2oc_swarm.errors import ConfigError, ProtocolError, Rd2ocError
from rd2oc_swarm.runtime.events import EventQueue
from rd2oc_swarm.runtime.processes import die_with_parent, lower_priority, quiet_gc
from rd2oc_swarm.scenario import parse_scenario
from rd2oc_swarm.wire import auth, bus, keys, protocol
from rd2oc_swarm.wire.bus import NO_SHM

#: Most state messages queued; beyond it new ones are dropped and counted.
STATE_QUEUE = 10_000

EXIT_OK, EXIT_USAGE, EXIT_NO_WORLD, EXIT_REFUSED = 0, 2, 3, 4


class SetupRefused(Rd2ocError, RuntimeError):
    """The world answered the setup query with an error."""


class AgentCore:
    """The agent's method side: states in, controls out (no networking).

    Parameters
    ----------
    swarm : str
    agent_id : int
    setup : protocol.SetupMsg
        The world's setup reply.
    pid : int
        Reported in every control (default: this process's).
    key : bytes or None
        This agent's key: accept only states signed with it, sign controls
        (None: unsigned).

    Raises
    ------
    ConfigError
        If the setup's scenario does not validate or the controller refuses
        its parameters.
    """

    def __init__(self, swarm: str, agent_id: int, setup: protocol.SetupMsg, pid: int | None = None,
                 key: bytes | None = None) -> None:
        self.swarm = swarm
        self.agent_id = agent_id
        self.key = key
        try:
            scenario = parse_scenario(setup.scenario, origin="setup.scenario")
            self.manifold = scenario.build_manifold()
            self.manifold.check_point(setup.samples, "setup.samples")
            target = SimpleNamespace(samples=setup.samples, weights=setup.beta0)
            self.controller = AgentController(
                agent_id, self.manifold, target, setup.alpha, scenario.dt, scenario.horizon, scenario.w_f,
                setup.capacity,
            )  # fmt: skip
        except (ValueError, TypeError) as exc:
            raise ConfigError(f"setup: {exc}") from None
        self.n = self.manifold.ambient_dim
        self.n_samples = int(setup.samples.shape[0])
        self._mass0 = float(np.sum(setup.beta0))
        self.pid = os.getpid() if pid is None else pid
        self.last_tick = -1
        self.rejected = 0
        self.stale = 0
        self.last_error = ""

    def decode(self, payload: bytes) -> tuple[protocol.StateMsg, Inbox] | None:
        """A state that validates and moves time forward, with its inbox kept flat; or None (counted)."""
        try:
            if self.key is not None:
                _, payload = protocol.decode_signed(payload, "state", self.swarm, self._key, self.agent_id)
            msg, inbox = protocol.decode_state_flat(payload, self.swarm, self.agent_id, self.n, self.n_samples)
            with np.errstate(over="ignore", invalid="ignore"):  # huge coordinates: refused below, quietly
                self.manifold.check_point(msg.x, "state.x")
                self.manifold.check_tangent(msg.x, msg.v, "state.v")
        except (ProtocolError, ValueError) as exc:
            self.rejected += 1
            self.last_error = str(exc)
            return None
        if msg.tick <= self.last_tick:
            self.stale += 1
            return None
        self.last_tick = msg.tick
        return msg, inbox

    def _key(self, agent_id: int) -> bytes:
        assert self.key is not None
        return self.key

    def encode(self, control: protocol.ControlMsg) -> bytes:
        """A control's payload, signed with this agent's key if it has one."""
        payload = protocol.encode_control(control)
        if self.key is None:
            return payload
        return protocol.encode_signed(payload, "control", self.swarm, self.agent_id, self.key)

    def handle(self, payloads: Sequence[bytes]) -> tuple[protocol.ControlMsg | None, bool]:
        """Process the states received since the last call (oldest first).

        Returns
        -------
        control : ControlMsg or None
            The answer to the newest valid state (None if none was valid).
        final : bool
            That state was the final one.
        """
        decoded = [m for m in (self.decode(p) for p in payloads) if m is not None]
        if not decoded:
            return None, False
        c = self.controller
        # oldest first; each sender's newest delta is what its versions are read from
        c.incoming_inboxes([inbox for _, inbox in decoded])
        newest = decoded[-1][0]
        # decode() checked x (shape (n,), on the manifold) and v (tangent at x): no second check
        if newest.tick > 0:
            c.consume(newest.x, check=False)
        u = np.zeros(self.n) if newest.final else c.plan(newest.x, newest.v, check=False).u
        delta = c.outgoing()
        # its own values, valid by construction (the world validates what arrives)
        msg = protocol.trusted(
            protocol.ControlMsg, swarm=self.swarm, id=self.agent_id, tick=newest.tick, u=u, delta=delta,
            done=bool(newest.final or c.done), pid=self.pid, rejected=self.rejected,
            known=max(self._mass0 - float(c.ledger.belief_view.sum()), 0.0),
        )  # fmt: skip
        return msg, newest.final


# ==================================================================== process
class AgentProcess:
    """The zenoh side of one agent (see the module docstring)."""

    def __init__(self, swarm: str, agent_id: int, conf: Any, setup_timeout: float, world_timeout: float,
                 key: bytes | None = None) -> None:
        self.swarm = swarm
        self.agent_id = agent_id
        self.key = key
        self.conf = conf
        self.setup_timeout = setup_timeout
        self.world_timeout = world_timeout
        self.events = EventQueue()
        self.stop_signal: int | None = None
        self._logged_rejects = 0

    def log(self, text: str) -> None:
        print(f"rd2oc-agent[{self.swarm}/{self.agent_id}]: {text}", file=sys.stderr, flush=True)

    @property
    def dropped(self) -> int:
        """Events dropped because :data:`STATE_QUEUE` were queued already."""
        return self.events.dropped

    def _put(self, event: tuple) -> None:
        self.events.put(event, STATE_QUEUE)

    def query_setup(self, session: Any, deadline: float) -> protocol.SetupMsg | None:
        """Ask the world for this agent's setup until it answers or ``deadline`` (monotonic) passes.

        Raises
        ------
        SetupRefused
            The world answered with an error.
        """
        request = protocol.encode_setup_request(self.swarm, self.agent_id)
        if self.key is not None:
            request = protocol.encode_signed(request, "setup-request", self.swarm, self.agent_id, self.key)
        key = keys.setup_key(self.swarm)
        while time.monotonic() < deadline and self.stop_signal is None:
            timeout = max(0.1, min(1.0, deadline - time.monotonic()))
            for reply in session.get(key, payload=request, timeout=timeout):
                if reply.ok is not None:
                    try:
                        raw = reply.ok.payload.to_bytes()
                        if self.key is not None:
                            _, raw = protocol.decode_signed(raw, "setup", self.swarm, lambda i: self.key, self.agent_id)
                        return protocol.decode_setup(raw, self.swarm, self.agent_id)
                    except ProtocolError as exc:
                        self.log(f"rejected setup reply: {exc}")
                        continue
                raw = reply.err.payload.to_bytes()
                try:
                    message = protocol.decode_error(raw, self.swarm)
                except ProtocolError:
                    message = raw[:200].decode(errors="replace")
                raise SetupRefused(message)
            if time.monotonic() < deadline:
                time.sleep(0.1)
        return None

    def run(self) -> int:
        import zenoh

        deadline = time.monotonic() + self.setup_timeout
        with bus.open_session(self.conf, wait_s=self.setup_timeout) as session:
            sw, me = self.swarm, self.agent_id
            # keep every declaration referenced: a dropped token or subscriber is undeclared
            declared = [
                session.declare_subscriber(keys.state_key(sw, me), lambda s: self._put(("state", s.payload.to_bytes()))),
                session.liveliness().declare_subscriber(
                    keys.world_alive_key(sw), lambda s: self._put(("world", s.kind == zenoh.SampleKind.PUT)), history=True
                ),
            ]
            try:
                setup = self.query_setup(session, deadline)
            except SetupRefused as exc:
                self.log(f"the world refused this agent: {exc}")
                return EXIT_REFUSED
            if setup is None:
                if self.stop_signal is not None:
                    return EXIT_OK
                self.log(f"no world of swarm {sw!r} answered within {self.setup_timeout:g} s")
                return EXIT_NO_WORLD
            try:
                core = AgentCore(sw, me, setup, key=self.key)
            except ConfigError as exc:
                self.log(f"unusable setup: {exc}")
                return EXIT_USAGE
            pub = session.declare_publisher(
                keys.control_key(sw, me),
                congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE,
            )
            declared.append(session.liveliness().declare_token(keys.alive_key(sw, me)))
            quiet_gc()
            self.log(f"ready: pid {os.getpid()}, joins at tick {setup.tick}, alpha {setup.alpha:.6g}")
            try:
                return self._loop(session, core, pub)
            finally:
                declared.clear()

    def _loop(self, session: Any, core: AgentCore, pub: Any) -> int:
        world_gone_since: float | None = None
        while self.stop_signal is None:
            try:
                batch = [self.events.get(timeout=0.2)]
            except queue.Empty:
                batch = []
            with contextlib.suppress(queue.Empty):
                while True:
                    batch.append(self.events.get_nowait())
            states = [e[1] for e in batch if e[0] == "state"]
            for e in batch:
                if e[0] != "world":
                    continue
                if not e[1]:
                    if world_gone_since is None:
                        world_gone_since = time.monotonic()
                        self.log(f"the world's token is gone at tick {core.last_tick}; waiting up to {self.world_timeout:g} s")
                elif world_gone_since is not None:
                    world_gone_since = None
                    if not self._same_run(session, core):
                        return EXIT_OK
            if states:
                before = core.rejected
                control, final = core.handle(states)
                if core.rejected > before:
                    self._log_reject(core)
                if control is not None:
                    pub.put(core.encode(control))
                    if final:
                        self.log(f"final tick {control.tick}: done (cpu {time.process_time():.2f} s)")
                        return EXIT_OK
            if world_gone_since is not None and time.monotonic() - world_gone_since > self.world_timeout:
                self.log(f"no world for {self.world_timeout:g} s: exiting")
                return EXIT_OK
        self.log(f"{signal.Signals(self.stop_signal).name}: exiting at tick {core.last_tick}")
        return EXIT_OK

    def _same_run(self, session: Any, core: AgentCore) -> bool:
        """After the world's token came back: is it still this run (its tick not behind ours)?"""
        try:
            setup = self.query_setup(session, time.monotonic() + self.world_timeout)
        except SetupRefused as exc:
            self.log(f"the world that came back refused this agent: {exc}")
            return False
        if setup is None or setup.tick < core.last_tick:
            self.log("a world came back, but not this run's: exiting")
            return False
        self.log(f"the world is back at tick {setup.tick}: going on")
        return True

    def _log_reject(self, core: AgentCore) -> None:
        self._logged_rejects += 1
        if self._logged_rejects <= 20 or self._logged_rejects % 1000 == 0:
            self.log(f"rejected a state message ({core.rejected} so far): {core.last_error[:200]}")


# ==================================================================== command line
def _seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seconds, got {text!r}") from None
    if not 0 < value < float("inf"):
        raise argparse.ArgumentTypeError(f"expected a positive number of seconds, got {text!r}")
    return value


def _agent_id(text: str) -> int:
    try:
        return keys.validate_agent_id(int(text), "--id")
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected an integer in [0, {keys.MAX_AGENT_ID}], got {text!r}") from exc


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="rd2oc-agent", description="One agent of a distributed R-D2OC swarm.")
    p.add_argument("--swarm", default="default", help="swarm name, [A-Za-z0-9_-]{1,64} (default: default)")
    p.add_argument("--id", type=_agent_id, required=True, help="agent id, a non-negative integer")
    p.add_argument("--setup-timeout", type=_seconds, default=30.0, metavar="S",
                   help="seconds to wait for the world's setup (default 30)")
    p.add_argument("--world-timeout", type=_seconds, default=10.0, metavar="S",
                   help="seconds to wait for a world that went away before exiting (default 10)")
    p.add_argument("--nice", type=niceness, default=0, metavar="N",
                   help="add N (0-19) to this process's nice value: on a host it shares with the world, "
                        "the world (the clock) then gets the CPU first (default 0; launch passes its --agent-nice)")
    p.add_argument("--lease-ms", type=int, default=bus.AGENT_LEASE_MS, metavar="MS",
                   help=f"link lease, ms: a hung agent is dropped after about this long (default {bus.AGENT_LEASE_MS})")
    p.add_argument("--key-file", metavar="FILE", default=None,
                   help="this agent's key (rd2oc-swarm keys agent ...): sign controls, accept only signed states "
                        "(default: unsigned)")
    bus.add_zenoh_arguments(p)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``python -m agent`` / ``rd2oc-agent``; returns the exit code."""
    die_with_parent()
    args = build_parser().parse_args(argv)
    args.zenoh_set = [*NO_SHM, *(args.zenoh_set or ())]  # the user's --zenoh-set comes last and wins
    try:
        keys.validate_swarm(args.swarm, "--swarm")
        conf = bus.config_from_args(args, "client", lease_ms=args.lease_ms)
        key = None
        if args.key_file is not None:
            key = auth.read_agent_key(args.key_file, args.swarm, args.id,
                                      warn=lambda text: print(f"rd2oc-agent: warning: {text}", file=sys.stderr))
    except (Rd2ocError, ValueError) as exc:
        print(f"rd2oc-agent: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    if args.nice:
        lower_priority(args.nice)
    proc = AgentProcess(args.swarm, args.id, conf, args.setup_timeout, args.world_timeout, key)

    def on_signal(signum: int, frame: object) -> None:
        proc.stop_signal = signum

    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, on_signal)
    try:
        return proc.run()
    except bus.BusError as exc:
        print(f"rd2oc-agent: error: {exc}", file=sys.stderr)
        return EXIT_NO_WORLD
