"""Open-loop planner evaluation and the paper's tables (I, II, III) on our data.

Every method plans each window of a ``riskmap-train cost-data`` split; the plan is compared with
the logged demonstration through :func:`riskmap.metrics.summarize` (ADE, FDE, FDE lateral /
longitudinal in the demo's final heading frame, collision rate at 1/2/3 s against the true
agent boxes, off-route rate, jerk). Methods:

- ``constant_velocity``: the ego keeps its current speed straight ahead.
- ``handset``: the lattice with the hand-set cost (:func:`riskmap.cost.default_params`).
- ``riskmap`` (and variants): the lattice with the learned risk heads' parameters, converted by
  :func:`riskmap.model_io.cost_params_from_outputs` and costed by
  :func:`riskmap.cost.evaluate_cost`, the service's code path.
- ``bc``: the behaviour-cloning baseline BC-Vec (:mod:`model_export.bc_vec`): its top-scored
  mode as the network outputs it (no smoothing); a checkpoint of the old MLP
  (:class:`model_export.train_cost.BCPlanner`) still loads. Its jerk is
  :func:`riskmap.metrics.jerk_from_positions` of those positions (it has no acceleration
  channel), yaw the heading of the motion between steps.
- ``chauffeurnet``: the raster baseline ChauffeurNet (raster) (:mod:`model_export.chauffeurnet`),
  scored as BC-Vec is (its top-scored mode as it comes out, jerk from the positions, yaw from
  the motion); its rasters are drawn from the split's stored requests (or read from the
  checkpoint's raster cache), so it needs the split's directory and name (``source``).

Lattice methods pick the least-cost sample among the selectable ones (feasible, no hard
constraint violated); a window with none takes the least-cost real sample (the share is
reported as ``no_selectable``). All methods are evaluated on the same windows.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from model_export.bc_vec import BCVec
from model_export.bc_vec import plan as bc_vec_plan
from model_export.cost_data import load_split
from model_export.cost_measure import measurements_from_array
from model_export.train_cost import (
    CostTrainConfig,
    RiskHeads,
    load_bc,
    load_heads,
    train_bc,
    train_cost,
)
from riskmap.cost import CostParams, default_params, evaluate_cost
from riskmap.machine import describe_machine
from riskmap.metrics import summarize
from riskmap.model_io import cost_params_from_outputs

METRIC_KEYS = ("ade", "fde_lat", "fde_lon", "collision_1s", "collision_2s", "collision_3s",
               "off_route", "jerk")  # fmt: skip
T = np.round(np.arange(1, 31) * 0.1, 10)
METHOD_LABELS: dict[str, str] = {
    "constant_velocity": "Constant velocity",
    "handset": "Hand-set cost",
    "bc": "BC-Vec",
    "chauffeurnet": "ChauffeurNet (raster)",
    "riskmap": "RiskMap (learned, Risk + TV)",
}
TABLE1_METHODS: tuple[str, ...] = tuple(METHOD_LABELS)  # Table I's rows, in order


def select(costs: np.ndarray, valid: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, float]:
    """Selected sample per window (W,) and the share of windows without a selectable one.

    costs / valid / mask: (W, S); invalid samples lose; a window with no valid sample takes its
    least-cost real sample.
    """
    c = np.where(valid, costs, np.inf)
    none = ~valid.any(axis=1)
    c[none] = np.where(mask[none], costs[none], np.inf)
    return np.argmin(c, axis=1), float(none.mean())


def lattice_costs(
    data: dict[str, np.ndarray], params_of: Callable[[int], CostParams]
) -> np.ndarray:
    """(W, S) costs by :func:`riskmap.cost.evaluate_cost` with each window's parameters."""
    W, S = data["sample_mask"].shape
    out = np.full((W, S), np.inf)
    for w in range(W):
        m = data["sample_mask"][w]
        meas = measurements_from_array(data["meas"][w, m])
        # the planner's target (data written before it existed: the speed limit alone)
        vt = data["v_target"][w, m] if "v_target" in data else data["v_limit"][w, m][:, None]
        out[w, m] = evaluate_cost(meas, params_of(w), vt).cost
    return out


