"""Zenoh configuration: modes, defaults, file precedence, overrides, errors; opening and closing sessions."""

from __future__ import annotations

import argparse
import json
import socket
from pathlib import Path

import pytest

from rd2oc_swarm.errors import ConfigError
from rd2oc_swarm.wire import bus


def get(conf, key: str):
    return json.loads(conf.get_json(key))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def write(tmp_path: Path, text: str) -> str:
    path = tmp_path / "zenoh.json5"
    path.write_text(text)
    return str(path)


@pytest.mark.parametrize("mode", bus.MODES)
def test_mode_is_set_and_multicast_is_off_by_default(mode: str) -> None:
    conf = bus.zenoh_config(mode)
    assert get(conf, "mode") == mode
    assert get(conf, "scouting/multicast/enabled") is False


def test_router_listens_and_client_connects_on_the_default_endpoint() -> None:
    assert get(bus.zenoh_config("router"), "listen/endpoints") == [bus.DEFAULT_ENDPOINT]
    assert get(bus.zenoh_config("client"), "connect/endpoints") == [bus.DEFAULT_ENDPOINT]
    assert get(bus.zenoh_config("router"), "connect/endpoints") == []


def test_given_endpoints_replace_the_defaults() -> None:
    conf = bus.zenoh_config("client", connect=["tcp/10.0.0.1:7000", "udp/10.0.0.1:7001"])
    assert get(conf, "connect/endpoints") == ["tcp/10.0.0.1:7000", "udp/10.0.0.1:7001"]


def test_file_settings_are_kept_unless_flags_override_them(tmp_path: Path) -> None:
    path = write(
        tmp_path,
        '{ mode: "peer", listen: { endpoints: ["tcp/127.0.0.1:9001"] }, scouting: { multicast: { enabled: true } },'
        " transport: { link: { tx: { lease: 3000 } } } }",
    )
    conf = bus.zenoh_config("router", config_file=path)
    assert get(conf, "mode") == "router"
    assert get(conf, "listen/endpoints") == ["tcp/127.0.0.1:9001"]
    assert get(conf, "scouting/multicast/enabled") is True
    assert get(conf, "transport/link/tx/lease") == 3000
    conf = bus.zenoh_config("router", listen=["tcp/127.0.0.1:9002"], config_file=path, lease_ms=2000)
    assert get(conf, "listen/endpoints") == ["tcp/127.0.0.1:9002"]
    assert get(conf, "transport/link/tx/lease") == 2000


def test_file_that_sets_multicast_off_keeps_it_off(tmp_path: Path) -> None:
    path = write(tmp_path, "{ scouting: { multicast: { enabled: false } } }")
    assert get(bus.zenoh_config("client", config_file=path), "scouting/multicast/enabled") is False


def test_no_scouting_delay_without_multicast_unless_the_file_sets_one(tmp_path: Path) -> None:
    assert get(bus.zenoh_config("router"), "scouting/delay") == 0
    assert (
        get(bus.zenoh_config("router", config_file=write(tmp_path, "{ scouting: { delay: 250 } }")), "scouting/delay")
        == 250
    )
    on = write(tmp_path, "{ scouting: { multicast: { enabled: true } } }")
    assert get(bus.zenoh_config("router", config_file=on), "scouting/delay") is None  # zenoh's own default
    assert get(bus.zenoh_config("router", overrides=[("scouting/delay", "100")]), "scouting/delay") == 100


def test_overrides_apply_last() -> None:
    conf = bus.zenoh_config(
        "client", lease_ms=2000, overrides=[("transport/link/tx/lease", "4000"), ("scouting/multicast/enabled", "true")]
    )
    assert get(conf, "transport/link/tx/lease") == 4000
    assert get(conf, "scouting/multicast/enabled") is True


def test_missing_file_is_named(tmp_path: Path) -> None:
    path = str(tmp_path / "nope.json5")
    with pytest.raises(ConfigError, match=f"zenoh config file '{path}': no such file"):
        bus.zenoh_config("client", config_file=path)


