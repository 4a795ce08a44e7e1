"""The figures of one ``launch`` run and of a benchmark, and their table.

A *run* is what :func:`benchmarks.swarm.run_launch` returns (its sampler,
journal arrays and metrics); the functions here only compute and format,
so they are tested without processes.
"""

from __future__ import annotations

import os
import statistics
from collections.abc import Sequence
from typing import Any

import numpy as np

from .procstat import ProcSampler

#: The goals the verdicts judge by: lockstep wall ratio, missed agent-ticks (%), agent memory (MB).
GOAL_RATIO = 1.5
GOAL_MISSED_PCT = 1.0
#: Steal time (% of the CPU time) above which the host starved this virtual machine: the figures say little.
STARVED_STEAL_PCT = 5.0
GOAL_AGENT_MB = 60.0


def percentiles(values: np.ndarray) -> dict[str, float] | None:
    """``p50``, ``p90``, ``p99``, ``max``, ``n`` of ``values``; None when empty."""
    values = np.asarray(values, dtype=float)
    if values.size == 0:
        return None
    p50, p90, p99 = np.percentile(values, [50, 90, 99])
    return {"p50": float(p50), "p90": float(p90), "p99": float(p99), "max": float(values.max()), "n": int(values.size)}


def _spread(values: list[float]) -> dict[str, float] | None:
    if not values:
        return None
    return {"min": min(values), "median": statistics.median(values), "max": max(values), "n": len(values)}


def memory_figures(run: dict[str, Any]) -> dict[str, Any]:
    """Per role: agents' min/median/max of each memory figure; the world's, router's, launcher's."""
    sampler: ProcSampler = run["sampler"]
    by_role: dict[str, list[dict[str, float]]] = {}
    for pid, role in sampler.roles.items():
        mem = sampler.memory(pid)
        if mem is not None:
            by_role.setdefault(role, []).append(mem)
    out: dict[str, Any] = {}
    agents = by_role.get("agent", [])
    out["agents"] = {
        key: _spread([m[key] for m in agents if key in m])
        for key in ("rss_mb", "hwm_mb", "anon_mb", "file_mb", "pss_mb")
    }
    out["agents"]["sampled"] = len(agents)
    for role in ("world", "router", "launcher"):
        mems = by_role.get(role)
        out[role] = mems[0] if mems else None
    out["goal_agent_mb"] = GOAL_AGENT_MB
    peak = out["agents"]["hwm_mb"]
    out["agent_goal_met"] = None if peak is None else peak["max"] <= GOAL_AGENT_MB
    return out


def cpu_figures(run: dict[str, Any]) -> dict[str, Any]:
    """CPU seconds of world, agents, router over the tick loop's window, and the machine's busy share."""
    sampler: ProcSampler = run["sampler"]
    w0, w1, how = run["window"]
    span = max(w1 - w0, 1e-9)
    per_role: dict[str, float] = {}
    agent_cpu: list[float] = []
    for pid, role in sampler.roles.items():
        c = sampler.cpu_between(pid, w0, w1)
        per_role[role] = per_role.get(role, 0.0) + c
        if role == "agent":
            agent_cpu.append(c)
    busy, total, steal = sampler.machine_between(w0, w1)
    ticks = int(run["metrics"].get("ticks", len(run["journal_walls"])))
    ours = sum(per_role.values())
    threads: dict[str, dict[str, float]] = {}
    for pid, role in sampler.roles.items():
        for name, cpu in sampler.thread_cpu_between(pid, w0, w1).items():
            threads.setdefault(role, {})[name] = threads.get(role, {}).get(name, 0.0) + cpu
    thread_share = {
        role: {name: 100.0 * cpu / sum(by.values()) for name, cpu in sorted(by.items(), key=lambda kv: -kv[1])
               if cpu > 0}
        for role, by in threads.items() if role in ("world", "agent") and sum(by.values()) > 0
    }  # fmt: skip
    agent_ticks = max(ticks * len(agent_cpu), 1)
    return {
        "window_s": span,
        "window": how,
        "cores": os.cpu_count(),
        # CPU per agent-tick, ms: each role's CPU over the window divided by ticks x agents
        "per_agent_tick_ms": {
            "agents": 1e3 * per_role.get("agent", 0.0) / agent_ticks,
            "world": 1e3 * per_role.get("world", 0.0) / agent_ticks,
            "router": 1e3 * per_role.get("router", 0.0) / agent_ticks,
            "swarm": 1e3
            * (per_role.get("agent", 0.0) + per_role.get("world", 0.0) + per_role.get("router", 0.0))
            / agent_ticks,
        },
        "world_s": per_role.get("world", 0.0),
        "world_ms_per_tick": 1e3 * per_role.get("world", 0.0) / max(ticks, 1),
        "agents_s": per_role.get("agent", 0.0),
        "agent_ms_per_tick": 1e3 * statistics.mean(agent_cpu) / max(ticks, 1) if agent_cpu else None,
        "router_s": per_role.get("router", 0.0),
        "launcher_s": per_role.get("launcher", 0.0),
        "swarm_cores_used": ours / span,
        "machine_busy_pct": 100.0 * busy / total if total > 0 else None,
        # CPU time the virtual machine's host took (part of busy): a run with much of it says little
        "steal_pct": 100.0 * steal / total if total > 0 else None,
        "others_cores_used": max(busy - ours, 0.0) / span if total > 0 else None,
        "world_cpu_seconds_metric": run["metrics"].get("world_cpu_seconds"),
        "thread_share_pct": thread_share,
    }


