"""The docs against the code: each test fails, naming what differs, when a doc drifts from what it describes.

- docs/scenarios.md: the named-scenario table against ``named_scenario`` (every
  cell, every scenario), the keys table against what ``parse_scenario``
  accepts, and the defaults it states against a parsed minimal scenario;
- docs/swarm.md: the ``launch`` options table against ``rd2oc-swarm launch``'s parser;
- docs/protocol.md: every message struct of :mod:`rd2oc_swarm.wire.messages`
  (its field table: names, msgpack types, required or not), the schema
  version, the limits table, the key expressions and the delta's part columns;
- the docs this file keeps: no reference to files outside the repository,
  and every module, object and file they name exists.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import math
import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import msgspec
import msgspec.inspect as mi
import pytest

from rd2oc_swarm import scenario as scenario_module
from rd2oc_swarm.cli import build_parser
from rd2oc_swarm.coverage import delta
from rd2oc_swarm.scenario import SCENARIOS, Scenario, named_scenario, parse_scenario
from rd2oc_swarm.wire import auth, keys, messages

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
#: The docs whose every reference the tests check (the others have owners of their own).
CHECKED_DOCS = ("protocol.md", "scenarios.md", "deploy.md", "security.md")


# ====================================================================== markdown
@dataclass
class Table:
    line: int  # 1-based line of the header row
    header: list[str]
    rows: list[list[str]]

    def column(self, name: str) -> int | None:
        """Index of the column whose normalized header is ``name`` (None: no such column)."""
        names = [_norm_header(h) for h in self.header]
        return names.index(name) if name in names else None


@dataclass
class Section:
    level: int
    title: str
    line: int  # 1-based line of the heading
    body: str  # the text up to the next heading of any level


_PIPE = re.compile(r"(?<!\\)\|")
_SEPARATOR = re.compile(r"^\s*\|?\s*:?-{3,}:?\s*(\|\s*:?-{3,}:?\s*)*\|?\s*$")
_HEADING = re.compile(r"^(#{1,6})\s+(.*?)\s*#*\s*$")


def _read(name: str) -> str:
    path = DOCS / name
    assert path.is_file(), f"docs/{name} is missing"
    return path.read_text(encoding="utf-8")


def _cells(line: str) -> list[str]:
    """The cells of a table row; ``\\|`` is a pipe inside a cell."""
    text = line.strip()
    if text.startswith("|"):
        text = text[1:]
    if text.endswith("|") and not text.endswith("\\|"):
        text = text[:-1]
    return [c.strip().replace("\\|", "|") for c in _PIPE.split(text)]


def _outside_fences(text: str) -> Iterator[tuple[int, str]]:
    """(1-based line number, line) of every line outside fenced code blocks."""
    fenced = False
    for no, line in enumerate(text.splitlines(), start=1):
        if line.lstrip().startswith("```"):
            fenced = not fenced
            continue
        if not fenced:
            yield no, line


def tables(text: str, first_line: int = 1) -> list[Table]:
    """Every markdown table of ``text`` (outside code blocks): a header row, a separator row, the rows."""
    lines = list(_outside_fences(text))
    out: list[Table] = []
    i = 0
    while i < len(lines):
        no, line = lines[i]
        nxt = lines[i + 1][1] if i + 1 < len(lines) else ""
        if line.lstrip().startswith("|") and _SEPARATOR.match(nxt) and lines[i + 1][0] == no + 1:
            header = _cells(line)
            rows = []
            j = i + 2
            while j < len(lines) and lines[j][1].lstrip().startswith("|") and lines[j][0] == lines[j - 1][0] + 1:
                rows.append(_cells(lines[j][1]))
                j += 1
            out.append(Table(no + first_line - 1, header, rows))
            i = j
        else:
            i += 1
    return out


def sections(text: str) -> list[Section]:
    """Every heading of ``text`` (outside code blocks) with the text up to the next heading."""
    all_lines = text.splitlines()
    heads = [(no, _HEADING.match(line)) for no, line in _outside_fences(text)]
    heads = [(no, m) for no, m in heads if m]
    out = []
    for k, (no, m) in enumerate(heads):
        end = heads[k + 1][0] - 1 if k + 1 < len(heads) else len(all_lines)
        out.append(Section(len(m.group(1)), m.group(2), no, "\n".join(all_lines[no:end])))
    return out


def _norm_header(text: str) -> str:
    """A header cell without markup, units in parentheses or case: ``dt (s)`` -> ``dt``."""
    text = re.sub(r"\([^)]*\)", "", text.replace("`", "").replace("*", ""))
    return " ".join(text.lower().split())


def _code(cell: str) -> list[str]:
    """The backticked spans of a cell."""
    return re.findall(r"`([^`]+)`", cell)


def _plain(cell: str) -> str:
    """A cell without links' targets, backticks or emphasis."""
    cell = re.sub(r"\]\([^)]*\)", "]", cell)
    return cell.replace("`", "").replace("*", "").replace("[", "").replace("]", "")