@pytest.mark.parametrize("text", ["{ mode: ", '{ mode: "banana" }', "[1, 2]"])
def test_invalid_file_is_named(tmp_path: Path, text: str) -> None:
    path = write(tmp_path, text)
    with pytest.raises(ConfigError, match=f"zenoh config file '{path}': "):
        bus.zenoh_config("client", config_file=path)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"mode": "server"}, r"mode: expected one of \['router', 'peer', 'client'\]"),
        ({"connect": ["localhost"]}, "connect: expected endpoints like"),
        ({"listen": ["tcp/"]}, "listen: zenoh refused listen/endpoints"),
        ({"lease_ms": 10}, "lease_ms: expected an integer number of milliseconds >= 100"),
        ({"lease_ms": 2.5}, "lease_ms: expected an integer"),
        ({"overrides": [("no/such/key", "1")]}, "override no/such/key: zenoh refused"),
        ({"overrides": [("transport/link/tx/lease", "soon")]}, "override transport/link/tx/lease: zenoh refused"),
    ],
)
def test_bad_values_are_refused_naming_them(kwargs: dict, match: str) -> None:
    args = {"mode": "client"} | kwargs
    with pytest.raises(ConfigError, match=match):
        bus.zenoh_config(**args)


def parse(argv: list[str], **defaults) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    bus.add_zenoh_arguments(parser, **defaults)
    return parser.parse_args(argv)


def test_arguments_are_repeatable_and_reach_the_config(tmp_path: Path) -> None:
    path = write(tmp_path, "{ }")
    args = parse(
        [
            "--connect",
            "tcp/127.0.0.1:1",
            "--connect",
            "tcp/127.0.0.1:2",
            "--zenoh-config",
            path,
            "--zenoh-set",
            "transport/link/tx/lease=2500",
        ]
    )
    conf = bus.config_from_args(args, "client")
    assert get(conf, "connect/endpoints") == ["tcp/127.0.0.1:1", "tcp/127.0.0.1:2"]
    assert get(conf, "transport/link/tx/lease") == 2500


def test_argument_defaults_yield_to_the_file(tmp_path: Path) -> None:
    path = write(tmp_path, '{ connect: { endpoints: ["tcp/127.0.0.1:9100"] } }')
    conf = bus.config_from_args(parse(["--zenoh-config", path], default_connect=["tcp/127.0.0.1:9200"]), "client")
    assert get(conf, "connect/endpoints") == ["tcp/127.0.0.1:9100"]
    conf = bus.config_from_args(parse([], default_connect=["tcp/127.0.0.1:9200"]), "client")
    assert get(conf, "connect/endpoints") == ["tcp/127.0.0.1:9200"]


def test_lease_argument_of_config_from_args() -> None:
    conf = bus.config_from_args(parse([]), "client", lease_ms=bus.AGENT_LEASE_MS)
    assert get(conf, "transport/link/tx/lease") == bus.AGENT_LEASE_MS


def test_bad_override_syntax_is_an_argparse_error(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        parse(["--zenoh-set", "lease"])
    assert "expected KEY=JSON5" in capsys.readouterr().err


def test_endpoints_reads_back_the_mode_s_list() -> None:
    assert bus.endpoints(bus.zenoh_config("router")) == [bus.DEFAULT_ENDPOINT]
    assert bus.endpoints(bus.zenoh_config("client"), "connect/endpoints") == [bus.DEFAULT_ENDPOINT]


@pytest.mark.timeout(30)
def test_open_session_closes_on_exit_even_after_an_error() -> None:
    conf = bus.zenoh_config("router", listen=[f"tcp/127.0.0.1:{free_port()}"])
    with pytest.raises(RuntimeError, match="inside"):
        with bus.open_session(conf) as session:
            assert not session.is_closed()
            raise RuntimeError("inside")
    assert session.is_closed()


@pytest.mark.timeout(30)
def test_client_with_nothing_to_connect_to_raises_bus_error() -> None:
    conf = bus.zenoh_config("client", connect=[f"tcp/127.0.0.1:{free_port()}"])
    with pytest.raises(bus.BusError, match="cannot open a zenoh session"):
        with bus.open_session(conf, wait_s=0.3):
            pass
