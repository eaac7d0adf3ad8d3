"""The Grafana dashboard and the Prometheus alerts name only series that ``/metrics`` exports.

Every PromQL expression of ``deploy/grafana/riskmap.json`` (panels and template queries) and
``deploy/prometheus/alerts.yaml`` is parsed by a small recursive-descent PromQL parser (below):
metric names are taken from vector selectors only (not from function or aggregation names,
grouping labels or strings), and the label names of each selector's matchers must be labels that
metric carries. The exported names come from scraping the real app's ``/metrics``.
"""

from __future__ import annotations

import json
import re
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

yaml = pytest.importorskip("yaml")

ROOT = Path(__file__).resolve().parents[2]
DASHBOARD = ROOT / "deploy" / "grafana" / "riskmap.json"
ALERTS = ROOT / "deploy" / "prometheus" / "alerts.yaml"
# labels Prometheus attaches at scrape time (not in the exposition)
TARGET_LABELS = frozenset({"instance", "job"})
# Grafana's variables, replaced by what Grafana sends
GRAFANA_VARS = {"$__rate_interval": "1m", "$__interval": "15s", "$instance": ".*"}

FUNCTIONS = frozenset(
    [
        "abs",
        "absent",
        "absent_over_time",
        "avg_over_time",
        "ceil",
        "changes",
        "clamp",
        "clamp_max",
        "clamp_min",
        "count_over_time",
        "day_of_month",
        "day_of_week",
        "day_of_year",
        "days_in_month",
        "delta",
        "deriv",
        "exp",
        "floor",
        "histogram_quantile",
        "holt_winters",
        "hour",
        "idelta",
        "increase",
        "irate",
        "label_join",
        "label_replace",
        "last_over_time",
        "ln",
        "log10",
        "log2",
        "max_over_time",
        "min_over_time",
        "minute",
        "month",
        "predict_linear",
        "present_over_time",
        "quantile_over_time",
        "rate",
        "resets",
        "round",
        "scalar",
        "sgn",
        "sort",
        "sort_desc",
        "sqrt",
        "stddev_over_time",
        "stdvar_over_time",
        "sum_over_time",
        "time",
        "timestamp",
        "vector",
        "year",
    ]
)
AGGREGATIONS = frozenset(
    [
        "sum",
        "avg",
        "min",
        "max",
        "count",
        "group",
        "stddev",
        "stdvar",
        "topk",
        "bottomk",
        "quantile",
        "count_values",
    ]
)
SET_OPS = frozenset({"and", "or", "unless"})
KEYWORDS = frozenset({"by", "without", "on", "ignoring", "group_left", "group_right", "bool"})
KEYWORDS |= frozenset({"offset"}) | SET_OPS
COMPARISONS = frozenset({"==", "!=", "<", ">", "<=", ">="})
BINARY = {  # operator -> precedence (higher binds tighter); ^ is right-associative
    "or": 1,
    "and": 2,
    "unless": 2,
    **dict.fromkeys(COMPARISONS, 3),
    "+": 4,
    "-": 4,
    "*": 5,
    "/": 5,
    "%": 5,
    "atan2": 5,
    "^": 6,
}
TOKEN = re.compile(
    r"""\s*(?:
    (?P<string>"(?:[^"\\]|\\.)*"|'(?:[^'\\]|\\.)*'|`[^`]*`)
  | (?P<duration>(?:\d+(?:ms|[smhdwy]))+)
  | (?P<number>0[xX][0-9a-fA-F]+|(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?|[Ii]nf|NaN)
  | (?P<ident>[a-zA-Z_:][a-zA-Z0-9_:]*)
  | (?P<op>=~|!~|==|!=|<=|>=|[-+*/%^<>=,(){}\[\]:@])
    )""",
    re.VERBOSE,
)


class PromQLError(ValueError):
    pass


@dataclass
class Selector:
    metric: str
    labels: list[str] = field(default_factory=list)