def tick_figures(run: dict[str, Any]) -> dict[str, Any]:
    """Tick durations from the journal (difference of consecutive ``wall``), ms."""
    walls = np.array(run["journal_walls"])
    durations = np.diff(np.concatenate([[0.0], walls])) * 1e3
    return {"tick_ms": percentiles(durations), "loop_s": run["loop_s"], "ticks": int(walls.size)}


#: Most ticks with misses listed by :func:`miss_figures`.
MISSED_TICKS = 50


def miss_figures(run: dict[str, Any]) -> dict[str, Any]:
    """Misses over the agent-ticks that expected a control (every present agent, ticks 0..K-1)."""
    m = run["metrics"]
    present, misses = run["present"], run["misses"]
    due = int(present[:-1].sum())
    ticks = max(present.shape[0] - 1, 1)
    n_miss = int(m.get("misses", int(misses.sum())))
    return {
        "agents_present": int(present.any(axis=0).sum()),
        "agent_ticks": due,
        "agent_ticks_with_final": int(present.sum()),
        "misses": n_miss,
        "missed_pct": 100.0 * n_miss / due if due else None,
        "ticks_with_miss_pct": 100.0 * float(misses[:-1].any(axis=1).sum()) / ticks,
        # [tick, agents that missed it]: whether misses cluster (a costly tick) or spread out
        "missed_ticks": [
            [int(k), int(misses[k].sum())] for k in np.flatnonzero(misses[:-1].any(axis=1))[:MISSED_TICKS]
        ],
        "late_controls": m.get("late_controls"),
        "overruns": m.get("overruns"),
        "rejected_messages": m.get("rejected_messages"),
        "complete": m.get("complete"),
    }


def latency_figures(run: dict[str, Any]) -> dict[str, Any] | None:
    """Control latency as the world recorded it (state put to control received, on-time controls only), ms."""
    lat = run.get("latency")
    if lat is None:
        return None
    values = lat[np.isfinite(lat)]
    return {"latency_ms": percentiles(values * 1e3), "recorded": int(values.size)}


def launch_summary(run: dict[str, Any]) -> dict[str, Any]:
    return {
        "mode": run["metrics"].get("mode"),
        "wall_s": run["wall_s"],
        "ready_s": run["ready_s"],
        "ticks": tick_figures(run),
        "misses": miss_figures(run),
        "latency": latency_figures(run),
        "probe": run["probe"],
        "cpu": cpu_figures(run),
        "memory": memory_figures(run),
        "pids": run["pids"],
        "leftover_pids": run["leftover"],
        "command": " ".join(run["command"][2:]),
    }