_NUMBER = re.compile(r"(?<![\w.])[-+]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][-+]?\d+)?(?![\w.])", re.ASCII)


def _numbers(cell: str) -> list[float]:
    return [float(t) for t in _NUMBER.findall(_plain(cell).replace(",", " , "))]


def _same(a: float, b: float) -> bool:
    return math.isclose(a, b, rel_tol=1e-12, abs_tol=0.0)


def _same_list(got: list[float], want: list[float] | tuple) -> bool:
    return len(got) == len(want) and all(_same(g, float(w)) for g, w in zip(got, want, strict=True))


# ====================================================================== scenarios.md
def _scenario_table() -> Table:
    found = [t for t in tables(_read("scenarios.md")) if t.header and _norm_header(t.header[0]) == "scenario"]
    assert len(found) == 1, (
        f"docs/scenarios.md: expected one table whose first column is 'scenario' "
        f"(the named scenarios), found {len(found)}"
    )
    return found[0]


def _one_number(cell: str) -> float | str:
    got = _numbers(cell)
    return got[0] if len(got) == 1 else f"expected one number, found {len(got)}"


def _check_manifold(cell: str, s: Scenario) -> str | None:
    m = s.manifold
    words = re.findall(r"[a-z]+", _plain(cell).lower())
    if not words or words[0] != m["kind"]:
        return f"kind: the doc says {words[0] if words else None!r}, the code has {m['kind']!r}"
    want = {"ellipsoid": list(m.get("axes", ())), "sphere": [m.get("radius")], "euclidean": [m.get("dim")]}[m["kind"]]
    if not _same_list(_numbers(cell), want):
        return f"the doc's numbers {_numbers(cell)} are not the code's {want}"
    return None


def _check_target(cell: str, s: Scenario) -> str | None:
    t = s.target
    text = _plain(cell).lower()
    words = re.findall(r"[a-z]+", text)
    if not words or words[0] != t["kind"]:
        return f"kind: the doc says {words[0] if words else None!r}, the code has {t['kind']!r}"
    problems = []
    if t["kind"] == "file":
        if Path(t["path"]).name.lower() not in text:
            problems.append(f"the file {Path(t['path']).name!r} is not named")
        return "; ".join(problems) or None
    samples = re.findall(r"(\d+)\s+samples?\b", text)
    if samples != [str(t["samples"])]:
        problems.append(f"samples: the doc says {samples or 'nothing'}, the code has {t['samples']}")
    if t["kind"] == "mixture":
        centres = re.findall(r"(\d+)\s+(?:centres?|centers?|modes?)\b", text)
        if centres != [str(len(t["centres"]))]:
            problems.append(f"centres: the doc says {centres or 'nothing'}, the code has {len(t['centres'])}")
    return "; ".join(problems) or None


def _check_capacity(cell: str, s: Scenario) -> str | None:
    got = _numbers(cell)
    caps = list(s.capacities)
    if len(got) == 1 and all(_same(got[0], c) for c in caps):
        return None
    if _same_list(got, caps):
        return None
    return f"the doc says {got}, the code has capacities {caps}"


def _check_convention(cell: str, s: Scenario) -> str | None:
    got = _plain(cell).strip().lower()
    return None if got == s.alpha_convention else f"the doc says {got!r}, the code has {s.alpha_convention!r}"


def _check_number(get):
    def check(cell: str, s: Scenario) -> str | None:
        got = _one_number(cell)
        want = get(s)
        if isinstance(got, str):
            return f"{got} in {cell!r} (the code has {want!r})"
        return None if _same(got, want) else f"the doc says {got:g}, the code has {want!r}"

    return check


def _check_start(cell: str, s: Scenario) -> str | None:
    return (
        None if _same_list(_numbers(cell), s.start) else f"the doc says {_numbers(cell)}, the code has {list(s.start)}"
    )


