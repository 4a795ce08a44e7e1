"""What ``rd2oc-swarm launch`` was asked: pieces, agent ids, endpoints, and the checked options."""

from __future__ import annotations

import argparse
import errno
import socket
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from .processes import python_module

#: The pieces ``rd2oc-swarm launch`` can start (``--pieces``), in the order it starts them.
PIECES = ("router", "world", "agents")
#: The launcher's router endpoint when none is given (``bus.DEFAULT_ENDPOINT``, without importing zenoh).
DEFAULT_LISTEN = "tcp/127.0.0.1:7447"


def client_endpoint(listen: str) -> str:
    """Where a client on this host connects to reach a router listening on ``listen``.

    ``tcp/0.0.0.0:P`` and ``tcp/[::]:P`` become ``tcp/127.0.0.1:P`` and
    ``tcp/[::1]:P``; anything else is returned as is.
    """
    proto, _, addr = listen.partition("/")
    host, sep, port = addr.rpartition(":")
    if sep and host in ("0.0.0.0", "[::]"):
        host = "127.0.0.1" if host == "0.0.0.0" else "[::1]"
        return f"{proto}/{host}:{port}"
    return listen


def tcp_address(endpoint: str) -> tuple[str, int] | None:
    """``(host, port)`` of a ``tcp/HOST:PORT`` endpoint (IPv4 or a name; no options), else None."""
    if not endpoint.startswith("tcp/") or "#" in endpoint or "?" in endpoint:
        return None
    host, sep, port = endpoint[4:].rpartition(":")
    if not sep or not host or "[" in host or not port.isdigit() or not 0 < int(port) < 65536:
        return None
    return host, int(port)


def tcp_endpoint_taken(endpoint: str) -> bool:
    """Whether a ``tcp/HOST:PORT`` endpoint cannot be bound now (something listens there); False for others."""
    address = tcp_address(endpoint)
    if address is None:
        return False
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(address)
        except OSError as exc:
            return exc.errno == errno.EADDRINUSE
    return False


def parse_pieces(text: str) -> frozenset[str]:
    """``--pieces``: a comma-separated subset of :data:`PIECES`, e.g. ``router,agents`` (argparse type)."""
    names = [t.strip() for t in text.split(",")]
    if not all(names):
        raise argparse.ArgumentTypeError(f"expected a comma-separated list of {', '.join(PIECES)}, got {text!r}")
    for name in names:
        if name not in PIECES:
            raise argparse.ArgumentTypeError(
                f"unknown piece {name!r} in {text!r}: expected some of {', '.join(PIECES)}"
            )
    if len(set(names)) != len(names):
        raise argparse.ArgumentTypeError(f"a piece is named twice in {text!r}")
    return frozenset(names)


def parse_ids(text: str) -> list[int]:
    """``--ids``: agent ids as ``A-B`` (inclusive), ``3,4,7``, or both (``0-3,7``); sorted (argparse type)."""
    from ..wire.keys import MAX_AGENT_ID

    ids: list[int] = []
    for part in text.split(","):
        lo, sep, hi = part.strip().partition("-")
        if not lo.isdigit() or (sep and not hi.isdigit()):
            raise argparse.ArgumentTypeError(f"expected agent ids like 0-3, 3,4,7 or 0-3,7, got {text!r}")
        a, b = int(lo), int(hi) if sep else int(lo)
        if a > b:
            raise argparse.ArgumentTypeError(f"empty id range {part.strip()!r} in {text!r}: write the smaller id first")
        if b > MAX_AGENT_ID:
            raise argparse.ArgumentTypeError(f"agent id {b} in {text!r} is above the largest id, {MAX_AGENT_ID}")
        ids += range(a, b + 1)
    twice = sorted({i for i in ids if ids.count(i) > 1})
    if twice:
        raise argparse.ArgumentTypeError(f"agent id {twice[0]} is given twice in {text!r}")
    return sorted(ids)


def format_ids(ids: Iterable[int]) -> str:
    """Ids as :func:`parse_ids` reads them, runs compressed: ``[0, 1, 2, 5]`` -> ``"0-2,5"``."""
    ids = sorted(ids)
    runs: list[str] = []
    start = prev = None
    for i in [*ids, None]:
        if start is not None and (i is None or i != prev + 1):
            runs.append(str(start) if start == prev else f"{start}-{prev}")
            start = None
        if i is not None and start is None:
            start = i
        prev = i
    return ",".join(runs)


def router_listen(listen: Sequence[str], config_file: str | None) -> list[str]:
    """The endpoints a launcher's router listens on: ``listen`` if given, else the file's, else the default.

    Raises
    ------
    ConfigError
        If ``config_file`` cannot be read as a zenoh configuration.
    """
    import zenoh

    from ..wire import bus

    if listen:
        return list(listen)
    if config_file is not None:
        conf = bus.zenoh_config("router", config_file=config_file, default_listen=())
        # zenoh's own default (tcp/[::]:7447 for a router) is not the file's choice
        if conf.get_json("listen/endpoints") != zenoh.Config().get_json("listen/endpoints"):
            given = bus.endpoints(conf)
            if given:
                return given
    return [bus.DEFAULT_ENDPOINT]