def head_params(heads: RiskHeads, data: dict[str, np.ndarray]) -> list[CostParams]:
    """Every window's CostParams from the heads (numpy, through riskmap.model_io)."""
    with torch.no_grad():
        out = heads(torch.from_numpy(data["context"]), torch.from_numpy(data["state"]))
    arrays = {k: v.numpy() for k, v in out.items()}
    return [
        cost_params_from_outputs({k: v[w] for k, v in arrays.items()}, heads.cfg.form)
        for w in range(len(data["context"]))
    ]


def _lattice_plan(data: dict[str, np.ndarray], costs: np.ndarray) -> dict[str, Any]:
    idx, none = select(costs, data["valid"], data["sample_mask"])
    w = np.arange(len(idx))
    return {
        "xy": data["xy"][w, idx].astype(np.float64),
        "yaw": data["yaw"][w, idx].astype(np.float64),
        "accel": data["meas"][w, idx, :, 4].astype(np.float64),
        "no_selectable": none,
    }


def _heading_of(xy: np.ndarray) -> np.ndarray:
    """Yaw (W, 30) of the motion along positions (W, 30, 2) from the origin (0 when still)."""
    prev = np.concatenate((np.zeros_like(xy[:, :1]), xy[:, :-1]), axis=1)
    step = xy - prev
    yaw = np.arctan2(step[..., 1], step[..., 0])
    still = np.hypot(step[..., 0], step[..., 1]) < 0.05
    return np.where(still, 0.0, yaw)


def plans(
    method: str,
    data: dict[str, np.ndarray],
    path: str | None = None,
    source: tuple[str, str] | None = None,
) -> dict[str, Any]:
    """The plans of one method on a split: ``xy`` (W, 30, 2), ``yaw`` (W, 30), ``accel`` or None.

    ``source``: the split's cost-data directory and split name (``chauffeurnet`` needs them to
    draw its rasters from the windows' stored requests)."""
    if method == "constant_velocity":
        v0 = data["state"][:, 0].astype(np.float64)
        xy = np.stack((v0[:, None] * T[None], np.zeros((len(v0), 30))), axis=-1)
        return {"xy": xy, "yaw": np.zeros((len(v0), 30)), "accel": np.zeros((len(v0), 30)),
                "no_selectable": 0.0}  # fmt: skip
    if method == "handset":
        p = default_params()
        return _lattice_plan(data, lattice_costs(data, lambda w: p))
    if method == "bc":
        model = load_bc(path)  # type: ignore[arg-type]
        if isinstance(model, BCVec):
            xy = bc_vec_plan(model, data)["xy"]
        else:
            with torch.no_grad():
                xy = model(torch.from_numpy(data["context"]), torch.from_numpy(data["state"]))
            xy = xy.numpy().astype(np.float64)
        return {"xy": xy, "yaw": _heading_of(xy), "accel": None, "no_selectable": 0.0}
    if method == "chauffeurnet":
        from model_export.chauffeurnet import plan_split

        if source is None:
            raise ValueError("chauffeurnet needs the split's directory and name (source)")
        xy = plan_split(path, source[0], source[1], data)["xy"]  # type: ignore[arg-type]
        return {"xy": xy, "yaw": _heading_of(xy), "accel": None, "no_selectable": 0.0}
    # a learned cost: method "riskmap" or any variant name, path = its best.pt
    params = head_params(load_heads(path), data)  # type: ignore[arg-type]
    return _lattice_plan(data, lattice_costs(data, lambda w: params[w]))


def metrics_of(plan: dict[str, Any], data: dict[str, np.ndarray]) -> dict[str, float]:
    """:func:`riskmap.metrics.summarize` of a method's plans against the demos."""
    tb = data["truth_boxes"].astype(np.float64)
    m = summarize(
        pred_xy=plan["xy"],
        pred_yaw=plan["yaw"],
        true_xy=data["demo_xy"].astype(np.float64),
        true_yaw=data["demo_yaw"].astype(np.float64),
        ego_size=data["ego_size"].astype(np.float64),
        agent_xy=tb[..., :2],
        agent_yaw=tb[..., 2],
        agent_size=tb[:, :, 0, 3:5],
        agent_mask=data["truth_valid"],
        route_polylines=data["routes"].astype(np.float64),
        route_mask=np.broadcast_to(data["route_mask"][:, :, None], data["routes"].shape[:3]),
        pred_accel=plan["accel"],
    ).as_dict()
    m["no_selectable"] = plan["no_selectable"]
    return m