def median_run(missed_pct: Sequence[float | None]) -> int:
    """The index of the median run by missed share; for an even count the worse of the two middle ones.

    A run without a share (no agent-tick expected a control) ranks as the
    worst. Ties keep the runs' order.
    """
    if not missed_pct:
        raise ValueError("median_run: no runs")
    order = sorted(range(len(missed_pct)), key=lambda r: (missed_pct[r] is None, missed_pct[r] or 0.0))
    return order[len(order) // 2]


def run_brief(s: dict[str, Any]) -> dict[str, Any]:
    """One realtime run's figures that the verdict and the table compare across runs."""
    m, c, lat = s["misses"], s["cpu"], (s["latency"] or {}).get("latency_ms") or {}
    steal = c["steal_pct"]
    return {
        "missed_pct": m["missed_pct"],
        "misses": m["misses"],
        "ticks_with_miss_pct": m["ticks_with_miss_pct"],
        "first_missed_tick": m["missed_ticks"][0][0] if m["missed_ticks"] else None,
        "missed_ticks": m["missed_ticks"],
        "latency_p50_ms": lat.get("p50"),
        "latency_p99_ms": lat.get("p99"),
        "steal_pct": steal,
        "starved": steal is not None and steal > STARVED_STEAL_PCT,
        "agent_ms_per_tick": c["agent_ms_per_tick"],
        "world_ms_per_tick": c["world_ms_per_tick"],
        "per_agent_tick_ms": c["per_agent_tick_ms"],
        "overruns": m["overruns"],
        "tick_ms": s["ticks"]["tick_ms"],
        "agent_hwm_mb_max": (s["memory"]["agents"].get("hwm_mb") or {}).get("max"),
        "goal_met": m["missed_pct"] is not None and m["missed_pct"] < GOAL_MISSED_PCT,
    }


# ------------------------------------------------------------------ output
def _f(value: Any, fmt: str = ".2f") -> str:
    if value is None:
        return "-"
    return format(value, fmt) if isinstance(value, (int, float)) else str(value)


def _pct(p: dict[str, float] | None, unit: str) -> str:
    if not p:
        return "-"
    return f"p50 {p['p50']:.1f}  p90 {p['p90']:.1f}  p99 {p['p99']:.1f}  max {p['max']:.1f} {unit} (n {p['n']})"


def _memory_lines(mem: dict[str, Any]) -> list[str]:
    a = mem["agents"]
    lines = []
    for key, label in (("rss_mb", "VmRSS peak"), ("hwm_mb", "VmHWM"), ("anon_mb", "RssAnon"), ("pss_mb", "PSS")):
        s = a.get(key)
        if s:
            lines.append(
                f"  agents {label:<10} min {s['min']:.1f}  median {s['median']:.1f}  max {s['max']:.1f} MB"
                f" ({s['n']} agents)"
            )
    for role in ("world", "router", "launcher"):
        m = mem.get(role)
        if m:
            lines.append(
                f"  {role:<8} VmRSS peak {m['rss_mb']:.1f} MB, VmHWM {m['hwm_mb']:.1f} MB"
                + (f", PSS {m['pss_mb']:.1f} MB" if "pss_mb" in m else "")
            )
    met = "met" if mem["agent_goal_met"] else "NOT met"
    lines.append(f"  goal: agents <= {mem['goal_agent_mb']:g} MB (VmHWM): {met}")
    return lines


def _launch_lines(s: dict[str, Any]) -> list[str]:
    c, t, m, p = s["cpu"], s["ticks"], s["misses"], s["probe"]
    lines = [
        f"  launch: {s['wall_s']:.1f} s in all, ready after {s['ready_s']:.1f} s, tick loop {t['loop_s']:.1f} s "
        f"({t['ticks']} ticks)",
        f"  tick durations (journal): {_pct(t['tick_ms'], 'ms')}",
        f"  misses {m['misses']} of {m['agent_ticks']} agent-ticks ({_f(m['missed_pct'])} %), ticks with a miss "
        f"{_f(m['ticks_with_miss_pct'])} %, late controls {m['late_controls']}, overruns {m['overruns']}, "
        f"rejected {m['rejected_messages']}",
    ]
    if m["missed_ticks"]:
        lines.append("  ticks with misses (tick: agents): " + ", ".join(f"{k}: {n}" for k, n in m["missed_ticks"]))
    lat = s.get("latency")
    if lat:
        lines.append(
            f"  control latency, the world's put of a state to its control's arrival (journal): "
            f"{_pct(lat['latency_ms'], 'ms')}; {lat['recorded']} on-time controls"
        )
    if p:
        lines += [
            f"  control latency after the tick's first state (probe): {_pct(p['latency_ms'], 'ms')}; "
            + (f"within dt {_f(p['within_dt_pct'], '.1f')} %; " if s["mode"] == "realtime" else "")
            + f"controls seen {p['controls_seen']} for {m['agent_ticks_with_final']} agent-ticks (final tick included)",
            f"  state publishing spread, first to last agent: {_pct(p['publish_spread_ms'], 'ms')}; "
            f"state {_f(p['state_kb_mean'], '.1f')} kB, control {_f(p['control_kb_mean'], '.1f')} kB (means)",
        ]
    lines += [
        f"  CPU over {c['window_s']:.1f} s of ticks ({c['window']}): world {c['world_s']:.1f} s "
        f"({c['world_ms_per_tick']:.1f} ms/tick), agents {c['agents_s']:.1f} s ({_f(c['agent_ms_per_tick'], '.1f')} "
        f"ms/tick each), router {c['router_s']:.1f} s, launcher {c['launcher_s']:.1f} s",
        f"  cores used: swarm {c['swarm_cores_used']:.2f}, everything else {_f(c['others_cores_used'])} of "
        f"{c['cores']}; machine busy {_f(c['machine_busy_pct'], '.0f')} % (steal {_f(c['steal_pct'], '.1f')} %)",
        *(
            f"  {role} CPU by thread: " + ", ".join(f"{name} {pct:.0f} %" for name, pct in share.items())
            for role, share in c["thread_share_pct"].items()
        ),
        *_memory_lines(s["memory"]),
    ]
    if s["leftover_pids"]:
        lines.append(f"  processes left after the launcher (ended by force): {s['leftover_pids']}")
    return lines


def format_table(result: dict[str, Any]) -> str:
    """The figures as text, one section per benchmark."""
    h = result["host"]
    lines = [
        f"host: {h['cpus']} CPUs, load average before {h['loadavg_before']}, after {h.get('loadavg_after')}, "
        f"steal {_f(h.get('steal_pct'), '.1f')} % of the CPU time while it ran; "
        f"this benchmark's own CPU {_f(h.get('bench_cpu_s'), '.1f')} s"
    ]
    if h.get("starved"):
        lines.append(
            f"  warning: the host took more than {STARVED_STEAL_PCT:g} % of this machine's CPU time (steal): "
            "the swarm ran on less than its cores, and the goals' figures say little"
        )
    lo = result.get("lockstep")
    if lo:
        lines += [
            "",
            f"lockstep overhead: {lo['scenario']}, {lo['agents']} agents x {lo['steps']} ticks, seed {lo['seed']}, "
            f"{lo['repeat']} run(s) each, interleaved",
            f"  simulate wall {', '.join(f'{v:.1f}' for v in lo['simulate_wall_s'])} s "
            f"(in-process loop {', '.join(f'{v:.1f}' for v in lo['simulate_loop_s'])} s)",
            f"  launch wall {', '.join(f'{v:.1f}' for v in lo['launch_wall_s'])} s "
            f"(ready after {', '.join(f'{v:.1f}' for v in lo['launch_ready_s'])} s, "
            f"tick loop {', '.join(f'{v:.1f}' for v in lo['launch_loop_s'])} s)",
            f"  ratio launch/simulate: wall {lo['ratio_wall']:.2f}x, loops {lo['ratio_loop']:.2f}x "
            f"(goal <= {lo['goal_ratio']:g}x: {'met' if lo['goal_met'] else 'NOT met'})",
            f"  positions, max |launch - simulate|: {', '.join(_f(d, '.3g') for d in lo['max_abs_position_diff'])}",
            *_launch_lines(lo["last_launch"]),
        ]
    sizes = result.get("realtime") or []
    if sizes:
        lines += [
            "",
            f"realtime: {sizes[0]['scenario']}, {sizes[0]['steps']} ticks at dt {sizes[0]['dt']:g} s, "
            f"{sizes[0]['repeat']} run(s) per size; the median run of each size:",
            "  agents  missed %  (each run)           overruns  tick spacing p50 / p90 / p99 / max ms   "
            "CPU ms per agent-tick: agents + world + router = swarm",
        ]
        for rt in sizes:
            b = rt["runs"][rt["median_run"]]
            t, c = b["tick_ms"] or {}, b["per_agent_tick_ms"]
            each = " / ".join(_f(r["missed_pct"]) for r in rt["runs"])
            lines.append(
                f"  {rt['agents']:>6}  {_f(rt['missed_pct_median']):>8}  ({each}){'':<{max(0, 20 - len(each))}} "
                f"{b['overruns']:>8}  {_f(t.get('p50'), '.1f')} / {_f(t.get('p90'), '.1f')} / "
                f"{_f(t.get('p99'), '.1f')} / {_f(t.get('max'), '.1f')}{'':<12} "
                f"{c['agents']:.3f} + {c['world']:.3f} + {c['router']:.3f} = {c['swarm']:.3f}"
            )
    for rt in sizes:
        lines += [
            "",
            f"realtime: {rt['scenario']}, {rt['agents']} agents x {rt['steps']} ticks at dt {rt['dt']:g} s "
            f"(nominal {rt['nominal_loop_s']:.1f} s), {rt['repeat']} run(s) one after the other",
            *(
                f"  run {r + 1}: missed {_f(b['missed_pct'])} % ({b['misses']} agent-ticks"
                + (f", from tick {b['first_missed_tick']}" if b["first_missed_tick"] is not None else "")
                + f"), latency p50 {_f(b['latency_p50_ms'], '.1f')} / p99 {_f(b['latency_p99_ms'], '.1f')} ms, "
                f"agents' VmHWM max {_f(b['agent_hwm_mb_max'], '.1f')} MB, steal {_f(b['steal_pct'], '.1f')} %"
                + (" (starved)" if b["starved"] else "")
                for r, b in enumerate(rt["runs"])
            ),
            f"  the median run (run {rt['median_run'] + 1}) in detail:",
            *_launch_lines(rt),
            f"  goal: missed < {rt['goal_missed_pct']:g} % in the median run: {'met' if rt['goal_met'] else 'NOT met'} "
            f"({rt['runs_meeting_goal']} of {rt['repeat']} runs under it)",
        ]
    return "\n".join(lines)
