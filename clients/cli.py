"""``riskmap-client``: talk to a running plan-v1 service (``docs/clients.md``).

Subcommands:

- ``plan FILE [--full] [--png OUT.png] [--json OUT]``: post one request (JSON file, ``-`` for
  standard input), print a summary; ``--png`` draws the risk map from a ``full`` answer.
- ``replay --source {av2-motion,av2-sensor,lyft} PATH [--rate 10] [--frames N] [--json OUT]
  [--record FILE.mcap] [--live [--live-port 8765]]``: stream a logged scene frame by frame (open
  loop), report latency and open-loop metrics; record every frame for Foxglove (an MCAP file,
  a live WebSocket view, or both; ``clients/recording.py``).
- ``load [--concurrency N | --rate R] [--duration S] [--count N] [--request FILE] [--json OUT]``:
  a bounded load test; latency percentiles, errors by status, throughput.
- ``health``: ``/healthz``, ``/readyz`` and ``/v1/model`` of the service.

Every subcommand takes ``--url`` (default ``http://127.0.0.1:8000``), ``--encoding``
(``msgpack`` or ``json``), ``--timeout``, ``--retries`` and ``--api-key`` (default: the
``RISKMAP_API_KEY`` variable). ``--json -`` writes the JSON document to standard output (the
text summary then goes to standard error).

Exit status: 0 done; 1 the service failed or could not be reached (5xx, connection, timeout);
2 a usage error, an unreadable input or a request the service rejected (4xx; the error
document ``{"detail", "errors"}`` is printed on standard error).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any

import orjson

from clients.client import DEFAULT_URL, ENCODINGS, PlanClient, RetryEvent
from clients.results import (
    PlanAnswer,
    PlanClientError,
    PlanError,
    PlanRejectedError,
)

PROG = "riskmap-client"


class CliError(Exception):
    """A user-facing error: ``riskmap-client: error: ...``, exit status 2."""


def _read_json(path: str) -> Any:
    try:
        raw = sys.stdin.buffer.read() if path == "-" else Path(path).read_bytes()
    except FileNotFoundError:
        raise CliError(f"no such file: {path}") from None
    except OSError as exc:
        raise CliError(f"cannot read {path}: {exc}") from None
    try:
        return orjson.loads(raw)
    except orjson.JSONDecodeError as exc:
        raise CliError(f"{path}: malformed JSON: {exc}") from None


def _write_json(doc: Any, out: str) -> None:
    data = orjson.dumps(doc, option=orjson.OPT_INDENT_2 | orjson.OPT_SERIALIZE_NUMPY) + b"\n"
    if out == "-":
        sys.stdout.buffer.write(data)
        sys.stdout.flush()
    else:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_bytes(data)


def _text_stream(args: argparse.Namespace) -> Any:
    """Where the text summary goes: stderr when the JSON document takes stdout."""
    return sys.stderr if getattr(args, "json", None) == "-" else sys.stdout


def _client(args: argparse.Namespace, retries: int | None = None) -> PlanClient:
    def note(ev: RetryEvent) -> None:
        if args.verbose:
            print(
                f"{PROG}: attempt {ev.attempt} got {ev.reason}; retrying in {ev.delay_s:.2f} s",
                file=sys.stderr,
            )

    return PlanClient(
        args.url,
        encoding=args.encoding,
        timeout=args.timeout,
        retries=args.retries if args.retries is not None else (retries or 0),
        api_key=args.api_key,
        on_retry=note,
    )


# ---------------------------------------------------------------------------------------------
# plan
# ---------------------------------------------------------------------------------------------
def format_plan(result: PlanAnswer) -> str:
    """The summary ``riskmap-client plan`` prints."""
    lines = [
        f"status {result.status}  request_id {result.request_id}  model {result.model.name} "
        f"{result.model.version}  frame {result.frame}",
    ]
    s = result.samples
    if s is None:
        lines.append(f"selected sample {result.selected_index} (return=trajectory: no samples)")
    elif result.selected_index < 0:
        lines.append(f"fallback stop: no acceptable sample among {s.count}")
    else:
        i = result.selected_index
        valid, line = int(s.valid.sum()), int(s.route_index[i])
        lines.append(
            f"selected sample {i} of {s.count} ({valid} valid), route line {line}: "
            f"cost {s.cost[i]:.4f}  risk {s.risk[i]:.4f}"
        )
        comps = "  ".join(f"{k} {float(v[i]):.4f}" for k, v in s.components.items())
        lines.append(f"  risk components: {comps}")
    end = result.trajectory[-1]
    lines.append(
        f"trajectory: 30 rows to t={end[0]:.1f} s, end x {end[1]:.2f} y {end[2]:.2f} "
        f"yaw {end[3]:.3f} rad, v {result.speed[0]:.2f} -> {end[4]:.2f} m/s"
    )
    stages = "  ".join(f"{k} {v:.2f}" for k, v in result.timing_ms.items())
    lines.append(
        f"latency {result.latency_ms:.1f} ms client, {result.attempts} attempt"
        f"{'s' if result.attempts != 1 else ''} ({result.encoding}); server ms: {stages}"
    )
    for w in result.warnings:
        lines.append(f"warning: {w}")
    return "\n".join(lines)


def _cmd_plan(args: argparse.Namespace) -> int:
    doc = _read_json(args.file)
    if not isinstance(doc, dict):
        raise CliError(f"{args.file}: the request must be a JSON object")
    full = args.full or args.png is not None
    with _client(args, retries=3) as client:
        result = client.plan(doc, return_="full" if full else None)
    out = _text_stream(args)
    print(format_plan(result), file=out)
    if args.png is not None:
        from clients.plot import draw_risk_map

        try:
            path = draw_risk_map(doc, result, args.png)
        except ImportError as exc:
            raise CliError(str(exc)) from None
        print(f"risk map: {path}", file=out)
    if args.json is not None:
        _write_json(result.document, args.json)
    return 0


# ---------------------------------------------------------------------------------------------
# replay
# ---------------------------------------------------------------------------------------------
def _recorder(args: argparse.Namespace, scene: Any) -> Any:
    """The recorder ``--record`` / ``--live`` ask for (None without either)."""
    if args.record is None and not args.live:
        return None
    try:
        from clients.recording import Recorder
    except ImportError as exc:
        raise CliError(f"--record and --live need the 'recording' extra: {exc}") from None
    meta = {"scene_id": scene.scene_id, "source": scene.source, "path": args.path, "url": args.url}
    try:
        return Recorder(
            args.record,
            live=args.live,
            host=args.live_host,
            port=args.live_port,
            allow_overwrite=True,
            metadata=meta,
        )
    except (OSError, RuntimeError) as exc:
        raise CliError(f"cannot record: {exc}") from None


def _cmd_replay(args: argparse.Namespace) -> int:
    from clients.replay import format_report, read_scene, replay
    from riskmap.scene import SceneError

    try:
        scene = read_scene(args.source, args.path, scene_index=args.scene_index)
    except SceneError as exc:
        raise CliError(str(exc)) from None
    except ImportError as exc:
        raise CliError(f"reading {args.source} logs needs the 'data' extra: {exc}") from None
    out = _text_stream(args)
    recorder = _recorder(args, scene)

    def progress(rec: dict[str, Any]) -> None:
        if args.verbose:
            what = rec.get("status") or f"error {rec.get('error')}"
            lat = rec.get("latency_ms")
            extra = "" if "ade" not in rec else f"  ade {rec['ade']:.2f} m  fde {rec['fde']:.2f} m"
            lat_s = "" if lat is None else f"{lat:.1f} ms"
            print(f"  k {rec['k']:4d}  {what:9s} {lat_s}{extra}", file=out)

    try:
        with _client(args, retries=0) as client:
            if args.wait_ready:
                client.wait_ready(args.wait_ready)
            report = replay(
                scene,
                client,
                rate=args.rate,
                frames=args.frames,
                history=args.history,
                num_samples=args.num_samples,
                on_frame=progress,
                recorder=recorder,
            )
    finally:
        if recorder is not None:
            recorder.close()
    report = {"path": str(args.path), "url": args.url, "encoding": args.encoding, **report}
    print(format_report(report), file=out)
    if recorder is not None:
        r = report["recording"]
        where = [str(args.record)] if args.record else []
        where += [f"live ws://{args.live_host}:{recorder.live_port}"] if args.live else []
        print(
            f"  recorded {r['cycles']} cycles ({r['bytes'] / 1e6:.1f} MB of messages) to "
            f"{' and '.join(where)}; recorder p50 {r['cycle_ms']['p50']:.1f} ms per cycle",
            file=out,
        )
    if args.json is not None:
        _write_json(report, args.json)
    if report["frames"] == 0:
        print(
            f"{PROG}: no frame of the scene has {args.history} frames of history", file=sys.stderr
        )
        return 2
    return 0


# ---------------------------------------------------------------------------------------------
# load
# ---------------------------------------------------------------------------------------------
def _cmd_load(args: argparse.Namespace) -> int:
    from clients.load import LoadConfig, default_request, format_report, run_load

    doc = _read_json(args.request) if args.request else default_request()
    if not isinstance(doc, dict):
        raise CliError("the request must be a JSON object")
    try:
        cfg = LoadConfig(
            url=args.url,
            encoding=args.encoding,
            concurrency=args.concurrency or 1,
            rate=args.rate,
            arrival=args.arrival,
            duration_s=args.duration,
            count=args.count,
            timeout_s=args.timeout,
            retries=args.retries or 0,
            max_in_flight=args.max_in_flight,
            seed=args.seed,
            api_key=args.api_key,
        )
    except ValueError as exc:
        raise CliError(str(exc)) from None
    report = run_load(doc, cfg)
    print(format_report(report), file=_text_stream(args))
    if args.json is not None:
        _write_json(report, args.json)
    return 0


# ---------------------------------------------------------------------------------------------
# health
# ---------------------------------------------------------------------------------------------
def _cmd_health(args: argparse.Namespace) -> int:
    with _client(args, retries=0) as client:
        health = client.health()
        ready = client.ready()
        doc: dict[str, Any] = {
            "health": health,
            "ready": ready.ready,
            "ready_detail": ready.detail,
        }
        if ready.ready:
            doc["model"] = client.model()
    print(json.dumps(doc, indent=2, default=str))
    return 0 if ready.ready else 1


# ---------------------------------------------------------------------------------------------
# main
# ---------------------------------------------------------------------------------------------
def _common() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(add_help=False)
    g = p.add_argument_group("service")
    g.add_argument("--url", default=DEFAULT_URL, help=f"the service (default {DEFAULT_URL})")
    g.add_argument(
        "--encoding", choices=ENCODINGS, default="msgpack", help="body encoding (msgpack)"
    )
    g.add_argument("--timeout", type=float, default=10.0, help="seconds per attempt (10)")
    g.add_argument(
        "--retries",
        type=int,
        default=None,
        help="retries on 503 and connection errors (plan: 3; replay and load: 0)",
    )
    g.add_argument(
        "--api-key",
        default=os.environ.get("RISKMAP_API_KEY") or None,
        help="sent as X-API-Key (default: $RISKMAP_API_KEY)",
    )
    g.add_argument("-v", "--verbose", action="store_true", help="print retries and progress")
    return p


def build_parser() -> argparse.ArgumentParser:
    common = _common()
    parser = argparse.ArgumentParser(
        prog=PROG,
        description="Client of the RiskMap planning service (plan-v1).",
        epilog="docs/clients.md has examples of every subcommand.",
    )
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("plan", parents=[common], help="plan one request and print a summary")
    p.add_argument("file", help="plan-v1 request, JSON ('-' for standard input)")
    p.add_argument("--full", action="store_true", help="ask for return=full (every sample)")
    p.add_argument("--png", metavar="OUT.png", help="draw the risk map (implies --full)")
    p.add_argument("--json", metavar="OUT", help="write the response document ('-': stdout)")
    p.set_defaults(func=_cmd_plan)

    r = sub.add_parser("replay", parents=[common], help="stream a logged scene (open loop)")
    r.add_argument("--source", required=True, choices=("av2-motion", "av2-sensor", "lyft"))
    r.add_argument("path", type=Path, help="scenario folder, log folder or .zarr store")
    r.add_argument("--scene-index", type=int, default=0, help="Lyft: the scene of the store")
    r.add_argument("--rate", type=float, default=10.0, help="frames per second (10; 0: max)")
    r.add_argument("--frames", type=int, default=None, help="send at most N frames")
    r.add_argument("--history", type=int, default=16, help="history frames per request (16)")
    r.add_argument("--num-samples", type=int, default=None, help="options.num_samples")
    r.add_argument(
        "--wait-ready", type=float, default=0.0, metavar="S", help="wait up to S s for /readyz"
    )
    r.add_argument("--json", metavar="OUT", help="write the report ('-': stdout)")
    g = r.add_argument_group("recording (the 'recording' extra; docs/clients.md)")
    g.add_argument(
        "--record", type=Path, metavar="FILE.mcap", help="write every frame to an MCAP file"
    )
    g.add_argument("--live", action="store_true", help="serve the frames to Foxglove live")
    g.add_argument("--live-host", default="127.0.0.1", help="live server address (127.0.0.1)")
    g.add_argument("--live-port", type=int, default=8765, help="live server port (8765)")
    r.set_defaults(func=_cmd_replay)

    ld = sub.add_parser("load", parents=[common], help="a bounded load test")
    mode = ld.add_mutually_exclusive_group()
    mode.add_argument("--concurrency", type=int, help="N requests in flight (closed loop; 1)")
    mode.add_argument("--rate", type=float, help="R requests per second (open loop)")
    ld.add_argument("--arrival", choices=("poisson", "fixed"), default="poisson")
    ld.add_argument("--duration", type=float, help="seconds (10 where neither this nor --count)")
    ld.add_argument("--count", type=int, help="requests to send")
    ld.add_argument("--request", metavar="FILE", help="the request (a built-in one by default)")
    ld.add_argument("--max-in-flight", type=int, default=1000, help="rate mode's cap (1000)")
    ld.add_argument("--seed", type=int, default=0, help="seed of the Poisson arrivals")
    ld.add_argument("--json", metavar="OUT", help="write the report ('-': stdout)")
    ld.set_defaults(func=_cmd_load)

    h = sub.add_parser("health", parents=[common], help="liveness, readiness and the model")
    h.set_defaults(func=_cmd_health)

    # closed loop in SUMO: needs the `sim` extra at run time (libsumo is imported per episode)
    from clients import sumo_loop

    sumo_loop.add_subparser(sub)
    return parser


def _print_error_body(exc: PlanError) -> None:
    body = {"status": exc.status, "request_id": exc.request_id, **exc.body}
    print(json.dumps(body), file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except CliError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    except PlanError as exc:
        tries = f" after {exc.attempts} attempts" if exc.attempts > 1 else ""
        print(f"{PROG}: {exc.status} {exc.code}{tries}: {exc.detail}", file=sys.stderr)
        _print_error_body(exc)
        return 2 if isinstance(exc, PlanRejectedError) else 1
    except PlanClientError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
