"""Zenoh key expressions of the distributed swarm, in one place.

Every key starts with ``rd2oc/<swarm>/``::

    rd2oc/<swarm>/agent/<id>/state     world -> agent, one StateMsg per tick
    rd2oc/<swarm>/agent/<id>/control   agent -> world, one ControlMsg per tick
    rd2oc/<swarm>/alive/<id>           the agent's liveliness token
    rd2oc/<swarm>/world/alive          the world's liveliness token
    rd2oc/<swarm>/world/setup          queryable on the world: an agent's setup
    rd2oc/<swarm>/admin/<verb>         queryables: status, add, kill, stop

A swarm name matches ``[A-Za-z0-9_-]{1,64}`` (so it never contains a key
separator or a wildcard); an agent id is an integer in ``[0, 2**31)``,
written in decimal without sign or leading zeros. docs/protocol.md describes
the messages sent on these keys.
"""

from __future__ import annotations

import re

from ..errors import ConfigError, ProtocolError

#: Common prefix of every key.
ROOT = "rd2oc"
#: Agent ids are in ``[0, MAX_AGENT_ID]``.
MAX_AGENT_ID = 2**31 - 1
#: The admin verbs served as queryables under ``rd2oc/<swarm>/admin/``.
ADMIN_VERBS = ("status", "add", "kill", "stop")

_SWARM_RE = re.compile(r"[A-Za-z0-9_-]{1,64}")
_ID_RE = re.compile(r"0|[1-9][0-9]{0,9}")


class KeyValidationError(ConfigError):
    """A swarm name, agent id or admin verb is not valid in a key expression."""


def validate_swarm(swarm: object, name: str = "swarm") -> str:
    """Return ``swarm`` if it is a valid swarm name, else raise naming ``name``.

    Raises
    ------
    KeyValidationError
        If ``swarm`` is not a string matching ``[A-Za-z0-9_-]{1,64}``.
    """
    if not isinstance(swarm, str) or _SWARM_RE.fullmatch(swarm) is None:
        raise KeyValidationError(f"{name}: expected a swarm name matching [A-Za-z0-9_-]{{1,64}}, got {swarm!r:.80}")
    return swarm


def validate_agent_id(agent_id: object, name: str = "agent_id") -> int:
    """Return ``agent_id`` as an int if it is a valid agent id, else raise naming ``name``.

    Raises
    ------
    KeyValidationError
        If ``agent_id`` is not an integer (bool excluded) in ``[0, 2**31)``.
    """
    if isinstance(agent_id, bool) or not isinstance(agent_id, int) or not 0 <= agent_id <= MAX_AGENT_ID:
        raise KeyValidationError(f"{name}: expected an integer in [0, {MAX_AGENT_ID}], got {agent_id!r:.80}")
    return int(agent_id)


def swarm_prefix(swarm: str) -> str:
    """``rd2oc/<swarm>``: the prefix of every key of one swarm."""
    return f"{ROOT}/{validate_swarm(swarm)}"


def state_key(swarm: str, agent_id: int) -> str:
    """``rd2oc/<swarm>/agent/<id>/state``: where the world publishes agent ``id``'s state."""
    return f"{swarm_prefix(swarm)}/agent/{validate_agent_id(agent_id)}/state"


def control_key(swarm: str, agent_id: int) -> str:
    """``rd2oc/<swarm>/agent/<id>/control``: where agent ``id`` publishes its control."""
    return f"{swarm_prefix(swarm)}/agent/{validate_agent_id(agent_id)}/control"


def control_prefix(swarm: str) -> str:
    """``rd2oc/<swarm>/agent/*/control``: every agent's control (the world subscribes to it)."""
    return f"{swarm_prefix(swarm)}/agent/*/control"


def state_prefix(swarm: str) -> str:
    """``rd2oc/<swarm>/agent/*/state``: every agent's state (for watchers)."""
    return f"{swarm_prefix(swarm)}/agent/*/state"


def alive_key(swarm: str, agent_id: int) -> str:
    """``rd2oc/<swarm>/alive/<id>``: agent ``id``'s liveliness token."""
    return f"{swarm_prefix(swarm)}/alive/{validate_agent_id(agent_id)}"


def alive_prefix(swarm: str) -> str:
    """``rd2oc/<swarm>/alive/*``: every agent's liveliness token (the world watches it)."""
    return f"{swarm_prefix(swarm)}/alive/*"


def world_alive_key(swarm: str) -> str:
    """``rd2oc/<swarm>/world/alive``: the world's liveliness token (agents watch it)."""
    return f"{swarm_prefix(swarm)}/world/alive"


def setup_key(swarm: str) -> str:
    """``rd2oc/<swarm>/world/setup``: the world's queryable that answers an agent's setup."""
    return f"{swarm_prefix(swarm)}/world/setup"


def admin_key(swarm: str, verb: str) -> str:
    """``rd2oc/<swarm>/admin/<verb>`` for a verb in :data:`ADMIN_VERBS`.

    Raises
    ------
    KeyValidationError
        If ``verb`` is not one of :data:`ADMIN_VERBS`.
    """
    if verb not in ADMIN_VERBS:
        raise KeyValidationError(f"verb: expected one of {list(ADMIN_VERBS)}, got {verb!r:.80}")
    return f"{swarm_prefix(swarm)}/admin/{verb}"


def admin_prefix(swarm: str) -> str:
    """``rd2oc/<swarm>/admin/**``: every admin queryable."""
    return f"{swarm_prefix(swarm)}/admin/**"


def parse_agent_id(key: object, swarm: str) -> int:
    """The agent id in an agent key of ``swarm``.

    Accepts ``rd2oc/<swarm>/alive/<id>``, ``rd2oc/<swarm>/agent/<id>/state``
    and ``rd2oc/<swarm>/agent/<id>/control`` (as ``str`` or anything whose
    ``str()`` is the key, e.g. a ``zenoh.KeyExpr``).

    Raises
    ------
    ProtocolError
        If ``key`` is not one of those keys of this swarm, or its id is not a
        canonical decimal integer in ``[0, 2**31)``.
    KeyValidationError
        If ``swarm`` itself is not a valid swarm name.
    """
    prefix = swarm_prefix(swarm)
    text = key if isinstance(key, str) else str(key)
    if len(text) > 256:
        raise ProtocolError(f"key: {len(text)} characters, not an agent key of swarm {swarm!r}")
    parts = text.split("/")
    if "/".join(parts[:2]) != prefix:
        raise ProtocolError(f"key: {text!r:.120} is not a key of swarm {swarm!r}")
    rest = parts[2:]
    if len(rest) == 2 and rest[0] == "alive":
        raw = rest[1]
    elif len(rest) == 3 and rest[0] == "agent" and rest[2] in ("state", "control"):
        raw = rest[1]
    else:
        raise ProtocolError(
            f"key: {text!r:.120} is not an agent key (alive/<id>, agent/<id>/state or agent/<id>/control)"
        )
    if _ID_RE.fullmatch(raw) is None or int(raw) > MAX_AGENT_ID:
        raise ProtocolError(f"key: {text!r:.120}: agent id {raw!r:.40} is not an integer in [0, {MAX_AGENT_ID}]")
    return int(raw)