def evaluate_methods(
    data_root: str,
    split: str,
    methods: dict[str, tuple[str, str | None]],
    figure: str | None = None,
) -> dict[str, dict[str, float]]:
    """``{name: metrics}`` for ``methods = {name: (kind, checkpoint)}`` on one split; with
    ``figure``, a PNG there of four frames spread over the split with every method's chosen
    trajectory (:func:`model_export.frames_figure.plot_frames`)."""
    data = load_split(data_root, split)
    out = {}
    chosen: dict[str, np.ndarray] = {}
    for name, (kind, path) in methods.items():
        plan = plans(kind, data, path, (data_root, split))
        chosen[name] = plan["xy"]
        out[name] = metrics_of(plan, data)
        out[name]["windows"] = float(len(data["index"]))
    if figure:
        from model_export.frames_figure import plot_frames

        title = f"{data_root} ({split}): the trajectory each method chose, ego frame at t = 0"
        plot_frames(data, chosen, METHOD_LABELS, figure, title)
    return out


# ---------------------------------------------------------------------------------------------
# The paper's tables
# ---------------------------------------------------------------------------------------------
VARIANTS: dict[str, dict[str, Any]] = {
    "riskmap": {},  # Risk + TV, every loss term
    "risk_const": {"head": {"time_varying": False}},
    "ln_tv": {"head": {"form": "linear"}},
    **{
        f"no_{t}": {"loss": {"terms": [x for x in ("demo", "sel", "l2", "con", "v") if x != t]}}
        for t in ("v", "sel", "con", "l2", "demo")
    },
}
LOSS_NAMES = {"v": "Ind. Vel. Reg. (L_v)", "sel": "Cross entropy (L_sel)",
              "con": "Cost consistency (L_con)", "l2": "Cost regression (L_l2)",
              "demo": "Demo cost"}  # fmt: skip


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = json.loads(json.dumps(base))
    for k, v in over.items():
        out[k] = {**out.get(k, {}), **v} if isinstance(v, dict) else v
    return out


