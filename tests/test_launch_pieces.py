"""``rd2oc-swarm launch`` for one host's share of a swarm: --pieces, --ids and the options they need."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from rd2oc_swarm.cli_swarm import main
from rd2oc_swarm.errors import ConfigError
from rd2oc_swarm.runtime.options import (
    LaunchOptions,
    format_ids,
    parse_ids,
    parse_pieces,
    router_listen,
)
from rd2oc_swarm.wire.keys import MAX_AGENT_ID

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize(
    ("text", "ids"),
    [("3", [3]), ("0-3", [0, 1, 2, 3]), ("3,4,7", [3, 4, 7]), ("0-2,7, 9", [0, 1, 2, 7, 9]), ("7,0-1", [0, 1, 7])],
)
def test_ids_are_ranges_and_lists(text, ids):
    assert parse_ids(text) == ids


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("", "expected agent ids"),
        ("a-b", "expected agent ids"),
        ("-1", "expected agent ids"),
        ("1,,2", "expected agent ids"),
        ("3-1", "empty id range '3-1'"),
        ("0-2,2", "agent id 2 is given twice"),
        (f"{MAX_AGENT_ID + 1}", "above the largest id"),
    ],
)
def test_bad_ids_are_named(text, message):
    with pytest.raises(argparse.ArgumentTypeError, match=message):
        parse_ids(text)


@given(st.sets(st.integers(0, 300), min_size=1, max_size=40))
def test_format_ids_reads_back(ids):
    text = format_ids(ids)
    assert parse_ids(text) == sorted(ids)
    assert text.count(",") + 1 <= len(ids)


def test_pieces_are_a_subset():
    assert parse_pieces("agents") == {"agents"}
    assert parse_pieces("router, agents") == {"router", "agents"}
    for text, message in (("", "comma-separated"), ("router,", "comma-separated"), ("robots", "unknown piece 'robots'"),
                          ("world,world", "named twice")):  # fmt: skip
        with pytest.raises(argparse.ArgumentTypeError, match=message):
            parse_pieces(text)


def _opts(tmp_path, **kw) -> LaunchOptions:
    base = {"scenario_args": [], "agents": 4, "swarm": "s", "listen": [], "run_dir": tmp_path}
    return LaunchOptions(**{**base, **kw})


def test_default_options_start_everything_on_loopback(tmp_path):
    opts = _opts(tmp_path)
    opts.check()
    assert opts.ids == [0, 1, 2, 3]
    assert opts.client_connect == ["tcp/127.0.0.1:7447"]
    assert opts.listen == [] and "--listen" in opts.router_command()


def test_a_share_connects_where_it_is_told(tmp_path):
    opts = _opts(tmp_path, pieces={"agents"}, agent_ids=[5, 6], connect=["tcp/10.0.0.1:7447"])
    opts.check()
    assert opts.ids == [5, 6] and opts.client_connect == ["tcp/10.0.0.1:7447"]
    opts = _opts(tmp_path, pieces={"router", "agents"}, listen=["tcp/0.0.0.0:9000"], router_connect=["tcp/10.0.0.1:7447"],
                 router_config="r.json5", zenoh_config="c.json5")  # fmt: skip
    assert opts.client_connect == ["tcp/127.0.0.1:9000"]
    cmd = opts.router_command()
    assert cmd[cmd.index("--connect") + 1] == "tcp/10.0.0.1:7447" and cmd[cmd.index("--zenoh-config") + 1] == "r.json5"
    assert _opts(tmp_path, pieces={"world"}, connect=["tcp/h:1"]).ids == []


@pytest.mark.parametrize(
    ("kw", "message"),
    [
        ({"pieces": {"agents"}}, r"--pieces agents starts no router: give --connect EP, the router the agents join"),
        ({"pieces": {"world", "agents"}}, "the router the world and agents join"),
        ({"connect": ["tcp/h:1"]}, "--connect is for a launcher that starts no router"),
        (
            {"pieces": {"agents"}, "connect": ["tcp/h:1"], "router_connect": ["tcp/h:2"]},
            "--router-connect configures this launcher's router",
        ),
        ({"pieces": {"world"}, "connect": ["tcp/h:1"], "listen": ["tcp/0.0.0.0:1"]}, "--listen configures"),
        ({"pieces": {"router"}, "agent_ids": [1]}, "--ids names the agents to start, but --pieces router starts none"),
        (
            {"pieces": {"router", "world"}, "agent_args": ["--world-timeout", "9"]},
            "--world-timeout is an agents' option",
        ),
        ({"agent_ids": []}, "--ids: no agent to start"),
        ({"pieces": set()}, "--pieces: expected some of"),
    ],
)
def test_combinations_that_cannot_work_are_refused(tmp_path, kw, message):
    with pytest.raises(ConfigError, match=message):
        _opts(tmp_path, **kw).check()


def test_router_listen_prefers_the_command_line_then_the_file(tmp_path):
    world_host = ROOT / "deploy" / "hosts" / "router-world-host.json5"
    assert router_listen(["tcp/127.0.0.1:1"], str(world_host)) == ["tcp/127.0.0.1:1"]
    assert router_listen([], str(world_host)) == ["tcp/0.0.0.0:7447"]
    assert router_listen([], str(ROOT / "deploy" / "hosts" / "client.json5")) == ["tcp/127.0.0.1:7447"]
    assert router_listen([], None) == ["tcp/127.0.0.1:7447"]
    with pytest.raises(ConfigError, match="no such file"):
        router_listen([], str(tmp_path / "missing.json5"))


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--pieces", "agents"], "starts no router: give --connect EP"),
        (["--pieces", "router,agents", "--connect", "tcp/h:1"], "--connect is for a launcher that starts no router"),
        (["--pieces", "world", "--connect", "tcp/h:1", "--router-connect", "tcp/h:2"], "--router-connect configures"),
        (["--pieces", "router,world", "--ids", "0-3"], "--ids names the agents to start"),
        (["--pieces", "router", "--world-timeout", "30"], "--world-timeout is an agents' option"),
    ],
)
def test_launch_refuses_bad_combinations_with_exit_2(tmp_path, capsys, argv, message):
    out = tmp_path / "run"
    assert main(["launch", "--scenario", "sphere", "--out", str(out), *argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith("rd2oc-swarm launch: error: ") and message in err, err
    assert not out.exists()  # nothing was made


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--pieces", "robots"], "unknown piece 'robots'"),
        (["--ids", "5-2"], "empty id range '5-2'"),
        (["--world-timeout", "0"], "positive number of seconds"),
    ],
)
def test_bad_values_are_usage_errors(capsys, argv, message):
    with pytest.raises(SystemExit) as exc:
        main(["launch", *argv])
    assert exc.value.code == 2
    assert message in capsys.readouterr().err


class _Exited:
    """A child that has exited with ``code`` (what _wait_ready looks at)."""

    def __init__(self, pid: int, code: int) -> None:
        self.pid, self.returncode = pid, code

    def poll(self) -> int:
        return self.returncode


class _NoWorld:
    def get(self, *args, **kwargs):
        return iter(())


def _supervisor(opts, world, agents, errors):
    from rd2oc_swarm.runtime.supervisor import Supervisor

    sup = Supervisor(opts, err=errors.append)
    sup.session, sup.world, sup.agents = _NoWorld(), world, agents
    return sup


def test_a_run_that_ended_before_the_first_status_reply_is_not_a_failure(tmp_path):
    errors: list[str] = []
    opts = _opts(tmp_path, ready_timeout=5.0)
    world = _Exited(10, 0)
    assert _supervisor(opts, world, {}, errors)._wait_ready() is None  # no run folder written
    assert "the world exited with code 0 before the swarm was ready" in errors[-1]
    (tmp_path / "metrics.json").write_text("{}")
    done = _supervisor(opts, world, {0: _Exited(11, 0)}, errors)._wait_ready()
    assert done is not None and done["phase"] == "finished" and len(errors) == 1

    share = _opts(tmp_path, pieces={"agents"}, connect=["tcp/h:1"], ready_timeout=5.0)
    ended = _supervisor(share, None, {0: _Exited(12, 0), 1: _Exited(13, 0)}, errors)._wait_ready()
    assert ended is not None and ended["phase"] == "finished" and len(errors) == 1
    failed = _supervisor(share, None, {0: _Exited(12, 0), 1: _Exited(13, 3)}, errors)._wait_ready()
    assert failed is None
    assert errors[1:] == [
        "launch: agent 1 (pid 13) exited with code 3 before joining; not restarted",
        f"launch: every agent started here exited before the swarm was ready (see {tmp_path / 'logs'})",
    ]
