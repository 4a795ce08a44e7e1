"""Linux network namespaces joined by veth pairs: several "hosts" on one machine.

A :class:`Star` is one hub namespace and ``leaves`` leaf namespaces, each
leaf joined to the hub by its own veth pair on its own /24 subnet
(``10.77.<i>.1`` on the hub's end, ``10.77.<i>.2`` on the leaf's, ``i`` from
1), with ``lo`` up everywhere. Processes run inside a namespace through
``ip netns exec`` (:meth:`Star.command`); a leaf's link is cut and restored
with ``ip link set ... down|up`` (:meth:`Star.set_link`); interface byte
counters come from ``/sys/class/net/<if>/statistics`` read inside the
namespace (:meth:`Star.counters`).

Names are unique per process and per star (``r2o<pid>-<n>h``,
``r2o<pid>-<n>l<i>``, the pid in base 36), so runs in parallel never meet,
and the addresses are private to each star's namespaces. :meth:`Star.close`
ends every process still inside the star's namespaces (by pid, from
``ip netns pids``) and deletes them (which deletes their veth pairs); it runs
on ``with`` exit, whatever happened. :func:`remove_stale` deletes the
namespaces of stars whose creating process is gone (a run that was killed).

Everything here needs root (CAP_SYS_ADMIN and CAP_NET_ADMIN) and iproute2;
:func:`unavailable_reason` says in one line why namespaces cannot be made.
"""

from __future__ import annotations

import contextlib
import itertools
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from rd2oc_swarm.errors import Rd2ocError

#: First two octets of every star's subnets (private to its namespaces).
SUBNET_PREFIX = "10.77"
_PREFIX = "r2o"
_NAME = re.compile(rf"^{_PREFIX}([0-9a-z]+)-[0-9a-z]+[hl][0-9]*$")
_counter = itertools.count()
_IP_TIMEOUT = 20.0


class NetnsError(Rd2ocError, RuntimeError):
    """An ``ip`` command failed (its command line and stderr are in the message)."""


def _b36(n: int) -> str:
    digits = "0123456789abcdefghijklmnopqrstuvwxyz"
    out = ""
    while True:
        n, r = divmod(n, 36)
        out = digits[r] + out
        if n == 0:
            return out


def ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    """Run ``ip ARGS...``; raise :class:`NetnsError` naming it if it fails and ``check``."""
    cmd = ["ip", *args]
    try:
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=_IP_TIMEOUT)
    except FileNotFoundError:
        raise NetnsError("`ip` (iproute2) is not installed") from None
    except subprocess.TimeoutExpired:
        raise NetnsError(f"`{' '.join(cmd)}` did not finish within {_IP_TIMEOUT:g} s") from None
    if check and done.returncode != 0:
        raise NetnsError(f"`{' '.join(cmd)}` failed: {done.stderr.strip() or f'exit code {done.returncode}'}")
    return done


_reason_cache: list[str | None] = []


def unavailable_reason() -> str | None:
    """Why network namespaces cannot be used here, or None when they can.

    Checks the platform, ``ip``, root, then creates and deletes a probe
    namespace with a veth pair (the only sure test of the capabilities).
    The answer is cached for the process.
    """
    if _reason_cache:
        return _reason_cache[0]
    reason: str | None = None
    if not sys.platform.startswith("linux"):
        reason = f"network namespaces need Linux (this is {sys.platform})"
    elif shutil.which("ip") is None:
        reason = "`ip` (iproute2) is not installed (apt-get install -y iproute2)"
    elif os.geteuid() != 0:
        reason = "creating network namespaces needs root (CAP_SYS_ADMIN, CAP_NET_ADMIN)"
    else:
        try:
            with Star(leaves=1):
                pass
        except NetnsError as exc:
            reason = f"cannot create network namespaces and veth pairs: {exc}"
    _reason_cache.append(reason)
    return reason


@dataclass(frozen=True)
class Link:
    """One veth pair of a :class:`Star`: the hub's end and the leaf's end, with their addresses."""

    leaf: str
    hub_if: str
    leaf_if: str
    hub_addr: str
    leaf_addr: str


