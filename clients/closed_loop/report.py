"""Aggregates of episodes and the closed-loop table."""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

from clients.closed_loop.episode import _percentile


# ---------------------------------------------------------------------------------------------
# Aggregates
# ---------------------------------------------------------------------------------------------
def summarize(results: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Aggregate episodes (those with an ``error`` are counted, not included).

    Returns episodes, errors, collision_episodes_pct (SUMO's report or the box check),
    sumo_collision_episodes_pct, box_collision_episodes_pct, red_light_violations (total),
    red_light_episodes, yellow_crossings, progress_m_mean, route_completion_mean (fraction),
    route_completed_pct, mean_abs_jerk (mean of episodes), p95_abs_jerk (mean), max_abs_jerk
    (max), latency_ms_p50 / p99 (over every plan), server_ms_p50, request_build_ms_p50
    (median of episodes), statuses (totals), fallback_pct (of plans), ran_all_steps_pct.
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
        latency_ms_p50=_percentile(lat, 50),
        latency_ms_p99=_percentile(lat, 99),
        server_ms_p50=float(np.median(server)) if server else None,
        request_build_ms_p50=float(np.median(build)) if build else None,
        statuses=statuses,
        fallback_pct=100.0 * statuses.get("fallback", 0) / plans if plans else None,
        plan_errors=int(sum(r.get("plan_errors", 0) for r in ok)),
        ran_all_steps_pct=pct(r["ran_all_steps"] for r in ok),
    )
    return out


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
    f"{'driver':<24} {'eps':>4} {'coll.%':>7} {'(sumo/box)':>11} {'red':>4} {'prog.m':>7} "
    f"{'vs SUMO%':>8} {'route%':>7} {'done%':>6} {'jerk':>6} {'jerk max':>8} "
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
        f"{s['red_light_violations']:>4} {_fmt(s['progress_m_mean']):>7} {_fmt(vs):>8} "
        f"{_fmt(100.0 * s['route_completion_mean']):>7} {_fmt(s['route_completed_pct'], '.0f'):>6} "
        f"{_fmt(s['mean_abs_jerk'], '.2f'):>6} {_fmt(s['max_abs_jerk']):>8} "
        f"{_fmt(s['latency_ms_p50']):>7} {_fmt(s['latency_ms_p99']):>7} "
        f"{_fmt(s['fallback_pct']):>7}"
    )


def episode_line(r: dict[str, Any]) -> str:
    """A one-line account of one episode."""
    if "error" in r:
        return f"seed {r['seed']:>5} {r['driver']:<7} skipped: {r['error']}"
    lat = f" p50 {_fmt(r['latency_ms_p50'])} ms" if r.get("latency_ms_p50") is not None else ""
    coll = f" COLLISION({','.join(r['collision_partners'])})" if r["collision"] else ""
    red = f" RED x{r['red_light_violations']}" if r["red_light_violations"] else ""
    return (
        f"seed {r['seed']:>5} {r['driver']:<7} ego {r['ego_id']:<6} steps {r['steps']:>4}/"
        f"{r['steps_planned']} progress {r['progress_m']:6.1f} m of {r['goal_m']:6.1f} "
        f"v {r['mean_speed_mps']:4.1f} m/s jerk {r['mean_abs_jerk']:5.2f}{lat}{coll}{red} "
        f"({r['wall_s']:.0f} s)"
    )
