"""The command line: ``riskmap-client sumo`` and ``python -m clients.sumo_loop``."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

from clients.closed_loop.config import (
    DEFAULT_DURATION_S,
    DEFAULT_LIVE_PORT,
    DEFAULT_URL,
    DRIVERS,
    EpisodeConfig,
    episode_seeds,
)
from clients.closed_loop.episode import run_episodes
from clients.closed_loop.estimation import LAG
from clients.closed_loop.report import (
    TABLE_HEADER,
    episode_line,
    progress_ratio,
    summarize,
    table_row,
)
from riskmap.machine import machine_info
from riskmap.sim.kinds import KINDS


# ---------------------------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------------------------
def _seed_list(text: str) -> list[int]:
    try:
        return [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        msg = f"--seeds takes integers separated by commas: {text!r}"
        raise argparse.ArgumentTypeError(msg) from None


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The arguments of ``riskmap-client sumo`` (and ``python -m clients.sumo_loop``)."""
    p.add_argument("--url", default=DEFAULT_URL, help=f"the service (default {DEFAULT_URL})")
    p.add_argument("--encoding", choices=("msgpack", "json"), default="msgpack")
    p.add_argument("--timeout", type=float, default=10.0, help="seconds per attempt (10)")
    p.add_argument("--retries", type=int, default=2, help="retries per plan on 503/errors (2)")
    p.add_argument(
        "--api-key",
        default=os.environ.get("RISKMAP_API_KEY") or None,
        help="sent as X-API-Key (default: $RISKMAP_API_KEY)",
    )
    p.add_argument("--driver", choices=DRIVERS, default="service", help="who drives the ego")
    p.add_argument(
        "--kind",
        choices=KINDS,
        default="generated",
        help="scenario kind: the training data's generator (generated), 3-lane netgenerate "
        "networks (random, grid), junctions with turn lanes (turns), real city networks (city)",
    )
    p.add_argument("--episodes", type=int, default=5, help="episodes (5)")
    p.add_argument(
        "--seed",
        type=int,
        default=0,
        help="first seed: generated takes the test-split seeds (s %% 10 == 9) from here, the "
        "other kinds seed, seed + 1, ...",
    )
    p.add_argument("--seeds", type=_seed_list, default=None, help="explicit seeds, e.g. 9,19,29")
    p.add_argument(
        "--duration",
        type=float,
        default=DEFAULT_DURATION_S,
        help=f"controlled seconds ({DEFAULT_DURATION_S:.0f})",
    )
    est = p.add_argument_group("state estimation (what the planner is told about the ego)")
    est.add_argument(
        "--speed-from-positions",
        action="store_true",
        help="the ego's speed and velocity are its differenced positions over the last step "
        "(a position-only estimator: half a step late)",
    )
    est.add_argument(
        "--position-noise",
        type=float,
        default=0.0,
        metavar="M",
        help="Gaussian noise of std M metres on each reported ego position (per axis)",
    )
    est.add_argument(
        "--speed-noise",
        type=float,
        default=0.0,
        metavar="MPS",
        help="Gaussian noise of std MPS m/s on each reported ego speed",
    )
    est.add_argument(
        "--lag",
        action="store_true",
        help=f"shorthand for --speed-from-positions --position-noise {LAG.position_noise_m} "
        f"--speed-noise {LAG.speed_noise_mps}",
    )
    p.add_argument(
        "--draw-failures",
        metavar="DIR",
        default=None,
        help="draw each failure (collision, red light, stuck) to a PNG in DIR",
    )
    p.add_argument("--samples", type=int, default=100, help="options.num_samples (100)")
    p.add_argument("--warmup", type=float, default=60.0, help="SUMO warm-up seconds (60)")
    p.add_argument("--radius", type=float, default=60.0, help="request radius, m (60)")
    p.add_argument("--processes", type=int, default=1, help="episodes at once (1)")
    p.add_argument(
        "--reference",
        action="store_true",
        help="also run SUMO's own driver on the same episodes and report progress against it",
    )
    p.add_argument(
        "--workdir",
        default=None,
        help="build each world (network, trips) once here and reuse it (e.g. with --reference)",
    )
    p.add_argument("--json", metavar="OUT", help="write every episode and the summary ('-')")
    p.add_argument("-v", "--verbose", action="store_true", help="print failed plans")
    rec = p.add_argument_group("recording (the 'recording' extra; docs/clients.md)")
    rec.add_argument(
        "--record",
        metavar="DIR",
        default=None,
        help="write every step of each episode to DIR/<kind>-<seed>-<driver>-<exact|lag>.mcap "
        "for Foxglove (the service is asked for return full and the predictions)",
    )
    rec.add_argument(
        "--live",
        action="store_true",
        help="serve the steps to Foxglove live while the loop drives (one episode at a time)",
    )
    rec.add_argument("--live-host", default="127.0.0.1", help="live server address (127.0.0.1)")
    rec.add_argument(
        "--live-port",
        type=int,
        default=DEFAULT_LIVE_PORT,
        help=f"live server port ({DEFAULT_LIVE_PORT})",
    )


