"""The ``depthpilot`` command line: argument parsing only.

Each command calls one function elsewhere; errors of the :mod:`app.errors`
hierarchy are printed as ``depthpilot: <message>`` on one line with their exit code,
never as a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
from typing import Any, Callable, Sequence

from app.errors import DepthpilotError

BENCHES = {
    "perception": "app.bench.perception:run",
    "planner": "app.bench.planner:run",
    "sim": "app.bench.sim:run",
    "stream": "app.bench.stream:run",
}


def _load(target: str) -> Callable[..., Any]:
    module, _, name = target.partition(":")
    return getattr(importlib.import_module(module), name)


class _Parser(argparse.ArgumentParser):
    """argparse that reports usage errors on one line with exit code 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.print_usage(sys.stderr)
        print(f"depthpilot: {message}", file=sys.stderr)
        raise SystemExit(2)


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="depthpilot", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    c = sub.add_parser("check", help="validate a mission, vehicle or world YAML file")
    c.add_argument("files", nargs="+", metavar="FILE.yaml")

    a = sub.add_parser("analyze", help="LQR gains, closed-loop stability and switching check")
    a.add_argument("--config", metavar="FILE.yaml", help="mission file whose planner settings to use")
    a.add_argument("--t-s", type=float, default=None, help="override the setpoint period T_s, seconds")
    a.add_argument("--json", action="store_true", help="print one JSON object")

    b = sub.add_parser("bench", help="benchmarks; print JSON")
    b.add_argument("what", choices=sorted(BENCHES))
    b.add_argument("--json", action="store_true", help="print only the JSON object")
    b.add_argument("--quick", action="store_true", help="fewer repetitions (smoke test)")

    return p


def _print_result(result: dict[str, Any], as_json: bool) -> None:
    if not as_json:
        for key, value in result.items():
            print(f"{key:>32}: {value}")
    print(json.dumps(result))


def _dispatch(args: argparse.Namespace) -> int:
    if args.command == "check":
        from app.config import check_file

        for f in args.files:
            print(check_file(f))
        return 0
    if args.command == "analyze":
        from app.planning.stability import analyze_command

        _print_result(analyze_command(config_path=args.config, t_s_s=args.t_s), args.json)
        return 0
    if args.command == "bench":
        result = _load(BENCHES[args.what])(quick=args.quick)
        _print_result(result, args.json)
        return 0
    raise DepthpilotError(f"unknown command {args.command!r}")


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``depthpilot`` and ``python -m app``; returns the exit code."""
    args = build_parser().parse_args(argv)
    try:
        return _dispatch(args)
    except DepthpilotError as err:
        print(f"depthpilot: {err}", file=sys.stderr)
        return err.exit_code
    except KeyboardInterrupt:
        print("depthpilot: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 1


if __name__ == "__main__":
    raise SystemExit(main())
