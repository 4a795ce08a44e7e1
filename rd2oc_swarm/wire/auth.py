"""Per-agent message keys of the secure profile: derivation, MACs, key files.

A swarm has one **master key** (32 random bytes) held by the world. Agent
``i`` of swarm ``S`` has its own key, derived from the master::

    K_i = HMAC-SHA256(master, "rd2oc/<S>/agent/<i>")      (UTF-8, i in decimal)

so the world can derive every agent's key while an agent holds only its own.
Messages between the world and agent ``i`` carry a MAC made with ``K_i``
(:func:`mac`); docs/protocol.md ("Signed messages") gives the exact bytes,
docs/security.md the threat model. The envelope that carries the MAC is
:func:`rd2oc_swarm.wire.messages.encode_signed`.

Key files are one line of text, readable by their owner only (mode 0600; a
file that others may read or write is refused)::

    rd2oc-master-key <64 hex digits>
    rd2oc-agent-key <swarm> <id> <64 hex digits>

``rd2oc-swarm keys new FILE`` writes a master, ``rd2oc-swarm keys agent``
derives an agent's key file from it.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import secrets
import stat
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from ..errors import ConfigError
from .keys import validate_agent_id, validate_swarm

#: Bytes in a master key, an agent key and a MAC (HMAC-SHA256).
KEY_BYTES = 32
MAC_BYTES = 32
#: What a MAC can cover: the kind is part of the MAC input, so a MAC made for one kind never verifies as another.
KINDS = ("state", "control", "setup-request", "setup")
#: First word of a key file's line, by what the file holds.
MASTER_TAG = "rd2oc-master-key"
AGENT_TAG = "rd2oc-agent-key"
#: Largest key file read (a key file is one short line).
MAX_KEY_FILE = 4096
_MAC_LABEL = "rd2oc-mac-v1:"


class KeyFileError(ConfigError):
    """A key file is missing, unreadable, malformed, of the wrong kind, or readable by others."""


def _key(value: object, name: str) -> bytes:
    if not isinstance(value, (bytes, bytearray)):
        raise ValueError(f"{name}: expected {KEY_BYTES} bytes, got {type(value).__name__}")
    if len(value) != KEY_BYTES:
        raise ValueError(f"{name}: expected {KEY_BYTES} bytes, got {len(value)}")
    return bytes(value)


def new_master() -> bytes:
    """A fresh master key: :data:`KEY_BYTES` bytes from the OS's random source."""
    return secrets.token_bytes(KEY_BYTES)


def agent_key(master: bytes, swarm: str, agent_id: int) -> bytes:
    """Agent ``agent_id``'s key in ``swarm``: ``HMAC-SHA256(master, "rd2oc/<swarm>/agent/<id>")``.

    Raises
    ------
    ValueError
        A master that is not :data:`KEY_BYTES` bytes, a bad swarm name or id.
    """
    label = f"rd2oc/{validate_swarm(swarm)}/agent/{validate_agent_id(agent_id)}"
    return hmac.new(_key(master, "master"), label.encode("utf-8"), hashlib.sha256).digest()


def mac_input(kind: str, body: bytes) -> bytes:
    """The bytes a MAC covers: ``"rd2oc-mac-v1:" + kind + ":"`` (ASCII) followed by ``body``."""
    if kind not in KINDS:
        raise ValueError(f"kind: expected one of {list(KINDS)}, got {kind!r}")
    return (_MAC_LABEL + kind + ":").encode("ascii") + bytes(body)


def mac(key: bytes, kind: str, body: bytes) -> bytes:
    """``HMAC-SHA256(key, mac_input(kind, body))``: :data:`MAC_BYTES` bytes."""
    return hmac.new(_key(key, "key"), mac_input(kind, body), hashlib.sha256).digest()


def verify(key: bytes, kind: str, body: bytes, tag: bytes) -> bool:
    """Whether ``tag`` is ``body``'s MAC under ``key`` for ``kind`` (constant-time comparison)."""
    return hmac.compare_digest(mac(key, kind, body), bytes(tag))