def add_subparser(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``sumo`` subcommand to a ``riskmap-client`` subparsers object; its ``func``
    default is :func:`run`."""
    p = subparsers.add_parser(
        "sumo",
        help="closed-loop driving in SUMO through the service",
        description="Closed loop: each 0.1 s the ego's request is built from SUMO's state, "
        "planned by the service and executed in SUMO (docs/closed_loop.md).",
    )
    add_arguments(p)
    p.set_defaults(func=run)
    return p


def configs_from_args(args: argparse.Namespace, driver: str | None = None) -> list[EpisodeConfig]:
    """The episodes ``args`` ask for (``driver`` overrides ``args.driver``)."""
    kind = getattr(args, "kind", "generated")
    seeds = args.seeds if args.seeds else episode_seeds(args.seed, args.episodes, kind)
    lag = getattr(args, "lag", False)
    return [
        EpisodeConfig(
            seed=s,
            driver=driver or args.driver,
            duration_s=args.duration,
            kind=kind,
            speed_from_positions=lag or getattr(args, "speed_from_positions", False),
            position_noise_m=LAG.position_noise_m if lag else getattr(args, "position_noise", 0.0),
            speed_noise_mps=LAG.speed_noise_mps if lag else getattr(args, "speed_noise", 0.0),
            draw_failures=getattr(args, "draw_failures", None),
            url=args.url,
            encoding=args.encoding,
            timeout_s=args.timeout,
            retries=args.retries,
            api_key=args.api_key,
            samples=args.samples,
            warmup_s=args.warmup,
            radius_m=args.radius,
            workdir=args.workdir,
            record=None if getattr(args, "record", None) is None else str(args.record),
            live=getattr(args, "live", False),
            live_host=getattr(args, "live_host", "127.0.0.1"),
            live_port=getattr(args, "live_port", DEFAULT_LIVE_PORT),
        )
        for s in seeds
    ]


def check_recording(args: argparse.Namespace) -> str | None:
    """Why ``--record`` / ``--live`` cannot be done as asked (None: they can, or neither was
    asked for); creates the ``--record`` folder."""
    record, live = getattr(args, "record", None), getattr(args, "live", False)
    if record is None and not live:
        return None
    if live and args.processes > 1:
        return "--live serves one episode at a time: use --processes 1 (or --record alone)"
    try:
        import clients.recording  # noqa: F401
    except ImportError as exc:
        return f"--record and --live need the 'recording' extra: {exc}"
    if record is not None:
        try:
            Path(record).mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            return f"cannot record into {record}: {exc}"
    return None


def check_service(url: str, timeout: float = 30.0, api_key: str | None = None) -> dict[str, Any]:
    """Wait until the service answers ``/readyz``; returns ``/v1/model`` (raises
    ``clients.results.PlanClientError`` when it is not ready in ``timeout`` s)."""
    from clients.client import PlanClient

    with PlanClient(url, retries=1, timeout=5.0, api_key=api_key) as c:
        c.wait_ready(timeout=timeout)
        return c.model()


def machine() -> dict[str, Any]:
    """The machine the numbers come from (:func:`riskmap.machine.machine_info`)."""
    return machine_info()


def run(args: argparse.Namespace) -> int:
    """``riskmap-client sumo``: run the episodes, print each and the summary; exit status."""
    if args.episodes < 1 and not args.seeds:
        print("riskmap-client sumo: error: --episodes must be >= 1", file=sys.stderr)
        return 2
    try:
        configs = configs_from_args(args)
    except ValueError as exc:
        print(f"riskmap-client sumo: error: {exc}", file=sys.stderr)
        return 2
    problem = check_recording(args)
    if problem is not None:
        print(f"riskmap-client sumo: error: {problem}", file=sys.stderr)
        return 2
    text = sys.stderr if args.json == "-" else sys.stdout
    model: dict[str, Any] | None = None
    if args.driver == "service":
        from clients.results import PlanClientError

        try:
            model = check_service(args.url, api_key=args.api_key)
        except PlanClientError as exc:
            print(f"riskmap-client sumo: error: {exc}", file=sys.stderr)
            return 1
        name = (model.get("model") or model).get("name", "?") if isinstance(model, dict) else "?"
        print(f"service {args.url}: model {name} ({model.get('kind', '?')})", file=text)

    if getattr(args, "live", False):
        print(
            f"live: each episode at ws://{args.live_host}:{args.live_port} while it runs",
            file=text,
        )

    def show(r: dict[str, Any]) -> None:
        print(episode_line(r), file=text, flush=True)
        if r.get("recording"):
            ms = r.get("record_ms_p50")
            per_step = "-" if ms is None else f"{ms:.1f}"
            print(
                f"  recorded {r['recorded_cycles']} steps to {r['recording']} (recorder p50 "
                f"{per_step} ms per step)",
                file=text,
                flush=True,
            )

    t0 = time.perf_counter()
    results = run_episodes(configs, args.processes, progress=show, verbose=args.verbose)
    reference: list[dict[str, Any]] = []
    if args.reference and args.driver != "sumo":
        reference = run_episodes(
            configs_from_args(args, driver="sumo"), args.processes, progress=show
        )
    summary = summarize(results)
    ratio = progress_ratio(results, reference) if reference else None
    print(TABLE_HEADER, file=text)
    print(table_row(args.driver, summary, ratio), file=text)
    if reference:
        print(table_row("sumo (reference)", summarize(reference), None), file=text)
    doc = {
        "command": " ".join(sys.argv),
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "wall_s": time.perf_counter() - t0,
        "machine": machine(),
        "model": model,
        "config": {k: v for k, v in vars(args).items() if k not in ("func", "api_key")},
        "episodes": results,
        "summary": summary,
        "reference": {"episodes": reference, "summary": summarize(reference)}
        if reference
        else None,
        "progress_vs_reference": ratio,
    }
    if args.json:
        body = json.dumps(doc, indent=1, default=str)
        if args.json == "-":
            sys.stdout.write(body + "\n")
        else:
            Path(args.json).parent.mkdir(parents=True, exist_ok=True)
            Path(args.json).write_text(body + "\n")
    return 0 if summary.get("episodes") else 1


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m clients.sumo_loop",
        description="Closed-loop driving in SUMO through the planning service.",
    )
    add_arguments(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return run(args)
    except KeyboardInterrupt:
        return 130