def run_tables(
    base_config: dict[str, Any],
    runs_dir: str = "runs/tables",
    sample_data: dict[int, str] | None = None,
    real_data: dict[str, str] | None = None,
    results_json: str = "runs/tables/tables.json",
    bc_config: dict[str, Any] | None = None,
    chauffeurnet: str | None = None,
) -> dict[str, Any]:
    """Train every variant and the BC baseline, evaluate, and return the tables' numbers.

    Args:
        base_config: the ``riskmap-train cost`` config every variant starts from.
        sample_data: ``{num_samples: cost-data dir}`` holding a ``test`` split measured at
            other lattice sizes (Table II's sample counts, no retraining); the training data's
            own size is ``base_config``'s.
        real_data: ``{name: cost-data dir}`` of real logs (their ``test`` split) for Table I.
        bc_config: the ``riskmap-train bc`` config of BC-Vec (its data and output dirs are
            replaced by the tables'); None: its defaults.
        chauffeurnet: a trained ChauffeurNet (raster) checkpoint to evaluate beside them (not
            retrained here: ``riskmap-train chauffeurnet``); None: no such row.
    """
    t0 = time.perf_counter()
    runs = Path(runs_dir)
    trained: dict[str, Any] = {}
    for name, over in VARIANTS.items():
        cfg = _merge({**base_config, "out_dir": str(runs / name), "progress": False}, over)
        from model_export.train_cost import cost_config_from_dict

        tc: CostTrainConfig = cost_config_from_dict(cfg)
        trained[name] = train_cost(tc)
        print(f"trained {name}: val ADE {trained[name]['best_val_ade']:.3f}", flush=True)
    bc = train_bc(base_config["data_root"], str(runs / "bc"), config=bc_config)
    print(f"trained bc: val ADE {bc['best_val_ade']:.3f}", flush=True)
    root = base_config["data_root"]
    learned = {n: (n, str(runs / n / "best.pt")) for n in VARIANTS}
    methods = {
        "constant_velocity": ("constant_velocity", None),
        "handset": ("handset", None),
        "bc": ("bc", str(runs / "bc" / "bc.pt")),
        **({"chauffeurnet": ("chauffeurnet", chauffeurnet)} if chauffeurnet else {}),
        **learned,
    }
    base_samples = json.loads((Path(root) / "manifest.json").read_text())["config"]["num_samples"]
    results: dict[str, Any] = {"test": evaluate_methods(root, "test", methods)}
    by_samples = {base_samples: {"riskmap": results["test"]["riskmap"]}}
    for n, d in sorted((sample_data or {}).items()):
        by_samples[n] = evaluate_methods(d, "test", {"riskmap": learned["riskmap"]})
    results["samples"] = by_samples
    table1 = [k for k in TABLE1_METHODS if k in methods]
    results["real"] = {
        name: evaluate_methods(d, "test", {k: methods[k] for k in table1})
        for name, d in (real_data or {}).items()
    }
    doc = {
        "created": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "machine": describe_machine(),
        "cost_data_manifest": json.loads((Path(root) / "manifest.json").read_text()),
        "training": {n: {k: s[k] for k in ("best_val_ade", "best_epoch", "wall_time_s",
                                           "train_windows")} for n, s in trained.items()},
        "bc": bc,
        "results": results,
        "wall_time_s": round(time.perf_counter() - t0, 1),
    }  # fmt: skip
    Path(results_json).parent.mkdir(parents=True, exist_ok=True)
    Path(results_json).write_text(json.dumps(doc, indent=2, default=float) + "\n")
    return doc


def _row(name: str, m: dict[str, float], keys: tuple[str, ...]) -> str:
    cells = []
    for k in keys:
        v = m[k]
        cells.append(f"{100 * v:.2f}" if k.startswith("collision") or k == "off_route"
                     else f"{v:.3f}")  # fmt: skip
    return f"| {name} | " + " | ".join(cells) + " |"


def tables_markdown(doc: dict[str, Any], command: str) -> str:
    """Markdown of Tables I-III from :func:`run_tables`' document."""
    r = doc["results"]
    keys1 = ("ade", "fde_lat", "fde_lon", "collision_1s", "collision_2s", "collision_3s",
             "off_route", "jerk")  # fmt: skip
    head1 = (
        "| method | ADE (m) | FDE lat (m) | FDE lon (m) | coll. 1 s (%) | coll. 2 s (%) "
        "| coll. 3 s (%) | off-route (%) | jerk (m/s^3) |\n|---|" + "---|" * len(keys1)
    )
    names = METHOD_LABELS
    out = [f"Made by `{command}` on {doc['created']} ({doc['machine']}), "
           f"{doc['wall_time_s']:.0f} s in all.", ""]  # fmt: skip
    m = doc["cost_data_manifest"]
    out.append(
        f"Data: {m['splits']['train']['windows']} train / {m['splits']['val']['windows']} val / "
        f"{m['splits']['test']['windows']} test windows of the synthetic SUMO dataset "
        f"(`{m['config']['data_root']}`, manifest sha256 "
        f"`{(m['data_manifest_sha256'] or '')[:16]}`), "
        f"{m['config']['num_samples']} lattice samples per window, stage-1 predictor "
        f"`{m['config']['predictor']}` (sha256 `{(m['predictor_sha256'] or '')[:16]}`)."
    )
    out += ["", "### Table I: comparison (synthetic test split)", "", head1]
    for k in TABLE1_METHODS:
        if k in r["test"]:
            out.append(_row(names[k], r["test"][k], keys1))
    for real, res in r.get("real", {}).items():
        out += ["", f"Real frames: `{real}`", "", head1]
        for k in TABLE1_METHODS:
            if k in res:
                out.append(_row(names[k], res[k], keys1))
    keys2 = ("ade", "fde_lat", "fde_lon", "jerk")
    head2 = (
        "| variant | samples | ADE (m) | FDE lat (m) | FDE lon (m) | jerk (m/s^3) |\n"
        "|---|---|---|---|---|---|"
    )
    out += ["", "### Table II: model components and sample counts (test split)", "", head2]
    base_n = m["config"]["num_samples"]
    for k, label in (("risk_const", "Risk, constant"), ("ln_tv", "LN, TV"),
                     ("riskmap", "Risk, TV")):  # fmt: skip
        out.append(_row(f"{label} | {base_n}", r["test"][k], keys2))
    for n, res in sorted(r["samples"].items(), key=lambda kv: int(kv[0])):
        if int(n) != base_n:
            out.append(_row(f"Risk, TV | {n}", res["riskmap"], keys2))
    head3 = (
        "| removed loss term | ADE (m) | FDE lat (m) | FDE lon (m) | jerk (m/s^3) |\n"
        "|---|---|---|---|---|"
    )
    out += ["", "### Table III: removing one loss term at a time (test split)", "", head3]
    for t in ("v", "sel", "con", "l2", "demo"):
        out.append(_row(LOSS_NAMES[t], r["test"][f"no_{t}"], keys2))
    out.append(_row("(none: all terms)", r["test"]["riskmap"], keys2))
    return "\n".join(out) + "\n"