class Keyring:
    """The world's keys: every agent's, derived from the master on first use and kept.

    Parameters
    ----------
    master : bytes
    swarm : str
    """

    def __init__(self, master: bytes, swarm: str) -> None:
        self.master = _key(master, "master")
        self.swarm = validate_swarm(swarm)
        self._agents: dict[int, bytes] = {}

    def agent(self, agent_id: int) -> bytes:
        """Agent ``agent_id``'s key."""
        key = self._agents.get(agent_id)
        if key is None:
            key = self._agents[agent_id] = agent_key(self.master, self.swarm, agent_id)
        return key

    def write_agent_file(self, path: str | os.PathLike, agent_id: int) -> Path:
        """Write agent ``agent_id``'s key file (mode 0600, replacing one already there; its folder made 0700); its path."""
        Path(path).parent.mkdir(mode=0o700, parents=True, exist_ok=True)
        return write_key_file(path, format_agent_key(self.agent(agent_id), self.swarm, agent_id), overwrite=True)


# ----------------------------------------------------------------- key files
@dataclass(frozen=True)
class KeyFile:
    """What a key file holds.

    Attributes
    ----------
    kind : str
        ``"master"`` or ``"agent"``.
    key : bytes
    swarm : str or None
        The agent key's swarm (None for a master).
    agent_id : int or None
        The agent key's id (None for a master).
    path : str
    """

    kind: str
    key: bytes
    swarm: str | None = None
    agent_id: int | None = None
    path: str = ""


def format_master(master: bytes) -> str:
    """A master key file's text."""
    return f"{MASTER_TAG} {_key(master, 'master').hex()}\n"


def format_agent_key(key: bytes, swarm: str, agent_id: int) -> str:
    """An agent key file's text."""
    return f"{AGENT_TAG} {validate_swarm(swarm)} {validate_agent_id(agent_id)} {_key(key, 'key').hex()}\n"


def _hex_key(text: str, where: str) -> bytes:
    if len(text) != 2 * KEY_BYTES:
        raise KeyFileError(f"{where}: the key has {len(text)} hex digits, expected {2 * KEY_BYTES}")
    try:
        return bytes.fromhex(text)
    except ValueError:
        raise KeyFileError(f"{where}: the key is not hexadecimal (digits 0-9, a-f)") from None


def read_key_file(path: str | os.PathLike) -> KeyFile:
    """Read and check a key file (see the module docstring for the format).

    Raises
    ------
    KeyFileError
        No such file, not a regular file, others may read or write it,
        unreadable, or not one line of the format; the message names the file.
    """
    where = f"key file {os.fspath(path)}"
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise KeyFileError(f"{where}: no such file") from None
    except OSError as exc:
        raise KeyFileError(f"{where}: {exc.strerror}") from None
    if not stat.S_ISREG(st.st_mode):
        raise KeyFileError(f"{where}: not a regular file")
    if st.st_mode & 0o077:
        raise KeyFileError(
            f"{where}: permissions {stat.S_IMODE(st.st_mode):04o} let others read or write it; "
            f"chmod 600 {os.fspath(path)}"
        )
    if st.st_size > MAX_KEY_FILE:
        raise KeyFileError(f"{where}: {st.st_size} bytes, not a key file (one short line)")
    try:
        text = Path(path).read_text(encoding="ascii")
    except UnicodeDecodeError:
        raise KeyFileError(f"{where}: not a key file (it is not ASCII text)") from None
    except OSError as exc:
        raise KeyFileError(f"{where}: {exc.strerror}") from None
    words = text.split()
    if len(words) == 2 and words[0] == MASTER_TAG:
        return KeyFile("master", _hex_key(words[1], where), path=os.fspath(path))
    if len(words) == 4 and words[0] == AGENT_TAG:
        if not (words[2].isdigit() and str(int(words[2])) == words[2]):
            raise KeyFileError(f"{where}: the agent id {words[2]!r:.20} is not a decimal integer without leading zeros")
        try:
            swarm = validate_swarm(words[1], "swarm")
            agent_id = validate_agent_id(int(words[2]), "id")
        except ValueError as exc:
            raise KeyFileError(f"{where}: {exc}") from None
        return KeyFile("agent", _hex_key(words[3], where), swarm, agent_id, os.fspath(path))
    raise KeyFileError(
        f"{where}: not an rd2oc key file (expected one line '{MASTER_TAG} <64 hex digits>' "
        f"or '{AGENT_TAG} <swarm> <id> <64 hex digits>')"
    )


