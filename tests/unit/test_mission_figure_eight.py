"""Figure-eight mission: phases, lag identification, compensation on the simulated PX4.

``fly`` is a small lockstep executor: the mission's commands drive
:class:`app.sim.dynamics.SimVehicle` (PX4 v1.16-like cascade with SIH drag) at
T_s = 20 ms, telemetry every step. The other mission tests use it too.
"""

from __future__ import annotations

import numpy as np
import pytest

from app.config import FigureEightMission, load_mission
from app.missions import make_mission
from app.missions.base import Arm, Event, Finish, Hold, Land, Observation, Outcome, Phase, Queue, StartOffboard, Takeoff, min_jerk_trajectory
from app.missions.figure_eight import HarmonicSetpoint
from app.planning.loop import LoopModel, identify_loop
from app.planning.trajectory import Trajectory
from app.sim.controller import Setpoint
from app.sim.dynamics import SimVehicle
from app.state import FlightMode, LandedState, VehicleState

class _Queue:
    """The streamer's queue semantics: a trajectory replaces samples from its first time."""

    def __init__(self) -> None:
        self.traj: Trajectory | None = None

    def push(self, tr: Trajectory) -> None:
        if self.traj is None:
            self.traj = tr
            return
        keep = int(np.searchsorted(self.traj.t_s, tr.t_s[0], side="left"))
        self.traj = Trajectory.concat([self.traj.slice(0, keep), tr]) if keep else tr

    def due(self, t: float):
        if self.traj is None:
            return None
        i = int(np.searchsorted(self.traj.t_s, t + 1e-9, side="right")) - 1
        if i < 0:
            return None
        tr = self.traj
        if i >= len(tr) - 1:
            return tr.p_W[-1], np.zeros(3), np.zeros(3), float(tr.yaw_rad[-1])
        return tr.p_W[i], tr.v_W[i], tr.a_W[i], float(tr.yaw_rad[i])


def fly(mission, t_max_s=200.0, sim=None, frame_fn=None, on_step=None, t_s_s=0.02):
    """Run ``mission`` against a SimVehicle; return (Finish or None, final state, log dict)."""
    sim = sim or SimVehicle()
    state = mission.initial_state()
    q = _Queue()
    mode, armed, hold_p, finish, frame = FlightMode.READY, False, None, None, None
    log: dict = {"t": [], "p": [], "commands": [], "events": []}
    t = 0.0
    while t < t_max_s:
        s = sim.state
        vs = VehicleState(
            stamp_s=t, p_W=s.p_W, v_W=s.v_W, R_WB=s.R_WB, armed=armed, flight_mode=mode,
            landed_state=LandedState.ON_GROUND if sim.landed else LandedState.IN_AIR, link_up=True,
        )
        if frame_fn is not None:
            frame = frame_fn(t, s) or frame
        qe, rem = None, 0.0
        if q.traj is not None and float(q.traj.t_s[-1]) >= t:
            qe, rem = q.traj.end(), float(q.traj.t_s[-1]) - t
        state, cmds = mission.step(state, Observation(t, vs, frame, qe, rem))
        for c in cmds:
            log["commands"].append((t, c))
            if isinstance(c, Arm):
                armed = True
            elif isinstance(c, Takeoff):
                mode, hold_p = FlightMode.TAKEOFF, np.array([s.p_W[0], s.p_W[1], c.altitude_m])
            elif isinstance(c, StartOffboard):
                mode = FlightMode.OFFBOARD
            elif isinstance(c, Queue):
                q.push(c.trajectory)
            elif isinstance(c, Land):
                mode = FlightMode.LAND
            elif isinstance(c, Hold):
                mode, hold_p, q.traj = FlightMode.HOLD, s.p_W.copy(), None
            elif isinstance(c, Event):
                log["events"].append((t, c.kind, dict(c.data)))
            elif isinstance(c, Finish):
                finish = c
        if finish is not None:
            break
        if on_step is not None:
            on_step(t, s, state)
        if mode is FlightMode.OFFBOARD:
            d = q.due(t)
            sp = Setpoint.position(s.p_W) if d is None else Setpoint.pva(d[0], d[1], d[2], yaw_rad=d[3])
        elif mode is FlightMode.LAND:
            sp = Setpoint(p_W=np.array([s.p_W[0], s.p_W[1], np.nan]), v_W=np.array([0.0, 0.0, -0.7]))
            armed = armed and not sim.landed
        elif mode in (FlightMode.TAKEOFF, FlightMode.HOLD):
            sp = Setpoint.position(hold_p)
        else:
            sp = None
        log["t"].append(t)
        log["p"].append(s.p_W)
        sim.advance(t_s_s, sp, armed)
        t = round(t + t_s_s, 9)
    return finish, state, log


