"""Schemathesis hooks of ``bench/schemathesis_run.py`` (set as SCHEMATHESIS_HOOKS).

- msgpack bodies are sent as msgpack and msgpack answers read as msgpack, so that both encodings
  are generated and every answer is checked against its schema;
- generated plan bodies get the rules JSON Schema cannot state (and the OpenAPI descriptions
  name): ``t`` strictly increasing with the last ego row at ``t == 0`` and agents at ``t <= 0``,
  unique agent ids, route lines within the 5 km length limit and of 2 distinct points.
  Everything the schema states is left as generated, and bodies that are not plan-shaped (the
  negative phase) are left alone.
"""

from __future__ import annotations

import itertools
import math
from typing import Any

import msgpack
import schemathesis

from riskmap.contract import DT, POLYLINE_LENGTH_LIMIT_M


def _fit(value: Any) -> Any:
    """msgpack has no integers beyond 64 bits: such a generated number travels as a float."""
    if isinstance(value, dict):
        return {k: _fit(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_fit(v) for v in value]
    if isinstance(value, int) and not isinstance(value, bool) and not -(2**63) <= value < 2**64:
        return float(value)
    return value


@schemathesis.serializer("application/msgpack", "application/x-msgpack")
def to_msgpack(ctx: Any, value: Any) -> bytes:
    return msgpack.packb(_fit(value), use_bin_type=True)


@schemathesis.deserializer("application/msgpack", "application/x-msgpack")
def from_msgpack(ctx: Any, response: Any) -> Any:
    return msgpack.unpackb(response.content, raw=False)


def _is_rows(rows: Any) -> bool:
    return isinstance(rows, list) and all(
        isinstance(r, list) and r and isinstance(r[0], int | float) for r in rows
    )


def _retime(rows: list[list[Any]], last: float) -> None:
    """t = last - (n - 1 - i) * DT: strictly increasing, ending at ``last``."""
    n = len(rows)
    for i, r in enumerate(rows):
        r[0] = round(last - (n - 1 - i) * DT, 6)


def _shrink_route(line: dict[str, Any]) -> None:
    pts = line.get("centerline")
    if not (isinstance(pts, list) and all(isinstance(p, list) and len(p) == 2 for p in pts)):
        return
    if len(pts) >= 2 and all(p == pts[0] for p in pts):  # a line of one point: give it length
        pts[-1] = [pts[-1][0] + 1.0, pts[-1][1]]
    try:
        length = sum(math.dist(a, b) for a, b in itertools.pairwise(pts))
    except TypeError:
        return
    if length > POLYLINE_LENGTH_LIMIT_M:
        x0, y0 = pts[0]
        k = 0.5 * POLYLINE_LENGTH_LIMIT_M / length
        line["centerline"] = [[x0 + (x - x0) * k, y0 + (y - y0) * k] for x, y in pts]


@schemathesis.hook
def map_body(context: Any, body: Any) -> Any:
    if not isinstance(body, dict):
        return body
    ego = body.get("ego")
    if isinstance(ego, dict) and _is_rows(ego.get("states")):
        _retime(ego["states"], 0.0)
    agents = body.get("agents")
    if isinstance(agents, list):
        for i, a in enumerate(agents):
            if isinstance(a, dict):
                if _is_rows(a.get("states")):
                    _retime(a["states"], 0.0)
                if isinstance(a.get("id"), str):
                    a["id"] = f"{i}-{a['id']}"[:128]
    m = body.get("map")
    if isinstance(m, dict) and isinstance(m.get("route"), list):
        for line in m["route"]:
            if isinstance(line, dict):
                _shrink_route(line)
    return body
