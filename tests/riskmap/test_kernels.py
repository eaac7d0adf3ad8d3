"""The compiled kernels (riskmap._kernels_c) against the numpy reference, and the backend switch.

The numpy code in riskmap.measurements is the reference; the C kernels repeat its arithmetic
operation for operation, so the values agree to the last bits (the issue asks for <= 1e-4; the
tests hold them to 1e-12 for P_col and d_sdf and 1e-9 for d_ref, whose cos / sin may come from
another math library than numpy's on some machines), on random configurations, on the scenes of
bench/planner.py and on the real AV2 frames, and the planner picks the same sample with either.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import pytest

import riskmap.measurements as meas
from riskmap import _kernels, urban
from riskmap.context import DrivingContext
from riskmap.extract import extract_request, frames_with_history
from riskmap.io.av2 import read_av2_scenario
from riskmap.lattice import Lattice, sample_lattice
from riskmap.planner import plan
from riskmap.prediction import FUTURE_T, Prediction, constant_velocity
from riskmap.synthetic import LANE_WIDTH, straight_road

ROOT = Path(__file__).resolve().parents[2]
COMPILED = ("scalar", "auto")  # the two compiled paths (auto: AVX2 where the CPU has it)


def bench_module() -> ModuleType:
    """The scenes of bench/planner.py: :mod:`riskmap.urban` (scene generator and six-mode
    prediction)."""
    return urban


@pytest.fixture(scope="module")
def ext() -> ModuleType:
    """The compiled extension; a missing one fails (``pip install -e .`` builds it)."""
    module = _kernels._EXT
    assert module is not None, (
        f"riskmap._kernels_c is not built ({_kernels.status()['reason']}); "
        "`pip install -e .` compiles it (it needs a C compiler and the Python headers)"
    )
    return module


def measure_all(
    ctx: DrivingContext, pred: Prediction, lat: Lattice, backend: str
) -> dict[str, np.ndarray]:
    """P_col, d_ref and d_sdf of the feasible samples with one backend."""
    xy, yaw = lat.xy[:, 1:], lat.yaw[:, 1:]
    with _kernels.use(backend):
        return {
            "p_col": meas.collision_probability(ctx, pred, lat, skip=~lat.feasible),
            "d_ref": meas.reference_distance(ctx, lat),
            "d_sdf": meas.obstacle_distance(ctx, xy, yaw, skip=~lat.feasible),
        }


TOLERANCE = {"p_col": 1e-12, "d_ref": 1e-9, "d_sdf": 1e-12}


def assert_parity(ctx: DrivingContext, pred: Prediction, lat: Lattice) -> dict[str, np.ndarray]:
    """Every compiled path equals numpy (``TOLERANCE``); returns numpy's values."""
    ref = measure_all(ctx, pred, lat, "numpy")
    for backend in COMPILED:
        got = measure_all(ctx, pred, lat, backend)
        for name, value in ref.items():
            np.testing.assert_allclose(
                got[name], value, rtol=0, atol=TOLERANCE[name], err_msg=f"{name} ({backend})"
            )
    return ref


# --------------------------------------------------------------------------------------------
# random configurations
# --------------------------------------------------------------------------------------------
def random_scene(rng: np.random.Generator) -> tuple[DrivingContext, Prediction, int]:
    """A random road (1-3 lanes) with 1-40 agents of random sizes, headings and speeds, some
    parked cars, and a random mixture prediction (1-6 modes, sigma 0.05-3 m, |rho| < 0.95,
    some modes below the 1e-4 probability cut)."""
    lanes = int(rng.integers(1, 4))
    n = int(rng.integers(1, 41))
    agents = []
    for j in range(n):
        kind = rng.choice(["vehicle", "pedestrian", "cyclist"], p=[0.6, 0.25, 0.15])
        size = {"vehicle": (4.5, 1.9), "pedestrian": (0.6, 0.6), "cyclist": (1.8, 0.7)}[kind]
        agents.append(
            {
                "id": f"a{j}",
                "x": float(rng.uniform(-20.0, 70.0)),
                "y": float(rng.uniform(-3.0, lanes * LANE_WIDTH + 1.0)),
                "vx": float(rng.uniform(-12.0, 14.0)),
                "vy": float(rng.normal(0.0, 1.0)),
                "type": str(kind),
                "length": size[0] * float(rng.uniform(0.8, 2.5)),
                "width": size[1] * float(rng.uniform(0.8, 1.3)),
            }
        )
    obstacles = [
        (float(rng.uniform(5, 80)), float(rng.uniform(-4, 8)), float(rng.uniform(0.3, 6)), 1.9)
        for _ in range(int(rng.integers(0, 4)))
    ]
    doc = straight_road(
        lanes=lanes,
        ego_lane=int(rng.integers(0, lanes)),
        ego_speed=float(rng.uniform(0.0, 16.0)),
        agents=agents,
        obstacles=obstacles,
    )
    ctx = DrivingContext.from_request(doc)
    N, M, T = ctx.num_agents, int(rng.integers(1, 7)), len(FUTURE_T)
    cv = constant_velocity(ctx)
    mu = cv.mu[:, :1] + rng.normal(0.0, 1.5, (N, M, 1, 2)) * (FUTURE_T[None, None, :, None] / 3)
    mu = mu + rng.normal(0.0, 0.3, (N, M, T, 2))
    sigma = rng.uniform(0.05, 3.0, (N, M, 1, 2)) * (0.3 + FUTURE_T[None, None, :, None] / 3)
    probs = rng.dirichlet(np.full(M, 0.7), N)
    if M > 1:
        probs[:, -1] = 5e-5  # below the 1e-4 cut: never integrated
        probs /= probs.sum(axis=1, keepdims=True)
    pred = Prediction(mu=mu, sigma=sigma, rho=rng.uniform(-0.95, 0.95, (N, M, T)), probs=probs)
    pred.check()
    return ctx, pred, int(rng.integers(40, 500))


