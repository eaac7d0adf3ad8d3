"""The core's command line: ``riskmap plan FILE`` (``python -m riskmap.cli plan FILE``).

The ``riskmap`` console script is :mod:`service.cli`, above both the core and the service: it
adds ``riskmap serve`` and takes ``plan`` from here (the core never imports the service).
``riskmap plan FILE`` reads a plan-v1 request in JSON (``-`` for standard input) and prints the
plan-v1 response JSON, the same document the service answers. A bad request prints the error
document (``detail`` and the location of every bad field) on standard error and exits 2.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import orjson

from riskmap.errors import RequestError


def _read(path: str) -> Any:
    raw = sys.stdin.buffer.read() if path == "-" else Path(path).read_bytes()
    return orjson.loads(raw)


def _cmd_plan(args: argparse.Namespace) -> int:
    from riskmap.planner import plan_request

    try:
        doc = _read(args.file)
    except FileNotFoundError:
        print(f"riskmap plan: no such file: {args.file}", file=sys.stderr)
        return 2
    except orjson.JSONDecodeError as exc:
        print(json.dumps({"detail": f"malformed JSON: {exc}"}), file=sys.stderr)
        return 2
    try:
        response = plan_request(doc)
    except RequestError as exc:
        body = {"detail": str(exc), "errors": [i.as_dict() for i in exc.issues]}
        print(json.dumps(body), file=sys.stderr)
        return 2
    opt = orjson.OPT_INDENT_2 if args.pretty else 0
    sys.stdout.buffer.write(orjson.dumps(response, option=opt | orjson.OPT_SERIALIZE_NUMPY))
    sys.stdout.buffer.write(b"\n")
    return 0


def add_plan_command(sub: Any) -> None:
    """Add ``plan`` to an argparse subparsers object (here and in :mod:`service.cli`)."""
    p = sub.add_parser("plan", help="plan one plan-v1 request (JSON file or - for stdin)")
    p.add_argument("file")
    p.add_argument("--pretty", action="store_true", help="indent the JSON")
    p.set_defaults(func=_cmd_plan)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="riskmap", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    add_plan_command(sub)
    args = parser.parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":
    raise SystemExit(main())
