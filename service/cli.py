"""The ``riskmap`` console script: ``riskmap plan FILE`` (the core's, :mod:`riskmap.cli`) and
``riskmap serve`` (uvicorn, :func:`service.main.serve`).

It lives above the core and the service so that the arrows point one way: the core never
imports the service. ``riskmap plan`` needs only the core; ``riskmap serve`` the ``serve``
extra.
"""

from __future__ import annotations

import argparse
import sys

from riskmap.cli import add_plan_command


def _cmd_serve(args: argparse.Namespace) -> int:
    try:
        from service.main import serve
    except ImportError as exc:  # the serve extra is not installed
        print(f"riskmap serve needs the 'serve' extra: {exc}", file=sys.stderr)
        return 2
    return serve(host=args.host, port=args.port, workers=args.workers)  # None: RISKMAP_* or default


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="riskmap", description="RiskMap: plan one request, or run the planning service."
    )
    sub = parser.add_subparsers(dest="command", required=True)
    add_plan_command(sub)
    s = sub.add_parser("serve", help="run the planning service (uvicorn)")
    s.add_argument("--host", default=None, help="default $RISKMAP_HOST or 127.0.0.1")
    s.add_argument("--port", type=int, default=None, help="default $RISKMAP_PORT or 8000")
    s.add_argument("--workers", type=int, default=None, help="default $RISKMAP_WORKERS or 1")
    s.set_defaults(func=_cmd_serve)
    args = parser.parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":
    raise SystemExit(main())