def tokenize(expr: str) -> list[tuple[str, str]]:
    out, pos = [], 0
    expr = expr.rstrip()
    while pos < len(expr):
        m = TOKEN.match(expr, pos)
        if m is None or m.end() == pos:
            raise PromQLError(f"cannot read {expr[pos : pos + 20]!r} at {pos}")
        kind = m.lastgroup
        assert kind is not None
        out.append((kind, m.group(kind)))
        pos = m.end()
    return out


class Parser:
    """PromQL's grammar as far as dashboards and rules use it; collects vector selectors."""

    def __init__(self, expr: str) -> None:
        self.toks = tokenize(expr)
        self.i = 0
        self.selectors: list[Selector] = []

    def peek(self, ahead: int = 0) -> tuple[str, str]:
        j = self.i + ahead
        return self.toks[j] if j < len(self.toks) else ("eof", "")

    def take(self, value: str | None = None, kind: str | None = None) -> str:
        k, v = self.peek()
        if (value is not None and v != value) or (kind is not None and k != kind):
            raise PromQLError(f"expected {value or kind!r}, got {v or 'end'!r} (token {self.i})")
        self.i += 1
        return v

    def parse(self) -> list[Selector]:
        self.expr(0)
        if self.peek()[0] != "eof":
            raise PromQLError(f"unexpected {self.peek()[1]!r} after the expression")
        if not self.selectors:
            raise PromQLError("no metric selector in the expression")
        return self.selectors

    def expr(self, min_prec: int) -> None:
        self.unary()
        while True:
            k, v = self.peek()
            prec = BINARY.get(v) if k in ("op", "ident") else None
            if prec is None or prec < min_prec:
                return
            self.i += 1
            if v in COMPARISONS and self.peek()[1] == "bool":
                self.i += 1
            if self.peek()[1] in ("on", "ignoring"):
                self.i += 1
                self.label_list()
                if self.peek()[1] in ("group_left", "group_right"):
                    self.i += 1
                    if self.peek()[1] == "(":
                        self.label_list()
            self.expr(prec if v == "^" else prec + 1)

    def unary(self) -> None:
        if self.peek()[1] in ("+", "-"):
            self.i += 1
            self.unary()
            return
        self.primary()
        self.postfix()

    def postfix(self) -> None:
        while True:
            v = self.peek()[1]
            if v == "[":
                self.i += 1
                self.take(kind="duration")
                if self.peek()[1] == ":":
                    self.i += 1
                    if self.peek()[0] == "duration":
                        self.i += 1
                self.take("]")
            elif v == "offset":
                self.i += 1
                if self.peek()[1] == "-":
                    self.i += 1
                self.take(kind="duration")
            elif v == "@":
                self.i += 1
                self.take(kind="number")
            else:
                return

    def label_list(self) -> list[str]:
        self.take("(")
        names = []
        while self.peek()[1] != ")":
            names.append(self.take(kind="ident"))
            if self.peek()[1] == ",":
                self.i += 1
        self.take(")")
        return names

    def primary(self) -> None:
        k, v = self.peek()
        if k in ("number", "string"):
            self.i += 1
        elif v == "(":
            self.i += 1
            self.expr(0)
            self.take(")")
        elif v == "{":
            self.selector(None)
        elif k == "ident" and v in AGGREGATIONS and self.peek(1)[1] in ("(", "by", "without"):
            self.i += 1
            if self.peek()[1] in ("by", "without"):
                self.i += 1
                self.label_list()
            self.call_args()
            if self.peek()[1] in ("by", "without"):
                self.i += 1
                self.label_list()
        elif k == "ident" and self.peek(1)[1] == "(":
            if v not in FUNCTIONS:
                raise PromQLError(f"unknown function {v!r}")
            self.i += 1
            self.call_args()
        elif k == "ident" and v not in KEYWORDS:
            self.i += 1
            self.selector(v)
        else:
            raise PromQLError(f"unexpected {v or 'end'!r} (token {self.i})")

    def call_args(self) -> None:
        self.take("(")
        while self.peek()[1] != ")":
            self.expr(0)
            if self.peek()[1] == ",":
                self.i += 1
            elif self.peek()[1] != ")":
                raise PromQLError(f"expected ',' or ')', got {self.peek()[1]!r}")
        self.take(")")

    def selector(self, metric: str | None) -> None:
        labels: list[str] = []
        if self.peek()[1] == "{":
            self.i += 1
            while self.peek()[1] != "}":
                name = self.take(kind="ident")
                op = self.take(kind="op")
                if op not in ("=", "!=", "=~", "!~"):
                    raise PromQLError(f"bad matcher operator {op!r}")
                value = self.take(kind="string")
                if name == "__name__" and op == "=":
                    metric = value[1:-1]
                else:
                    labels.append(name)
                if self.peek()[1] == ",":
                    self.i += 1
            self.take("}")
        if metric is None:
            raise PromQLError("a selector without a metric name")
        self.selectors.append(Selector(metric, labels))