def _cfg(**kw) -> FigureEightMission:
    base = dict(mission="figure_eight", period_s=17.0, laps=1)
    base.update(kw)
    return FigureEightMission(**base)


@pytest.fixture(scope="module")
def yaml_flight():
    cfg = load_mission("missions/figure_eight.yaml")
    return cfg, fly(make_mission(cfg))


def test_figure_eight_yaml_flies_at_least_6x3_m_at_1_5_m_s(yaml_flight):
    cfg, _ = yaml_flight
    from app.planning.references import FigureEight as Ref

    ref = Ref.from_mission(cfg)
    assert cfg.size_x_m >= 6.0 and cfg.size_y_m >= 3.0
    assert ref.peak_speed_m_s >= 1.5


def test_compensated_flight_tracks_the_reference_within_0_25_m_rmse(yaml_flight):
    _, (finish, _, _) = yaml_flight
    assert finish is not None and finish.outcome is Outcome.SUCCESS
    r = finish.report
    assert r["tracking_rmse_m"] <= 0.25
    assert r["tracking_max_error_m"] < 0.5
    assert all(x <= 0.25 for x in r["lap_rmse_m"]) and len(r["lap_rmse_m"]) == 2
    # the identification found PX4 SIH's drag (1 /s) within 25 %
    assert 0.75 <= r["identified_drag_per_s"] <= 1.25


def test_flown_path_spans_the_figure_not_just_the_setpoints(yaml_flight):
    _, (_, _, log) = yaml_flight
    p = np.array(log["p"])
    high = p[p[:, 2] > 2.0]
    assert np.ptp(high[:, 0]) >= 5.8 and np.ptp(high[:, 1]) >= 2.9


def test_raw_reference_lags_behind_by_more_than_0_4_m_rmse():
    finish, _, _ = fly(make_mission(_cfg(lag_compensation=False)))
    assert finish is not None and finish.outcome is Outcome.SUCCESS
    assert finish.report["tracking_rmse_m"] > 0.4


def test_mission_arms_takes_off_starts_offboard_then_lands_in_order():
    finish, _, log = fly(make_mission(_cfg()))
    kinds = [type(c).__name__ for _, c in log["commands"] if not isinstance(c, (Event, Queue))]
    assert kinds == ["Arm", "Takeoff", "StartOffboard", "Land", "Finish"]
    first_queue = next(i for i, (_, c) in enumerate(log["commands"]) if isinstance(c, Queue))
    offboard = next(i for i, (_, c) in enumerate(log["commands"]) if isinstance(c, StartOffboard))
    assert first_queue < offboard  # the stream is primed before offboard
    phases = [e[2]["to"] for e in log["events"] if e[1] == "phase"]
    assert phases == ["takeoff", "to_start", "running", "hold", "landing", "done"]
    assert finish.report["path_length_m"] > 2 * 6.0


