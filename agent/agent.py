"""One agent process: a zenoh session around an unchanged :class:`AgentController`.

``python -m agent --swarm S --id I [--connect EP]``

Start-up, in this order:

1. open a client session (link lease 2 s: a hung agent's token goes in about
   2 s);
2. ask ``rd2oc/<S>/world/setup`` for its setup, retrying until the world
   answers or ``--setup-timeout`` passes (exit code 3);
3. rebuild the scenario (``parse_scenario``) and its manifold, and make the
   controller with the world's samples, weights, ``alpha`` and capacity;
4. subscribe to ``rd2oc/<S>/agent/<I>/state`` and to the world's token
   ``rd2oc/<S>/world/alive``, then declare the token ``rd2oc/<S>/alive/<I>``
   (so when the world sees the token, the agent already listens).

Then every state is handled in the zenoh callback that receives it, in the
simulator's tick order (:mod:`rd2oc_swarm.sim`): merge the inbox, consume at
``x_k`` if ``k > 0``, plan ``u_k`` at ``(x_k, v_k)``, and publish the control
with the outgoing delta and the ledger's report. One thread wakes per tick,
and no hand-over to another thread follows. A state that fails validation
(:mod:`rd2oc_swarm.wire.messages`, a position off the manifold, a velocity
not tangent) or does not move time forward is dropped and counted. On the
final state the agent consumes, answers, and exits 0. The main thread only
waits: for a signal, the final state, or the world's token.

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
zenoh's shared-memory transport off (:data:`rd2oc_swarm.wire.bus.NO_SHM`).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import sys
import threading
import time
from collections.abc import Sequence
from types import SimpleNamespace
from typing import Any

import numpy as np

from rd2oc_swarm.argtypes import seconds
from rd2oc_swarm.control.controller import AgentController
from rd2oc_swarm.coverage.delta import Delta
from rd2oc_swarm.errors import ConfigError, ProtocolError, Rd2ocError
from rd2oc_swarm.runtime.processes import (
    LIFELINE_SIGNAL,
    die_with_parent,
    quiet_gc,
)
from rd2oc_swarm.scenario import parse_scenario
from rd2oc_swarm.wire import auth, bus, keys, messages
from rd2oc_swarm.wire.bus import NO_SHM

EXIT_OK, EXIT_USAGE, EXIT_NO_WORLD, EXIT_REFUSED = 0, 2, 3, 4


class SetupRefused(Rd2ocError, RuntimeError):
    """The world answered the setup query with an error."""


class AgentCore:
    """The agent's method side: state payloads in, control payloads out (no networking).

    Parameters
    ----------
    swarm : str
    agent_id : int
    setup : messages.SetupMsg
        The world's setup reply (validated).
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

    def __init__(
        self, swarm: str, agent_id: int, setup: messages.SetupMsg, pid: int | None = None, key: bytes | None = None
    ) -> None:
        self.swarm = swarm
        self.agent_id = agent_id
        self.key = key
        try:
            samples, beta0 = setup.arrays()
            scenario = parse_scenario(setup.scenario, origin="setup.scenario")
            self.manifold = scenario.build_manifold()
            self.manifold.check_point(samples, "setup.samples")
            target = SimpleNamespace(samples=samples, weights=beta0)
            self.controller = AgentController(
                agent_id, self.manifold, target, setup.alpha, scenario.dt, scenario.horizon, scenario.w_f,
                setup.capacity,
            )  # fmt: skip
            self.controller.incoming(setup.own_row(samples.shape[0]))  # its own past, as the world holds it
        except (ValueError, TypeError) as exc:
            raise ConfigError(f"setup: {exc}") from None
        self.n = self.manifold.ambient_dim
        self.n_samples = int(samples.shape[0])
        self._mass0 = float(np.sum(beta0))
        self.pid = os.getpid() if pid is None else pid
        self.last_tick = -1
        self.rejected = 0
        self.stale = 0
        self.repeated = 0
        self.last_error = ""
        self._last_out: bytes | None = None  # the control that answered last_tick

    def decode(self, payload: bytes) -> messages.State | None:
        """A state that validates and does not go back in time; or None (counted in :attr:`rejected` or :attr:`stale`).

        A state of the tick answered last is returned too (:meth:`handle`
        answers it with the same control); one of a tick not answered, or
        older, is stale.
        """
        try:
            if self.key is not None:
                _, payload = messages.decode_signed(payload, "state", self.swarm, self._key, self.agent_id)
            state = messages.decode_state(payload, self.swarm, self.agent_id, self.n, self.n_samples)
            with np.errstate(over="ignore", invalid="ignore"):  # huge coordinates: refused below, quietly
                self.manifold.check_point(state.x, "state.x")
                self.manifold.check_tangent(state.x, state.v, "state.v")
        except (ProtocolError, ValueError) as exc:
            self.rejected += 1
            self.last_error = str(exc)
            return None
        if state.tick < self.last_tick or (state.tick == self.last_tick and self._last_out is None):
            self.stale += 1
            return None
        self.last_tick = state.tick
        return state

    def _key(self, agent_id: int) -> bytes:
        assert self.key is not None
        return self.key

    def control_payload(self, tick: int, u: np.ndarray, delta: Delta, final: bool) -> bytes:
        """The (unsigned) control of ``tick``: ``u``, this tick's outgoing ``delta`` and the agent's report."""
        c = self.controller
        return messages.encode_control(
            self.swarm, self.agent_id, tick, u, delta, c.held(), done=final or c.done, pid=self.pid,
            rejected=self.rejected, known=max(self._mass0 - c.mass, 0.0),
        )  # fmt: skip

    def handle(self, payload: bytes) -> tuple[bytes | None, bool]:
        """One state in, in the simulator's tick order (:mod:`rd2oc_swarm.sim`); its control out.

        A second state of the tick answered last (a world resumed from its
        journal sends the tick in flight again) gets the same control again,
        byte for byte, counted in :attr:`repeated`.

        Returns
        -------
        control : bytes or None
            The control's payload, signed with this agent's key if it has
            one (None: the state was refused).
        final : bool
            That state was the final one.
        """
        answered = self.last_tick if self._last_out is not None else None
        state = self.decode(payload)
        if state is None:
            return None, False
        if state.tick == answered:
            self.repeated += 1
            return self._last_out, state.final
        c = self.controller
        c.incoming(state.inbox, check=False)  # decode_state checked it
        # decode() checked x (shape (n,), on the manifold) and v (tangent at x): no second check
        if state.tick > 0:
            c.consume(state.x, check=False)
        u = np.zeros(self.n) if state.final else c.plan(state.x, state.v, check=False).u
        out = self.control_payload(state.tick, u, c.outgoing(state.since, state.kept), bool(state.final))
        if self.key is not None:
            out = messages.encode_signed(out, "control", self.swarm, self.agent_id, self.key)
        self._last_out = out
        return out, state.final


