"""The layers of the house (docs/architecture.md): what each package may import, read from the source's imports."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
METHOD = ("rd2oc_swarm/manifolds", "rd2oc_swarm/control", "rd2oc_swarm/coverage", "rd2oc_swarm/sim.py")
#: Neither the wire, nor processes, nor the network libraries: the method runs the same in every face.
METHOD_MAY_NOT = ("rd2oc_swarm.wire", "rd2oc_swarm.runtime", "rd2oc_swarm.runs", "rd2oc_swarm.cli", "world", "agent",
                  "zenoh", "msgspec", "msgpack", "subprocess", "multiprocessing", "socket")  # fmt: skip
#: The launcher's own modules: the world and the agent never need them.
LAUNCHER = ("rd2oc_swarm.runtime.supervisor", "rd2oc_swarm.runtime.options", "rd2oc_swarm.runtime.admin",
            "rd2oc_swarm.runtime.starter", "rd2oc_swarm.cli_swarm", "rd2oc_swarm.cli")  # fmt: skip


def imports(path: Path) -> set[str]:
    """Absolute names of the modules ``path`` imports (relative imports resolved against its package)."""
    package = path.relative_to(ROOT).with_suffix("").parts[:-1]
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = list(package[: len(package) - node.level + 1]) if node.level else []
            module = ".".join([*base, *(node.module.split(".") if node.module else [])])
            out.add(module)
            out.update(f"{module}.{alias.name}" for alias in node.names)
    return out


def _within(name: str, prefixes: tuple[str, ...]) -> bool:
    return any(name == p or name.startswith(p + ".") for p in prefixes)


def _files(*places: str) -> list[Path]:
    """The Python files of ``places`` (folders, searched whole, or single files)."""
    return sorted(p for f in places for p in ([ROOT / f] if f.endswith(".py") else (ROOT / f).rglob("*.py")))


def test_imports_are_read_with_relative_ones_resolved():
    found = imports(ROOT / "rd2oc_swarm/control/controller.py")
    assert "rd2oc_swarm.coverage.ledger" in found and "rd2oc_swarm.control.bounds" in found
    assert "rd2oc_swarm.runtime.processes" in imports(ROOT / "world/world.py")


@pytest.mark.parametrize("path", _files(*METHOD), ids=lambda p: str(p.relative_to(ROOT)))
def test_the_method_packages_import_nothing_of_the_wire_or_of_processes(path):
    bad = sorted(name for name in imports(path) if _within(name, METHOD_MAY_NOT))
    assert not bad, f"{path.relative_to(ROOT)} imports {bad}"


@pytest.mark.parametrize("path", _files("world", "agent"), ids=lambda p: str(p.relative_to(ROOT)))
def test_the_world_and_the_agent_import_nothing_of_the_launcher(path):
    bad = sorted(name for name in imports(path) if _within(name, LAUNCHER))
    assert not bad, f"{path.relative_to(ROOT)} imports {bad}"