def read_master(path: str | os.PathLike) -> bytes:
    """The master key in ``path``.

    Raises
    ------
    KeyFileError
        As :func:`read_key_file`, or the file holds an agent's key.
    """
    kf = read_key_file(path)
    if kf.kind != "master":
        raise KeyFileError(
            f"key file {os.fspath(path)}: holds agent {kf.agent_id}'s key of swarm {kf.swarm!r}, "
            "not a master key (rd2oc-swarm keys new FILE makes one)"
        )
    return kf.key


def read_agent_key(
    path: str | os.PathLike, swarm: str, agent_id: int, warn: Callable[[str], None] | None = None
) -> bytes:
    """Agent ``agent_id``'s key of ``swarm``, from its own key file or (with a warning) the master.

    Parameters
    ----------
    warn : callable or None
        Called with a warning when the file holds the master key (an agent
        that holds the master could forge every other agent's messages).

    Raises
    ------
    KeyFileError
        As :func:`read_key_file`, or the file is another agent's or another swarm's key.
    """
    kf = read_key_file(path)
    if kf.kind == "master":
        if warn is not None:
            warn(
                f"key file {kf.path} holds the swarm's master key: this agent could forge every agent's messages; "
                "give it its own key (rd2oc-swarm keys agent --master FILE --swarm S --id I)"
            )
        return agent_key(kf.key, swarm, agent_id)
    if kf.swarm != swarm or kf.agent_id != agent_id:
        raise KeyFileError(
            f"key file {kf.path}: holds agent {kf.agent_id}'s key of swarm {kf.swarm!r}, "
            f"but this is agent {agent_id} of swarm {swarm!r}"
        )
    return kf.key


def write_key_file(path: str | os.PathLike, text: str, overwrite: bool = False) -> Path:
    """Write a key file's ``text`` with mode 0600 (created so: never readable by others, not even briefly).

    Raises
    ------
    KeyFileError
        ``path`` exists and ``overwrite`` is False, or it cannot be written.
    """
    path = Path(path)
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL
    target = path if not overwrite else path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")
    try:
        fd = os.open(target, flags, 0o600)
    except FileExistsError:
        raise KeyFileError(f"key file {path}: already exists; refusing to overwrite a key") from None
    except OSError as exc:
        raise KeyFileError(f"key file {path}: cannot write it ({exc.strerror})") from None
    try:
        with os.fdopen(fd, "w", encoding="ascii") as f:
            f.write(text)
        os.chmod(target, 0o600)  # whatever the umask
        if target != path:
            os.replace(target, path)
    except OSError as exc:
        target.unlink(missing_ok=True)
        raise KeyFileError(f"key file {path}: cannot write it ({exc.strerror})") from None
    return path


def write_master(path: str | os.PathLike) -> Path:
    """Write a new master key file at ``path`` (mode 0600; refuses to overwrite)."""
    return write_key_file(path, format_master(new_master()))


__all__ = [
    "KEY_BYTES", "MAC_BYTES", "KINDS", "KeyFileError", "KeyFile", "Keyring",
    "new_master", "agent_key", "mac_input", "mac", "verify",
    "format_master", "format_agent_key", "read_key_file", "read_master", "read_agent_key",
    "write_key_file", "write_master",
]  # fmt: skip
