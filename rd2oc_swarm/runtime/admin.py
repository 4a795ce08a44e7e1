"""The client side of the admin requests: ``status``, ``add``, ``kill``, ``stop``.

Each is a query on the world's ``rd2oc/<swarm>/admin/<verb>`` queryable,
from any Zenoh session that reaches the swarm's router.
"""

from __future__ import annotations

import json
import time
from typing import Any, TypeVar

T = TypeVar("T")


class AdminError(RuntimeError):
    """An admin request got no valid answer (no world listening, an error reply, or an invalid reply)."""


def admin_request(session: Any, swarm: str, verb: str, payload: bytes, timeout: float = 3.0) -> bytes:
    """Ask the world's ``rd2oc/<swarm>/admin/<verb>`` queryable; the first reply's payload.

    Raises
    ------
    AdminError
        No reply within ``timeout`` seconds, or an error reply (its message).
    """
    from ..errors import ProtocolError
    from ..wire import messages
    from ..wire.keys import admin_key

    key = admin_key(swarm, verb)
    start = time.monotonic()
    for reply in session.get(key, payload=payload, timeout=timeout):
        if reply.ok is not None:
            return reply.ok.payload.to_bytes()
        raw = reply.err.payload.to_bytes()
        try:
            message = messages.decode(raw, messages.ErrorReply, swarm, "error").error
        except ProtocolError:
            if time.monotonic() - start >= 0.9 * timeout:
                break  # zenoh's own error at the timeout (a world that holds the query and never answers)
            message = raw[:200].decode(errors="replace")
        raise AdminError(f"{verb}: the world refused: {message}")
    waited = time.monotonic() - start
    if waited < 0.9 * timeout:  # zenoh ends a query at once when nothing on the network serves its key
        raise AdminError(f"{verb}: no world of swarm {swarm!r} is reachable: nothing serves {key} "
                         f"(no answer after {waited:.2f} s)")  # fmt: skip
    raise AdminError(f"{verb}: no world of swarm {swarm!r} answered within {waited:.1f} s")


def ask(session: Any, swarm: str, verb: str, request: Any, reply_type: type[T], timeout: float = 3.0) -> T:
    """Send an admin ``request`` (a :mod:`~rd2oc_swarm.wire.messages` struct); the validated reply.

    Raises
    ------
    AdminError
        No answer, an error reply, or an invalid reply.
    """
    from ..errors import ProtocolError
    from ..wire import messages

    raw = admin_request(session, swarm, verb, messages.encode(request), timeout)
    try:
        return messages.decode(raw, reply_type, swarm, f"{verb} reply")
    except ProtocolError as exc:
        raise AdminError(f"{verb}: invalid reply: {exc}") from None


def query_status(session: Any, swarm: str, timeout: float = 3.0) -> dict[str, Any]:
    """The world's status reply as plain data (what ``rd2oc-swarm status --json`` prints).

    Raises
    ------
    AdminError
        No valid reply.
    """
    import msgspec

    from ..wire import messages

    reply = ask(session, swarm, "status", messages.StatusRequest(swarm=swarm), messages.StatusReply, timeout)
    return msgspec.to_builtins(reply)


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
