"""Process handling of the launcher: escalation, pid checks, endpoints, option round trips."""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import subprocess
import sys
import time

import pytest

from rd2oc_swarm.argtypes import (
    add_scenario_arguments,
    scenario_argv,
    scenario_from_args,
)
from rd2oc_swarm.runtime.options import client_endpoint
from rd2oc_swarm.runtime.processes import pid_runs, spawn, stop_processes

# SIGINT's default handler first: a test run started in the background (SIGINT ignored, and inherited) must not change it
IGNORE = (
    "import signal, sys, time; signal.signal(signal.SIGINT, signal.default_int_handler); "
    "[signal.signal(s, signal.SIG_IGN) for s in ({sigs})]; print('up', flush=True); time.sleep(60)"
)


def _start(tmp_path, sigs: str) -> subprocess.Popen:
    log = tmp_path / "child.log"
    proc = spawn([sys.executable, "-c", IGNORE.format(sigs=sigs)], log)
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline:  # its handlers are installed once it printed
        if b"up" in log.read_bytes():
            return proc
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(timeout=0.02)
            raise AssertionError(f"child exited early with {proc.returncode}")
    raise AssertionError("child did not start")


@pytest.mark.parametrize(
    ("sigs", "expect"),
    [("", -signal.SIGINT), ("signal.SIGINT,", -signal.SIGTERM), ("signal.SIGINT, signal.SIGTERM", -signal.SIGKILL)],
)
def test_stop_escalates_from_sigint_to_sigkill(tmp_path, sigs, expect):
    proc = _start(tmp_path, sigs)
    try:
        codes = stop_processes([proc], timeouts=(0.5, 0.5, 5.0))
        assert codes[proc.pid] == expect
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def test_children_get_their_own_process_group(tmp_path):
    proc = _start(tmp_path, "")
    try:
        assert os.getpgid(proc.pid) == proc.pid != os.getpgid(0)
    finally:
        stop_processes([proc], timeouts=(2.0, 2.0, 2.0))


def test_pid_runs_checks_the_command_line(tmp_path):
    proc = _start(tmp_path, "")
    try:
        assert pid_runs(proc.pid, "-c")
        assert not pid_runs(proc.pid, "agent", "--id", "3")
    finally:
        stop_processes([proc], timeouts=(2.0, 2.0, 2.0))
    assert not pid_runs(proc.pid, "-c")
    assert not pid_runs(0)


@pytest.mark.parametrize(
    ("listen", "connect"),
    [
        ("tcp/0.0.0.0:7447", "tcp/127.0.0.1:7447"),
        ("tcp/[::]:9000", "tcp/[::1]:9000"),
        ("tcp/10.0.0.2:7447", "tcp/10.0.0.2:7447"),
        ("unixsock-stream//tmp/z.sock", "unixsock-stream//tmp/z.sock"),
    ],
)
def test_client_endpoint(listen, connect):
    assert client_endpoint(listen) == connect


@pytest.mark.parametrize(
    "argv",
    [
        [],
        ["--scenario", "sphere", "--agents", "3", "--steps", "7", "--seed", "2", "--samples", "50"],
        ["--scenario", "flat"],
    ],
)
def test_scenario_options_round_trip(argv):
    p = argparse.ArgumentParser()
    add_scenario_arguments(p)
    args = p.parse_args(argv)
    again = p.parse_args(scenario_argv(args))
    a, b = scenario_from_args(args), scenario_from_args(again)
    assert a == b and a.source == b.source


def test_a_router_endpoint_in_use_is_refused_before_anything_starts(tmp_path):
    """Two launches on one port: the second names the endpoint and starts no router, world or agent."""
    import socket

    from benchmarks.watch import free_tcp_endpoint
    from rd2oc_swarm.runtime.options import LaunchOptions, tcp_endpoint_taken
    from rd2oc_swarm.runtime.supervisor import launch

    ep = free_tcp_endpoint()
    host, port = ep[4:].rsplit(":", 1)
    assert not tcp_endpoint_taken(ep)
    with socket.socket() as busy:
        busy.bind((host, int(port)))
        busy.listen()
        assert tcp_endpoint_taken(ep)
        assert not tcp_endpoint_taken("udp/127.0.0.1:1") and not tcp_endpoint_taken("tcp/[::1]:7447")
        errors: list[str] = []
        opts = LaunchOptions(
            scenario_args=["--steps", "3"], agents=2, swarm="taken", listen=[ep], run_dir=tmp_path / "run"
        )
        assert launch(opts, out=lambda s: None, err=errors.append) == 1
    assert errors and f"the router's endpoint {ep} is in use" in errors[0]
    pids = tmp_path / "run" / "pids.json"
    assert not pids.exists()  # nothing was started