#: Column of the named-scenario table -> check of a cell against the scenario (None: the cell agrees).
SCENARIO_COLUMNS = {
    "manifold": _check_manifold,
    "target": _check_target,
    "agents": _check_number(lambda s: s.agents),
    "start": _check_start,
    "spread": _check_number(lambda s: s.spread),
    "capacity": _check_capacity,
    "alpha convention": _check_convention,
    "dt": _check_number(lambda s: s.dt),
    "horizon": _check_number(lambda s: s.horizon),
    "w_f": _check_number(lambda s: s.w_f),
    "comm range": _check_number(lambda s: s.comm_range),
    "default steps": _check_number(lambda s: s.steps),
    "seed": _check_number(lambda s: s.seed),
}
REQUIRED_SCENARIO_COLUMNS = ("manifold", "target", "agents", "start", "spread", "capacity", "alpha convention", "dt",
                             "horizon", "w_f", "comm range", "default steps")  # fmt: skip


def _scenario_rows() -> dict[str, list[str]]:
    table = _scenario_table()
    rows: dict[str, list[str]] = {}
    for row in table.rows:
        names = _code(row[0]) or [row[0].strip()]
        assert names[0] not in rows, f"docs/scenarios.md line {table.line}: scenario {names[0]!r} has two rows"
        rows[names[0]] = row
    return rows


def test_scenario_table_has_the_columns_it_should():
    table = _scenario_table()
    names = [_norm_header(h) for h in table.header[1:]]
    unknown = [n for n in names if n not in SCENARIO_COLUMNS]
    missing = [n for n in REQUIRED_SCENARIO_COLUMNS if n not in names]
    assert not unknown, f"docs/scenarios.md line {table.line}: columns this test cannot check: {unknown}"
    assert not missing, f"docs/scenarios.md line {table.line}: the named-scenario table lacks the columns {missing}"


def test_scenario_table_has_one_row_per_named_scenario():
    rows = _scenario_rows()
    missing = sorted(set(SCENARIOS) - set(rows))
    extra = sorted(set(rows) - set(SCENARIOS))
    assert not missing, f"docs/scenarios.md: no row for the scenarios {missing} of rd2oc_swarm.scenario.SCENARIOS"
    assert not extra, f"docs/scenarios.md: rows for scenarios that SCENARIOS does not define: {extra}"


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_scenario_table_row_matches_the_code(name):
    table = _scenario_table()
    row = _scenario_rows().get(name)
    if row is None:
        pytest.fail(f"docs/scenarios.md: no row for scenario {name!r}")
    assert len(row) == len(table.header), (
        f"docs/scenarios.md, scenario {name!r}: {len(row)} cells, the header has {len(table.header)}"
    )
    s = named_scenario(name)
    problems = []
    for header, cell in zip(table.header[1:], row[1:], strict=True):
        check = SCENARIO_COLUMNS.get(_norm_header(header))
        if check is None:
            continue  # reported by test_scenario_table_has_the_columns_it_should
        problem = check(cell, s)
        if problem:
            problems.append(f"  column {_norm_header(header)!r} ({cell!r}): {problem}")
    assert not problems, f"docs/scenarios.md, scenario {name!r} differs from named_scenario({name!r}):\n" + "\n".join(
        problems
    )


def _keys_table() -> Table:
    found = [t for t in tables(_read("scenarios.md")) if t.header and _norm_header(t.header[0]) == "key"]
    assert len(found) == 1, f"docs/scenarios.md: expected one table whose first column is 'key', found {len(found)}"
    return found[0]


def _doc_keys() -> dict[tuple[str, str], list[str]]:
    """``(section, key)`` -> row of the keys table (section ``""``: top level)."""
    out = {}
    for row in _keys_table().rows:
        spans = _code(row[0]) or [row[0]]
        m = re.fullmatch(r"\s*(?:\[([a-z_]+)\]\s*)?([a-z_]+)\s*", spans[0])
        assert m, f"docs/scenarios.md, keys table: cannot read the key {row[0]!r} (expected `key` or `[section] key`)"
        out[(m.group(1) or "", m.group(2))] = row
    return out


def _code_keys() -> set[tuple[str, str]]:
    # parse_scenario's own list of the keys it accepts (a key not in it is an error naming the list)
    accepted = scenario_module._KEYS
    return {(section, key) for section, names in accepted.items() for key in names
            if not (section == "" and key in accepted)}  # fmt: skip