# ==================================================================== process
class AgentProcess:
    """The zenoh side of one agent (see the module docstring)."""

    def __init__(
        self, swarm: str, agent_id: int, conf: Any, setup_timeout: float, world_timeout: float, key: bytes | None = None
    ) -> None:
        self.swarm = swarm
        self.agent_id = agent_id
        self.key = key
        self.conf = conf
        self.setup_timeout = setup_timeout
        self.world_timeout = world_timeout
        self.stop_signal: int | None = None
        self.wake = threading.Event()  # something for the main thread: a signal, the final state, the world's token
        self._lock = threading.Lock()
        self._core: AgentCore | None = None
        self._pub: Any = None
        self._final_tick: int | None = None
        self._world: list[bool] = []  # the world's token, as it came and went
        self._logged_rejects = 0
        self.run_id = ""  # the run of the first setup reply

    def log(self, text: str) -> None:
        print(f"rd2oc-agent[{self.swarm}/{self.agent_id}]: {text}", file=sys.stderr, flush=True)

    def query_setup(self, session: Any, deadline: float) -> messages.SetupMsg | None:
        """Ask the world for this agent's setup until it answers or ``deadline`` (monotonic) passes.

        Raises
        ------
        SetupRefused
            The world answered with an error.
        """
        request = messages.encode(messages.SetupRequest(swarm=self.swarm, id=self.agent_id, run=self.run_id))
        if self.key is not None:
            request = messages.encode_signed(request, "setup-request", self.swarm, self.agent_id, self.key)
        key = keys.setup_key(self.swarm)
        while time.monotonic() < deadline and self.stop_signal is None:
            timeout = max(0.1, min(1.0, deadline - time.monotonic()))
            for reply in session.get(key, payload=request, timeout=timeout):
                if reply.ok is not None:
                    try:
                        raw = reply.ok.payload.to_bytes()
                        if self.key is not None:
                            _, raw = messages.decode_signed(raw, "setup", self.swarm, lambda i: self.key, self.agent_id)
                        return messages.decode_setup(raw, self.swarm, self.agent_id)
                    except ProtocolError as exc:
                        self.log(f"rejected setup reply: {exc}")
                        continue
                raw = reply.err.payload.to_bytes()
                try:
                    message = messages.decode(raw, messages.ErrorReply, self.swarm, "error").error
                except ProtocolError:
                    message = raw[:200].decode(errors="replace")
                raise SetupRefused(message)
            if time.monotonic() < deadline:
                time.sleep(0.1)
        return None

    # ---------------------------------------------------------------- callbacks (zenoh threads)
    def _on_state(self, sample: Any) -> None:
        """Each state is handled where it arrives: decode, Stage C, B, A, the control out (one wake-up a tick)."""
        with self._lock:
            core = self._core
            if core is None or self._final_tick is not None:
                return
            before = core.rejected
            control, final = core.handle(sample.payload.to_bytes())
            if control is not None:
                if len(control) > messages.MAX_PAYLOAD:
                    self.log(f"not sent: the control of tick {core.last_tick} is {len(control)} bytes, above the "
                             f"{messages.MAX_PAYLOAD}-byte limit")  # fmt: skip
                else:
                    self._pub.put(control)
                if final:
                    self._final_tick = core.last_tick
                    self.wake.set()
            if core.rejected > before:
                self._log_reject(core)

    def _on_world(self, sample: Any) -> None:
        import zenoh

        with self._lock:
            self._world.append(sample.kind == zenoh.SampleKind.PUT)
        self.wake.set()

    # ---------------------------------------------------------------- main thread
    def run(self) -> int:
        import zenoh

        deadline = time.monotonic() + self.setup_timeout
        with bus.open_session(self.conf, wait_s=self.setup_timeout) as session:
            sw, me = self.swarm, self.agent_id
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
            self.run_id = setup.run
            self._pub = session.declare_publisher(
                keys.control_key(sw, me),
                congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE,
            )
            self._core = core
            # keep every declaration referenced: a dropped token or subscriber is undeclared. The state
            # subscriber comes before the token: when the world sees the token, the agent already listens.
            declared = [
                session.declare_subscriber(keys.state_key(sw, me), self._on_state),
                session.liveliness().declare_subscriber(keys.world_alive_key(sw), self._on_world, history=True),
                session.liveliness().declare_token(keys.alive_key(sw, me)),
            ]
            quiet_gc()
            self.log(f"ready: pid {os.getpid()}, joins at tick {setup.tick}, alpha {setup.alpha:.6g}")
            try:
                return self._loop(session, core)
            finally:
                with self._lock:
                    self._core = None  # a state arriving now is dropped
                for d in declared:
                    with contextlib.suppress(Exception):
                        d.undeclare()

    def _loop(self, session: Any, core: AgentCore) -> int:
        world_gone_since: float | None = None
        tick_when_gone = -1
        while self.stop_signal is None:
            self.wake.wait(0.2)
            self.wake.clear()
            if self._final_tick is not None:
                own = float(core.controller.ledger.consumed(self.agent_id).sum())
                self.log(f"final tick {self._final_tick}: done (cpu {time.process_time():.2f} s, consumed {own!r})")
                return EXIT_OK
            with self._lock:
                changes, self._world = self._world, []
            for present in changes:
                if not present:
                    if world_gone_since is None:
                        world_gone_since = time.monotonic()
                        tick_when_gone = core.last_tick
                        self.log(
                            f"the world's token is gone at tick {core.last_tick}; waiting up to {self.world_timeout:g} s"
                        )
                elif world_gone_since is not None:
                    world_gone_since = None
                    if not self._same_run(session, tick_when_gone):
                        return EXIT_OK
            if world_gone_since is not None and time.monotonic() - world_gone_since > self.world_timeout:
                self.log(f"no world for {self.world_timeout:g} s: exiting")
                return EXIT_OK
        self.log(f"{signal.Signals(self.stop_signal).name}: exiting at tick {core.last_tick}")
        return EXIT_OK

    def _same_run(self, session: Any, tick_when_gone: int) -> bool:
        """After the world's token came back: is it still this run (its tick not behind ``tick_when_gone``)?

        ``tick_when_gone`` is the last tick handled when the token went: states
        the callback handles while the setup query waits (a world that is back
        sends them) must not make the world's answer look behind.
        """
        try:
            setup = self.query_setup(session, time.monotonic() + self.world_timeout)
        except SetupRefused as exc:
            self.log(f"the world that came back refused this agent: {exc}")
            return False
        if setup is None or setup.tick < tick_when_gone:
            self.log("a world came back, but not this run's: exiting")
            return False
        self.log(f"the world is back at tick {setup.tick}: going on")
        return True

    def _log_reject(self, core: AgentCore) -> None:
        self._logged_rejects += 1
        if self._logged_rejects <= 20 or self._logged_rejects % 1000 == 0:
            self.log(f"rejected a state message ({core.rejected} so far): {core.last_error[:200]}")