def test_the_extension_is_built_and_chosen_by_default(ext: ModuleType) -> None:
    assert ext.VERSION == _kernels.EXPECTED_VERSION
    features = ext.cpu_features()
    with _kernels.use("auto") as backend:
        assert backend == (
            "c-avx2" if features["avx2"] and features["compiled_avx2"] else "c-scalar"
        )
        assert _kernels.compiled() is ext
    with _kernels.use("numpy") as backend:
        assert backend == "numpy" and _kernels.compiled() is None
    with _kernels.use("scalar") as backend:
        assert backend == "c-scalar" and not _kernels.simd()


def test_random_configurations_match_numpy(ext: ModuleType) -> None:
    rng = np.random.default_rng(19)
    hits = 0
    for _ in range(30):
        ctx, pred, samples = random_scene(rng)
        lat = sample_lattice(ctx, samples)
        ref = assert_parity(ctx, pred, lat)
        hits += bool(ref["p_col"].max() > 0.5)
    assert hits >= 5  # the configurations include collisions, not only empty space


def test_bench_scenes_match_numpy_and_plan_the_same(ext: ModuleType) -> None:
    bench = bench_module()
    for agents in (0, 8, 32, 64):
        for sc in bench.build_scenes(0, agents, 2):
            for samples in (100, 400, 900):
                lat = sample_lattice(sc.ctx, samples)
                ref = assert_parity(sc.ctx, sc.pred, lat)
                if agents:
                    assert ref["p_col"].max() > 0.1  # the scene has collision mass to integrate
                results = {}
                for backend in ("numpy", *COMPILED):
                    with _kernels.use(backend):
                        results[backend] = plan(sc.ctx, sc.pred, None, samples)
                for backend in COMPILED:
                    assert results[backend].selected_index == results["numpy"].selected_index
                    np.testing.assert_array_equal(
                        results[backend].costs.cost, results["numpy"].costs.cost
                    )


def test_av2_frames_match_numpy_and_plan_the_same(ext: ModuleType, av2_scenario_dir: Path) -> None:
    bench = bench_module()
    scene = read_av2_scenario(av2_scenario_dir)
    frames = frames_with_history(scene, history=16, horizon=None)[::6]
    assert len(frames) >= 15
    for k in frames:
        ctx = DrivingContext.from_request(extract_request(scene, k))
        for pred in (bench.six_mode_prediction(ctx), constant_velocity(ctx)):
            lat = sample_lattice(ctx, 400)
            assert_parity(ctx, pred, lat)
            with _kernels.use("numpy"):
                want = plan(ctx, pred, None, 400)
            got = plan(ctx, pred, None, 400)
            assert got.selected_index == want.selected_index and got.status == want.status
            np.testing.assert_array_equal(got.trajectory, want.trajectory)


def test_the_lattice_is_identical(ext: ModuleType, av2_scenario_dir: Path) -> None:
    """The compiled lattice states equal numpy's bit for bit (lattice.py promises it), on the
    bench scenes, AV2 frames and random roads (stopped, slow and fast egos, 1-3 lines)."""
    bench = bench_module()
    ctxs = [sc.ctx for sc in bench.build_scenes(0, 8, 3)]
    scene = read_av2_scenario(av2_scenario_dir)
    ctxs += [
        DrivingContext.from_request(extract_request(scene, k))
        for k in frames_with_history(scene, history=16, horizon=None)[::12]
    ]
    rng = np.random.default_rng(7)
    ctxs += [random_scene(rng)[0] for _ in range(12)]
    for ctx in ctxs:
        for samples in (60, 400, 900):
            with _kernels.use("numpy"):
                want = sample_lattice(ctx, samples)
            got = sample_lattice(ctx, samples)
            for name in Lattice.__dataclass_fields__:
                a, b = getattr(want, name), getattr(got, name)
                if isinstance(a, np.ndarray):
                    np.testing.assert_array_equal(b, a, err_msg=name)
                else:
                    assert a == b, name


