"""``depthpilot run``: load a mission, start the simulator when asked, fly, report.

With no ``--connect`` the built-in simulator (fake PX4 + depth camera, :mod:`app.sim`)
is started as its own process on free loopback ports and the mission is flown
through the real MAVSDK path against it, exactly as against PX4 SITL. The runtime
(:mod:`app.runtime`) never imports the simulator: this module starts the process
and hands the runtime the URLs.
"""

from __future__ import annotations

import asyncio
import contextlib
import datetime as _dt
import json
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator, TextIO

from app.config import load_mission, load_world
from app.errors import DepthpilotError, FlightLogError, OperatorError, UsageError, VehicleError
from app.runtime.realtime import DEFAULT_PRIORITY
from app.signals import sigterm_as_interrupt, sigterm_cancels, sigterm_ignored

__all__ = ["RunArgs", "run_command", "SimProcess", "free_port", "planner_placement"]

READY_PREFIX = "depthpilot-sim ready "


@dataclass(frozen=True)
class RunArgs:
    mission: str
    connect: str | None = None
    depth: str | None = None
    world: str | None = None
    log_dir: str | None = None
    record: bool = False
    json: bool = False
    sim_args: tuple[str, ...] = ()
    boot_delay_s: float | None = None
    # operator control (docs/operator.md); None: from the mission's operator section
    wait_arm: bool | None = None  # None: on with --connect, off on the built-in simulator
    control: str | None = None
    keys_dir: str | None = None
    curve: bool = False
    abort_policy: str | None = None
    planner_in: str = "auto"  # auto, process or thread: see planner_placement
    realtime_priority: int | None = DEFAULT_PRIORITY  # SCHED_FIFO of the setpoint path; None: time-shared


# with fewer cores the mission's process competes for the CPU with the streamer's
# (and, on a development machine, with the simulator): measured on 2 cores, the
# send-side setpoint jitter p99 of `depthpilot run missions/obstacle_field.yaml` was
# 1.1 ms with the planner in a thread and 3.3 ms with it in a process, the setpoint
# path at real-time priority (README, Known limits)
PROCESS_MIN_CPUS = 4


def usable_cpus() -> int:
    """CPUs this process may run on (its affinity, e.g. under taskset or a cpuset)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # not on Linux
        return max(1, os.cpu_count() or 1)


def planner_placement(choice: str, cpus: int | None = None) -> str:
    """Where the mission's step runs: ``process`` or ``thread`` (``auto``: by core count).

    Raises
    ------
    UsageError
        ``choice`` is not auto, process or thread.
    """
    if choice in ("process", "thread"):
        return choice
    if choice != "auto":
        raise UsageError(f"--planner-in must be auto, process or thread, not {choice!r}")
    n = usable_cpus() if cpus is None else cpus
    return "process" if n >= PROCESS_MIN_CPUS else "thread"


def _operator_config(base: Any, args: RunArgs) -> Any:
    """The mission's ``operator:`` section with the command line's overrides."""
    from app.config import AbortPolicy
    from app.runtime.keys import AUTHORIZED_DIR, SERVER_NAME
    from app.runtime.operator import parse_control_url

    update: dict[str, Any] = {}
    if args.control is not None:
        parse_control_url(args.control)
        update["control_url"] = args.control
    if args.curve:
        update["curve"] = True
    if args.keys_dir is not None:  # keys given: CURVE on, loopback or not
        update["curve"] = True
        update["server_secret_key_file"] = str(Path(args.keys_dir) / f"{SERVER_NAME}.key_secret")
        update["authorized_keys_dir"] = str(Path(args.keys_dir) / AUTHORIZED_DIR)
    if args.abort_policy is not None:
        update["abort_policy"] = AbortPolicy(args.abort_policy)
    return base.model_copy(update=update)


def free_port(kind: int = socket.SOCK_DGRAM) -> int:
    """A port that is free on 127.0.0.1 right now (UDP by default, else TCP)."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class SimProcess:
    """The built-in simulator as a child process on free loopback ports.

    Parameters
    ----------
    scenario_path : str
        A mission or world YAML the simulator loads its world (and spawn point) from.
    status_path : Path
        Where the simulator writes its JSON status (collisions, clearance).
    extra_args : sequence of str
        More ``depthpilot sim`` arguments (faults, parameters).
    """

    def __init__(
        self,
        scenario_path: str,
        status_path: Path,
        extra_args: tuple[str, ...] = (),
        boot_delay_s: float | None = None,
    ) -> None:
        self.mav_port = free_port(socket.SOCK_DGRAM)
        self.depth_port = free_port(socket.SOCK_STREAM)
        self.status_path = status_path
        cmd = [
            sys.executable,
            "-m",
            "app.sim",
            "--world",
            scenario_path,
            "--mavlink",
            f"udpout://127.0.0.1:{self.mav_port}",
            "--depth",
            f"tcp://127.0.0.1:{self.depth_port}",
            "--status",
            str(status_path),
            *extra_args,
        ]
        if boot_delay_s is not None:
            cmd += ["--boot-delay", str(boot_delay_s)]
        self.cmd = cmd
        self.proc: subprocess.Popen[str] | None = None

    @property
    def connect_url(self) -> str:
        return f"udpin://127.0.0.1:{self.mav_port}"

    @property
    def depth_url(self) -> str:
        return f"tcp://127.0.0.1:{self.depth_port}"

    def start(self, timeout_s: float = 30.0) -> None:
        """Start the process and wait for its ready line."""
        self.proc = subprocess.Popen(
            self.cmd,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            start_new_session=True,
        )
        deadline = time.monotonic() + timeout_s
        assert self.proc.stdout is not None
        while time.monotonic() < deadline:
            line = self.proc.stdout.readline()
            if not line:
                err = self.proc.stderr.read() if self.proc.stderr else ""
                last = (err.strip().splitlines() or ["no output"])[-1]
                raise DepthpilotError("the built-in simulator exited at start: " + last.removeprefix("depthpilot: "))
            if line.startswith(READY_PREFIX):
                return
        self.stop()
        raise DepthpilotError(f"the built-in simulator was not ready within {timeout_s:g} s")

    def stop(self) -> dict[str, Any] | None:
        """Stop the process (SIGTERM, then SIGKILL) and return its final status."""
        proc, self.proc = self.proc, None
        if proc is not None and proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        try:
            return json.loads(self.status_path.read_text())
        except (OSError, ValueError):
            return None


