"""Key expressions: exact spellings, validation, and parsing agent ids back out."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from rd2oc_swarm.errors import ProtocolError
from rd2oc_swarm.wire import keys as K

swarms = st.from_regex(r"[A-Za-z0-9_-]{1,64}", fullmatch=True)
ids = st.integers(0, K.MAX_AGENT_ID)


def test_keys_are_spelled_as_the_spec_says() -> None:
    assert K.state_key("s1", 7) == "rd2oc/s1/agent/7/state"
    assert K.control_key("s1", 7) == "rd2oc/s1/agent/7/control"
    assert K.alive_key("s1", 7) == "rd2oc/s1/alive/7"
    assert K.alive_prefix("s1") == "rd2oc/s1/alive/*"
    assert K.control_prefix("s1") == "rd2oc/s1/agent/*/control"
    assert K.state_prefix("s1") == "rd2oc/s1/agent/*/state"
    assert K.world_alive_key("s1") == "rd2oc/s1/world/alive"
    assert K.setup_key("s1") == "rd2oc/s1/world/setup"
    assert [K.admin_key("s1", v) for v in K.ADMIN_VERBS] == [
        f"rd2oc/s1/admin/{v}" for v in ("status", "add", "kill", "stop")
    ]
    assert K.admin_prefix("s1") == "rd2oc/s1/admin/**"


@given(swarms, ids)
def test_parse_agent_id_inverts_every_agent_key(swarm: str, agent_id: int) -> None:
    for make in (K.state_key, K.control_key, K.alive_key):
        assert K.parse_agent_id(make(swarm, agent_id), swarm) == agent_id


def test_parse_agent_id_takes_anything_whose_str_is_the_key() -> None:
    class KeyExprLike:
        def __str__(self) -> str:
            return "rd2oc/s/alive/12"

    assert K.parse_agent_id(KeyExprLike(), "s") == 12


@pytest.mark.parametrize(
    ("key", "match"),
    [
        ("rd2oc/other/alive/1", "not a key of swarm 's'"),
        ("rd2oc/s/alive", "not an agent key"),
        ("rd2oc/s/alive/1/extra", "not an agent key"),
        ("rd2oc/s/agent/1/velocity", "not an agent key"),
        ("rd2oc/s/world/alive", "not an agent key"),
        ("rd2oc/s/alive/-1", "agent id '-1' is not an integer"),
        ("rd2oc/s/alive/01", "agent id '01' is not an integer"),
        ("rd2oc/s/alive/+1", "agent id '\\+1' is not an integer"),
        ("rd2oc/s/alive/2147483648", "agent id '2147483648' is not an integer"),
        ("rd2oc/s/alive/99999999999", "agent id '99999999999' is not an integer"),
        ("rd2oc/s/alive/*", "agent id '\\*' is not an integer"),
        ("rd2oc/s/alive/ 1", "agent id ' 1' is not an integer"),
        ("rd2oc/s/alive/1" + "0" * 300, "characters, not an agent key"),
        ("", "not a key of swarm"),
    ],
)
def test_parse_agent_id_refuses_malformed_keys(key: str, match: str) -> None:
    with pytest.raises(ProtocolError, match=match):
        K.parse_agent_id(key, "s")


@given(st.text(max_size=80))
def test_parse_agent_id_raises_only_protocol_error(key: str) -> None:
    try:
        agent_id = K.parse_agent_id(key, "s")
    except ProtocolError:
        return
    assert key == K.alive_key("s", agent_id) or key in (K.state_key("s", agent_id), K.control_key("s", agent_id))


@pytest.mark.parametrize("swarm", ["", "a/b", "a*", "a b", "x" * 65, "é", None, 3, "a\n"])
def test_bad_swarm_names_are_refused_naming_the_argument(swarm: object) -> None:
    with pytest.raises(K.KeyValidationError, match=r"^swarm: expected a swarm name"):
        K.state_key(swarm, 1)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"^swarm: "):
        K.alive_prefix(swarm)  # type: ignore[arg-type]


@pytest.mark.parametrize("agent_id", [-1, 2**31, 2**70, 1.0, "1", True, None])
def test_bad_agent_ids_are_refused_naming_the_argument(agent_id: object) -> None:
    for make in (K.state_key, K.control_key, K.alive_key):
        with pytest.raises(K.KeyValidationError, match=r"^agent_id: expected an integer in \[0, 2147483647\]"):
            make("s", agent_id)  # type: ignore[arg-type]


def test_unknown_admin_verb_is_refused() -> None:
    with pytest.raises(K.KeyValidationError, match=r"^verb: expected one of \['status', 'add', 'kill', 'stop'\]"):
        K.admin_key("s", "reboot")


def test_validators_return_their_input() -> None:
    assert K.validate_swarm("Swarm_1-a") == "Swarm_1-a"
    assert K.validate_agent_id(K.MAX_AGENT_ID) == K.MAX_AGENT_ID
    with pytest.raises(K.KeyValidationError, match="^sender: "):
        K.validate_agent_id(-3, "sender")
