"""Square gates found in depth (thesis section 5.2).

Each gate's pose is only approximately known (the YAML gives it with an
uncertainty). For every gate in turn the mission

1. flies to a viewing point ``view_distance_m`` in front of the believed gate,
   facing along its believed normal;
2. detects the gate in the depth image (:func:`app.perception.gates.detect_gate`);
3. aligns by image-space P-control: the lateral and vertical velocity is
   ``-gain * (gate centre - image centre)`` in pixels, mapped from the image axes
   (u right = body -y, v down = body -z) to F_W, until the image centre is within
   Delta (``align_tolerance_px``) of the gate's centre on two consecutive frames;
4. passes straight through along its heading to ``pass_beyond_m`` past the gate.
   When the pass ends short of the gate's plane (the runtime braked to a hold on
   stale depth, or the link stalled, and the queued pass was not flown), it is
   flown again from where the vehicle stands, up to ``PASS_TRIES`` times in all.

A gate counts as passed when telemetry crosses the detected gate plane inside the
opening (less the body radius). The report carries ``gates_passed`` and
``gates_total``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from enum import Enum
from typing import Any

import numpy as np
from numpy.typing import NDArray

from app.config import SquareGatesMission
from app.missions.base import (
    Command,
    Event,
    Observation,
    Outcome,
    Phase,
    PhasedMission,
    Queue,
    RunResult,
    min_jerk_trajectory,
    move_duration_s,
)
from app.perception.gates import detect_gate
from app.planning.trajectory import Trajectory

__all__ = ["GateStep", "SquareGatesState", "SquareGates", "align_velocity_W"]

SETTLE_S = 1.0  # hover at the viewing point before looking
DETECT_TIMEOUT_S = 6.0  # no detection this long: give up
ALIGN_TIMEOUT_S = 20.0  # not aligned this long: give up
ALIGNED_FRAMES = 2  # consecutive frames within Delta
PASS_TRIES = 3  # passes flown at a gate whose plane the vehicle has not reached
ALIGN_STEP_S = 0.4  # each P-control command flies this long, then holds
MAX_ALIGN_SPEED_M_S = 0.5


class GateStep(Enum):
    TO_VIEW = "to_view"
    ALIGN = "align"
    PASS = "pass"


def align_velocity_W(error_px: NDArray[np.float64], gain_m_s_per_px: float, yaw_rad: float, max_speed_m_s: float) -> NDArray[np.float64]:
    """Image-space P-control: the velocity (3,) in F_W that centres the gate.

    Parameters
    ----------
    error_px : (2,) ndarray
        Gate centre minus image centre, pixels (u right, v down).
    gain_m_s_per_px : float
        P gain, m/s per pixel.
    yaw_rad : float
        Vehicle heading in F_W (the camera looks along it, level).
    max_speed_m_s : float
        Clamp on the speed, m/s.
    """
    # u right is body -y, v down is body -z (eq. 3.2): move toward the gate centre
    v_B = np.array([0.0, -gain_m_s_per_px * error_px[0], -gain_m_s_per_px * error_px[1]])
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    v_W = np.array([c * v_B[0] - s * v_B[1], s * v_B[0] + c * v_B[1], v_B[2]])
    speed = float(np.linalg.norm(v_W))
    if speed > max_speed_m_s:
        v_W *= max_speed_m_s / speed
    return v_W


@dataclass(frozen=True, eq=False)
class SquareGatesState:
    """Inner state: which gate, which step, and the last trajectory queued."""

    gate: int = 0
    step: GateStep = GateStep.TO_VIEW
    step_t0_s: float = 0.0
    step_end_s: float = 0.0
    plan: Trajectory | None = None
    last_frame_stamp_s: float = -math.inf
    last_detect_s: float = -math.inf
    expected_range_m: float = 3.0
    aligned_frames: int = 0
    gate_center_W: NDArray[np.float64] | None = None
    pass_dir_W: NDArray[np.float64] | None = None
    side_m: float = -math.inf  # signed distance to the gate plane at the last sample
    passed: tuple[bool, ...] = ()
    crossing_offsets_m: tuple[float, ...] = ()
    detections: int = 0
    pass_tries: int = 0  # passes flown at this gate


class SquareGates(PhasedMission[SquareGatesState]):
    """The square-gates mission (see the module docstring)."""

    def __init__(self, cfg: SquareGatesMission) -> None:
        super().__init__(cfg.takeoff_altitude_m, cfg.timeout_s, cfg.planner.t_s_s)
        self.cfg = cfg
        self.limits = cfg.planner.limits
        self.body_radius_m = cfg.vehicle.body_radius_m

    # ------------------------------------------------------------- helpers

    def _setpoint_now(self, st: SquareGatesState, obs: Observation) -> tuple[NDArray[np.float64], float]:
        """Position and yaw the streamer is sending now (from the last queued plan)."""
        if st.plan is None:
            return np.asarray(obs.vehicle.p_W, dtype=float), obs.vehicle.yaw_rad
        i = int(np.clip(np.searchsorted(st.plan.t_s, obs.t_s, side="right") - 1, 0, len(st.plan) - 1))
        return st.plan.p_W[i].copy(), float(st.plan.yaw_rad[i])

    def _view_point(self, k: int) -> tuple[NDArray[np.float64], float]:
        g = self.cfg.gates[k]
        yaw = math.radians(g.yaw_deg)
        n = np.array([math.cos(yaw), math.sin(yaw), 0.0])
        return np.asarray(g.center_W_m, dtype=float) - self.cfg.view_distance_m * n, yaw

    def _go_to_view(self, st: SquareGatesState, obs: Observation, k: int) -> tuple[SquareGatesState, tuple[Command, ...]]:
        p_from, yaw_from = self._setpoint_now(st, obs)
        target, yaw = self._view_point(k)
        dur = move_duration_s(float(np.linalg.norm(target - p_from)), self.limits.v_max_m_s, self.limits.a_max_m_s2)
        dur = max(dur, abs(math.atan2(math.sin(yaw - yaw_from), math.cos(yaw - yaw_from))) / 0.5)
        move = min_jerk_trajectory(obs.t_s + self.t_s_s, p_from, target, dur, self.t_s_s, yaw_from, yaw)
        st = replace(
            st,
            gate=k,
            step=GateStep.TO_VIEW,
            step_t0_s=obs.t_s,
            step_end_s=float(move.t_s[-1]) + SETTLE_S,
            plan=move,
            expected_range_m=self.cfg.view_distance_m,
            aligned_frames=0,
            gate_center_W=None,
            pass_dir_W=None,
            side_m=-math.inf,
            pass_tries=0,
        )
        return st, (Queue(move, replace=True), Event("gate", {"gate": k, "step": "to_view", "view_W": target.tolist()}))

    # ------------------------------------------------------------- phases

    def begin(self, obs: Observation) -> tuple[SquareGatesState, tuple[Command, ...]]:
        return self._go_to_view(SquareGatesState(), obs, 0)

    def run(
        self, st: SquareGatesState, obs: Observation
    ) -> tuple[SquareGatesState, tuple[Command, ...], Phase, RunResult | None]:
        t = obs.t_s
        phase = Phase.TO_START if st.gate == 0 and st.step is GateStep.TO_VIEW else Phase.RUNNING
        if st.step is GateStep.TO_VIEW:
            if t < st.step_end_s:
                return st, (), phase, None
            st = replace(st, step=GateStep.ALIGN, step_t0_s=t, last_detect_s=t)
            return st, (Event("gate", {"gate": st.gate, "step": "align"}),), Phase.RUNNING, None
        if st.step is GateStep.ALIGN:
            return self._align(st, obs)
        return self._pass(st, obs)

    def _align(
        self, st: SquareGatesState, obs: Observation
    ) -> tuple[SquareGatesState, tuple[Command, ...], Phase, RunResult | None]:
        t = obs.t_s
        frame = obs.frame
        if t - st.last_detect_s > DETECT_TIMEOUT_S:
            return st, (), Phase.RUNNING, self._result(st, Outcome.STUCK, f"gate {st.gate} not detected")
        if t - st.step_t0_s > ALIGN_TIMEOUT_S:
            return st, (), Phase.RUNNING, self._result(st, Outcome.STUCK, f"gate {st.gate} not aligned")
        if frame is None or frame.stamp_s <= st.last_frame_stamp_s or frame.stamp_s < st.step_t0_s:
            return st, (), Phase.RUNNING, None
        st = replace(st, last_frame_stamp_s=frame.stamp_s)
        g = self.cfg.gates[st.gate]
        det = detect_gate(frame, st.expected_range_m, self.cfg.depth_window_m, g.inner_size_m)
        if det is None:
            return st, (), Phase.RUNNING, None
        cam = frame.camera
        err = np.asarray(det.center_px, dtype=float) - np.array([cam.cx_px, cam.cy_px])
        st = replace(st, last_detect_s=t, expected_range_m=float(det.range_m), detections=st.detections + 1)
        event = Event("gate_detected", {"gate": st.gate, "center_px": det.center_px, "error_px": err, "center_W": det.center_W, "range_m": det.range_m})
        delta = self.cfg.align_tolerance_px
        if abs(err[0]) <= delta and abs(err[1]) <= delta:
            st = replace(st, aligned_frames=st.aligned_frames + 1)
            if st.aligned_frames >= ALIGNED_FRAMES:
                return self._start_pass(st, obs, np.asarray(det.center_W, dtype=float), event)
            return st, (event,), Phase.RUNNING, None
        st = replace(st, aligned_frames=0)
        p_s, yaw_s = self._setpoint_now(st, obs)
        v_W = align_velocity_W(err, self.cfg.align_gain_m_s_per_px, yaw_s, MAX_ALIGN_SPEED_M_S)
        n = int(round(ALIGN_STEP_S / self.t_s_s))
        tau = self.t_s_s * np.arange(1, n + 1)
        traj = Trajectory(
            t + tau,
            p_s + tau[:, None] * v_W,
            np.repeat(v_W[None, :], n, axis=0),
            np.zeros((n, 3)),
            np.full(n, yaw_s),
        )
        # the last sample at rest: if no new frame comes, the streamer holds there
        traj.v_W[-1] = 0.0
        st = replace(st, plan=traj)
        return st, (event, Queue(traj, replace=True)), Phase.RUNNING, None

    def _start_pass(
        self, st: SquareGatesState, obs: Observation, center_W: NDArray[np.float64], event: Event
    ) -> tuple[SquareGatesState, tuple[Command, ...], Phase, RunResult | None]:
        p_s, yaw_s = self._setpoint_now(st, obs)
        h = np.array([math.cos(yaw_s), math.sin(yaw_s), 0.0])
        along = float((center_W - p_s) @ h)
        target = p_s + (along + self.cfg.pass_beyond_m) * h
        target[2] = center_W[2]
        dist = float(np.linalg.norm(target - p_s))
        dur = max(1.875 * dist / self.cfg.pass_speed_m_s, move_duration_s(dist, self.limits.v_max_m_s, self.limits.a_max_m_s2))
        move = min_jerk_trajectory(obs.t_s + self.t_s_s, p_s, target, dur, self.t_s_s, yaw_s)
        st = replace(
            st,
            step=GateStep.PASS,
            step_t0_s=obs.t_s,
            step_end_s=float(move.t_s[-1]) + 0.5,
            plan=move,
            gate_center_W=center_W,
            pass_dir_W=h,
            side_m=float((np.asarray(obs.vehicle.p_W) - center_W) @ h),
            pass_tries=st.pass_tries + 1,
        )
        return st, (event, Event("gate", {"gate": st.gate, "step": "pass", "target_W": target.tolist()}), Queue(move, replace=True)), Phase.RUNNING, None

    def _pass(
        self, st: SquareGatesState, obs: Observation
    ) -> tuple[SquareGatesState, tuple[Command, ...], Phase, RunResult | None]:
        assert st.gate_center_W is not None and st.pass_dir_W is not None
        p = np.asarray(obs.vehicle.p_W, dtype=float)
        rel = p - st.gate_center_W
        side = float(rel @ st.pass_dir_W)
        cmds: list[Command] = []
        if st.side_m < 0.0 <= side and len(st.passed) == st.gate:
            offset = float(np.max(np.abs(rel - side * st.pass_dir_W)))
            inside = offset <= self.cfg.gates[st.gate].inner_size_m / 2.0 - self.body_radius_m
            st = replace(st, passed=st.passed + (inside,), crossing_offsets_m=st.crossing_offsets_m + (offset,))
            cmds.append(Event("gate_crossed", {"gate": st.gate, "inside": inside, "offset_m": offset}))
        st = replace(st, side_m=side)
        if obs.t_s < st.step_end_s:
            return st, tuple(cmds), Phase.RUNNING, None
        if len(st.passed) == st.gate and side < 0.0 and st.pass_tries < PASS_TRIES:
            # short of the plane: the pass was not flown (a hold on stale depth, a
            # stalled link); fly it again from here, toward the same gate
            # (from the vehicle: the queued pass's end, where the setpoint would be, was
            # never reached)
            again = Event("gate", {"gate": st.gate, "step": "pass_again", "short_m": -side})
            st, more, phase, result = self._start_pass(replace(st, plan=None), obs, st.gate_center_W, again)
            return st, tuple(cmds) + more, phase, result
        if len(st.passed) == st.gate:  # never crossed the plane
            st = replace(st, passed=st.passed + (False,), crossing_offsets_m=st.crossing_offsets_m + (math.nan,))
        if st.gate + 1 < len(self.cfg.gates):
            st, more = self._go_to_view(st, obs, st.gate + 1)
            return st, tuple(cmds) + more, Phase.RUNNING, None
        ok = all(st.passed)
        outcome = Outcome.SUCCESS if ok else Outcome.ERROR
        missed = [k + 1 for k, off in enumerate(st.crossing_offsets_m) if math.isnan(off)]
        if ok:
            reason = None
        elif missed:
            reason = f"gate {', '.join(map(str, missed))} not crossed after {PASS_TRIES} passes"
        else:
            reason = "a gate was crossed outside its opening"
        return st, tuple(cmds), Phase.RUNNING, self._result(st, outcome, reason)

    def _result(self, st: SquareGatesState, outcome: Outcome, reason: str | None) -> RunResult:
        report: dict[str, Any] = {}
        if reason:
            report["reason"] = reason
        return RunResult(outcome, report)

    def progress(self, inner: SquareGatesState, obs: Observation) -> str:
        n = len(self.cfg.gates)
        if inner.gate >= n:
            return f"gates {n}/{n} passed"
        g = np.asarray(self.cfg.gates[inner.gate].center_W_m, dtype=float)
        to_gate_m = float(np.linalg.norm(g - np.asarray(obs.vehicle.p_W, dtype=float)))
        return f"gate {inner.gate + 1}/{n} step={inner.step.value} to_gate={to_gate_m:4.1f} m"

    def extra_report(self, inner: SquareGatesState | None) -> dict[str, Any]:
        passed = inner.passed if inner is not None else ()
        return {
            "mode_switches": 0,
            "gates_passed": int(sum(passed)),
            "gates_total": len(self.cfg.gates),
            "gate_crossing_offsets_m": [None if math.isnan(o) else round(o, 3) for o in (inner.crossing_offsets_m if inner else ())],
            "gate_detections": inner.detections if inner is not None else 0,
        }