def test_identify_loop_recovers_drag_lag_and_delay_of_a_known_loop():
    true = LoopModel(drag_per_s=0.6, attitude_tau_s=0.2, delay_s=0.15)
    mv = min_jerk_trajectory(0.0, np.zeros(3), np.array([1.5, -1.0, 0.0]), 2.5, 0.02, 0.0)
    t = np.concatenate([mv.t_s, mv.t_s[-1] + 0.02 * np.arange(1, 150)])
    sp = np.vstack([mv.p_W, np.repeat(mv.p_W[-1:], 149, axis=0)])[:, :2]
    y = true.simulate(t, sp)
    got = identify_loop(t, sp, t[::2], y[::2])
    assert got.drag_per_s == pytest.approx(0.6, abs=0.1)
    assert got.delay_s == pytest.approx(0.15, abs=0.05)
    assert got.residual_m < 0.01


def test_identify_loop_rejects_a_record_that_does_not_move():
    t = np.arange(100) * 0.02
    with pytest.raises(ValueError, match="does not move"):
        identify_loop(t, np.zeros((100, 2)), t, np.zeros((100, 2)))


def test_harmonic_setpoint_velocity_and_acceleration_are_its_derivatives():
    c = np.zeros((4, 3), dtype=complex)
    c[0] = [1.0, 2.0, 3.0]
    c[1, 0] = 3.0 - 0.5j
    c[2, 1] = 1.5 + 0.2j
    hs = HarmonicSetpoint(2.0, 0.37, c)
    t = np.linspace(0.0, 20.0, 20001)
    p, v, a = hs.evaluate(t)
    dt = t[1] - t[0]
    np.testing.assert_allclose(np.gradient(p, dt, axis=0)[1:-1], v[1:-1], atol=1e-5)
    np.testing.assert_allclose(np.gradient(v, dt, axis=0)[1:-1], a[1:-1], atol=1e-5)
    np.testing.assert_allclose(p[0], [1.0 + (c[1, 0] * np.exp(1j * 0.37 * -2.0)).imag, 2.0 + (c[2, 1] * np.exp(2j * 0.37 * -2.0)).imag, 3.0])


def test_a_vehicle_that_never_arms_finishes_with_error():
    m = make_mission(_cfg())
    st = m.initial_state()
    cmds_all = []
    for k in range(2000):
        st, cmds = m.step(st, Observation(k * 0.02, VehicleState(stamp_s=k * 0.02)))
        cmds_all += cmds
        if any(isinstance(c, Finish) for c in cmds):
            break
    fin = [c for c in cmds_all if isinstance(c, Finish)]
    assert [type(c).__name__ for c in cmds_all if isinstance(c, Arm)] == ["Arm"]
    assert fin and fin[0].outcome is Outcome.ERROR and "arm" in fin[0].report["reason"]
    assert st.phase is Phase.DONE


def test_leaving_offboard_mid_flight_is_a_failsafe():
    # fly until RUNNING, then report a mode change to POSCTL (RC override)
    m2 = make_mission(_cfg())
    sim = SimVehicle()
    st2 = m2.initial_state()
    t = 0.0
    mode = FlightMode.READY
    armed = False
    got = []
    while t < 60.0:
        s = sim.state
        running = st2.phase is Phase.RUNNING
        fm = FlightMode.POSCTL if running and mode is FlightMode.OFFBOARD else mode
        vs = VehicleState(stamp_s=t, p_W=s.p_W, v_W=s.v_W, armed=armed, flight_mode=fm, landed_state=LandedState.IN_AIR)
        st2, cmds = m2.step(st2, Observation(t, vs))
        got += cmds
        for c in cmds:
            if isinstance(c, Arm):
                armed = True
            elif isinstance(c, Takeoff):
                mode = FlightMode.TAKEOFF
            elif isinstance(c, StartOffboard):
                mode = FlightMode.OFFBOARD
        if any(isinstance(c, Land) for c in cmds):
            break
        sim.advance(0.02, Setpoint.position([0, 0, 2.5]) if armed else None, armed)
        t += 0.02
    assert any(isinstance(c, Event) and c.kind == "failsafe" for c in got)
    assert st2.phase is Phase.LANDING and st2.result.outcome is Outcome.FAILSAFE