def _remove_unflown(run_dir: Path) -> None:
    """Remove what a run that never started wrote (its header, an empty log and recording, the simulator's status).

    The directory was new or empty (:class:`~app.flightlog.writer.FlightLogWriter`
    refuses any other), so nothing else is touched; it is left in place when
    something else is in it.
    """
    from app.flightlog.writer import HEADER_NAME, LOG_NAME

    for name in (HEADER_NAME, LOG_NAME, "sim_status.json", "depth.rec"):
        try:
            (run_dir / name).unlink()
        except OSError:
            pass
    try:
        run_dir.rmdir()
    except OSError:
        pass


def _default_run_dir(mission_name: str) -> Path:
    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    return Path("runs") / f"{stamp}-{mission_name}"


def _result_json(cfg: Any, report: Any, sim_status: dict[str, Any] | None, run_dir: Path | None) -> dict[str, Any]:
    from app.missions.base import Outcome

    outcome = report.outcome
    collisions = None
    min_clearance = None
    if sim_status is not None:
        collisions = int(sim_status.get("collisions", 0))
        min_clearance = sim_status.get("min_clearance_m")
        if collisions > 0 and outcome is Outcome.SUCCESS:
            outcome = Outcome.COLLISION
    rep = dict(report.report)
    out: dict[str, Any] = {
        "mission": cfg.mission,
        "name": cfg.name,
        "planner": cfg.planner.kind.value,
        "outcome": outcome.value,
        "duration_s": round(report.duration_s, 3),
        "path_length_m": rep.pop("path_length_m", None),
        "min_clearance_m": min_clearance,
        "collisions": collisions,
        "mode_switches": rep.pop("mode_switches", 0),
    }
    if cfg.mission == "figure_eight":
        out["tracking_rmse_m"] = rep.pop("tracking_rmse_m", None)
        out["tracking_max_error_m"] = rep.pop("tracking_max_error_m", None)
    if cfg.mission == "square_gates":
        out["gates_passed"] = rep.pop("gates_passed", 0)
        out["gates_total"] = rep.pop("gates_total", len(cfg.gates))
    if report.error:
        out["error"] = report.error
    rep.pop("outcome", None)
    out.update(rep)
    out["log_dir"] = None if run_dir is None else str(run_dir)
    return out


@contextlib.contextmanager
def notice_if_slow(say: Callable[[], None], after_s: float) -> Iterator[None]:
    """Run the body; if it has not ended after ``after_s`` seconds, call ``say`` once (from a timer thread)."""
    timer = threading.Timer(after_s, say)
    timer.daemon = True
    timer.start()
    try:
        yield
    finally:
        timer.cancel()


