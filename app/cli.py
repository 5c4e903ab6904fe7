"""The ``depthpilot`` command line: argument parsing only.

Each command calls one function elsewhere; errors of the :mod:`app.errors`
hierarchy are printed as ``depthpilot: <message>`` on one line with their exit code,
never as a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import sys
from typing import Any, Callable, Sequence

from app.errors import DepthpilotError, UsageError

BENCHES = {
    "perception": "app.bench.perception:run",
    "planner": "app.bench.planner:run",
    "sim": "app.bench.sim:run",
    "stream": "app.bench.stream:run",
    "abort": "app.bench.abort:run",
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

    r = sub.add_parser("run", help="fly a mission (on the built-in simulator unless --connect)")
    r.add_argument("mission", metavar="MISSION.yaml")
    r.add_argument("--connect", metavar="URL", default=None,
                   help="MAVSDK URL of the autopilot, e.g. udpin://0.0.0.0:14540 (PX4 SITL);"
                   " default: start the built-in simulator")
    r.add_argument("--depth", metavar="SOURCE", default=None,
                   help="depth source: tcp://HOST:PORT (ZMQ) or replay:FILE (default: the simulator's camera)")
    r.add_argument("--world", metavar="FILE.yaml", default=None, help="world file replacing the mission's world")
    r.add_argument("--log", metavar="DIR", default=None, help="run directory (default runs/<time>-<mission>)")
    r.add_argument("--record", action="store_true", help="record depth frames to DIR/depth.rec for replay")
    r.add_argument("--json", action="store_true", help="progress to stderr; the last stdout line is the JSON result")
    r.add_argument("--boot-delay", type=float, default=None, metavar="S",
                   help="built-in simulator: arming is rejected this long after boot (PX4-like default 4.5 s)")
    r.add_argument("--fault", action="append", default=[], metavar="SPEC",
                   help="built-in simulator fault (see depthpilot sim --help); repeatable")
    r.add_argument("--wait-arm", action=argparse.BooleanOptionalAction, default=None,
                   help="after the preflight checks wait for `depthpilot arm` (default: on with --connect,"
                   " off on the built-in simulator)")
    r.add_argument("--control", metavar="URL", default=None,
                   help="bind the operator control socket here (default: the mission's operator.control_url,"
                   " tcp://127.0.0.1:5570); a non-loopback address needs --keys")
    r.add_argument("--keys", metavar="DIR", default=None,
                   help="CurveZMQ keys from `depthpilot keys DIR`: DIR/server.key_secret, DIR/authorized/")
    r.add_argument("--curve", action="store_true", help="require CurveZMQ even on loopback (implied by --keys)")
    r.add_argument("--abort-policy", choices=["hold", "land", "return"], default=None,
                   help="what abort does after leaving offboard (default: the mission's operator.abort_policy, land)")
    r.add_argument("--planner-in", choices=["auto", "process", "thread"], default="auto",
                   help="where the mission's step (the planner) runs: its own lower-priority process, or a"
                   " worker thread beside the streamer (default auto: a process on 4 or more CPU cores)")
    r.add_argument("--realtime-priority", type=int, default=None, metavar="N",
                   help="SCHED_FIFO priority (1-99) of the setpoint streamer's thread and MAVSDK's threads;"
                   " 0 runs them time-shared (default 10; refused without root or CAP_SYS_NICE, then said)")

    for name, text in (("status", "show the running flight's state"), ("arm", "arm a flight waiting for it"),
                       ("abort", "abort the running flight (out of offboard, then the abort policy)"),
                       ("land", "end the running flight: out of offboard and land")):
        o = sub.add_parser(name, help=text)
        o.add_argument("--control", metavar="URL", default="tcp://127.0.0.1:5570",
                       help="the control socket of `depthpilot run` (default tcp://127.0.0.1:5570)")
        o.add_argument("--keys", metavar="DIR", default=None,
                       help="CurveZMQ: DIR/operators/NAME.key_secret and DIR/server.key (needed off-host)")
        o.add_argument("--operator", metavar="NAME", default="operator", help="operator key name in --keys DIR")
        o.add_argument("--timeout", type=float, default=3.0, metavar="S", help="seconds to wait for the answer")
        if name == "status":
            o.add_argument("--json", action="store_true", help="print one JSON object")
        if name == "abort":
            o.add_argument("--policy", choices=["hold", "land", "return"], default=None,
                           help="override the run's abort policy")

    k = sub.add_parser("keys", help="generate CurveZMQ keys for the control socket")
    k.add_argument("dir", metavar="DIR", help="key directory (server pair, authorized/, operators/)")
    k.add_argument("--operator", metavar="NAME", default="operator", help="name of the operator key pair to add")

    c = sub.add_parser("check", help="validate a mission, vehicle or world YAML file")
    c.add_argument("files", nargs="+", metavar="FILE.yaml")

    a = sub.add_parser("analyze", help="LQR gains, closed-loop stability and switching check")
    a.add_argument("--config", metavar="FILE.yaml", help="mission file whose planner settings to use")
    a.add_argument("--t-s", type=float, default=None, help="override the setpoint period T_s, seconds")
    a.add_argument("--json", action="store_true", help="print one JSON object")

    pl = sub.add_parser("plot", help="PNGs of a run directory's flight log")
    pl.add_argument("run_dir", metavar="RUN_DIR")
    pl.add_argument("--out", metavar="DIR", default=None, help="output directory (default: RUN_DIR)")

    b = sub.add_parser("bench", help="benchmarks; print JSON")
    b.add_argument("what", choices=sorted(BENCHES))
    b.add_argument("--json", action="store_true", help="print only the JSON object")
    b.add_argument("--quick", action="store_true", help="fewer repetitions (smoke test)")
    b.add_argument("--spin-ms", type=float, default=None, metavar="MS",
                   help="stream only: busy-wait the last MS milliseconds before each setpoint deadline")
    b.add_argument("--planner-in", choices=["auto", "process", "thread"], default=None,
                   help="stream only: the planner in its own process or a worker thread (default auto, as run)")
    b.add_argument("--streamer-in", choices=["thread", "loop"], default=None,
                   help="stream only: the streamer in a thread of its own (default, as run) or in the event loop")
    b.add_argument("--realtime-priority", type=int, default=None, metavar="N",
                   help="stream only: SCHED_FIFO priority of the setpoint path, 0 time-shared (default 10, as run)")

    s = sub.add_parser("sim", help="the simulator: fake PX4 (MAVLink/UDP) + depth camera (ZMQ)")
    s.add_argument("sim_mode", nargs="?", choices=["camera"],
                   help="camera: only the depth camera, following a real autopilot's pose")
    s.add_argument("--world", metavar="FILE.yaml", help="world (or mission) file")
    s.add_argument("--mavlink", metavar="URL", default=None,
                   help="udpout://HOST:PORT or udpin://HOST:PORT (default udpout://127.0.0.1:14540;"
                   " camera mode: udpin://0.0.0.0:14550)")
    s.add_argument("--depth", metavar="URL", default=None, help="ZMQ PUB address of depth frames (default tcp://127.0.0.1:5600)")
    s.add_argument("--no-camera", action="store_true", help="no depth camera")
    s.add_argument("--status", metavar="FILE.json", help="write the run's status (collisions, clearance) here")
    s.add_argument("--boot-delay", type=float, default=None, metavar="S", help="arming rejected this long after boot (default 4.5)")
    s.add_argument("--param", action="append", metavar="NAME=VALUE", help="PX4 parameter at boot (repeatable)")
    s.add_argument("--fault", action="append", metavar="SPEC",
                   help="loss=F, latency=S, cut=AT:DUR, arming-denied, gps-loss=AT:DUR (repeatable)")
    s.add_argument("--faults", metavar="FILE.yaml", help="fault file (see docs/simulator.md)")
    s.add_argument("--seed", type=int, default=0, help="camera noise seed")

    w = sub.add_parser("sweep", help="fly a mission over seeded random worlds in lockstep, in parallel; aggregate")
    w.add_argument("mission", metavar="MISSION.yaml", help="an obstacle_field mission")
    w.add_argument("--seeds", required=True, metavar="A:B", help="run seeds A..B-1 (each varies world and noise)")
    w.add_argument("--planner", default="hybrid,apf", metavar="NAMES",
                   help="comma-separated: hybrid, apf, thesis (hybrid with the thesis's escape search)")
    w.add_argument("--workers", type=int, default=None, metavar="N", help="parallel runs (default: the CPUs this process may use; at most 8 a CPU)")
    w.add_argument("--executor", choices=["process", "dask"], default="process",
                   help="process: local process pool (default); dask: Dask distributed (pip install 'depthpilot[dask]')")
    w.add_argument("--scheduler", metavar="ADDRESS", default=None,
                   help="Dask scheduler, e.g. tcp://10.0.0.5:8786 (default: a LocalCluster of --workers)")
    w.add_argument("--camera-scale", type=float, default=0.5, metavar="F", help="render at this fraction of the resolution")
    w.add_argument("--densities", metavar="S1,S2,...", default=None,
                   help="scale factors of the random fields' count/density (default 1)")
    w.add_argument("--speeds", metavar="V1,V2,...", default=None,
                   help="cruise speeds planner.limits.v_max_m_s, m/s (a_max scaled alike)")
    w.add_argument("--timeout", type=float, default=None, metavar="S", help="flight time limit (default: the mission's)")
    w.add_argument("--no-noise", action="store_true", help="depth noise and holes off")
    w.add_argument("--no-plots", action="store_true", help="skip the PNGs")
    w.add_argument("--out", required=True, metavar="DIR", help="output directory: runs.jsonl, summary.json, table.md, *.png")
    w.add_argument("--overwrite", action="store_true", help="replace an earlier sweep's files in --out")
    w.add_argument("--json", action="store_true", help="progress to stderr; the last stdout line is the JSON summary")

    return p


def _realtime_priority(value: int | None) -> int | None:
    """``--realtime-priority``: None (not given) is the default, 0 is off."""
    from app.runtime.realtime import DEFAULT_PRIORITY

    if value is None:
        return DEFAULT_PRIORITY
    if value == 0:
        return None
    if not 1 <= value <= 99:
        raise UsageError(f"--realtime-priority must be 0 (off) or 1-99, got {value}")
    return value


def _print_result(result: dict[str, Any], as_json: bool) -> None:
    if not as_json:
        for key, value in result.items():
            print(f"{key:>32}: {value}")
    print(json.dumps(result))


def _dispatch(args: argparse.Namespace) -> int:
    if args.command == "run":
        from app.launch import RunArgs, run_command

        sim_args: tuple[str, ...] = tuple(x for f in args.fault for x in ("--fault", f))
        return run_command(
            RunArgs(
                mission=args.mission,
                connect=args.connect,
                depth=args.depth,
                world=args.world,
                log_dir=args.log,
                record=args.record,
                json=args.json,
                sim_args=sim_args,
                boot_delay_s=args.boot_delay,
                wait_arm=args.wait_arm,
                control=args.control,
                keys_dir=args.keys,
                curve=args.curve,
                abort_policy=args.abort_policy,
                planner_in=args.planner_in,
                realtime_priority=_realtime_priority(args.realtime_priority),
            )
        )
    if args.command in ("status", "arm", "abort", "land"):
        from app.runtime.operator import operator_command

        return operator_command(args)
    if args.command == "keys":
        from app.runtime.keys import keys_command

        for line in keys_command(args.dir, args.operator):
            print(line)
        return 0
    if args.command == "check":
        from app.config import check_file

        # every file is checked, each bad one named on its own line
        bad = 0
        for f in args.files:
            try:
                print(check_file(f))
            except DepthpilotError as err:
                print(f"depthpilot: {err}", file=sys.stderr)
                bad += 1
        return 2 if bad else 0
    if args.command == "analyze":
        from app.planning.stability import analyze_command

        _print_result(analyze_command(config_path=args.config, t_s_s=args.t_s), args.json)
        return 0
    if args.command == "plot":
        from app.flightlog.plot import plot_run

        if args.out is not None and not args.out.strip():
            raise UsageError("--out: the directory's name is empty")
        for path in plot_run(args.run_dir, args.out):
            print(path)
        return 0
    if args.command == "bench":
        kwargs: dict[str, Any] = {"quick": args.quick}
        if args.spin_ms is not None:
            if args.what != "stream":
                raise UsageError("--spin-ms applies to 'bench stream' only")
            if not (math.isfinite(args.spin_ms) and 0.0 <= args.spin_ms <= 20.0):
                raise UsageError(f"--spin-ms must be between 0 and 20 ms, got {args.spin_ms}")
            kwargs["spin_s"] = args.spin_ms / 1000.0
        if args.planner_in is not None:
            if args.what != "stream":
                raise UsageError("--planner-in applies to 'bench stream' only")
            kwargs["step_in"] = args.planner_in
        if args.streamer_in is not None:
            if args.what != "stream":
                raise UsageError("--streamer-in applies to 'bench stream' only")
            kwargs["streamer_in"] = args.streamer_in
        if args.realtime_priority is not None:
            if args.what != "stream":
                raise UsageError("--realtime-priority applies to 'bench stream' only")
            kwargs["realtime_priority"] = _realtime_priority(args.realtime_priority)
        if kwargs.get("streamer_in") == "loop":
            if kwargs.get("realtime_priority") is not None:
                raise UsageError("--realtime-priority applies to the streamer's own thread, not --streamer-in loop")
            kwargs["realtime_priority"] = None  # the event loop is time-shared
        if kwargs.get("streamer_in", "thread") == "thread" and kwargs.get("spin_s", 0.0) > 0:
            raise UsageError("--spin-ms applies to the event-loop streamer: add --streamer-in loop")
        result = _load(BENCHES[args.what])(**kwargs)
        _print_result(result, args.json)
        return 0
    if args.command == "sim":
        from app.sim.server import sim_command

        return sim_command(args)
    if args.command == "sweep":
        from app.eval.sweep import sweep_command

        return sweep_command(args)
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
