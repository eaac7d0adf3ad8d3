"""``riskmap-client``: plan (with the risk-map PNG), load and replay against a real service."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import orjson
import pytest

from clients.cli import main

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "examples" / "request.json"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
LOAD_KEYS = {
    "mode",
    "url",
    "encoding",
    "concurrency",
    "rate_rps",
    "arrival",
    "limits",
    "retries",
    "request_bytes",
    "requests",
    "completed",
    "ok",
    "errors",
    "error_count",
    "status_codes",
    "plan_status",
    "dropped",
    "retries_done",
    "wall_s",
    "throughput_rps",
    "offered_rps",
    "latency_ms",
    "error_latency_ms",
    "server_total_ms",
}
STATS_KEYS = {"count", "mean", "min", "p50", "p95", "p99", "max"}


def test_plan_png_through_the_command(server: Any, tmp_path: Path) -> None:
    """The real command line in its own process: summary on stdout, a PNG risk map."""
    pytest.importorskip("matplotlib")
    png = tmp_path / "risk.png"
    # the installed entry point where `pip install -e .` made it, else the module
    script = shutil.which("riskmap-client", path=str(Path(sys.executable).parent))
    cmd = [script] if script else [sys.executable, "-m", "clients.cli"]
    out = subprocess.run(
        [*cmd, "plan", str(EXAMPLE), "--url", server.url, "--png", str(png), "--encoding", "json"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
    )
    assert out.returncode == 0, out.stderr
    assert "status ok" in out.stdout and "selected sample" in out.stdout
    assert "risk components: reference_lane" in out.stdout
    assert f"risk map: {png}" in out.stdout
    data = png.read_bytes()
    assert data.startswith(PNG_MAGIC) and len(data) > 20_000


def test_plan_json_to_stdout(server: Any, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["plan", str(EXAMPLE), "--url", server.url, "--full", "--json", "-"]) == 0
    captured = capsys.readouterr()
    doc = json.loads(captured.out)
    assert len(doc["trajectory"]) == 30 and len(doc["samples"]["points"][0]) == 30
    assert "status ok" in captured.err  # the summary moved to stderr


def test_plan_from_stdin(server: Any, monkeypatch: pytest.MonkeyPatch, capsys: Any) -> None:
    import io

    monkeypatch.setattr(sys, "stdin", io.TextIOWrapper(io.BytesIO(EXAMPLE.read_bytes())))
    assert main(["plan", "-", "--url", server.url]) == 0
    assert "status ok" in capsys.readouterr().out


def test_plan_invalid_request_exits_2_with_the_error_body(
    server: Any, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    doc = orjson.loads(EXAMPLE.read_bytes())
    doc["ego"]["states"][0][1] = "north"
    bad = tmp_path / "bad.json"
    bad.write_bytes(orjson.dumps(doc))
    assert main(["plan", str(bad), "--url", server.url]) == 2
    err = capsys.readouterr().err.splitlines()
    assert err[0].startswith("riskmap-client: 422 invalid_request")
    body = json.loads(err[1])
    assert body["status"] == 422 and body["request_id"] == "synthetic"
    assert ["ego", "states", 0, 1] in [e["loc"] for e in body["errors"]]


def test_plan_missing_file_and_unreachable_service(tmp_path: Path, capsys: Any) -> None:
    assert main(["plan", str(tmp_path / "none.json")]) == 2
    assert "no such file" in capsys.readouterr().err
    import service_helpers

    url = f"http://127.0.0.1:{service_helpers.free_port()}"
    assert main(["plan", str(EXAMPLE), "--url", url, "--retries", "0"]) == 1
    assert "ConnectError" in capsys.readouterr().err


def test_load_fixed_concurrency(server: Any, tmp_path: Path) -> None:
    out = tmp_path / "load.json"
    argv = ["load", "--url", server.url, "--concurrency", "2", "--count", "6"]
    assert main([*argv, "--duration", "60", "--json", str(out)]) == 0
    rep = json.loads(out.read_text())
    assert set(rep) == LOAD_KEYS
    assert rep["mode"] == "concurrency" and rep["concurrency"] == 2
    assert rep["requests"] == rep["completed"] == rep["ok"] == 6
    assert rep["errors"] == {} and rep["error_count"] == 0 and rep["status_codes"] == {"200": 6}
    assert sum(rep["plan_status"].values()) == 6 and rep["retries_done"] == 0
    assert set(rep["latency_ms"]) == STATS_KEYS and rep["latency_ms"]["count"] == 6
    lat = rep["latency_ms"]
    assert 0 < lat["min"] <= lat["p50"] <= lat["p95"] <= lat["p99"] <= lat["max"]
    assert rep["throughput_rps"] > 0 and rep["server_total_ms"]["count"] == 6


def test_load_open_loop_rate(server: Any, tmp_path: Path) -> None:
    req = tmp_path / "req.json"
    req.write_bytes(EXAMPLE.read_bytes())
    out = tmp_path / "load.json"
    argv = ["load", "--url", server.url, "--rate", "20", "--arrival", "fixed", "--count", "5"]
    assert main([*argv, "--request", str(req), "--encoding", "json", "--json", str(out)]) == 0
    rep = json.loads(out.read_text())
    assert rep["mode"] == "rate" and rep["rate_rps"] == 20.0 and rep["arrival"] == "fixed"
    assert rep["requests"] == 5 and rep["ok"] == 5 and rep["errors"] == {}
    assert rep["concurrency"] is None and rep["encoding"] == "json"


def test_load_rejects_bad_arguments(capsys: Any) -> None:
    assert main(["load", "--rate", "-1", "--count", "1"]) == 2
    assert "rate must be > 0" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["load", "--rate", "5", "--concurrency", "2"])  # one mode or the other


def test_replay_av2_scenario(server: Any, av2_scenario_dir: Path, tmp_path: Path) -> None:
    pytest.importorskip("pyarrow")
    out = tmp_path / "replay.json"
    argv = ["replay", "--source", "av2-motion", str(av2_scenario_dir), "--url", server.url]
    assert main([*argv, "--frames", "3", "--rate", "0", "--json", str(out)]) == 0
    rep = json.loads(out.read_text())
    assert rep["source"] == "av2-motion" and rep["scene_id"] in str(av2_scenario_dir)
    assert rep["frames"] == 3 and rep["frames_available"] > 3
    assert sum(rep["statuses"].values()) == 3 and rep["errors"] == {}
    assert [f["k"] for f in rep["per_frame"]] == [15, 16, 17]  # 16 frames of history first
    assert rep["latency_ms"]["count"] == 3
    m = rep["metrics"]
    assert m["frames"] == 3 and m["horizon_s"] == pytest.approx(3.0)
    assert m["ade"] >= 0 and m["fde"] >= 0 and m["fde_lat"] >= 0 and m["fde_lon"] >= 0
    assert 0 <= m["collision_3s"] <= 1 and m["jerk"] >= 0
    assert rep["metrics_full_horizon"]["frames"] == 3
    for f in rep["per_frame"]:
        assert f["status"] in ("ok", "degraded") and f["ade"] >= 0 and f["horizon_s"] > 0


def test_replay_missing_path(tmp_path: Path, capsys: Any) -> None:
    assert main(["replay", "--source", "av2-motion", str(tmp_path / "nope")]) == 2
    assert "no such file or folder" in capsys.readouterr().err