# the planner's compiled loops load from numba's cache in about 3 s; on the first
# run after an install they are compiled first (about 80 s on 2 cores)
_SLOW_IMPORT_S = 8.0
_COMPILING = "loading the planner: the first run after an install compiles its loops first (a minute or two)"


def run_command(args: RunArgs, out: TextIO = sys.stdout) -> int:
    """What ``depthpilot run`` does; returns the exit code (0 only for success)."""
    say = sys.stderr if args.json else out
    with notice_if_slow(lambda: print(_COMPILING, file=say, flush=True), _SLOW_IMPORT_S):
        import app.runtime.supervisor  # the planner's compiled loops load with it (:func:`_fly_and_report`)
        from app.flightlog.writer import FlightLogWriter
        from app.runtime.depth import check_depth_source
        from app.runtime.operator import server_keys_for
        from app.runtime.vehicle import check_connection_url

    cfg = load_mission(args.mission)
    from app.planning.lqr import check_design

    check_design(cfg.planner, args.mission)
    step_in = planner_placement(args.planner_in)
    if args.world is not None:
        cfg = cfg.model_copy(update={"world": load_world(args.world)})
    operator_cfg = _operator_config(cfg.operator, args)
    try:
        control_keys = server_keys_for(operator_cfg)  # before anything starts: bad keys fly nothing
    except OperatorError as err:
        raise UsageError(f"--keys {args.keys_dir}: {err}" if args.keys_dir is not None else str(err)) from None
    # the options, before a simulator starts or a run directory is made
    if args.connect is not None and args.sim_args:
        raise UsageError("simulator options only apply without --connect")
    if args.boot_delay_s is not None:
        if args.connect is not None:
            raise UsageError("--boot-delay applies to the built-in simulator only, not with --connect")
        from app.sim.server import check_boot_delay

        check_boot_delay(args.boot_delay_s)
    if args.sim_args:
        # the simulator's own parser, before it starts: a typo flies nothing
        from app.sim.faults import parse_fault_args

        parse_fault_args([v for k, v in zip(args.sim_args[::2], args.sim_args[1::2]) if k == "--fault"])
    if args.log_dir is not None and not args.log_dir.strip():
        raise UsageError("--log: the run directory's name is empty")
    if args.depth is not None:
        check_depth_source(args.depth, record=args.record)
    if args.connect is not None:
        try:
            check_connection_url(args.connect)
        except VehicleError as err:
            raise UsageError(f"--connect: {err}") from err
        if cfg.mission in ("square_gates", "obstacle_field") and args.depth is None:
            raise UsageError(f"mission {cfg.mission} needs a depth source: --depth tcp://HOST:PORT or replay:FILE")

    run_dir = Path(args.log_dir) if args.log_dir else _default_run_dir(cfg.mission)
    header = {
        "mission": cfg.model_dump(mode="json"),
        "world": cfg.world.model_dump(mode="json"),
        "command": sys.argv,
        "mission_file": str(args.mission),
    }
    try:
        flight_log = FlightLogWriter(run_dir, header)
    except FlightLogError as err:
        if args.log_dir is None:
            raise
        raise UsageError(f"--log {err}") from None
    with sigterm_as_interrupt():  # SIGTERM stops the simulator too, as Ctrl-C does
        return _fly_and_report(args, cfg, run_dir, flight_log, operator_cfg, control_keys, step_in, say, out)


