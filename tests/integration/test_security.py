"""The secure profile end to end: a TLS router with user/password and access control, signed messages.

The certificates come from deploy/secure/make-certs.sh (openssl) into
tmp_path; the router and the clients use the shipped deploy/secure/*.json5
with the paths and passwords of the test set by --zenoh-set. Every wait polls
a status reply, a log line or a sample; every process is ended by pid.
"""

from __future__ import annotations

import contextlib
import json
import queue
import secrets
import subprocess
import sys
from pathlib import Path

import msgpack
import numpy as np
import pytest

from benchmarks.watch import free_tcp_endpoint
from rd2oc_swarm.coverage.delta import Delta, Versions
from rd2oc_swarm.errors import ConfigError
from rd2oc_swarm.runs.records import load_run
from rd2oc_swarm.runtime.admin import AdminError, query_status
from rd2oc_swarm.runtime.processes import python_module, spawn, stop_processes
from rd2oc_swarm.runtime.router import READY_PREFIX
from rd2oc_swarm.scenario import named_scenario
from rd2oc_swarm.sim import run
from rd2oc_swarm.wire import auth, bus, deltas, keys, messages

from .harness import Launched, cli_module, swarm_name, wait_until

pytestmark = pytest.mark.integration

DEPLOY = Path(__file__).resolve().parents[2] / "deploy" / "secure"
USERS = ("world", "agent", "operator")


class SecureRouter:
    """deploy/secure/router.json5 as a real router process, with this test's certificates and users."""

    def __init__(self, tmp_path: Path) -> None:
        self.tls = tmp_path / "tls"
        subprocess.run(
            ["sh", str(DEPLOY / "make-certs.sh"), str(self.tls), "localhost", "127.0.0.1"],
            check=True,
            capture_output=True,
            timeout=60,
        )
        self.passwords = {u: secrets.token_hex(12) for u in USERS}
        users = tmp_path / "users.txt"
        users.write_text("".join(f"{u}:{p}\n" for u, p in self.passwords.items()))
        users.chmod(0o600)
        self.endpoint = "tls/" + free_tcp_endpoint().split("/", 1)[1]
        self.log = tmp_path / "logs" / "router.log"
        self.proc = spawn(python_module(
            "rd2oc_swarm.runtime.router", "--zenoh-config", str(DEPLOY / "router.json5"), "--listen", self.endpoint,
            *self._set("transport/link/tls/root_ca_certificate", self.tls / "ca.pem"),
            *self._set("transport/link/tls/listen_private_key", self.tls / "router.key"),
            *self._set("transport/link/tls/listen_certificate", self.tls / "router.pem"),
            *self._set("transport/auth/usrpwd/dictionary_file", users),
        ), self.log)  # fmt: skip
        self.procs = [self.proc]
        wait_until(self._ready, 30, "the secure router's ready line")

    def _ready(self) -> bool:
        if self.proc.poll() is not None:
            raise AssertionError(f"router exited with {self.proc.returncode}: {self.log.read_text()}")
        return self.log.is_file() and READY_PREFIX.encode() in self.log.read_bytes()

    @staticmethod
    def _set(key: str, value: object) -> list[str]:
        return ["--zenoh-set", f"{key}={json.dumps(str(value) if isinstance(value, Path) else value)}"]

    def client_args(self, user: str | None, password: str | None = None, ca: bool = True) -> list[str]:
        """Options of a world, agent or admin command connecting as ``user`` (its own password by default)."""
        out = ["--zenoh-config", str(DEPLOY / "client.json5"), "--connect", self.endpoint]
        out += self._set("transport/link/tls/root_ca_certificate", self.tls / "ca.pem" if ca else None)
        out += self._set("transport/auth/usrpwd/user", user)
        out += self._set("transport/auth/usrpwd/password", self.passwords.get(user) if password is None else password)
        return out

    def conf(self, user: str | None, password: str | None = None, ca: bool = True, tls: bool = True):
        """A zenoh client configuration as the processes build it from :meth:`client_args`."""
        args = self.client_args(user, password, ca)
        overrides = [bus.parse_override(v) for k, v in zip(args, args[1:]) if k == "--zenoh-set"]
        endpoint = self.endpoint if tls else self.endpoint.replace("tls/", "tcp/")
        if not tls:
            overrides.append(("transport/link/protocols", '["tcp"]'))
        return bus.zenoh_config("client", connect=[endpoint], config_file=DEPLOY / "client.json5", overrides=overrides)

    def start(self, cmd: list[str], log: Path) -> subprocess.Popen:
        proc = spawn(cmd, log)
        self.procs.append(proc)
        return proc

    def close(self) -> None:
        stop_processes([p for p in self.procs if p.poll() is None], timeouts=(10.0, 3.0, 3.0))