def selectors(expr: str) -> list[Selector]:
    for var, value in GRAFANA_VARS.items():
        expr = expr.replace(var, value)
    if "$" in expr:
        raise PromQLError(f"an unknown Grafana variable in {expr!r}")
    return Parser(expr).parse()


# ---------------------------------------------------------------------------------------------
# the parser itself: it must not pass anything
# ---------------------------------------------------------------------------------------------
def test_parser_finds_selectors_and_only_selectors() -> None:
    sel = selectors(
        "histogram_quantile(0.99, sum by (le, stage)"
        ' (rate(a_bucket{stage="total"}[$__rate_interval])))'
        " / ignoring(reason) group_left"
        ' clamp_min(sum(rate(b_total{x=~"rate(c)"}[5m] offset 1h)), 1)'
        ' > bool 0.5 or absent(c) unless on(instance) {__name__="d", job="x"}'
        ' + label_replace(e, "dst", "not_a_metric", "src", "(.*)")'
    )
    assert [(s.metric, s.labels) for s in sel] == [
        ("a_bucket", ["stage"]),
        ("b_total", ["x"]),
        ("c", []),
        ("d", ["job"]),
        ("e", []),
    ]
    assert [s.metric for s in selectors("sum without (code) (f) * -2 ^ 3 ^ g")] == ["f", "g"]


@pytest.mark.parametrize(
    "expr",
    [
        "rate(x[5m]",  # unbalanced
        "sum by (le) x",  # an aggregation without its argument
        "rates(x[5m])",  # an unknown function
        "x{code=5}",  # a matcher value must be a string
        "x{code=~}",
        "x[5]",  # a range needs a unit
        "1 + 2",  # no metric at all
        "x y",  # two expressions
        "sum(x) by",  # grouping without labels
        'x{a="b"} $unknown',
    ],
)
def test_parser_rejects_broken_expressions(expr: str) -> None:
    with pytest.raises(PromQLError):
        selectors(expr)


# ---------------------------------------------------------------------------------------------
# the files
# ---------------------------------------------------------------------------------------------
def _panels(panels: list[dict[str, Any]]) -> Iterator[dict[str, Any]]:
    for p in panels:
        yield p
        yield from _panels(p.get("panels", []))


def dashboard_expressions() -> list[tuple[str, str]]:
    dash = json.loads(DASHBOARD.read_text())
    out = []
    for p in _panels(dash["panels"]):
        for t in p.get("targets", []):
            out.append((f"panel {p['title']!r} {t['refId']}", t["expr"]))
    for var in dash["templating"]["list"]:
        if var["type"] == "query":
            q = var["query"]["query"] if isinstance(var["query"], dict) else var["query"]
            m = re.fullmatch(r"label_values\((.+),\s*([a-zA-Z_]\w*)\)", q)
            assert m, f"variable {var['name']}: {q!r} is not label_values(selector, label)"
            out.append((f"variable {var['name']}", m.group(1)))
    return out