def _fly_and_report(
    args: RunArgs, cfg: Any, run_dir: Path, flight_log: Any, operator_cfg: Any, control_keys: Any, step_in: str,
    say: TextIO, out: TextIO,
) -> int:
    """:func:`run_command` from its run directory on: start the simulator, fly, write the result."""
    from app.runtime.collector import CollectorWatch, freeze_heap
    from app.runtime.depth import DepthRecorder, open_depth_source
    from app.runtime.operator import ControlServer, serve_during
    from app.runtime.supervisor import Supervisor
    from app.runtime.vehicle import MavsdkVehicle

    def progress(line: str) -> None:
        print(line, file=say, flush=True)

    sim: SimProcess | None = None
    connect = args.connect
    depth_spec = args.depth
    sim_status: dict[str, Any] | None = None
    flown = False
    try:
        if connect is None:
            scenario = args.world or args.mission
            sim = SimProcess(scenario, run_dir / "sim_status.json", args.sim_args, args.boot_delay_s)
            progress(f"starting the built-in simulator (MAVLink {sim.connect_url}, depth {sim.depth_url})")
            sim.start()
            connect = sim.connect_url
            if depth_spec is None:
                depth_spec = sim.depth_url
        recorder = DepthRecorder(run_dir / "depth.rec", source=depth_spec or "") if args.record and depth_spec else None
        depth = open_depth_source(depth_spec, recorder=recorder) if depth_spec else None
        vehicle = MavsdkVehicle(connect)
        wait_arm = args.wait_arm if args.wait_arm is not None else args.connect is not None
        supervisor = Supervisor(
            cfg, vehicle, depth, flight_log, progress, wait_arm=wait_arm, abort_policy=operator_cfg.abort_policy,
            step_in=step_in, realtime_priority=args.realtime_priority,
        )
        # a run of the built-in simulator moves to a free port when the default is taken
        fallback = "tcp://127.0.0.1:*" if sim is not None and args.control is None and control_keys is None else None
        control = ControlServer(operator_cfg.control_url, supervisor, control_keys, fallback_url=fallback)

        async def fly() -> Any:
            # in flight SIGTERM is Ctrl-C: the flight is cancelled and the supervisor
            # makes its safe stop (asyncio cancels the main task so on SIGINT); a
            # second one, or one as the flight ends, is KeyboardInterrupt
            main = asyncio.current_task()
            assert main is not None
            with sigterm_cancels(main):
                try:
                    async with control:
                        progress(
                            f"operator control on {control.endpoint}"
                            f" ({'CURVE' if control.curve else 'loopback'}; abort policy {operator_cfg.abort_policy.value})"
                        )
                        return await serve_during(control, supervisor.run())
                finally:
                    await vehicle.close()

        # everything is built: keep the startup heap out of the collector's passes
        heap = freeze_heap()
        with CollectorWatch() as collector:
            try:
                report = asyncio.run(fly())
            except asyncio.CancelledError:
                # a SIGTERM's cancel that landed past the supervisor's own handling (in
                # its clean-up): the run was interrupted, as by a second Ctrl-C
                raise KeyboardInterrupt from None
        flown = True
        if recorder is not None:
            recorder.close()
    finally:
        # the clean-up runs to its end whatever is sent meanwhile (it is bounded:
        # the simulator gets 5 s): a SIGTERM here would leave the simulator running
        with sigterm_ignored():
            try:
                if sim is not None:
                    sim_status = sim.stop()
            finally:
                flight_log.close()
            # failed before the first record (the simulator, the control socket), or the
            # autopilot never heard (the link; the safe stop's event is all the log holds):
            # nothing was flown, and the same --log may be given again
            unflown = (not flown and flight_log.records == 0) or (flown and not supervisor.link_up)
            if unflown:
                _remove_unflown(run_dir)
    with sigterm_ignored():  # (nor is the result cut off)
        return _report(args, cfg, report, sim_status, run_dir, unflown, supervisor, heap, collector, say, out)


def _report(
    args: RunArgs, cfg: Any, report: Any, sim_status: dict[str, Any] | None, run_dir: Path, unflown: bool,
    supervisor: Any, heap: Any, collector: Any, say: TextIO, out: TextIO,
) -> int:
    """Write result.json (unless nothing was flown) and print the result; the exit code."""
    result = _result_json(cfg, report, sim_status, None if unflown else run_dir)
    result["planner_in"] = supervisor.step_in
    if supervisor.step_ms:
        steps = sorted(supervisor.step_ms)
        result["mission_step_p99_ms"] = round(steps[min(len(steps) - 1, int(0.99 * len(steps)))], 3)
        compute = sorted(supervisor.step_compute_ms)
        result["mission_compute_p99_ms"] = round(compute[min(len(compute) - 1, int(0.99 * len(compute)))], 3)
    try:
        result["setpoint_jitter_p99_ms"] = round(supervisor.streamer.jitter()["period_jitter_p99_ms"], 3)
    except DepthpilotError:
        pass
    # failsafe and bad-input counters (depth received/accepted/stale/malformed, fence clips)
    result["health"] = supervisor.health()
    # the cycle collector's passes in the run, after the startup heap was frozen
    result["collector"] = {"frozen_objects": heap.frozen_objects, "freeze_ms": round(heap.collect_ms, 1), **collector.summary()}
    if not unflown:
        tmp = run_dir / "result.json.tmp"
        tmp.write_text(json.dumps(result, indent=2) + "\n")
        os.replace(tmp, run_dir / "result.json")
    if not args.json:
        where = "  (nothing flown, no run directory kept)" if unflown else f"  ({run_dir})"
        print(f"outcome: {result['outcome']}{where}", file=say, flush=True)
    print(json.dumps(result), file=out, flush=True)
    return 0 if result["outcome"] == "success" else 1