@pytest.fixture
def router(tmp_path):
    r = SecureRouter(tmp_path)
    yield r
    r.close()
    assert all(p.poll() is not None for p in r.procs)


def _cannot_open(conf) -> str:
    with pytest.raises(bus.BusError, match="cannot open a zenoh session") as info:
        bus.open_with_retry(conf, wait_s=0.0).close()
    return str(info.value)


@pytest.mark.timeout(60)
def test_a_client_without_credentials_or_the_ca_cannot_open_a_session(router):
    with bus.open_session(router.conf("operator"), wait_s=5.0):
        pass  # the authorised client gets in: the refusals below are the router's, not a dead port
    message = _cannot_open(router.conf(None))
    assert "the CA certificate" in message  # the hint names what to check
    assert "the user and password" in _cannot_open(router.conf("operator", password="wrong"))
    _cannot_open(router.conf("intruder", password="guess"))
    _cannot_open(router.conf("operator", ca=False))  # the router's certificate cannot be checked
    other = router.tls.parent / "other-ca"
    subprocess.run(
        ["sh", str(DEPLOY / "make-certs.sh"), str(other), "localhost", "127.0.0.1"],
        check=True,
        capture_output=True,
        timeout=60,
    )
    trusting_another = router.conf("operator")
    trusting_another.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(other / "ca.pem")))
    _cannot_open(trusting_another)  # a router its CA did not certify
    _cannot_open(router.conf("operator", tls=False))  # clear text to the TLS port
    with pytest.raises(ConfigError, match="a user without a password"):
        bus.zenoh_config("client", overrides=[("transport/auth/usrpwd/user", '"operator"')])
    with pytest.raises(ConfigError, match=r"root_ca_certificate: no such file '/nonexistent/ca.pem'"):
        bus.zenoh_config("client", overrides=[("transport/link/tls/root_ca_certificate", '"/nonexistent/ca.pem"')])
    status = subprocess.run(
        [
            sys.executable,
            "-m",
            "rd2oc_swarm.cli",
            "status",
            "--swarm",
            "s",
            "--timeout",
            "1",
            *router.client_args("operator", password="wrong"),
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert status.returncode == 1 and "cannot open a zenoh session" in status.stderr


@pytest.mark.timeout(60)
def test_the_router_keeps_the_agents_user_off_the_worlds_keys(router):
    sw = swarm_name()
    seen: queue.Queue = queue.Queue()
    with bus.open_session(router.conf("world"), wait_s=5.0) as world, \
            bus.open_session(router.conf("agent"), wait_s=5.0) as agent, \
            bus.open_session(router.conf("operator"), wait_s=5.0) as operator:  # fmt: skip
        declared = [
            world.declare_subscriber(
                f"rd2oc/{sw}/agent/**", lambda s: seen.put((str(s.key_expr), s.payload.to_bytes()))
            )
        ]
        for verb in ("status", "stop"):
            key = keys.admin_key(sw, verb)
            declared.append(world.declare_queryable(key, lambda q, key=key: q.reply(key, b"world")))
        fake = agent.declare_queryable(keys.setup_key(sw), lambda q: q.reply(keys.setup_key(sw), b"fake"))
        probe_key = f"rd2oc/{sw}/agent/0/probe"
        probe = agent.declare_queryable(probe_key, lambda q: q.reply(probe_key, b"probe"))  # allowed, declared after
        tokens = [
            agent.liveliness().declare_token(keys.world_alive_key(sw)),  # denied
            agent.liveliness().declare_token(keys.alive_key(sw, 1)),
        ]  # allowed, declared after

        def answers(session, verb_key) -> list[bytes]:
            return [r.ok.payload.to_bytes() for r in session.get(verb_key, timeout=2.0) if r.ok is not None]

        wait_until(lambda: answers(operator, keys.admin_key(sw, "status")) == [b"world"], 10, "the world's queryable")
        wait_until(lambda: answers(operator, probe_key) == [b"probe"], 10, "the agent's allowed queryable")

        def alive() -> list[str]:
            return sorted(str(r.ok.key_expr) for r in operator.liveliness().get(f"rd2oc/{sw}/**", timeout=2.0) if r.ok)

        assert wait_until(alive, 10, "the agent's allowed token") == [keys.alive_key(sw, 1)]
        assert answers(agent, keys.admin_key(sw, "status")) == [b"world"]
        assert answers(agent, keys.admin_key(sw, "stop")) == []  # denied at the router
        assert answers(operator, keys.admin_key(sw, "stop")) == [b"world"]
        assert answers(operator, keys.setup_key(sw)) == []  # the agents' user cannot pose as the world
        agent.put(keys.state_key(sw, 0), b"forged state")  # denied
        agent.put(keys.control_key(sw, 0), b"marker")  # allowed, and after the state on the same session
        operator.put(keys.state_key(sw, 1), b"operator state")
        got = [seen.get(timeout=10), seen.get(timeout=10)]
        assert sorted(got) == sorted([(keys.control_key(sw, 0), b"marker"), (keys.state_key(sw, 1), b"operator state")])
        assert seen.empty()
        fake.undeclare()
        probe.undeclare()
        for t in tokens:
            t.undeclare()
        for d in declared:
            d.undeclare()


def _agent_key_file(tmp_path: Path, master: Path, swarm: str, i: int) -> Path:
    out = tmp_path / f"agent-{i}.key"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "rd2oc_swarm.cli",
            "keys",
            "agent",
            "--master",
            str(master),
            "--swarm",
            swarm,
            "--id",
            str(i),
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 0, r.stderr
    return out


def _forged_control(swarm: str, i: int, tick: int) -> bytes:
    big = np.array([50.0, -50.0, 0.0])  # were it applied, the agent would leave the simulator's path at once
    return messages.encode_control(swarm, i, tick, big, Delta.empty(), Versions.of({}), done=False, pid=1)


@pytest.mark.timeout(120)
def test_a_signed_mission_over_tls_ends_and_impersonators_are_rejected_and_counted(router, tmp_path):
    sw, steps, team = swarm_name(), 300, 3
    master = tmp_path / "master.key"
    r = subprocess.run(
        [sys.executable, "-m", "rd2oc_swarm.cli", "keys", "new", str(master)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 0, r.stderr
    logs, run_dir = tmp_path / "logs", tmp_path / "run"
    scenario = ["--scenario", "sphere", "--agents", str(team), "--samples", "80", "--steps", str(steps), "--seed", "5"]
    world = router.start(
        python_module(
            "world",
            "--swarm",
            sw,
            "--out",
            str(run_dir),
            *scenario,
            "--tick-timeout",
            "20",
            "--no-plot",
            "--key-file",
            str(master),
            *router.client_args("world"),
        ),
        logs / "world.log",
    )
    agents = [
        router.start(
            python_module(
                "agent",
                "--swarm",
                sw,
                "--id",
                str(i),
                "--key-file",
                str(_agent_key_file(tmp_path, master, sw, i)),
                *router.client_args("agent"),
            ),
            logs / f"agent-{i}.log",
        )
        for i in range(team)
    ]
    key1 = auth.read_agent_key(tmp_path / "agent-1.key", sw, 1)  # what the impersonating agent 1 holds
    states: queue.Queue = queue.Queue()
    forged_controls = forged_states = 0
    # the impersonator is agent 1's user (the router lets it publish controls); the state forger holds the
    # world's zenoh password but not the master key
    with bus.open_session(router.conf("agent"), wait_s=5.0) as imp, \
            bus.open_session(router.conf("world"), wait_s=5.0) as forger:  # fmt: skip
        sub = imp.declare_subscriber(keys.state_key(sw, 0), lambda s: states.put(s.payload.to_bytes()))
        seen_ticks = []
        while len(seen_ticks) < 10:
            env = msgpack.unpackb(states.get(timeout=60), raw=False)  # anyone may read a state: it is not secret
            tick = msgpack.unpackb(env["body"], raw=False)["tick"]
            seen_ticks.append(tick)
            plain = _forged_control(sw, 0, tick)
            imp.put(keys.control_key(sw, 0), plain)  # unsigned
            imp.put(keys.control_key(sw, 0), messages.encode_signed(plain, "control", sw, 0, key1))  # 1's key
            forged_controls += 2
            state = messages.encode_state(
                sw, 1, tick + 1, 0.0, np.array([0.0, 0.0, 1.0]), np.zeros(3), False, [], None, deltas.EMPTY_DELTA
            )
            forger.put(keys.state_key(sw, 1), state)  # unsigned
            forger.put(
                keys.state_key(sw, 1), messages.encode_signed(state, "state", sw, 1, key1[::-1])
            )  # a guessed key
            forged_states += 2
        sub.undeclare()
        with bus.open_session(router.conf("operator"), wait_s=5.0) as op:

            def counted():
                with contextlib.suppress(AdminError):
                    s = query_status(op, sw, timeout=2.0)
                    a1 = next(a for a in s["agents"] if a["id"] == 1)
                    return s if s["rejected_messages"] == forged_controls and a1["rejected"] == forged_states else None
                return None

            status = wait_until(counted, 30, "every forged control and state counted")
    assert status["signed"] is True and status["phase"] == "running" and seen_ticks[0] < seen_ticks[-1]
    assert [a["rejected"] for a in status["agents"]] == [0, forged_states, 0]
    assert world.wait(timeout=60) == 0, (logs / "world.log").read_text()
    for i, a in enumerate(agents):
        assert a.wait(timeout=20) == 0, (logs / f"agent-{i}.log").read_text()
    world_log = (logs / "world.log").read_text()
    assert "the MAC does not verify with agent 0's key" in world_log
    assert "signed control: Object missing required field `body`" in world_log  # the unsigned control
    agent1_log = (logs / "agent-1.log").read_text()
    assert "the MAC does not verify with agent 1's key" in agent1_log and f"final tick {steps}: done" in agent1_log
    metrics, arrays = load_run(run_dir)
    assert metrics["complete"] and metrics["ticks"] == steps + 1 and metrics["misses"] == 0
    assert metrics["rejected_messages"] == forged_controls
    ref = run(named_scenario("sphere").with_overrides(agents=team, samples=80, steps=steps, seed=5))
    np.testing.assert_allclose(arrays["positions"], ref.positions, rtol=0, atol=1e-9)  # no forgery moved anyone


@pytest.mark.timeout(120)
def test_launch_with_a_master_key_gives_each_agent_its_own_key_and_keeps_none(tmp_path):
    master = auth.write_master(tmp_path / "master.key")
    sw = Launched(
        tmp_path,
        "--key-file",
        str(master),
        "--scenario",
        "sphere",
        "--agents",
        "3",
        "--samples",
        "60",
        "--steps",
        "150",
        "--seed",
        "2",
        "--tick-timeout",
        "20",
        "--no-plot",
    )
    try:
        sw.wait_ready()
        files = sorted((sw.run_dir / "keys").iterdir())
        assert [f.name for f in files] == ["agent-0.key", "agent-1.key", "agent-2.key"]
        for i, f in enumerate(files):
            assert f.stat().st_mode & 0o777 == 0o600
            assert auth.read_agent_key(f, sw.swarm, i) == auth.agent_key(auth.read_master(master), sw.swarm, i)
        status = sw.status()
        assert status is not None and status["signed"] is True
        assert sw.wait_exit(90) == 0, sw.err.text() + sw.logs()
    finally:
        assert not sw.close()
    assert not (sw.run_dir / "keys").exists()
    metrics, arrays = load_run(sw.run_dir)
    assert metrics["complete"] and metrics["rejected_messages"] == 0 and metrics["misses"] == 0
    ref = run(named_scenario("sphere").with_overrides(agents=3, samples=60, steps=150, seed=2))
    np.testing.assert_allclose(arrays["positions"], ref.positions, rtol=0, atol=1e-9)
    assert "warning" not in sw.logs()


@pytest.mark.timeout(60)
@pytest.mark.parametrize("bad", ["agent key as master", "missing CA file"])
def test_launch_refuses_a_bad_master_or_tls_file_before_starting_anything(tmp_path, bad):
    if bad == "agent key as master":
        path = auth.write_key_file(tmp_path / "a.key", auth.format_agent_key(bytes(32), "s", 0))
        args, match = ["--key-file", str(path)], "not a master key"
    else:
        conf = tmp_path / "client.json5"
        conf.write_text('{ transport: { link: { tls: { root_ca_certificate: "/nonexistent/ca.pem" } } } }')
        args, match = ["--zenoh-config", str(conf)], "root_ca_certificate: no such file '/nonexistent/ca.pem'"
    r = subprocess.run(
        [sys.executable, "-m", cli_module(), "launch", *args, "--out", str(tmp_path / "run")],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2 and match in r.stderr
    assert not (tmp_path / "run").exists()