def alert_expressions() -> list[tuple[str, str]]:
    doc = yaml.safe_load(ALERTS.read_text())
    return [(f"alert {r['alert']}", r["expr"]) for g in doc["groups"] for r in g["rules"]]


@pytest.fixture(scope="module")
def exported() -> dict[str, set[str]]:
    """Sample name -> its label names, from the real app's /metrics after one plan."""
    from fastapi.testclient import TestClient
    from prometheus_client.parser import text_string_to_metric_families

    from riskmap.synthetic import straight_road
    from service.app import create_app
    from service.settings import Settings

    settings = Settings(model="handset", warmup_runs=1)  # the hand-set model, by name
    with TestClient(create_app(settings)) as client:
        deadline = time.monotonic() + 60.0
        while client.get("/readyz").status_code != 200:
            assert time.monotonic() < deadline
            time.sleep(0.05)
        assert client.post("/v1/plan", json=straight_road(num_samples=50)).status_code == 200
        text = client.get("/metrics").text
    names: dict[str, set[str]] = {}
    for fam in text_string_to_metric_families(text):
        for s in fam.samples:
            names.setdefault(s.name, set()).update(s.labels)
    return names


def test_exported_names_include_the_suffixes(exported: dict[str, set[str]]) -> None:
    for name in ("riskmap_plan_stage_seconds", "riskmap_plan_samples"):
        for suffix in ("_bucket", "_count", "_sum"):
            assert name + suffix in exported
    assert "riskmap_plan_requests_total" in exported and "riskmap_model_info" in exported
    assert exported["riskmap_plan_stage_seconds_bucket"] == {"stage", "le"}


@pytest.mark.parametrize(
    ("where", "expr"),
    [pytest.param(w, e, id=w) for w, e in dashboard_expressions() + alert_expressions()],
)
def test_every_expression_names_exported_series(
    where: str, expr: str, exported: dict[str, set[str]]
) -> None:
    for sel in selectors(expr):
        assert sel.metric in exported, f"{where}: {sel.metric} is not exported by /metrics"
        unknown = set(sel.labels) - exported[sel.metric] - TARGET_LABELS
        assert not unknown, f"{where}: {sel.metric} has no label {sorted(unknown)}"


def test_dashboard_has_the_panels_operators_need() -> None:
    dash = json.loads(DASHBOARD.read_text())
    panels = [p for p in _panels(dash["panels"]) if p["type"] != "row"]
    assert len({p["id"] for p in _panels(dash["panels"])}) == len(list(_panels(dash["panels"])))
    text = " ".join(t["expr"] for p in panels for t in p["targets"])
    for needle in (
        "sum by (code) (rate(riskmap_plan_requests_total",  # request rate by status
        "histogram_quantile(0.5, sum by (le, stage)",  # p50 per stage
        "histogram_quantile(0.99, sum by (le, stage)",  # p99 per stage
        "riskmap_plan_over_budget_total",
        "riskmap_plan_degraded_total",
        "riskmap_plan_shed_total",
        'riskmap_plan_samples_sum{kind="planned"',
        "riskmap_plan_in_flight",
        "riskmap_ready",
    ):
        assert needle in text, needle
    for p in panels:
        assert p["datasource"]["uid"] == "${datasource}" and p["title"]
        assert all(t["datasource"]["uid"] == "${datasource}" for t in p["targets"])


def test_alerts_are_complete_rules() -> None:
    doc = yaml.safe_load(ALERTS.read_text())
    rules = {r["alert"]: r for g in doc["groups"] for r in g["rules"]}
    assert {
        "RiskmapServerErrors",
        "RiskmapOverBudget",
        "RiskmapShedding",
        "RiskmapNotReady",
    } <= set(rules)
    for name, r in rules.items():
        assert re.fullmatch(r"\d+[smh]", r["for"]), name
        assert r["labels"]["severity"] in ("page", "warn"), name
        assert r["annotations"]["summary"] and r["annotations"]["description"], name
