"""Aggregates of episodes and the closed-loop table."""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

from riskmap.contract import DT
from riskmap.types import NDArrayF64


# ---------------------------------------------------------------------------------------------
# Aggregates
# ---------------------------------------------------------------------------------------------
def percentile(values: Sequence[float], q: float) -> float | None:
    """The ``q``-th percentile of ``values`` (None where there are none)."""
    return float(np.percentile(np.asarray(values, dtype=np.float64), q)) if values else None


def jerk_stats(speed: NDArrayF64, dt: float = DT) -> tuple[float, float, float]:
    """(mean, p95, max) |jerk| m/s^3 of a speed series (T,) m/s sampled every ``dt`` s."""
    if speed.size < 3:
        return 0.0, 0.0, 0.0
    jerk = np.abs(np.diff(speed, n=2)) / dt**2
    return float(jerk.mean()), float(np.percentile(jerk, 95)), float(jerk.max())


def summarize(results: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Aggregate episodes (those with an ``error`` are counted, not included).

    Returns episodes, errors, collision_episodes_pct (SUMO's report or the box check),
    sumo_collision_episodes_pct, box_collision_episodes_pct, red_light_violations (total),
    red_light_episodes, yellow_crossings, progress_m_mean, route_completion_mean (fraction),
    route_completed_pct, mean_abs_jerk (mean of episodes), p95_abs_jerk (mean), max_abs_jerk
    (max), latency_ms_p50 / p99 (over every plan), server_ms_p50, request_build_ms_p50
    (median of episodes), statuses (totals), fallback_pct (of plans), ran_all_steps_pct;
    stuck_episodes (episodes with a stretch over 10 s at standstill with a free path),
    stuck_longest_s (the longest stretch of any episode), standstill_free_s_mean; the route
    mix: route_m_mean, route_tier0_pct (routes exactly as targeted), first_turns (count per
    turn at the first signal), signals (count per number of signalised crossings).
    """
    ok = [r for r in results if "error" not in r]
    n = len(ok)
    out: dict[str, Any] = {"episodes": n, "errors": len(results) - n}
    if not n:
        return out

    def pct(flags: Iterable[bool]) -> float:
        return 100.0 * sum(bool(f) for f in flags) / n

    lat = [v for r in ok for v in r.get("latencies_ms") or []]
    statuses: dict[str, int] = {}
    for r in ok:
        for k, v in (r.get("statuses") or {}).items():
            statuses[k] = statuses.get(k, 0) + int(v)
    plans = sum(statuses.values())
    server = [r["server_ms_p50"] for r in ok if r.get("server_ms_p50") is not None]
    build = [r["request_build_ms_p50"] for r in ok if r.get("request_build_ms_p50") is not None]
    out.update(
        collision_episodes_pct=pct(r["collision"] for r in ok),
        sumo_collision_episodes_pct=pct(r["collisions_sumo"] > 0 for r in ok),
        box_collision_episodes_pct=pct(r["collision_steps_box"] > 0 for r in ok),
        red_light_violations=int(sum(r["red_light_violations"] for r in ok)),
        red_light_episodes=int(sum(r["red_light_violations"] > 0 for r in ok)),
        yellow_crossings=int(sum(r["yellow_crossings"] for r in ok)),
        progress_m_mean=float(np.mean([r["progress_m"] for r in ok])),
        route_completion_mean=float(np.mean([r["route_completion"] for r in ok])),
        route_completed_pct=pct(r["route_completed"] for r in ok),
        mean_abs_jerk=float(np.mean([r["mean_abs_jerk"] for r in ok])),
        p95_abs_jerk=float(np.mean([r["p95_abs_jerk"] for r in ok])),
        max_abs_jerk=float(np.max([r["max_abs_jerk"] for r in ok])),
        mean_speed_mps=float(np.mean([r["mean_speed_mps"] for r in ok])),
        latency_ms_p50=percentile(lat, 50),
        latency_ms_p99=percentile(lat, 99),
        server_ms_p50=float(np.median(server)) if server else None,
        request_build_ms_p50=float(np.median(build)) if build else None,
        statuses=statuses,
        fallback_pct=100.0 * statuses.get("fallback", 0) / plans if plans else None,
        plan_errors=int(sum(r.get("plan_errors", 0) for r in ok)),
        ran_all_steps_pct=pct(r["ran_all_steps"] for r in ok),
        stuck_episodes=int(sum(bool(r.get("stuck")) for r in ok)),
        stuck_longest_s=float(max(r.get("stuck_longest_s", 0.0) for r in ok)),
        standstill_free_s_mean=float(np.mean([r.get("standstill_free_s", 0.0) for r in ok])),
        route_m_mean=float(np.mean([r.get("route_m", 0.0) for r in ok])),
        route_tier0_pct=pct(r.get("route_tier", 0) == 0 for r in ok),
        first_turns=_counts(_first_turn(r) for r in ok),
        signals=_counts(str(r.get("route_signals", 0)) for r in ok),
    )
    return out


def _first_turn(r: dict[str, Any]) -> str:
    """The turn at the route's first junction (``-``: none)."""
    turns = r.get("route_turns") or []
    return str(turns[0]) if turns else "-"


def _counts(values: Iterable[str]) -> dict[str, int]:
    out: dict[str, int] = {}
    for v in values:
        out[v] = out.get(v, 0) + 1
    return dict(sorted(out.items()))


def progress_ratio(
    results: Sequence[dict[str, Any]], reference: Sequence[dict[str, Any]]
) -> dict[str, Any]:
    """Progress against the reference driver on the seeds both completed.

    Returns ``episodes`` (common seeds), ``progress_vs_reference_pct`` (total progress over the
    reference's total, %), ``median_episode_pct`` (median of per-episode ratios where the
    reference made at least 5 m) and ``route_completion_vs_reference_pct``.
    """
    ref = {r["seed"]: r for r in reference if "error" not in r}
    pairs = [(r, ref[r["seed"]]) for r in results if "error" not in r and r["seed"] in ref]
    if not pairs:
        return {"episodes": 0}
    mine = np.array([a["progress_m"] for a, _ in pairs])
    theirs = np.array([b["progress_m"] for _, b in pairs])
    comp_a = np.array([a["route_completion"] for a, _ in pairs])
    comp_b = np.array([b["route_completion"] for _, b in pairs])
    per = mine[theirs >= 5.0] / theirs[theirs >= 5.0]
    return {
        "episodes": len(pairs),
        "progress_vs_reference_pct": float(100.0 * mine.sum() / max(theirs.sum(), 1e-9)),
        "median_episode_pct": float(100.0 * np.median(per)) if per.size else None,
        "route_completion_vs_reference_pct": float(100.0 * comp_a.sum() / max(comp_b.sum(), 1e-9)),
    }


def _fmt(v: Any, spec: str = ".1f") -> str:
    if v is None:
        return "-"
    if isinstance(v, float) and not math.isfinite(v):
        return "-"
    return format(v, spec)


TABLE_HEADER = (
    f"{'driver':<24} {'eps':>4} {'coll.%':>7} {'(sumo/box)':>11} {'red':>4} {'stuck':>5} "
    f"{'max s':>5} {'prog.m':>7} {'vs SUMO%':>8} {'route%':>7} {'jerk':>6} {'jerk max':>8} "
    f"{'p50 ms':>7} {'p99 ms':>7} {'fallb.%':>7}"
)


def table_row(name: str, s: dict[str, Any], ratio: dict[str, Any] | None = None) -> str:
    """One line of the closed-loop table (see :data:`TABLE_HEADER`)."""
    if not s.get("episodes"):
        return f"{name:<24} {0:>4}  (no episode ran; {s.get('errors', 0)} errors)"
    vs = (ratio or {}).get("progress_vs_reference_pct")
    both = (
        f"{_fmt(s['sumo_collision_episodes_pct'], '.0f')}/"
        f"{_fmt(s['box_collision_episodes_pct'], '.0f')}"
    )
    return (
        f"{name:<24} {s['episodes']:>4} {_fmt(s['collision_episodes_pct']):>7} {both:>11} "
        f"{s['red_light_violations']:>4} {s['stuck_episodes']:>5} "
        f"{_fmt(s['stuck_longest_s']):>5} {_fmt(s['progress_m_mean']):>7} {_fmt(vs):>8} "
        f"{_fmt(100.0 * s['route_completion_mean']):>7} "
        f"{_fmt(s['mean_abs_jerk'], '.2f'):>6} {_fmt(s['max_abs_jerk']):>8} "
        f"{_fmt(s['latency_ms_p50']):>7} {_fmt(s['latency_ms_p99']):>7} "
        f"{_fmt(s['fallback_pct']):>7}"
    )


def episode_line(r: dict[str, Any]) -> str:
    """A one-line account of one episode."""
    if "error" in r:
        return f"{r.get('kind', '?'):<9} seed {r['seed']:>5} {r['driver']:<7} skipped: {r['error']}"
    lat = f" p50 {_fmt(r['latency_ms_p50'])} ms" if r.get("latency_ms_p50") is not None else ""
    coll = f" COLLISION({','.join(r['collision_partners'])})" if r["collision"] else ""
    red = f" RED x{r['red_light_violations']}" if r["red_light_violations"] else ""
    stuck = f" STUCK {r['stuck_longest_s']:.0f} s" if r.get("stuck") else ""
    turns = "/".join(t[0] for t in r.get("route_turns") or []) or "-"
    est = r.get("estimation") or {}
    lag = any(est.values()) if est else False
    who = r["driver"] if not r.get("model") else str(r["model"]).split("+")[0][:15]
    return (
        f"{r.get('kind', 'generated'):<9} seed {r['seed']:>5} {who:<15} {'lag' if lag else '':<3} "
        f"ego {r['ego_id']:<6} route {r.get('route_m', 0.0):4.0f} m {turns:<6} "
        f"steps {r['steps']:>4}/"
        f"{r['steps_planned']} progress {r['progress_m']:6.1f} m of {r['goal_m']:6.1f} "
        f"v {r['mean_speed_mps']:4.1f} m/s jerk {r['mean_abs_jerk']:5.2f}{lat}{coll}{red}{stuck} "
        f"({r['wall_s']:.0f} s)"
    )