def test_scenario_keys_table_lists_exactly_the_accepted_keys():
    doc, code = set(_doc_keys()), _code_keys()

    def show(pairs):
        return sorted(f"[{s}] {k}" if s else k for s, k in pairs)

    assert not code - doc, (
        f"docs/scenarios.md, keys table: keys that parse_scenario accepts are missing: {show(code - doc)}"
    )
    assert not doc - code, f"docs/scenarios.md, keys table: keys that parse_scenario refuses: {show(doc - code)}"


def test_scenario_keys_table_states_the_defaults_parse_scenario_applies():
    curved = parse_scenario({"manifold": {"kind": "sphere"}})
    flat = parse_scenario({"manifold": {"kind": "euclidean"}})
    expected = {
        ("", "seed"): curved.seed,
        ("manifold", "radius"): curved.manifold["radius"],
        ("manifold", "dim"): flat.manifold["dim"],
        ("target", "kind"): curved.target["kind"],
        ("target", "samples"): curved.target["samples"],
        ("agents", "count"): curved.agents,
        ("agents", "start"): list(curved.start),
        ("agents", "spread"): curved.spread,
        ("agents", "capacity"): curved.capacities[0],
        ("agents", "alpha_convention"): curved.alpha_convention,
        ("control", "dt"): curved.dt,
        ("control", "horizon"): curved.horizon,
        ("control", "w_f"): curved.w_f,
        ("comm", "range"): curved.comm_range,
    }
    column = _keys_table().column("default")
    assert column is not None, "docs/scenarios.md, keys table: no 'default' column"
    rows = _doc_keys()
    problems = []
    for (section, key), want in expected.items():
        row = rows.get((section, key))
        if row is None:
            continue  # reported by test_scenario_keys_table_lists_exactly_the_accepted_keys
        cell = row[column]
        where = f"[{section}] {key}" if section else key
        if isinstance(want, str):
            words = [w.strip().lower() for w in _code(cell)] or re.findall(r"[a-z_]+", cell.lower())
            if want not in words:
                problems.append(f"  {where}: the doc says {cell!r}, the default is {want!r}")
        elif isinstance(want, list):
            got = _numbers(cell)
            if not _same_list(got[: len(want)], want):
                problems.append(f"  {where}: the doc says {cell!r}, the default is {tuple(want)}")
        else:
            got = _numbers(cell)
            if not got or not _same(got[0], want):
                problems.append(f"  {where}: the doc says {cell!r}, the default is {want!r}")
    assert not problems, "docs/scenarios.md, keys table: defaults that differ from parse_scenario's:\n" + "\n".join(
        problems
    )


# ====================================================================== swarm.md
def _launch_parser() -> argparse.ArgumentParser:
    parser = build_parser()
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction) and "launch" in action.choices:
            return action.choices["launch"]
    raise AssertionError("rd2oc_swarm.cli.build_parser(): no 'launch' subcommand")


def _launch_options() -> set[str]:
    return {opt for action in _launch_parser()._actions for opt in action.option_strings
            if opt.startswith("--") and opt != "--help"}  # fmt: skip


_OPTION = re.compile(r"(?<![\w-])--[a-z0-9][a-z0-9-]*")


def _swarm_md_launch_table() -> Table:
    text = _read("swarm.md")
    heads = [s for s in sections(text) if s.title.strip().lower().startswith("launch")]
    assert heads, "docs/swarm.md: no 'Launch' section"
    head = heads[0]
    found = [t for t in tables(head.body, first_line=head.line + 1)
             if t.header and _norm_header(t.header[0]) == "option"]  # fmt: skip
    assert found, f"docs/swarm.md line {head.line}: the 'Launch' section has no table whose first column is 'option'"
    return found[0]


def _swarm_md_options() -> set[str]:
    table = _swarm_md_launch_table()
    return {opt for row in table.rows for cell in row for opt in _OPTION.findall(cell)}


def test_every_launch_option_is_in_the_swarm_md_options_table():
    missing = sorted(_launch_options() - _swarm_md_options())
    assert not missing, (
        f"docs/swarm.md, launch options table (line {_swarm_md_launch_table().line}): "
        f"options of `rd2oc-swarm launch` it does not name: {missing}"
    )