def plot_tables(doc: dict[str, Any], path: str = "docs/img/stage2_tables.png") -> str:
    """Bar charts of the tables' numbers (Table I ADE and collision at 3 s per method, Table II
    ADE per variant and sample count, Table III ADE per removed term); returns ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    test = doc["results"]["test"]
    fig, axes = plt.subplots(1, 4, figsize=(17, 3.8))
    methods = [m for m in TABLE1_METHODS if m in test]
    names = {"constant_velocity": "CV", "handset": "hand-set", "bc": "BC-Vec",
             "chauffeurnet": "ChauffeurNet", "riskmap": "RiskMap"}  # fmt: skip
    for ax, key, label in ((axes[0], "ade", "ADE (m)"), (axes[1], "collision_3s", "coll. 3 s")):
        ax.bar([names[m] for m in methods], [test[m][key] for m in methods], color="tab:blue")
        ax.set_title(f"Table I: {label}")
        ax.grid(axis="y", alpha=0.3)
    samples = doc["results"].get("samples", {})
    variants = [("risk_const", "Risk const"), ("ln_tv", "LN TV")]
    bars = [(lab, test[v]["ade"]) for v, lab in variants if v in test]
    bars += [
        (f"Risk TV {n}", r["riskmap"]["ade"])
        for n, r in sorted(samples.items(), key=lambda x: int(x[0]))
    ]
    axes[2].bar([b[0] for b in bars], [b[1] for b in bars], color="tab:green")
    axes[2].set_title("Table II: ADE (m)")
    axes[2].tick_params(axis="x", rotation=30)
    terms = [(f"no_{t}", f"-{t}") for t in ("v", "sel", "con", "l2", "demo")]
    rows = [("all", test["riskmap"]["ade"])] + [
        (lab, test[v]["ade"]) for v, lab in terms if v in test
    ]
    axes[3].bar([r[0] for r in rows], [r[1] for r in rows], color="tab:orange")
    axes[3].set_title("Table III: ADE (m), one loss term removed")
    for ax in axes[2:]:
        ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def write_results_section(markdown: str, path: str = "docs/results.md") -> None:
    """Replace the stage-2 section of ``docs/results.md`` (between its markers) or append it."""
    begin, end = "<!-- stage2-tables:begin -->", "<!-- stage2-tables:end -->"
    p = Path(path)
    text = p.read_text() if p.exists() else ""
    block = f"{begin}\n{markdown}{end}"
    if begin in text and end in text:
        a, b = text.index(begin), text.index(end) + len(end)
        text = text[:a] + block + text[b:]
    else:
        text = (
            text.rstrip()
            + "\n\n## Stage 2: learned risk maps (paper Tables I-III)\n\n"
            + block
            + "\n"
        )
    p.write_text(text)