def test_a_sample_is_measured_alike_whatever_else_is_evaluated(ext: ModuleType) -> None:
    """The lazy selection integrates P_col a few samples at a time: a sample's values must not
    depend on the other rows (blocks of pairs end at sample boundaries in numpy, too)."""
    bench = bench_module()
    sc = bench.build_scenes(3, 32, 1)[0]
    lat = sample_lattice(sc.ctx, 400)
    rows = np.flatnonzero(lat.feasible)
    for backend in ("numpy", *COMPILED):
        with _kernels.use(backend):
            setup = meas.CollisionSetup.build(sc.ctx, sc.pred, lat, lat.feasible)
            assert setup is not None
            whole = setup.log_free(rows)
            parts = np.zeros_like(whole)
            for chunk in np.array_split(np.random.default_rng(1).permutation(rows), 7):
                parts += setup.log_free(chunk)
            np.testing.assert_array_equal(parts, whole)


def test_kernels_refuse_bad_arguments(ext: ModuleType) -> None:
    bench = bench_module()
    sc = bench.build_scenes(0, 8, 1)[0]
    lat = sample_lattice(sc.ctx, 100)
    setup = meas.CollisionSetup.build(sc.ctx, sc.pred, lat, lat.feasible)
    assert setup is not None
    out = np.zeros(setup.S * setup.T)
    tail = (setup.ego_half[0], setup.ego_half[1], setup.T, setup._c_modes, True)
    with pytest.raises(ValueError, match="row index"):
        ext.collision_log_free(
            np.array([lat.count]), setup.px, setup.py, *setup._c_args, out, *tail
        )
    with pytest.raises(TypeError, match="dtype"):
        ext.collision_log_free(
            np.array([0.0]), setup.px, setup.py, *setup._c_args, out, *tail
        )  # float rows
    with pytest.raises(ValueError, match="S \\* T"):
        ext.collision_log_free(np.array([0]), setup.px, setup.py, *setup._c_args, out[:-1], *tail)
    assert not out.any()  # nothing was written by the refused calls


# --------------------------------------------------------------------------------------------
# the backend switch, in fresh interpreters
# --------------------------------------------------------------------------------------------
PROBE = """
import json, sys
{prelude}
from riskmap import _kernels
from riskmap.context import DrivingContext
from riskmap.planner import plan
from riskmap.synthetic import straight_road
doc = straight_road(lanes=2, agents=[{{"id": "a", "x": 20.0, "y": 0.0, "vx": 5.0}}])
r = plan(DrivingContext.from_request(doc), num_samples=200)
print(json.dumps({{"status": _kernels.status(), "selected": r.selected_index}}))
"""


def run_probe(env: dict[str, str], prelude: str = "") -> subprocess.CompletedProcess[str]:
    full = {**os.environ, **env, "PYTHONPATH": str(ROOT)}
    return subprocess.run(
        [sys.executable, "-c", PROBE.format(prelude=prelude)],
        capture_output=True,
        text=True,
        env=full,
        cwd=ROOT,
        timeout=120,
    )


def probe(env: dict[str, str], prelude: str = "") -> dict[str, Any]:
    out = run_probe(env, prelude)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_the_environment_variable_chooses_the_backend(ext: ModuleType) -> None:
    default = probe({"RISKMAP_KERNELS": ""})
    forced = probe({"RISKMAP_KERNELS": "numpy"})
    assert default["status"]["backend"].startswith("c-")
    assert (
        forced["status"]["backend"] == "numpy" and "RISKMAP_KERNELS" in forced["status"]["reason"]
    )
    assert forced["selected"] == default["selected"]
    bad = run_probe({"RISKMAP_KERNELS": "fortran"})
    assert bad.returncode != 0 and "RISKMAP_KERNELS must be one of" in bad.stderr


def test_without_the_extension_numpy_plans_and_says_why() -> None:
    hidden = probe({"RISKMAP_KERNELS": ""}, prelude="sys.modules['riskmap._kernels_c'] = None")
    assert hidden["status"]["backend"] == "numpy"
    assert "not installed" in hidden["status"]["reason"]
    assert hidden["selected"] >= 0


def test_a_stale_build_is_not_used(ext: ModuleType, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(_kernels, "EXPECTED_VERSION", ext.VERSION + 1)
    module, note = _kernels._load()
    assert module is None and "stale" in note