def test_every_option_in_the_swarm_md_options_table_exists():
    unknown = sorted(_swarm_md_options() - _launch_options())
    assert not unknown, (
        f"docs/swarm.md, launch options table (line {_swarm_md_launch_table().line}): "
        f"options that `rd2oc-swarm launch` does not have: {unknown}"
    )


# ====================================================================== protocol.md
def _message_structs() -> list[type]:
    return sorted((obj for name, obj in vars(messages).items()
                   if isinstance(obj, type) and issubclass(obj, msgspec.Struct)
                   and obj.__module__ == messages.__name__ and not name.startswith("_")),
                  key=lambda c: c.__name__)  # fmt: skip


_KINDS = ("int", "float", "bool", "str", "bin", "array", "map", "nil")
_KIND_WORD = re.compile(r"\b(" + "|".join(_KINDS) + r")s?\b")


def _msgpack_kinds(t: mi.Type) -> set[str]:
    """The msgpack types a field of type ``t`` takes (an array's items included; a map's contents not)."""
    if isinstance(t, mi.UnionType):
        return set().union(*(_msgpack_kinds(u) for u in t.types))
    if isinstance(t, mi.NoneType):
        return {"nil"}
    if isinstance(t, mi.BoolType):
        return {"bool"}
    if isinstance(t, mi.IntType):
        return {"int"}
    if isinstance(t, mi.FloatType):
        return {"float"}
    if isinstance(t, mi.StrType):
        return {"str"}
    if isinstance(t, mi.BytesType):
        return {"bin"}
    if isinstance(t, mi.LiteralType):
        return {"str" if isinstance(v, str) else "int" for v in t.values}
    if isinstance(t, (mi.ListType, mi.TupleType, mi.VarTupleType, mi.SetType, mi.FrozenSetType)):
        item = getattr(t, "item_type", None)
        return {"array"} | (_msgpack_kinds(item) if item is not None else set())
    if isinstance(t, (mi.DictType, mi.StructType, mi.TypedDictType, mi.DataclassType)):
        return {"map"}
    if isinstance(t, mi.AnyType):
        return set()
    raise AssertionError(f"test_docs: no msgpack type for {t!r}")


def _struct_section(cls: type) -> Section:
    marker = f"`{cls.__name__}`"
    found = [s for s in sections(_read("protocol.md")) if marker in s.title]
    assert len(found) == 1, f"docs/protocol.md: expected one heading naming {marker}, found {len(found)}" + (
        f" (lines {[s.line for s in found]})" if found else ""
    )
    return found[0]


@pytest.mark.parametrize("cls", _message_structs(), ids=lambda c: c.__name__)
def test_protocol_md_documents_every_field_of(cls):
    text = _read("protocol.md")
    info = mi.type_info(cls)
    common = {"schema", "swarm"} if issubclass(cls, messages._Message) else set()
    fields = {f.name: f for f in info.fields if f.name not in common}
    # the bare minimum: every field name appears in the doc, in backticks
    unmentioned = sorted(f.name for f in info.fields if f"`{f.name}`" not in text)
    assert not unmentioned, f"docs/protocol.md: fields of {cls.__name__} never mentioned: {unmentioned}"

    section = _struct_section(cls)
    where = f"docs/protocol.md, section {section.title!r} (line {section.line})"
    field_tables = [t for t in tables(section.body, first_line=section.line + 1)
                    if t.header and _norm_header(t.header[0]) == "field"]  # fmt: skip
    if not fields and not field_tables:
        return
    assert field_tables, f"{where}: no table whose first column is 'field' for {cls.__name__}'s fields {sorted(fields)}"
    table = field_tables[0]
    rows: dict[str, list[str]] = {}
    for row in table.rows:
        spans = _code(row[0])
        assert spans, f"{where}: the field cell {row[0]!r} has no `name`"
        rows[spans[0]] = row
    listed = {name for name in rows if name not in common}
    missing, extra = sorted(set(fields) - listed), sorted(listed - set(fields))
    assert not missing, f"{where}: {cls.__name__} fields missing from the table: {missing}"
    assert not extra, f"{where}: the table lists fields {cls.__name__} does not have: {extra}"

    problems = []
    required_col, type_col = table.column("required"), table.column("msgpack type")
    assert type_col is not None, f"{where}: the field table has no 'msgpack type' column"
    assert required_col is not None, f"{where}: the field table has no 'required' column"
    for name, f in fields.items():
        row = rows[name]
        says = _plain(row[required_col]).strip().lower()
        if says.startswith("yes") != f.required or not (says.startswith("yes") or says.startswith("no")):
            problems.append(
                f"  `{name}`: 'required' says {row[required_col]!r}, but the field is "
                f"{'required' if f.required else 'optional'}"
            )
        want = _msgpack_kinds(f.type)
        got = {m.group(1) for m in _KIND_WORD.finditer(_plain(row[type_col]).lower())}
        if got != want:
            problems.append(
                f"  `{name}`: msgpack type {row[type_col]!r} names {sorted(got)}, the field takes {sorted(want)}"
            )
    assert not problems, f"{where}: the table differs from {cls.__name__}:\n" + "\n".join(problems)