# ----------------------------------------------------------- launch
@dataclass
class LaunchOptions:
    """What ``rd2oc-swarm launch`` was asked (see :func:`launch`).

    Attributes
    ----------
    scenario_args : list of str
        Passed to the world as is: ``--scenario``/``--config`` and overrides.
    agents : int
        The scenario's team size after overrides (the default agent ids are ``0 .. agents-1``).
    swarm : str
    listen : list of str
        The router's endpoints (a string is taken as one); this host's world
        and agents connect to the first (:func:`client_endpoint`). Only with
        the router piece.
    run_dir : Path
    mode : str
        ``lockstep`` or ``realtime``.
    zenoh_config : str or None
        Zenoh configuration of the world, the agents and the launcher's own
        session (and of the router, unless ``router_config`` is given).
    zenoh_set : list of (key, value)
    ready_timeout : float
        Seconds to wait for the world and every agent.
    world_args : list of str
        Further options for the world.
    pieces : frozenset of str
        What this launcher starts: a subset of :data:`PIECES` (default all three).
    agent_ids : list of int or None
        The agents this launcher starts (None: ``0 .. agents-1``).
    connect : list of str
        Without the router piece: the router (on another host, or started
        separately) that the world and agents connect to.
    router_connect : list of str
        Routers on other hosts that this launcher's router connects to.
    router_config : str or None
        The router's own zenoh configuration file.
    agent_args : list of str
        Further options for every agent (e.g. ``--world-timeout 60``).
    key_file : str or None
        The swarm's master key (secure profile): passed to the world; each
        agent started here gets its own key file, ``<run_dir>/keys/agent-<i>.key``
        (mode 0600, removed when the launcher ends). None: unsigned messages.
    resume : bool
        The world goes on with the run in ``run_dir`` from its journal
        (``launch --resume``) instead of starting one.
    """

    scenario_args: list[str]
    agents: int
    swarm: str
    listen: list[str]
    run_dir: Path
    mode: str = "lockstep"
    zenoh_config: str | None = None
    zenoh_set: list[tuple[str, str]] = field(default_factory=list)
    ready_timeout: float = 60.0
    world_args: list[str] = field(default_factory=list)
    pieces: frozenset[str] = frozenset(PIECES)
    agent_ids: list[int] | None = None
    connect: list[str] = field(default_factory=list)
    router_connect: list[str] = field(default_factory=list)
    router_config: str | None = None
    agent_args: list[str] = field(default_factory=list)
    key_file: str | None = None
    resume: bool = False

    def __post_init__(self) -> None:
        if isinstance(self.listen, str):
            self.listen = [self.listen]
        self.pieces = frozenset(self.pieces)

    @property
    def ids(self) -> list[int]:
        """The ids of the agents this launcher starts (none without the agents piece)."""
        if "agents" not in self.pieces:
            return []
        return list(range(self.agents)) if self.agent_ids is None else list(self.agent_ids)

    @property
    def client_connect(self) -> list[str]:
        """Where this launcher's world, agents and own session connect."""
        if "router" in self.pieces:
            return [client_endpoint(self.listen[0] if self.listen else DEFAULT_LISTEN)]
        return list(self.connect)

    def check(self) -> None:
        """Refuse combinations that cannot work, naming the options.

        Raises
        ------
        ConfigError
        """
        from ..errors import ConfigError

        unknown = sorted(set(self.pieces) - set(PIECES))
        if not self.pieces or unknown:
            raise ConfigError(
                f"--pieces: expected some of {', '.join(PIECES)}, got {', '.join(sorted(self.pieces)) or 'none'}"
            )
        named = ",".join(p for p in PIECES if p in self.pieces)
        if "router" in self.pieces:
            if self.connect:
                raise ConfigError(
                    f"--connect is for a launcher that starts no router (--pieces {named} starts one, and this "
                    "host's processes connect to it at --listen); to join it to other hosts' routers use --router-connect"
                )
        else:
            if not self.connect:
                served = " and ".join(p for p in ("world", "agents") if p in self.pieces)
                raise ConfigError(f"--pieces {named} starts no router: give --connect EP, the router the {served} join")
            for option, given in (("--listen", self.listen), ("--router-connect", self.router_connect),
                                  ("--router-config", self.router_config)):  # fmt: skip
                if given:
                    raise ConfigError(f"{option} configures this launcher's router, but --pieces {named} starts none "
                                      "(add router to --pieces, or drop the option)")  # fmt: skip
        if "agents" not in self.pieces:
            if self.agent_ids is not None:
                raise ConfigError(f"--ids names the agents to start, but --pieces {named} starts none")
            if self.agent_args:
                raise ConfigError(f"{self.agent_args[0]} is an agents' option, but --pieces {named} starts no agents")
        elif not self.ids:
            raise ConfigError("--ids: no agent to start")

    def zenoh_args(self, connect: Sequence[str]) -> list[str]:
        """``--connect``, ``--zenoh-config`` and ``--zenoh-set`` options for a world or agent connecting to ``connect``."""
        args: list[str] = []
        for ep in connect:
            args += ["--connect", ep]
        if self.zenoh_config:
            args += ["--zenoh-config", self.zenoh_config]
        for key, value in self.zenoh_set:
            args += ["--zenoh-set", f"{key}={value}"]
        return args

    def router_command(self) -> list[str]:
        """``python -m rd2oc_swarm.runtime.router`` with this launcher's router options."""
        cmd = python_module("rd2oc_swarm.runtime.router")
        for ep in self.listen or [DEFAULT_LISTEN]:
            cmd += ["--listen", ep]
        for ep in self.router_connect:
            cmd += ["--connect", ep]
        config = self.router_config or self.zenoh_config
        if config:
            cmd += ["--zenoh-config", config]
        return cmd
