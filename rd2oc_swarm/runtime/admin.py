"""The client side of the admin requests: ``status``, ``add``, ``kill``, ``stop``.

Each is a query on the world's ``rd2oc/<swarm>/admin/<verb>`` queryable,
from any Zenoh session that reaches the swarm's router.
"""

from __future__ import annotations

import json
from typing import Any


class AdminError(RuntimeError):
    """An admin request got no valid answer (no world listening, or an error reply)."""


def admin_request(session: Any, swarm: str, verb: str, payload: bytes, timeout: float = 3.0) -> bytes:
    """Ask the world's ``rd2oc/<swarm>/admin/<verb>`` queryable; the first reply's payload.

    Raises
    ------
    AdminError
        No reply within ``timeout`` seconds, or an error reply (its message).
    """
    from ..errors import ProtocolError
    from ..wire.keys import admin_key
    from ..wire.protocol import decode_error

    key = admin_key(swarm, verb)
    for reply in session.get(key, payload=payload, timeout=timeout):
        if reply.ok is not None:
            return reply.ok.payload.to_bytes()
        raw = reply.err.payload.to_bytes()
        try:
            message = decode_error(raw, swarm)
        except ProtocolError:
            message = raw[:200].decode(errors="replace")
        raise AdminError(f"{verb}: the world refused: {message}")
    raise AdminError(f"{verb}: no world of swarm {swarm!r} answered within {timeout:g} s")


def query_status(session: Any, swarm: str, timeout: float = 3.0) -> dict[str, Any]:
    """The world's status reply as a dict (validated; extra fields kept).

    Raises
    ------
    AdminError
        No valid reply.
    """
    import msgpack

    from ..errors import ProtocolError
    from ..wire.protocol import decode_status_reply, encode_status_request

    raw = admin_request(session, swarm, "status", encode_status_request(swarm), timeout)
    try:
        reply = decode_status_reply(raw, swarm)
    except ProtocolError as exc:
        raise AdminError(f"status: invalid reply: {exc}") from None
    out = reply.as_dict()
    extra = msgpack.unpackb(raw, raw=False)
    for key, value in extra.items():
        if key not in out and _plain(value):
            out[key] = value
    return out


def _plain(value: Any, depth: int = 0) -> bool:
    """JSON-able: None, bool, int, float, str, and lists / string-keyed maps of them."""
    if depth > 8:
        return False
    if value is None or isinstance(value, (bool, int, float, str)):
        return True
    if isinstance(value, list):
        return all(_plain(v, depth + 1) for v in value)
    if isinstance(value, dict):
        return all(isinstance(k, str) and _plain(v, depth + 1) for k, v in value.items())
    return False


def status_text(status: dict[str, Any]) -> str:
    """A human-readable status: one header line, then one line per agent."""
    steps = status.get("steps")
    lines = [
        f"swarm {status['swarm']}  tick {status['tick']}{'/' + str(steps) if steps is not None else ''}  "
        f"mode {status['mode']}  phase {status.get('phase', '?')}  "
        f"rejected {status['rejected_messages']}  misses {status['misses']}",
        f"world pid {status['world_pid']}  run folder {status.get('run_dir')}",
        f"{'id':>6} {'pid':>8} {'alive':>5} {'misses':>6}  x",
    ]
    for a in status["agents"]:
        x = "-" if a["x"] is None else "(" + ", ".join(f"{c:.3f}" for c in a["x"]) + ")"
        lines.append(f"{a['id']:>6} {a['pid']:>8} {'yes' if a['alive'] else 'no':>5} {a['misses']:>6}  {x}")
    return "\n".join(lines)


def dumps_status(status: dict[str, Any]) -> str:
    """The JSON form of ``rd2oc-swarm status --json``: one object on one line."""
    return json.dumps(status, sort_keys=True)