def test_protocol_md_documents_the_common_fields():
    text = _read("protocol.md")
    common = [t for t in tables(text) if t.header and _norm_header(t.header[0]) == "field"
              and {r[0] for r in t.rows} >= {"`schema`", "`swarm`"}]  # fmt: skip
    assert common, "docs/protocol.md: no field table lists `schema` and `swarm` (the fields every message holds)"
    col = common[0].column("required")
    for row in common[0].rows:
        if row[0] in ("`schema`", "`swarm`"):
            assert col is not None and _plain(row[col]).strip().lower().startswith("yes"), (
                f"docs/protocol.md line {common[0].line}: {row[0]} must be marked required (every decoder reads it first)"
            )


def test_protocol_md_states_the_code_schema_version():
    text = _read("protocol.md")
    stated = re.findall(r"Schema version:\s*\**\s*`?(\d+)", text)
    assert len(stated) == 1, f"docs/protocol.md: expected one 'Schema version: **N**' line, found {len(stated)}"
    assert int(stated[0]) == messages.SCHEMA_VERSION, (
        f"docs/protocol.md states schema version {stated[0]}, rd2oc_swarm.wire.messages.SCHEMA_VERSION is "
        f"{messages.SCHEMA_VERSION}"
    )
    others = (re.findall(r'"schema"\s*:\s*(\d+)', text) + re.findall(r"`schema` is \**(\d+)", text)
              + re.findall(r"the schema version, `(\d+)`", text))  # fmt: skip
    wrong = sorted({int(v) for v in others} - {messages.SCHEMA_VERSION})
    assert not wrong, f"docs/protocol.md names schema versions {wrong} besides {messages.SCHEMA_VERSION}"


def test_protocol_md_limits_table_matches_the_constants():
    found = [t for t in tables(_read("protocol.md")) if t.header and _norm_header(t.header[0]) == "constant"]
    assert len(found) == 1, f"docs/protocol.md: expected one limits table (first column 'constant'), found {len(found)}"
    table = found[0]
    value_col = table.column("value")
    assert value_col is not None, f"docs/protocol.md line {table.line}: the limits table has no 'value' column"
    modules = {"messages": messages, "keys": keys, "delta": delta, "auth": auth}
    problems = []
    for row in table.rows:
        spans = _code(row[0])
        module, _, name = (spans[0] if spans else row[0]).partition(".")
        if module not in modules or not hasattr(modules[module], name):
            problems.append(f"  {row[0]}: no such constant (modules: {sorted(modules)})")
            continue
        want = getattr(modules[module], name)
        cell = _plain(row[value_col]).replace(",", "").strip()
        if not cell.isdigit() or int(cell) != want:
            problems.append(f"  {row[0]}: the doc says {row[value_col]!r}, the code has {want}")
    assert not problems, f"docs/protocol.md line {table.line}, limits table:\n" + "\n".join(problems)


def _key_templates() -> set[str]:
    swarm, agent = "SWARMNAME", 123456789
    made = [
        keys.state_key(swarm, agent),
        keys.control_key(swarm, agent),
        keys.alive_key(swarm, agent),
        keys.world_alive_key(swarm),
        keys.setup_key(swarm),
        *(keys.admin_key(swarm, v) for v in keys.ADMIN_VERBS),
    ]
    return {k.replace(swarm, "<swarm>").replace(str(agent), "<id>") for k in made}