class Star:
    """A hub namespace and ``leaves`` leaf namespaces, each joined to the hub by a veth pair.

    Parameters
    ----------
    leaves : int
        Number of leaf namespaces (0 to 250; 0: the hub alone, one isolated "host").

    Attributes
    ----------
    hub : str
        The hub namespace's name.
    leaves : list of str
        The leaf namespaces' names.
    links : list of Link
        ``links[i]`` joins ``leaves[i]`` to the hub on ``10.77.<i+1>.0/24``.

    Raises
    ------
    NetnsError
        From :meth:`open` (used by ``with``) when an ``ip`` command fails;
        whatever was made by then is removed first.
    """

    def __init__(self, leaves: int = 2) -> None:
        if isinstance(leaves, bool) or not isinstance(leaves, int) or not 0 <= leaves <= 250:
            raise ValueError(f"leaves: expected an integer from 0 to 250, got {leaves!r}")
        base = f"{_PREFIX}{_b36(os.getpid())}-{_b36(next(_counter))}"
        self.hub = f"{base}h"
        self.leaves = [f"{base}l{i}" for i in range(1, leaves + 1)]
        self.links = [
            Link(leaf, f"{base}h{i}", f"{base}l{i}", f"{SUBNET_PREFIX}.{i}.1", f"{SUBNET_PREFIX}.{i}.2")
            for i, leaf in enumerate(self.leaves, start=1)
        ]
        self._made: list[str] = []

    @property
    def namespaces(self) -> list[str]:
        """Every namespace of the star, hub first."""
        return [self.hub, *self.leaves]

    def open(self) -> Star:
        """Create the namespaces and links; on failure remove what was made and raise."""
        try:
            for ns in self.namespaces:
                ip("netns", "add", ns)
                self._made.append(ns)
                ip("-n", ns, "link", "set", "lo", "up")
            for link in self.links:
                ip("link", "add", link.hub_if, "netns", self.hub, "type", "veth", "peer", "name", link.leaf_if,
                   "netns", link.leaf)  # fmt: skip
                ip("-n", self.hub, "addr", "add", f"{link.hub_addr}/24", "dev", link.hub_if)
                ip("-n", link.leaf, "addr", "add", f"{link.leaf_addr}/24", "dev", link.leaf_if)
                ip("-n", self.hub, "link", "set", link.hub_if, "up")
                ip("-n", link.leaf, "link", "set", link.leaf_if, "up")
        except BaseException:
            self.close()
            raise
        return self

    def __enter__(self) -> Star:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------ using it
    def command(self, ns: str, cmd: Sequence[str]) -> list[str]:
        """``cmd`` run inside namespace ``ns`` (``ip netns exec NS CMD...``; the process is ``cmd`` itself)."""
        if ns not in self.namespaces:
            raise ValueError(f"ns: {ns!r} is not a namespace of this star ({', '.join(self.namespaces)})")
        return ["ip", "netns", "exec", ns, *cmd]

    def set_link(self, leaf: int, up: bool) -> None:
        """Bring the leaf end of ``links[leaf]`` up or down (down: that leaf is cut off from the hub)."""
        link = self.links[leaf]
        ip("-n", link.leaf, "link", "set", link.leaf_if, "up" if up else "down")

    def counters(self, ns: str, ifname: str) -> tuple[int, int]:
        """``(rx_bytes, tx_bytes)`` of interface ``ifname`` in namespace ``ns``."""
        script = f"cat /sys/class/net/{ifname}/statistics/rx_bytes /sys/class/net/{ifname}/statistics/tx_bytes"
        done = subprocess.run(self.command(ns, ["sh", "-c", script]), capture_output=True, text=True,
                              timeout=_IP_TIMEOUT)  # fmt: skip
        values = done.stdout.split()
        if done.returncode != 0 or len(values) != 2:
            raise NetnsError(f"counters of {ifname} in {ns}: {done.stderr.strip() or done.stdout.strip()}")
        return int(values[0]), int(values[1])

    def pids(self) -> list[int]:
        """The processes running inside the star's namespaces now."""
        out: list[int] = []
        for ns in self._made:
            done = ip("netns", "pids", ns, check=False)
            out += [int(p) for p in done.stdout.split() if p.isdigit()]
        return out

    def close(self, grace: float = 3.0) -> list[int]:
        """End the processes left inside (SIGTERM, then SIGKILL after ``grace`` s), delete the namespaces.

        Idempotent. Returns the pids that were still running when it was called.
        """
        left = self.pids()
        _end(left, grace)
        for ns in reversed(self._made):
            ip("netns", "del", ns, check=False)
        self._made.clear()
        return left


def _end(pids: Sequence[int], grace: float) -> None:
    for sig in (signal.SIGTERM, signal.SIGKILL):
        alive = [p for p in pids if Path(f"/proc/{p}").exists()]
        if not alive:
            return
        for p in alive:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.kill(p, sig)
        deadline = time.monotonic() + grace
        while time.monotonic() < deadline and any(_running(p) for p in alive):
            time.sleep(0.05)


def _running(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state != "Z"


def remove_stale() -> list[str]:
    """Delete the namespaces of stars whose creating process no longer runs; their names.

    Only names of this module's pattern (``r2o<pid>-...``) are touched.
    """
    done = ip("netns", "list", check=False)
    removed = []
    for line in done.stdout.splitlines():
        name = line.split()[0] if line.split() else ""
        m = _NAME.match(name)
        if m is None or Path(f"/proc/{int(m.group(1), 36)}").exists():
            continue
        pids = [int(p) for p in ip("netns", "pids", name, check=False).stdout.split() if p.isdigit()]
        _end(pids, 2.0)
        if ip("netns", "del", name, check=False).returncode == 0:
            removed.append(name)
    return removed
