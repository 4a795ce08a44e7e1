"""Zenoh configuration and sessions: the one place that builds a ``zenoh.Config``.

Every process of the swarm (router, world, agents, the admin commands) builds
its configuration with :func:`zenoh_config`, in this order:

1. ``--zenoh-config FILE``, if given, read with ``zenoh.Config.from_file``
   (JSON5, any zenoh setting);
2. the process's mode (``"router"`` or ``"client"``), always;
3. multicast scouting off, unless the file sets ``scouting/multicast/enabled``;
   and then, unless the file sets ``scouting/delay``, no scouting delay (in
   router and peer mode zenoh's ``open`` otherwise waits 500 ms for peers
   that multicast would find: with it off, only a wait at start-up);
4. ``--listen`` / ``--connect`` endpoints, when given on the command line;
   otherwise the file's, if it sets them; otherwise the defaults below;
5. the link lease (``transport/link/tx/lease``, ms), when given;
6. ``--zenoh-set KEY=JSON5`` overrides, last, in order.

Files the configuration names for TLS and user/password authentication
(:data:`SECURITY_FILES`) must exist, and a user goes with a password
(:func:`check_security`, run last), so that a typo is a clear error here
rather than zenoh's "Unable to connect" later; deploy/secure/ holds the
secure profile's configurations (docs/security.md).

Defaults: the router listens on :data:`DEFAULT_ENDPOINT`
(``tcp/127.0.0.1:7447``, loopback only); clients connect to it. To span
hosts, listen on ``tcp/0.0.0.0:7447`` (or ``tcp/[::]:7447``) and connect to
``tcp/<router-host>:7447``; deploy/router.json5 and deploy/client.json5 are
examples. Setting ``RUST_LOG`` (e.g. ``RUST_LOG=info``) turns on zenoh's own
log, which it writes to stdout.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import time
from collections.abc import Iterator, Sequence

import zenoh

from ..errors import ConfigError, Rd2ocError

#: Where the router listens and clients connect by default.
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
#: Link lease (ms) the agents use, so a hung agent's liveliness token goes in about this long.
AGENT_LEASE_MS = 2000
MODES = ("router", "peer", "client")
#: Zenoh settings the world and the agents apply before the user's ``--zenoh-set``:
#: zenoh's shared-memory transport maps a 16 MB pool (or two) into every process that
#: sends or receives a message above 3 kB, while the swarm's messages are a few kB, so
#: it is off (``--zenoh-set transport/shared_memory/enabled=true`` turns it back on).
NO_SHM = (("transport/shared_memory/enabled", "false"),)
#: Zenoh settings that name a file for TLS or user/password authentication.
SECURITY_FILES = (
    "transport/link/tls/root_ca_certificate",
    "transport/link/tls/listen_private_key",
    "transport/link/tls/listen_certificate",
    "transport/link/tls/connect_private_key",
    "transport/link/tls/connect_certificate",
    "transport/auth/usrpwd/dictionary_file",
)


class BusError(Rd2ocError, RuntimeError):
    """A zenoh session could not be opened (nothing listening, port in use, ...)."""


def _default_json(key: str) -> str:
    return zenoh.Config().get_json(key)


def _set(conf: zenoh.Config, key: str, value: str, what: str) -> None:
    try:
        conf.insert_json5(key, value)
    except zenoh.ZError as exc:
        raise ConfigError(f"{what}: zenoh refused {key} = {value} ({_short(exc)})") from None


def _short(exc: BaseException) -> str:
    text = str(exc)
    return text.split(" at /", 1)[0].strip()[:300]


def _endpoints(values: Sequence[str], name: str) -> list[str]:
    out = []
    for v in values:
        if not isinstance(v, str) or "/" not in v or not v.strip():
            raise ConfigError(f"{name}: expected endpoints like {DEFAULT_ENDPOINT!r}, got {v!r}")
        out.append(v.strip())
    return out


def zenoh_config(
    mode: str,
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    config_file: str | os.PathLike | None = None,
    lease_ms: int | None = None,
    overrides: Sequence[tuple[str, str]] = (),
    default_listen: Sequence[str] | None = None,
    default_connect: Sequence[str] | None = None,
) -> zenoh.Config:
    """Build a zenoh configuration (see the module docstring for the order).

    Parameters
    ----------
    mode : str
        ``"router"``, ``"peer"`` or ``"client"``; overrides the file's mode.
    listen, connect : Sequence[str]
        Endpoints (``tcp/host:port``, ``udp/...``, ``ws/...``,
        ``unixsock-stream/path``); given ones replace the file's.
    config_file : str or PathLike or None
        A zenoh JSON5 configuration file.
    lease_ms : int or None
        ``transport/link/tx/lease``: how long (ms) a silent peer keeps its
        session, hence its liveliness tokens.
    overrides : Sequence[tuple[str, str]]
        ``(key, json5 value)`` pairs applied last with ``insert_json5``.
    default_listen, default_connect : Sequence[str] or None
        Endpoints used when neither the arguments nor the file set any; None
        means the mode's default: a router listens on
        :data:`DEFAULT_ENDPOINT`, a client connects to it, a peer does
        neither.

    Returns
    -------
    zenoh.Config

    Raises
    ------
    ConfigError
        A missing or invalid file (naming it), a bad mode, endpoint, lease or
        override (naming it).
    """
    if mode not in MODES:
        raise ConfigError(f"mode: expected one of {list(MODES)}, got {mode!r}")
    if default_listen is None:
        default_listen = (DEFAULT_ENDPOINT,) if mode == "router" else ()
    if default_connect is None:
        default_connect = (DEFAULT_ENDPOINT,) if mode == "client" else ()
    listen = _endpoints(listen, "listen")
    connect = _endpoints(connect, "connect")
    if config_file is not None:
        path = os.fspath(config_file)
        if not os.path.isfile(path):
            raise ConfigError(f"zenoh config file {path!r}: no such file")
        try:
            conf = zenoh.Config.from_file(path)
        except zenoh.ZError as exc:
            raise ConfigError(f"zenoh config file {path!r}: {_short(exc)}") from None
    else:
        conf = zenoh.Config()
    _set(conf, "mode", json.dumps(mode), "mode")
    if conf.get_json("scouting/multicast/enabled") == "null":
        _set(conf, "scouting/multicast/enabled", "false", "scouting")
    if conf.get_json("scouting/multicast/enabled") == "false" and conf.get_json("scouting/delay") == "null":
        _set(conf, "scouting/delay", "0", "scouting")
    for key, given, default in (
        ("listen/endpoints", listen, default_listen),
        ("connect/endpoints", connect, default_connect),
    ):
        if given:
            _set(conf, key, json.dumps(given), key.split("/")[0])
        elif default and conf.get_json(key) == _default_json(key):
            _set(conf, key, json.dumps(_endpoints(default, key.split("/")[0])), key.split("/")[0])
    if lease_ms is not None:
        if isinstance(lease_ms, bool) or not isinstance(lease_ms, int) or lease_ms < 100:
            raise ConfigError(f"lease_ms: expected an integer number of milliseconds >= 100, got {lease_ms!r}")
        _set(conf, "transport/link/tx/lease", str(lease_ms), "lease_ms")
    for item in overrides:
        if not (isinstance(item, (tuple, list)) and len(item) == 2):
            raise ConfigError(f"overrides: expected (key, json5 value) pairs, got {item!r}")
        key, value = item
        _set(conf, str(key), str(value), f"override {key}")
    check_security(conf)
    return conf


def _setting(conf: zenoh.Config, key: str) -> object:
    try:
        return json.loads(conf.get_json(key))
    except (zenoh.ZError, ValueError):
        return None


def check_security(conf: zenoh.Config) -> None:
    """Check the TLS and user/password settings of ``conf``: named files exist, user and password go together.

    Raises
    ------
    ConfigError
        Naming the setting and the file.
    """
    for key in SECURITY_FILES:
        path = _setting(conf, key)
        if path is not None and not (isinstance(path, str) and os.path.isfile(path)):
            raise ConfigError(f"{key}: no such file {path!r}")
    user = _setting(conf, "transport/auth/usrpwd/user")
    password = _setting(conf, "transport/auth/usrpwd/password")
    if (user is None) != (password is None):
        given, missing = ("user", "password") if password is None else ("password", "user")
        raise ConfigError(f"transport/auth/usrpwd: a {given} without a {missing}; set both (or neither)")


def _secure_hint(conf: zenoh.Config) -> str:
    """What to check when a session with TLS or user/password authentication does not open."""
    eps = _setting(conf, "connect/endpoints")
    eps = eps if isinstance(eps, list) else []
    tls = any(str(e).startswith("tls/") for e in eps)
    usrpwd = _setting(conf, "transport/auth/usrpwd/user") is not None
    if not (tls or usrpwd):
        return ""
    checks = (
        ["the CA certificate (transport/link/tls/root_ca_certificate) and the router's name in the endpoint"]
        if tls
        else []
    ) + (["the user and password"] if usrpwd else [])
    return f" (if the router is up, it refused to authenticate this session: check {' and '.join(checks)})"


def parse_override(text: str) -> tuple[str, str]:
    """``"KEY=JSON5"`` -> ``(KEY, JSON5)``, for ``--zenoh-set`` (argparse type)."""
    key, sep, value = text.partition("=")
    if not sep or not key.strip() or not value.strip():
        raise argparse.ArgumentTypeError(f"expected KEY=JSON5 (e.g. transport/link/tx/lease=2000), got {text!r}")
    return key.strip(), value.strip()


def add_zenoh_arguments(
    parser: argparse.ArgumentParser,
    default_listen: Sequence[str] | None = None,
    default_connect: Sequence[str] | None = None,
) -> argparse.ArgumentParser:
    """Add ``--listen``, ``--connect`` (repeatable), ``--zenoh-config`` and ``--zenoh-set``.

    The defaults (None: the mode's, see :func:`zenoh_config`) are stored on
    the parser (``zenoh_default_listen``, ``zenoh_default_connect``) rather
    than in the options, so that a file's endpoints win over them;
    :func:`config_from_args` applies them.
    """
    group = parser.add_argument_group("zenoh")
    group.add_argument(
        "--listen", action="append", default=None, metavar="EP",
        help=f"endpoint to listen on, repeatable (default: {_describe(default_listen, 'router')}, or the config file's)",
    )  # fmt: skip
    group.add_argument(
        "--connect", action="append", default=None, metavar="EP",
        help=f"endpoint to connect to, repeatable (default: {_describe(default_connect, 'client')}, or the config file's)",
    )  # fmt: skip
    group.add_argument(
        "--zenoh-config", default=None, metavar="FILE", help="zenoh JSON5 configuration file (any zenoh setting)"
    )
    group.add_argument(
        "--zenoh-set", action="append", default=None, type=parse_override, metavar="KEY=JSON5",
        help="set one zenoh option, applied last, repeatable (e.g. transport/link/tx/lease=2000)",
    )  # fmt: skip
    parser.set_defaults(
        zenoh_default_listen=None if default_listen is None else tuple(default_listen),
        zenoh_default_connect=None if default_connect is None else tuple(default_connect),
    )
    return parser


def _describe(default: Sequence[str] | None, mode: str) -> str:
    if default is None:
        return f"{DEFAULT_ENDPOINT} for a {mode}, none otherwise"
    return ", ".join(default) or "none"


def config_from_args(args: argparse.Namespace, mode: str, lease_ms: int | None = None) -> zenoh.Config:
    """:func:`zenoh_config` from options added by :func:`add_zenoh_arguments`."""
    return zenoh_config(
        mode,
        listen=getattr(args, "listen", None) or (),
        connect=getattr(args, "connect", None) or (),
        config_file=getattr(args, "zenoh_config", None),
        lease_ms=lease_ms,
        overrides=getattr(args, "zenoh_set", None) or (),
        default_listen=getattr(args, "zenoh_default_listen", None),
        default_connect=getattr(args, "zenoh_default_connect", None),
    )


def endpoints(conf: zenoh.Config, key: str = "listen/endpoints") -> list[str]:
    """The endpoints a configuration lists under ``key`` (for the mode it is in, if per mode)."""
    value = json.loads(conf.get_json(key))
    if isinstance(value, dict):
        mode = json.loads(conf.get_json("mode")) or "peer"
        value = value.get(mode, [])
    return [str(v) for v in value]


def open_with_retry(conf: zenoh.Config, wait_s: float = 0.0, interval_s: float = 0.1) -> zenoh.Session:
    """``zenoh.open(conf)``, retried for up to ``wait_s`` seconds (e.g. while a router starts).

    Raises
    ------
    BusError
        If it still fails after ``wait_s`` (the message gives zenoh's reason).
    """
    zenoh.try_init_log_from_env()
    start = time.monotonic()
    deadline = start + max(0.0, wait_s)
    while True:
        try:
            return zenoh.open(conf)
        except zenoh.ZError as exc:
            if time.monotonic() >= deadline:
                tried = time.monotonic() - start
                raise BusError(f"cannot open a zenoh session (tried for {tried:.1f} s): {_short(exc)}"
                               f"{_secure_hint(conf)}") from None  # fmt: skip
        time.sleep(interval_s)


@contextlib.contextmanager
def open_session(conf: zenoh.Config, wait_s: float = 0.0) -> Iterator[zenoh.Session]:
    """Open a session and close it on exit, whatever happens.

    Closing undeclares every subscriber, queryable and liveliness token the
    session declared (a callback subscriber left declared hangs the
    interpreter at exit). Never fork while it is open.

    Raises
    ------
    BusError
        If the session cannot be opened within ``wait_s`` seconds.
    """
    session = open_with_retry(conf, wait_s)
    try:
        yield session
    finally:
        with contextlib.suppress(Exception):
            session.close()