def test_protocol_md_key_table_matches_keys_py():
    found = [t for t in tables(_read("protocol.md")) if t.header and _norm_header(t.header[0]) == "key"]
    assert len(found) == 1, (
        f"docs/protocol.md: expected one key-expression table (first column 'key'), found {len(found)}"
    )
    doc = {span for row in found[0].rows for span in _code(row[0])}
    code = _key_templates()
    assert not code - doc, f"docs/protocol.md line {found[0].line}: key expressions missing: {sorted(code - doc)}"
    assert not doc - code, (
        f"docs/protocol.md line {found[0].line}: key expressions keys.py does not make: {sorted(doc - code)}"
    )


def test_protocol_md_part_columns_match_the_ledger():
    found = [t for t in tables(_read("protocol.md")) if t.header and _norm_header(t.header[0]) == "column"]
    assert len(found) == 1, f"docs/protocol.md: expected one table of the delta's part columns, found {len(found)}"
    table = found[0]
    name_col = table.column("name")
    assert name_col is not None, f"docs/protocol.md line {table.line}: the part-columns table has no 'name' column"
    doc = {int(_plain(r[0]).strip()): _plain(r[name_col]).strip().lower() for r in table.rows}
    code = {getattr(delta, n): n.lower() for n in ("AGENT", "VERSION", "SINCE", "COMPLETE", "COUNT")}
    assert doc == code, f"docs/protocol.md line {table.line}: part columns {doc}, rd2oc_swarm.coverage.delta has {code}"


# ====================================================================== references
#: A path that climbs out of its file's folder: ``../x``, ``../../x/y``.
_CLIMB = re.compile(r"(?<![\w.])((?:\.\./)+[\w.-]+(?:/[\w.-]+)*)")
_ALL_DOCS = sorted(p.relative_to(ROOT).as_posix() for p in [ROOT / "README.md", *DOCS.glob("*.md")])


@pytest.mark.parametrize("name", _ALL_DOCS)
def test_no_reference_outside_the_repository(name):
    """Every ``../`` path resolves, from the file's folder, to something this repository holds."""
    path = ROOT / name
    bad = []
    for no, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
        for ref in _CLIMB.findall(line):
            target = (path.parent / ref).resolve()
            if not (target.is_relative_to(ROOT) and target.exists()):
                bad.append(f"  line {no}: {ref}")
    assert not bad, f"{name} refers to files outside the repository:\n" + "\n".join(bad)


def test_climbing_paths_are_found():
    assert _CLIMB.findall("see ../README.md and ../../notes/x.md, not a..b or ./x") == [
        "../README.md",
        "../../notes/x.md",
    ]


_PACKAGES = ("rd2oc_swarm", "world", "agent", "benchmarks")
_NAME = r"[A-Za-z_][A-Za-z0-9_]*"
#: ``rd2oc_swarm.x.y`` in backticks, or ``python -m pkg.x`` for any of the project's packages
_DOTTED = re.compile(rf"`(rd2oc_swarm(?:\.{_NAME})+)`|python -m ((?:{'|'.join(_PACKAGES)})(?:\.{_NAME})*)\b")
#: a path in the repository, in backticks (under world/ and agent/ only a .py file: `world/alive` is a key)
_PATH = re.compile(
    r"`((?:rd2oc_swarm|benchmarks|tests|deploy|docs)/[A-Za-z0-9_./*@{}-]*[A-Za-z0-9_*]"
    r"|(?:world|agent)/[A-Za-z0-9_/]*\.py)`"
)


def _resolves(dotted: str) -> bool:
    parts = dotted.split(".")
    for cut in range(len(parts), 0, -1):
        module_name = ".".join(parts[:cut])
        try:
            if importlib.util.find_spec(module_name) is None:
                continue
        except ModuleNotFoundError:
            continue
        obj = importlib.import_module(module_name)
        for attr in parts[cut:]:
            if not hasattr(obj, attr):
                return False
            obj = getattr(obj, attr)
        return True
    return False


@pytest.mark.parametrize("name", CHECKED_DOCS)
def test_every_module_object_and_file_named_exists(name):
    text = _read(name)
    problems = []
    for dotted in sorted({a or b for a, b in _DOTTED.findall(text)}):
        if not _resolves(dotted):
            problems.append(f"  `{dotted}`: no such module or object")
    for path in sorted(set(_PATH.findall(text))):
        if "*" in path:
            if not list(ROOT.glob(path)):
                problems.append(f"  `{path}`: matches no file")
        elif not (ROOT / path).exists():
            problems.append(f"  `{path}`: no such file")
    assert not problems, f"docs/{name} names what does not exist:\n" + "\n".join(problems)
