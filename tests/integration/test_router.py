"""The router as a real process: ready line, two clients talking through it, clean exit on SIGTERM."""

from __future__ import annotations

import os
import queue
import re
import signal
import subprocess
import sys
import threading
import time

import pytest
import zenoh

from rd2oc_swarm.runtime.router import READY_PREFIX
from rd2oc_swarm.wire.bus import open_session, zenoh_config

READY_TIMEOUT_S = 20.0
MESSAGE_TIMEOUT_S = 10.0


def start_router(*args: str) -> tuple[subprocess.Popen, queue.Queue]:
    """Start ``python -m rd2oc_swarm.runtime.router`` in its own process group; its stdout lines go to a queue."""
    env = {k: v for k, v in os.environ.items() if k != "RUST_LOG"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "rd2oc_swarm.runtime.router", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        start_new_session=True,
    )
    lines: queue.Queue = queue.Queue()

    def pump() -> None:
        for line in proc.stdout:  # type: ignore[union-attr]
            lines.put(line)
        lines.put(None)

    threading.Thread(target=pump, daemon=True).start()
    return proc, lines


def wait_ready(proc: subprocess.Popen, lines: queue.Queue) -> list[str]:
    """The endpoints of the router's ready line, waiting at most READY_TIMEOUT_S."""
    deadline = time.monotonic() + READY_TIMEOUT_S
    while (left := deadline - time.monotonic()) > 0:
        try:
            line = lines.get(timeout=left)
        except queue.Empty:
            break
        if line is None:
            pytest.fail(f"router exited before it was ready (rc={proc.wait()}): {proc.stderr.read()}")  # type: ignore[union-attr]
        if line.startswith(READY_PREFIX):
            return line[len(READY_PREFIX) :].split()
    pytest.fail(f"no ready line from the router within {READY_TIMEOUT_S} s")


def stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        proc.wait(timeout=10)


@pytest.mark.integration
@pytest.mark.timeout(60)
def test_two_clients_talk_through_the_router_and_it_exits_cleanly() -> None:
    proc, lines = start_router("--listen", "tcp/127.0.0.1:0")
    try:
        endpoints = wait_ready(proc, lines)
        assert len(endpoints) == 1 and endpoints[0].startswith("tcp/127.0.0.1:") and not endpoints[0].endswith(":0")
        conf = zenoh_config("client", connect=endpoints)
        with open_session(conf) as a, open_session(conf) as b:
            sub = b.declare_subscriber("rd2oc/test/agent/1/state", zenoh.handlers.FifoChannel(16))
            pub = a.declare_publisher("rd2oc/test/agent/1/state")
            deadline = time.monotonic() + MESSAGE_TIMEOUT_S
            received = None
            # The subscription reaches the router asynchronously: publish until it is heard.
            while received is None and time.monotonic() < deadline:
                pub.put(b"\x81\xa5hello\xa5world")
                received = sub.try_recv()
                if received is None:
                    time.sleep(0.05)
                    received = sub.try_recv()
            assert received is not None, f"nothing received through the router within {MESSAGE_TIMEOUT_S} s"
            assert received.payload.to_bytes() == b"\x81\xa5hello\xa5world"
            assert str(received.key_expr) == "rd2oc/test/agent/1/state"
        os.kill(proc.pid, signal.SIGTERM)
        assert proc.wait(timeout=20) == 0
    finally:
        stop(proc)


@pytest.mark.integration
@pytest.mark.timeout(60)
def test_router_refuses_a_taken_port_with_exit_status_1() -> None:
    first, lines = start_router("--listen", "tcp/127.0.0.1:0")
    try:
        endpoint = wait_ready(first, lines)[0]
        second, _ = start_router("--listen", endpoint)
        try:
            assert second.wait(timeout=30) == 1
            assert "cannot open a zenoh session" in second.stderr.read()  # type: ignore[union-attr]
        finally:
            stop(second)
        os.kill(first.pid, signal.SIGINT)
        assert first.wait(timeout=20) == 0
    finally:
        stop(first)


@pytest.mark.integration
@pytest.mark.timeout(60)
def test_status_of_an_unknown_swarm_says_how_long_it_waited() -> None:
    """Nothing serves the key: zenoh ends the query at once, and the message says so; a silent server: the timeout."""
    from rd2oc_swarm.runtime.admin import AdminError, query_status
    from rd2oc_swarm.wire.keys import admin_key

    proc, lines = start_router("--listen", "tcp/127.0.0.1:0")
    try:
        endpoints = wait_ready(proc, lines)
        cli = subprocess.run(
            [sys.executable, "-m", "rd2oc_swarm.cli", "status", "--swarm", "nobody", "--connect", endpoints[0],
             "--timeout", "5"],
            capture_output=True, text=True, timeout=30,
        )  # fmt: skip
        assert cli.returncode == 1, cli.stderr
        assert "no world of swarm 'nobody' is reachable" in cli.stderr and "no answer after" in cli.stderr
        waited = float(cli.stderr.split("no answer after ")[1].split(" s")[0])
        assert 0.0 <= waited < 5.0
        conf = zenoh_config("client", connect=endpoints)
        with open_session(conf) as world, open_session(conf) as admin:
            held: list = []  # a query kept unanswered and alive: zenoh ends it only at the timeout
            silent = world.declare_queryable(admin_key("mute", "status"), held.append)
            deadline = time.monotonic() + 10.0
            while True:  # until the queryable's declaration has reached the router
                start = time.monotonic()
                try:
                    query_status(admin, "mute", timeout=1.0)
                except AdminError as exc:
                    if "answered within" in str(exc) or time.monotonic() > deadline:
                        message = str(exc)
                        break
                else:
                    pytest.fail("a queryable that never answers gave a status")
            assert re.search(r"no world of swarm 'mute' answered within 1\.\d s", message), message
            assert time.monotonic() - start >= 0.9
            held.clear()
            silent.undeclare()
        os.kill(proc.pid, signal.SIGTERM)
        assert proc.wait(timeout=20) == 0
    finally:
        stop(proc)
