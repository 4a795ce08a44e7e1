"""The swarm subcommands' parser and their answers when no swarm is there."""

from __future__ import annotations

import argparse

import pytest

from benchmarks.watch import free_tcp_endpoint
from rd2oc_swarm.cli_swarm import add_swarm_commands, main


def _parser():
    p = argparse.ArgumentParser(prog="rd2oc-swarm")
    add_swarm_commands(p.add_subparsers(dest="command", required=True))
    return p


def test_the_five_commands_are_added():
    p = _parser()
    for argv in (["launch"], ["status"], ["add"], ["kill", "3"], ["stop"]):
        assert callable(p.parse_args(argv).handler)


@pytest.mark.parametrize(
    "argv",
    [
        ["launch", "--agents", "0"],
        ["launch", "--lockstep", "--realtime"],
        ["add", "--at", "1,x,0"],
        ["kill"],
        ["kill", "-1"],
        ["status", "--timeout", "0"],
        ["launch", "--scenario", "a", "--config", "b"],
    ],
)
def test_bad_options_are_usage_errors(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        _parser().parse_args(argv)
    assert exc.value.code == 2


def test_status_without_a_swarm_fails_with_1(capsys):
    code = main(["status", "--swarm", "nobody", "--connect", free_tcp_endpoint(), "--timeout", "0.5"])
    assert code == 1
    assert "cannot open a zenoh session" in capsys.readouterr().err


def test_a_bad_swarm_name_is_a_usage_error(capsys):
    assert main(["stop", "--swarm", "a/b", "--connect", free_tcp_endpoint()]) == 2
    assert "--swarm" in capsys.readouterr().err


def test_launch_refuses_a_run_folder_in_use(tmp_path, capsys):
    (tmp_path / "x").write_text("taken")
    assert main(["launch", "--scenario", "sphere", "--out", str(tmp_path)]) == 2
    assert "not empty" in capsys.readouterr().err


def test_launch_refuses_the_removed_agent_niceness(capsys):
    from rd2oc_swarm.cli import main

    with pytest.raises(SystemExit) as exc:
        main(["launch", "--agent-nice", "5"])
    assert exc.value.code == 2
    assert "unrecognized arguments: --agent-nice" in capsys.readouterr().err


def test_launch_with_an_out_that_cannot_be_created_is_one_line_and_exit_2(tmp_path, capsys):
    (tmp_path / "file").write_text("a file, not a folder")
    assert main(["launch", "--scenario", "sphere", "--out", str(tmp_path / "file" / "run")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("rd2oc-swarm launch: error: --out: cannot create") and err.count("\n") == 1