# ==================================================================== command line
def _agent_id(text: str) -> int:
    try:
        return keys.validate_agent_id(int(text), "--id")
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected an integer in [0, {keys.MAX_AGENT_ID}], got {text!r}") from exc


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="rd2oc-agent", description="One agent of a distributed R-D2OC swarm.")
    p.add_argument("--swarm", default="default", help="swarm name, [A-Za-z0-9_-]{1,64} (default: default)")
    p.add_argument("--id", type=_agent_id, required=True, help="agent id, a non-negative integer")
    p.add_argument(
        "--setup-timeout",
        type=seconds,
        default=30.0,
        metavar="S",
        help="seconds to wait for the world's setup (default 30)",
    )
    p.add_argument(
        "--world-timeout",
        type=seconds,
        default=10.0,
        metavar="S",
        help="seconds to wait for a world that went away before exiting (default 10)",
    )
    p.add_argument(
        "--lease-ms",
        type=int,
        default=bus.AGENT_LEASE_MS,
        metavar="MS",
        help=f"link lease, ms: a hung agent is dropped after about this long (default {bus.AGENT_LEASE_MS})",
    )
    p.add_argument(
        "--key-file",
        metavar="FILE",
        default=None,
        help="this agent's key (rd2oc-swarm keys agent ...): sign controls, accept only signed states "
        "(default: unsigned)",
    )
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
            key = auth.read_agent_key(
                args.key_file,
                args.swarm,
                args.id,
                warn=lambda text: print(f"rd2oc-agent: warning: {text}", file=sys.stderr),
            )
    except (Rd2ocError, ValueError) as exc:
        print(f"rd2oc-agent: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    proc = AgentProcess(args.swarm, args.id, conf, args.setup_timeout, args.world_timeout, key)

    def on_signal(signum: int, frame: object) -> None:
        proc.stop_signal = signum
        proc.wake.set()

    for s in (signal.SIGINT, signal.SIGTERM, LIFELINE_SIGNAL):
        signal.signal(s, on_signal)
    try:
        return proc.run()
    except bus.BusError as exc:
        print(f"rd2oc-agent: error: {exc}", file=sys.stderr)
        return EXIT_NO_WORLD
