"""A fake PX4: a MAVLink autopilot on UDP, flying :class:`app.sim.dynamics.SimVehicle`.

It plays the part PX4 SITL plays for real projects, on the same wire: MAVLink 2 over
UDP, system 1, component 1, autopilot ``MAV_AUTOPILOT_PX4``. The real mavsdk library
cannot tell it from PX4 SITL for everything depthpilot uses (telemetry, health,
parameters, arm/disarm, takeoff, land, return, hold, offboard), because it follows what
PX4 v1.16 does where a client can see it. Behaviour was taken from PX4's sources
(``commander/px4_custom_mode.h`` for the mode encoding, ``commander`` for arming and
the offboard rules, ``failsafe`` for ``COM_OBL_RC_ACT``, ``mavlink/streams`` for the
rates) and from MAVSDK's (``telemetry_impl.cpp``: health comes from SYS_STATUS sensor
bits and HOME_POSITION) and was checked against a PX4 v1.16 SITL (SIH):

=====================================  =========================================
what a client sees                     here (as on PX4 v1.16 SITL)
=====================================  =========================================
HEARTBEAT / ATTITUDE / ATTITUDE_QUAT.   1 / 100 / 50 Hz
a mode change, an arming                in the next heartbeat of its 1 Hz
                                        schedule, none sent for it
GLOBAL_POSITION_INT / LOCAL_POS. NED    50 / 30 Hz; ODOMETRY 30 Hz
TIMESYNC / GPS_RAW_INT                  10 / 8 Hz
SYS_STATUS / EXTENDED_SYS_STATE         5 / 5 Hz; HOME_POSITION, BATTERY 0.5 Hz
arming right after boot                 TEMPORARILY_REJECTED for ``boot_delay_s``
DO_SET_MODE offboard, in air, no        ACK ACCEPTED, mode unchanged (trust the
setpoint stream                         heartbeat, never the ACK)
DO_SET_MODE offboard while disarmed     selected; arming rejected until setpoints
                                        have streamed for ~1 s
setpoints stop in offboard              after COM_OF_LOSS_T (1 s) the
                                        COM_OBL_RC_ACT failsafe shows in the mode
takeoff                                 to MIS_TAKEOFF_ALT (2.5 m) at
                                        MPC_TKO_SPEED, then Hold
land                                    MPC_LAND_SPEED (0.7 m/s), disarm
                                        COM_DISARM_LAND (2 s) after touchdown
=====================================  =========================================

GPS is the only aiding source: while it is lost (fault injection) there is no
global or local position (no GLOBAL_POSITION_INT, LOCAL_POSITION_NED, ODOMETRY), health
says so, arming is rejected, and in the air the vehicle descends (shown as Land).

Limits (a client could tell): no RC, so manual modes (Position, Altitude,
Stabilized, Acro, Manual) cannot run; their ``COM_OBL_RC_ACT`` fallbacks (0, 1, 2)
become Hold, which is where PX4's fallback chain ends for a vehicle with a valid
position and no RC. No missions, no geofence, no SET_ATTITUDE_TARGET, no MAVLink FTP
or component metadata (requests for them are answered UNSUPPORTED). After an offboard
failsafe the vehicle stays in the failsafe mode until a client asks for offboard
again.

Frames: the physics runs in F_W (x north, y west, z up); this module is the NED edge:
north = x, east = -y, down = -z, yaw_ned = -yaw_W, body FRD = FLU with y, z negated.
"""

from __future__ import annotations

import math
import socket
import struct
import time
from dataclasses import dataclass, field, replace
from enum import Enum
from typing import Any, Callable
from urllib.parse import urlparse

import numpy as np
from numpy.typing import NDArray
from pymavlink.dialects.v20 import common as mavlink
from scipy.spatial.transform import Rotation

from app.config import VehicleConfig
from app.errors import UsageError
from app.sim.dynamics import Px4Params, Setpoint, SimVehicle
from app.sim.faults import FaultConfig, LinkFaults
from app.state import FlightMode

__all__ = [
    "Px4Mode",
    "Home",
    "FAKE_PARAM_DEFAULTS",
    "MavlinkUdp",
    "FakePx4",
    "DEFAULT_RATES_HZ",
]

# Diagonal map F_W <-> NED and body FLU <-> FRD (its own inverse).
_T = np.diag([1.0, -1.0, -1.0])
_EARTH_RADIUS_M = 6_371_000.0
_NAN3 = np.full(3, np.nan)

#: PX4 v1.16 SITL's stream rates on its offboard link (``mavlink start -m onboard``
#: as measured); message id -> Hz.
DEFAULT_RATES_HZ: dict[int, float] = {
    mavlink.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: 100.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 50.0,
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 50.0,
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 30.0,
    mavlink.MAVLINK_MSG_ID_ODOMETRY: 30.0,
    mavlink.MAVLINK_MSG_ID_TIMESYNC: 10.0,
    mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: 8.0,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: 5.0,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 5.0,
    mavlink.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
    mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: 0.5,
}

# Sensors PX4 SITL reports present, enabled and healthy in SYS_STATUS.
_SENSORS = (
    mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mavlink.MAV_SYS_STATUS_SENSOR_GPS
    | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | mavlink.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | mavlink.MAV_SYS_STATUS_AHRS
    | mavlink.MAV_SYS_STATUS_SENSOR_BATTERY
    | mavlink.MAV_SYS_STATUS_PREARM_CHECK
)

_FORCE_MAGIC = 21196  # MAV_CMD_COMPONENT_ARM_DISARM param2: force (PX4 and ArduPilot)
_OFFBOARD_STREAM_MIN_S = 1.0  # setpoints must have streamed this long before offboard


class Px4Mode(Enum):
    """PX4 modes as (custom main mode, custom sub mode) of ``px4_custom_mode.h``."""

    MANUAL = (1, 0)
    ALTCTL = (2, 0)
    POSCTL = (3, 0)
    TAKEOFF = (4, 2)
    HOLD = (4, 3)  # AUTO_LOITER
    MISSION = (4, 4)
    RETURN = (4, 5)
    LAND = (4, 6)
    ACRO = (5, 0)
    OFFBOARD = (6, 0)
    STABILIZED = (7, 0)

    @property
    def custom_mode(self) -> int:
        """The HEARTBEAT ``custom_mode``: sub mode in bits 24-31, main mode in 16-23."""
        main, sub = self.value
        return (sub << 24) | (main << 16)

    @property
    def needs_rc(self) -> bool:
        return self in (Px4Mode.MANUAL, Px4Mode.ALTCTL, Px4Mode.POSCTL, Px4Mode.ACRO, Px4Mode.STABILIZED)

    @property
    def flight_mode(self) -> FlightMode:
        return {
            Px4Mode.MANUAL: FlightMode.MANUAL,
            Px4Mode.ALTCTL: FlightMode.ALTCTL,
            Px4Mode.POSCTL: FlightMode.POSCTL,
            Px4Mode.TAKEOFF: FlightMode.TAKEOFF,
            Px4Mode.HOLD: FlightMode.HOLD,
            Px4Mode.MISSION: FlightMode.MISSION,
            Px4Mode.RETURN: FlightMode.RETURN,
            Px4Mode.LAND: FlightMode.LAND,
            Px4Mode.ACRO: FlightMode.ACRO,
            Px4Mode.OFFBOARD: FlightMode.OFFBOARD,
            Px4Mode.STABILIZED: FlightMode.STABILIZED,
        }[self]

    @classmethod
    def from_custom(cls, main: int, sub: int) -> "Px4Mode | None":
        """The mode a DO_SET_MODE (param2 main, param3 sub) asks for, or None."""
        if main == 4 and sub == 1:  # AUTO_READY: PX4 treats it as loiter
            return cls.HOLD
        for mode in cls:
            m, s = mode.value
            if m == main and (m != 4 or s == sub):  # only AUTO has meaningful sub modes
                return mode
        return None


#: Parameters the fake autopilot itself honours (PX4 names, units and defaults),
#: besides those of the controller (:class:`app.sim.dynamics.Px4Params`, which also
#: holds MIS_TAKEOFF_ALT, MPC_TKO_SPEED and MPC_LAND_SPEED).
FAKE_PARAM_DEFAULTS: dict[str, float | int] = {
    "COM_OF_LOSS_T": 1.0,  # s, offboard setpoint loss timeout
    "COM_OBL_RC_ACT": 0,  # offboard loss action: 0 pos, 1 alt, 2 stab, 3 RTL, 4 land, 5 hold, 6 term, 7 disarm
    "COM_DISARM_LAND": 2.0,  # s after landing until auto-disarm (<= 0: never)
    "COM_DISARM_PRFLT": 10.0,  # s armed without takeoff until auto-disarm (<= 0: never)
    "MPC_LAND_ALT1": 10.0,  # m, above it descend at MPC_Z_V_AUTO_DN
    "MPC_LAND_ALT2": 5.0,  # m, below it descend at MPC_LAND_SPEED
    "MPC_Z_V_AUTO_DN": 1.5,  # m/s
    "MPC_XY_CRUISE": 5.0,  # m/s, return-to-launch cruise
    "NAV_MC_ALT_RAD": 0.8,  # m, takeoff altitude acceptance
    "RTL_RETURN_ALT": 60.0,  # m above home
    "RTL_DESCEND_ALT": 30.0,  # m above home
    "NAV_DLL_ACT": 0,  # GCS link loss action (0: disabled, as in SITL)
}
_INT_PARAMS = {"COM_OBL_RC_ACT", "NAV_DLL_ACT"}


@dataclass(frozen=True)
class Home:
    """Where the vehicle boots: the origin of its local NED frame is F_W's origin.

    Defaults are PX4 SITL's home (Zurich, 488 m AMSL).
    """

    lat_deg: float = 47.397742
    lon_deg: float = 8.545594
    alt_m: float = 488.0

    def to_global(self, p_W: NDArray[np.float64]) -> tuple[float, float, float]:
        """(lat_deg, lon_deg, alt_amsl_m) of a point in F_W (flat earth about home)."""
        north, east, up = float(p_W[0]), -float(p_W[1]), float(p_W[2])
        lat = self.lat_deg + math.degrees(north / _EARTH_RADIUS_M)
        lon = self.lon_deg + math.degrees(east / (_EARTH_RADIUS_M * math.cos(math.radians(self.lat_deg))))
        return lat, lon, self.alt_m + up


# --------------------------------------------------------------------------- the wire


def parse_udp_url(url: str) -> tuple[str, str, int]:
    """``udpout://HOST:PORT`` or ``udpin://HOST:PORT`` -> (kind, host, port).

    Raises
    ------
    UsageError
        Any other form.
    """
    parsed = urlparse(url)
    if parsed.scheme not in ("udpout", "udpin") or not parsed.hostname or parsed.port is None:
        raise UsageError(
            f"MAVLink URL {url!r}: expected udpout://HOST:PORT (send to a client, like PX4"
            " SITL) or udpin://HOST:PORT (listen)"
        )
    if parsed.port == 0:
        raise UsageError(f"MAVLink URL {url!r}: port 0 is no port to send to or be found on; give one in 1-65535")
    return parsed.scheme, parsed.hostname, parsed.port


class MavlinkUdp:
    """MAVLink 2 over one UDP socket, with faults applied both ways.

    ``udpout://HOST:PORT`` sends to HOST:PORT from an ephemeral port and hears the
    replies there (PX4 SITL's offboard link); ``udpin://HOST:PORT`` binds and answers
    whoever spoke last.
    """

    def __init__(self, url: str, faults: LinkFaults, system_id: int = 1, component_id: int = 1) -> None:
        kind, host, port = parse_udp_url(url)
        self.url = url
        self.faults = faults
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        self.peer: tuple[str, int] | None = None
        try:
            if kind == "udpout":
                self.sock.bind(("127.0.0.1" if host in ("127.0.0.1", "localhost") else "0.0.0.0", 0))
                self.peer = (socket.gethostbyname(host), port)
            else:
                self.sock.bind((host, port))
        except OSError as err:
            self.sock.close()
            raise UsageError(f"MAVLink URL {url!r}: {err.strerror or err}") from None
        self._enc = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self._dec = mavlink.MAVLink(None)
        self._dec.robust_parsing = True
        self.sent = 0
        self.received = 0

    def fileno(self) -> int:
        return self.sock.fileno()

    def send(self, msg: mavlink.MAVLink_message, t_s: float) -> None:
        """Encode and send one message (or queue it, if latency is injected)."""
        data = msg.pack(self._enc)
        for datagram in self.faults.offer("out", data, t_s):
            self._sendto(datagram)

    def _sendto(self, data: bytes) -> None:
        if self.peer is None:
            return
        try:
            self.sock.sendto(data, self.peer)
            self.sent += 1
        except OSError:
            # the client is not there (yet): PX4 keeps streaming into the void too
            pass

    def poll(self, t_s: float) -> list[mavlink.MAVLink_message]:
        """All messages that arrived (and survived the faults) by ``t_s``."""
        for datagram in self.faults.due("out", t_s):
            self._sendto(datagram)
        incoming: list[bytes] = []
        while True:
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # ICMP port unreachable from an earlier send
                continue
            if self.url.startswith("udpin") and not self.faults.cfg.link_cut(t_s):
                self.peer = addr
            incoming.extend(self.faults.offer("in", data, t_s))
        incoming.extend(self.faults.due("in", t_s))
        out: list[mavlink.MAVLink_message] = []
        for data in incoming:
            msgs = self._dec.parse_buffer(data) or []
            for m in msgs:
                if m.get_type() != "BAD_DATA":
                    out.append(m)
                    self.received += 1
        return out

    def close(self) -> None:
        self.sock.close()


# --------------------------------------------------------------------------- params


class ParamStore:
    """PX4-named parameters: the controller's (Px4Params) and the autopilot's own."""

    def __init__(self, controller: Px4Params, overrides: dict[str, float] | None = None) -> None:
        self.values: dict[str, float | int] = {}
        for name, value in controller.as_dict().items():
            self.values[name] = value
        for name, value in FAKE_PARAM_DEFAULTS.items():
            self.values.setdefault(name, value)
        self.controller_names = set(controller.as_dict())
        for name, value in (overrides or {}).items():
            self.set(name, value)

    def set(self, name: str, value: float) -> None:
        if name not in self.values:
            raise UsageError(f"unknown parameter {name!r}")
        if not math.isfinite(float(value)):
            raise UsageError(f"parameter {name}: {value!r} is not a finite number")
        self.values[name] = int(round(value)) if name in _INT_PARAMS else float(value)

    def __getitem__(self, name: str) -> float:
        return float(self.values[name])

    def names(self) -> list[str]:
        return sorted(self.values)

    def type_of(self, name: str) -> int:
        return mavlink.MAV_PARAM_TYPE_INT32 if name in _INT_PARAMS else mavlink.MAV_PARAM_TYPE_REAL32

    def wire_value(self, name: str) -> float:
        """The PARAM_VALUE float: INT32 encoded bytewise, as PX4 does."""
        value = self.values[name]
        if name in _INT_PARAMS:
            return struct.unpack("<f", struct.pack("<i", int(value)))[0]
        return float(value)

    @staticmethod
    def from_wire(value: float, param_type: int) -> float:
        if param_type in (mavlink.MAV_PARAM_TYPE_INT32, mavlink.MAV_PARAM_TYPE_UINT32,
                          mavlink.MAV_PARAM_TYPE_INT16, mavlink.MAV_PARAM_TYPE_INT8,
                          mavlink.MAV_PARAM_TYPE_UINT8, mavlink.MAV_PARAM_TYPE_UINT16):
            return float(struct.unpack("<i", struct.pack("<f", value))[0])
        return float(value)

    def controller_overrides(self) -> dict[str, float]:
        return {n: float(self.values[n]) for n in self.controller_names}


# --------------------------------------------------------------------------- autopilot


@dataclass
class _Offboard:
    """The offboard setpoint stream as commander sees it."""

    last_rx_s: float = -math.inf
    stream_start_s: float = math.inf
    setpoint: Setpoint | None = None
    count: int = 0


@dataclass
class _Flight:
    """State of PX4's flight tasks (takeoff, hold, land, return)."""

    hold_p_W: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))
    hold_yaw_rad: float = 0.0
    takeoff_start_s: float = 0.0
    takeoff_z0_m: float = 0.0
    takeoff_target_z_m: float = 2.5
    rtl_phase: str = "climb"
    rtl_leg_start_s: float = 0.0
    rtl_leg_from_W: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))
    rtl_alt_m: float = 0.0


class FakePx4:
    """The autopilot: modes, arming, offboard rules, failsafes, telemetry, parameters.

    Drive it with :meth:`tick` from one thread, as often as the physics step (e.g.
    every 4 ms); it steps the physics up to the clock on drift-free deadlines, answers
    what arrived, and sends the streams that are due.

    Parameters
    ----------
    vehicle : VehicleConfig
    link : MavlinkUdp
    params : dict, optional
        PX4 parameter overrides (names of :class:`Px4Params` or FAKE_PARAM_DEFAULTS).
    faults : FaultConfig, optional
        Arming denial and GPS losses are applied here; loss, latency and cuts by the link.
    p0_W : (3,) array_like
        Spawn position in F_W, metres (the vehicle boots landed there; it is home).
    yaw0_rad : float
        Spawn heading in F_W.
    boot_delay_s : float
        Arming is TEMPORARILY_REJECTED this long after boot (PX4 SITL: about 4-5 s).
    clock : callable
        Monotonic seconds; the boot time is its value at construction.
    dt_s : float
        Physics step.
    """

    def __init__(
        self,
        vehicle: VehicleConfig,
        link: MavlinkUdp,
        params: dict[str, float] | None = None,
        faults: FaultConfig | None = None,
        p0_W: tuple[float, float, float] = (0.0, 0.0, 0.0),
        yaw0_rad: float = 0.0,
        boot_delay_s: float = 4.5,
        home: Home = Home(),
        clock: Callable[[], float] = time.monotonic,
        dt_s: float = 0.004,
    ) -> None:
        self.link = link
        self.faults = faults or FaultConfig()
        self.clock = clock
        self.t_boot = clock()
        self.boot_delay_s = boot_delay_s
        self.home = home
        self.params = ParamStore(Px4Params(), params)
        self.sim = SimVehicle(
            vehicle,
            Px4Params().with_overrides(self.params.controller_overrides()),
            p0_W=p0_W,
            yaw0_rad=yaw0_rad,
            dt_s=dt_s,
        )
        self.dt_s = dt_s
        self.p_home_W = np.asarray(p0_W, dtype=float)
        self.t_phys_s = 0.0  # simulated time, seconds since boot
        self.armed = False
        self.mode = Px4Mode.HOLD
        self.armed_at_s = 0.0
        self.taken_off = False
        self.flown_since_arm = False
        self.landed_since_s: float | None = 0.0
        self.offboard = _Offboard()
        self.flight = _Flight(hold_p_W=self.p_home_W.copy(), hold_yaw_rad=yaw0_rad)
        self.failsafe: str | None = None
        self.intervals_s = {k: 1.0 / v for k, v in DEFAULT_RATES_HZ.items()}
        self._next_due = {k: 0.0 for k in self.intervals_s}
        self.events: list[tuple[float, str]] = []
        self.mode_history: list[tuple[float, Px4Mode]] = [(0.0, self.mode)]
        self.pose_log: list[tuple[float, NDArray[np.float64]]] = []
        self.setpoint_log: list[tuple[float, Setpoint]] = []
        self.record = False
        self._gps_was_lost = False
        self._takeovers_done: set[int] = set()
        self._statustext_queue: list[tuple[int, str]] = []

    # ------------------------------------------------------------------ time

    def now_s(self) -> float:
        """Seconds since boot."""
        return self.clock() - self.t_boot

    def _log(self, t_s: float, text: str, severity: int = mavlink.MAV_SEVERITY_INFO) -> None:
        self.events.append((t_s, text))
        self._statustext_queue.append((severity, text))

    def _set_mode(self, mode: Px4Mode, t_s: float) -> None:
        if mode == self.mode:
            return
        st = self.sim.state
        if mode in (Px4Mode.HOLD, Px4Mode.LAND):
            self.flight.hold_p_W = np.array(st.p_W, dtype=float)
            self.flight.hold_yaw_rad = _yaw_of(st.R_WB)
        if mode == Px4Mode.TAKEOFF:
            self.flight.takeoff_start_s = t_s
            self.flight.takeoff_z0_m = float(st.p_W[2])
            self.flight.hold_p_W = np.array(st.p_W, dtype=float)
            self.flight.hold_yaw_rad = _yaw_of(st.R_WB)
        if mode == Px4Mode.RETURN:
            self.flight.rtl_phase = "climb"
            self.flight.rtl_alt_m = max(float(st.p_W[2]), self.p_home_W[2] + self.params["RTL_RETURN_ALT"])
            self.flight.hold_p_W = np.array(st.p_W, dtype=float)
            self.flight.hold_yaw_rad = _yaw_of(st.R_WB)
        self.mode = mode
        self.mode_history.append((t_s, mode))

    # ------------------------------------------------------------------ the loop

    def tick(self) -> None:
        """Receive, step the physics to the clock, supervise, send what is due."""
        t = self.now_s()
        for msg in self.link.poll(t):
            self._handle(msg, t)
        while self.t_phys_s + self.dt_s <= t:
            sp = self._flight_setpoint(self.t_phys_s)
            self.sim.step(sp, self.armed)
            self.t_phys_s += self.dt_s
            if self.record:
                st = self.sim.state
                self.pose_log.append((self.t_phys_s, np.array(st.p_W, dtype=float)))
                if sp is not None and self.mode == Px4Mode.OFFBOARD:
                    self.setpoint_log.append((self.t_phys_s, sp))
        self._supervise(t)
        self._send_streams(t)

    def next_deadline_s(self) -> float:
        """Seconds since boot of the next physics step (the loop sleeps until then)."""
        return self.t_phys_s + self.dt_s

    # ------------------------------------------------------------------ supervision

    def gps_ok(self, t_s: float) -> bool:
        return not self.faults.gps_lost(t_s)

    def offboard_alive(self, t_s: float) -> bool:
        return t_s - self.offboard.last_rx_s <= self.params["COM_OF_LOSS_T"]

    def offboard_available(self, t_s: float) -> bool:
        """PX4's rule: setpoints have streamed (no gap > COM_OF_LOSS_T) for ~1 s."""
        return self.offboard_alive(t_s) and t_s - self.offboard.stream_start_s >= _OFFBOARD_STREAM_MIN_S

    def _supervise(self, t: float) -> None:
        st = self.sim.state
        on_ground = self.sim.on_ground
        if not self.offboard_alive(t):
            self.offboard.stream_start_s = math.inf
        gps_ok = self.gps_ok(t)
        if gps_ok != (not self._gps_was_lost):
            self._gps_was_lost = not gps_ok
            self._log(t, "GPS fix lost" if not gps_ok else "GPS fix regained",
                      mavlink.MAV_SEVERITY_CRITICAL if not gps_ok else mavlink.MAV_SEVERITY_INFO)
        if not self.armed:
            return
        for i, tk in enumerate(self.faults.takeovers):
            if t >= tk.at_s and i not in self._takeovers_done:
                self._takeovers_done.add(i)
                self._pilot_takeover(tk.mode, t)
        # take-off and landing detection (the vehicle's land detector, like PX4's)
        if not self.taken_off and not on_ground and float(st.p_W[2]) - self.p_home_W[2] > 0.3:
            self.taken_off = True
            self.flown_since_arm = True
            self.landed_since_s = None
        elif self.taken_off and self.sim.landed:
            self.taken_off = False
            self.landed_since_s = t
            self._log(t, "Landing detected")
        if not self.taken_off:
            disarm_land = self.params["COM_DISARM_LAND"]
            prflt = self.params["COM_DISARM_PRFLT"]
            if self.flown_since_arm:
                since = t - (self.landed_since_s if self.landed_since_s is not None else t)
                if disarm_land > 0 and since >= disarm_land:
                    self._disarm(t, "Disarmed by landing")
                    return
            elif prflt > 0 and self.mode != Px4Mode.TAKEOFF and t - self.armed_at_s >= prflt:
                self._disarm(t, "Disarmed: no takeoff (COM_DISARM_PRFLT)")
                return
        # flight task completion
        if self.mode == Px4Mode.TAKEOFF:
            if float(st.p_W[2]) >= self.flight.takeoff_target_z_m - self.params["NAV_MC_ALT_RAD"]:
                hold_p = np.array(self.flight.hold_p_W, dtype=float)
                self._set_mode(Px4Mode.HOLD, t)
                self.flight.hold_p_W = np.array([hold_p[0], hold_p[1], self.flight.takeoff_target_z_m])
        if self.mode == Px4Mode.RETURN and self.flight.rtl_phase == "land":
            self._set_mode(Px4Mode.LAND, t)
            self.flight.hold_p_W = np.array([self.p_home_W[0], self.p_home_W[1], st.p_W[2]])
        # failsafes
        if self.mode == Px4Mode.OFFBOARD and not self.offboard_alive(t):
            self._offboard_loss(t)
        if not gps_ok and self.taken_off and self.mode in (
            Px4Mode.OFFBOARD, Px4Mode.HOLD, Px4Mode.TAKEOFF, Px4Mode.RETURN, Px4Mode.MISSION
        ):
            # no position estimate: PX4 descends (reported as Land)
            self.failsafe = "position loss"
            self._log(t, "Failsafe: no position estimate, descending", mavlink.MAV_SEVERITY_CRITICAL)
            self._set_mode(Px4Mode.LAND, t)

    def _pilot_takeover(self, mode_name: str, t: float) -> None:
        """Injected fault: a pilot selects a mode (RC switch or ground station).

        The manual modes are flown as a position hold where the pilot took over (a
        pilot with centred sticks); this fake has no RC input to fly them otherwise.
        """
        mode = {"hold": Px4Mode.HOLD, "posctl": Px4Mode.POSCTL, "altctl": Px4Mode.ALTCTL,
                "land": Px4Mode.LAND, "return": Px4Mode.RETURN}[mode_name]
        st = self.sim.state
        self.flight.hold_p_W = np.array(st.p_W, dtype=float)
        self.flight.hold_yaw_rad = _yaw_of(st.R_WB)
        self._log(t, f"Pilot took over: {mode.flight_mode.value}", mavlink.MAV_SEVERITY_WARNING)
        self._set_mode(mode, t)

    def _offboard_loss(self, t: float) -> None:
        act = int(self.params["COM_OBL_RC_ACT"])
        self.failsafe = "offboard loss"
        if act in (6, 7):
            self._log(t, "Failsafe: offboard lost, disarming", mavlink.MAV_SEVERITY_CRITICAL)
            self._set_mode(Px4Mode.HOLD, t)
            self._disarm(t, "Disarmed by failsafe")
            return
        target = {3: Px4Mode.RETURN, 4: Px4Mode.LAND}.get(act, Px4Mode.HOLD)
        self._log(t, f"Failsafe: offboard lost, switching to {target.flight_mode.value}",
                  mavlink.MAV_SEVERITY_CRITICAL)
        self._set_mode(target, t)

    def _disarm(self, t: float, why: str) -> None:
        self.armed = False
        self.taken_off = False
        self.landed_since_s = t
        self._log(t, why)

    # ------------------------------------------------------------------ flight tasks

    def _flight_setpoint(self, t: float) -> Setpoint | None:
        """What PX4's active flight task asks of the position controller, in F_W."""
        if not self.armed:
            return None
        f = self.flight
        mode = self.mode
        if mode == Px4Mode.OFFBOARD:
            return self.offboard.setpoint
        if mode == Px4Mode.TAKEOFF:
            speed = self.params["MPC_TKO_SPEED"]
            z = min(f.takeoff_z0_m + speed * (t - f.takeoff_start_s), f.takeoff_target_z_m)
            vz = speed if z < f.takeoff_target_z_m else 0.0
            return Setpoint(
                p_W=np.array([f.hold_p_W[0], f.hold_p_W[1], z]),
                v_W=np.array([0.0, 0.0, vz]),
                a_W=_NAN3,
                yaw_rad=f.hold_yaw_rad,
                yaw_rate_rad_s=math.nan,
            )
        if not self.taken_off and self.sim.on_ground:
            return None  # armed on the ground in Hold/Land: idle
        if mode == Px4Mode.LAND:
            return self._land_setpoint(f.hold_p_W[0], f.hold_p_W[1])
        if mode == Px4Mode.RETURN:
            return self._rtl_setpoint(t)
        # Hold, and the modes this fake cannot fly (they never become active armed)
        return Setpoint(p_W=f.hold_p_W.copy(), v_W=np.zeros(3), a_W=_NAN3, yaw_rad=f.hold_yaw_rad,
                        yaw_rate_rad_s=math.nan)

    def _land_setpoint(self, x: float, y: float) -> Setpoint:
        h = float(self.sim.state.p_W[2]) - self.p_home_W[2]
        slow, fast = self.params["MPC_LAND_SPEED"], self.params["MPC_Z_V_AUTO_DN"]
        alt1, alt2 = self.params["MPC_LAND_ALT1"], self.params["MPC_LAND_ALT2"]
        if h <= alt2:
            speed = slow
        elif h >= alt1:
            speed = fast
        else:
            speed = slow + (fast - slow) * (h - alt2) / max(alt1 - alt2, 1e-6)
        return Setpoint(p_W=np.array([x, y, math.nan]), v_W=np.array([0.0, 0.0, -speed]), a_W=_NAN3,
                        yaw_rad=self.flight.hold_yaw_rad, yaw_rate_rad_s=math.nan)

    def _rtl_setpoint(self, t: float) -> Setpoint:
        f = self.flight
        p = np.asarray(self.sim.state.p_W, dtype=float)
        yaw = f.hold_yaw_rad
        if f.rtl_phase == "climb":
            if p[2] >= f.rtl_alt_m - 0.3:
                f.rtl_phase = "cruise"
                f.rtl_leg_start_s = t
                f.rtl_leg_from_W = np.array([p[0], p[1], f.rtl_alt_m])
            return Setpoint(p_W=np.array([f.hold_p_W[0], f.hold_p_W[1], f.rtl_alt_m]), v_W=_NAN3, a_W=_NAN3,
                            yaw_rad=yaw, yaw_rate_rad_s=math.nan)
        if f.rtl_phase == "cruise":
            target = np.array([self.p_home_W[0], self.p_home_W[1], f.rtl_alt_m])
            leg = target - f.rtl_leg_from_W
            dist = float(np.linalg.norm(leg))
            speed = self.params["MPC_XY_CRUISE"]
            s = min(speed * (t - f.rtl_leg_start_s), dist)
            u = leg / dist if dist > 1e-6 else np.zeros(3)
            if s >= dist and float(np.linalg.norm(p[:2] - target[:2])) < 0.5:
                f.rtl_phase = "descend"
                f.rtl_alt_m = min(f.rtl_alt_m, self.p_home_W[2] + self.params["RTL_DESCEND_ALT"])
            return Setpoint(p_W=f.rtl_leg_from_W + u * s, v_W=u * speed if s < dist else np.zeros(3), a_W=_NAN3,
                            yaw_rad=yaw, yaw_rate_rad_s=math.nan)
        if f.rtl_phase == "descend":
            if p[2] <= f.rtl_alt_m + 0.3:
                f.rtl_phase = "land"
            sp = self._land_setpoint(self.p_home_W[0], self.p_home_W[1])
            return replace(sp, v_W=np.array([0.0, 0.0, -self.params["MPC_Z_V_AUTO_DN"]]))
        return self._land_setpoint(self.p_home_W[0], self.p_home_W[1])

    # ------------------------------------------------------------------ incoming

    def _handle(self, msg: Any, t: float) -> None:
        kind = msg.get_type()
        handler = {
            "COMMAND_LONG": self._on_command_long,
            "COMMAND_INT": self._on_command_int,
            "SET_POSITION_TARGET_LOCAL_NED": self._on_position_target,
            "PARAM_REQUEST_READ": self._on_param_read,
            "PARAM_REQUEST_LIST": self._on_param_list,
            "PARAM_SET": self._on_param_set,
            "TIMESYNC": self._on_timesync,
        }.get(kind)
        if handler is not None:
            try:
                handler(msg, t)
            except (ValueError, TypeError, OverflowError, struct.error, UsageError) as err:
                # a malformed message must not stop the autopilot; PX4 drops it too
                self._log(t, f"ignored malformed {kind}: {err}"[:50], mavlink.MAV_SEVERITY_WARNING)

    def _for_me(self, msg: Any) -> bool:
        return getattr(msg, "target_system", 1) in (0, 1) and getattr(msg, "target_component", 1) in (0, 1)

    def _ack(self, msg: Any, command: int, result: int, t: float) -> None:
        self.link.send(
            mavlink.MAVLink_command_ack_message(
                command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
            ),
            t,
        )

    def _on_command_long(self, msg: Any, t: float) -> None:
        if not self._for_me(msg):
            return
        params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        self._ack(msg, msg.command, self._command(msg.command, params, t), t)

    def _on_command_int(self, msg: Any, t: float) -> None:
        if not self._for_me(msg):
            return
        params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.x * 1e-7, msg.y * 1e-7, msg.z)
        self._ack(msg, msg.command, self._command(msg.command, params, t), t)

    def _command(self, command: int, p: tuple[float, ...], t: float) -> int:
        """Execute a command; return its MAV_RESULT."""
        R = mavlink
        if command == R.MAV_CMD_COMPONENT_ARM_DISARM:
            if p[0] >= 0.5:
                return self._arm(t, force=_as_int(p[1]) == _FORCE_MAGIC)
            if self.taken_off and int(round(p[1])) != _FORCE_MAGIC:
                self._log(t, "Disarming denied: not landed", R.MAV_SEVERITY_CRITICAL)
                return R.MAV_RESULT_TEMPORARILY_REJECTED
            if self.armed:
                self._disarm(t, "Disarmed by external command")
            return R.MAV_RESULT_ACCEPTED
        if command == R.MAV_CMD_NAV_TAKEOFF:
            if not self.gps_ok(t):
                self._log(t, "Takeoff denied: no position estimate", R.MAV_SEVERITY_CRITICAL)
                return R.MAV_RESULT_TEMPORARILY_REJECTED
            alt_amsl = p[6]
            rel = (alt_amsl - self.home.alt_m) if math.isfinite(alt_amsl) else self.params["MIS_TAKEOFF_ALT"]
            self.flight.takeoff_target_z_m = max(self.p_home_W[2] + rel, float(self.sim.state.p_W[2]))
            self._set_mode(Px4Mode.TAKEOFF, t)
            self.flight.takeoff_start_s = t
            self.flight.takeoff_z0_m = float(self.sim.state.p_W[2])
            return R.MAV_RESULT_ACCEPTED
        if command == R.MAV_CMD_NAV_LAND:
            self._set_mode(Px4Mode.LAND, t)
            return R.MAV_RESULT_ACCEPTED
        if command == R.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            self._set_mode(Px4Mode.RETURN, t)
            return R.MAV_RESULT_ACCEPTED
        if command == R.MAV_CMD_DO_SET_MODE:
            return self._do_set_mode(_as_int(p[0]), _as_int(p[1]), _as_int(p[2]), t)
        if command == R.MAV_CMD_REQUEST_MESSAGE:
            return self._send_requested(_as_int(p[0]), t)
        if command == R.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            return self._send_requested(R.MAVLINK_MSG_ID_AUTOPILOT_VERSION, t)
        if command == R.MAV_CMD_SET_MESSAGE_INTERVAL:
            msg_id, interval_us = _as_int(p[0]), p[1]
            if msg_id not in self._builders():
                return R.MAV_RESULT_UNSUPPORTED
            if not math.isfinite(interval_us):
                return R.MAV_RESULT_DENIED
            if interval_us < 0:
                self.intervals_s[msg_id] = math.inf
            elif interval_us == 0:
                self.intervals_s[msg_id] = 1.0 / DEFAULT_RATES_HZ.get(msg_id, 1.0)
            else:
                self.intervals_s[msg_id] = interval_us * 1e-6
            self._next_due[msg_id] = t
            return R.MAV_RESULT_ACCEPTED
        if command == R.MAV_CMD_GET_MESSAGE_INTERVAL:
            msg_id = _as_int(p[0])
            interval = self.intervals_s.get(msg_id, math.inf)
            us = -1 if not math.isfinite(interval) else int(interval * 1e6)
            self.link.send(R.MAVLink_message_interval_message(msg_id, us if msg_id in self._builders() else 0), t)
            return R.MAV_RESULT_ACCEPTED
        return R.MAV_RESULT_UNSUPPORTED

    def _arm(self, t: float, force: bool) -> int:
        R = mavlink
        if self.armed:
            return R.MAV_RESULT_ACCEPTED
        if not force:
            reason = None
            if t < self.boot_delay_s:
                reason = "Arming denied: preflight checks still running"
            elif self.faults.arming_denied:
                reason = "Arming denied: Resolve system health failures first"
            elif not self.gps_ok(t):
                reason = "Arming denied: no position estimate (GPS)"
            elif self.mode == Px4Mode.OFFBOARD and not self.offboard_available(t):
                reason = "Arming denied: offboard not available"
            elif self.mode.needs_rc:
                reason = f"Arming denied: {self.mode.flight_mode.value} needs manual control"
            if reason is not None:
                self._log(t, reason, R.MAV_SEVERITY_CRITICAL)
                return R.MAV_RESULT_TEMPORARILY_REJECTED
        self.armed = True
        self.armed_at_s = t
        self.taken_off = False
        self.flown_since_arm = False
        self.landed_since_s = t
        self.failsafe = None
        self._log(t, "Armed by external command")
        if self.mode == Px4Mode.TAKEOFF:
            self.flight.takeoff_start_s = t
            self.flight.takeoff_z0_m = float(self.sim.state.p_W[2])
        return R.MAV_RESULT_ACCEPTED

    def _do_set_mode(self, base_mode: int, main: int, sub: int, t: float) -> int:
        R = mavlink
        if not base_mode & R.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return R.MAV_RESULT_UNSUPPORTED
        mode = Px4Mode.from_custom(main, sub)
        if mode is None:
            return R.MAV_RESULT_DENIED
        if not self.armed:
            # while disarmed a mode is selected even if it cannot run yet; arming checks it
            if mode == Px4Mode.TAKEOFF:
                self.flight.takeoff_target_z_m = self.p_home_W[2] + self.params["MIS_TAKEOFF_ALT"]
            self._set_mode(mode, t)
            return R.MAV_RESULT_ACCEPTED
        can_run = not mode.needs_rc and mode != Px4Mode.MISSION
        if mode == Px4Mode.OFFBOARD:
            can_run = self.offboard_available(t)
        if not can_run:
            # real PX4 v1.16 ACKs this ACCEPTED and stays in its mode
            self._log(t, f"Switching to {mode.flight_mode.value} is currently not possible",
                      R.MAV_SEVERITY_CRITICAL)
            return R.MAV_RESULT_ACCEPTED
        if mode == Px4Mode.TAKEOFF:
            self.flight.takeoff_target_z_m = max(self.p_home_W[2] + self.params["MIS_TAKEOFF_ALT"],
                                                 float(self.sim.state.p_W[2]))
        self.failsafe = None if mode == Px4Mode.OFFBOARD else self.failsafe
        self._set_mode(mode, t)
        return R.MAV_RESULT_ACCEPTED

    def _on_position_target(self, msg: Any, t: float) -> None:
        if not self._for_me(msg):
            return
        sp = _setpoint_from_ned(msg, self.sim.state)
        if sp is None:
            return
        if not self.offboard_alive(t):
            self.offboard.stream_start_s = t
        self.offboard.last_rx_s = t
        self.offboard.setpoint = sp
        self.offboard.count += 1

    def _on_param_read(self, msg: Any, t: float) -> None:
        if not self._for_me(msg):
            return
        names = self.params.names()
        if msg.param_index >= 0:
            if msg.param_index < len(names):
                self._send_param(names[msg.param_index], t)
            return
        name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode()
        name = name.rstrip("\x00")
        if name in self.params.values:
            self._send_param(name, t)

    def _on_param_list(self, msg: Any, t: float) -> None:
        if not self._for_me(msg):
            return
        for name in self.params.names():
            self._send_param(name, t)

    def _on_param_set(self, msg: Any, t: float) -> None:
        if not self._for_me(msg):
            return
        name = (msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode()).rstrip("\x00")
        if name not in self.params.values:
            return  # PX4 ignores unknown names; the client times out
        value = ParamStore.from_wire(msg.param_value, msg.param_type)
        if not math.isfinite(value):
            return
        self.params.set(name, value)
        if name in self.params.controller_names:
            self.sim.set_params(Px4Params().with_overrides(self.params.controller_overrides()))
        self._log(t, f"param {name} = {self.params.values[name]}")
        self._send_param(name, t)

    def _send_param(self, name: str, t: float) -> None:
        names = self.params.names()
        self.link.send(
            mavlink.MAVLink_param_value_message(
                name.encode(), self.params.wire_value(name), self.params.type_of(name), len(names), names.index(name)
            ),
            t,
        )

    def _on_timesync(self, msg: Any, t: float) -> None:
        if msg.tc1 == 0:
            self.link.send(mavlink.MAVLink_timesync_message(self._boot_ns(t), msg.ts1), t)

    def _boot_ns(self, t: float) -> int:
        return int(t * 1e9)

    # ------------------------------------------------------------------ outgoing

    def _send_requested(self, msg_id: int, t: float) -> int:
        builder = self._builders().get(msg_id)
        if builder is None:
            return mavlink.MAV_RESULT_UNSUPPORTED
        msg = builder(t)
        if msg is not None:
            self.link.send(msg, t)
        return mavlink.MAV_RESULT_ACCEPTED

    def _send_streams(self, t: float) -> None:
        while self._statustext_queue:
            severity, text = self._statustext_queue.pop(0)
            self.link.send(mavlink.MAVLink_statustext_message(severity, text[:50].encode()), t)
        builders = self._builders()
        for msg_id, interval in self.intervals_s.items():
            if not math.isfinite(interval):
                continue
            due = self._next_due.get(msg_id, 0.0)
            if t < due:
                continue
            builder = builders.get(msg_id)
            msg = builder(t) if builder is not None else None
            if msg is not None:
                self.link.send(msg, t)
            # drift-free schedule, but never a burst after a stall
            nxt = due + interval
            self._next_due[msg_id] = nxt if nxt > t else t + interval

    def _builders(self) -> dict[int, Callable[[float], Any]]:
        M = mavlink
        return {
            M.MAVLINK_MSG_ID_HEARTBEAT: self._heartbeat,
            M.MAVLINK_MSG_ID_ATTITUDE: self._attitude,
            M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: self._attitude_quaternion,
            M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self._global_position,
            M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._local_position,
            M.MAVLINK_MSG_ID_ODOMETRY: self._odometry,
            M.MAVLINK_MSG_ID_TIMESYNC: lambda t: M.MAVLink_timesync_message(0, self._boot_ns(t)),
            M.MAVLINK_MSG_ID_GPS_RAW_INT: self._gps_raw,
            M.MAVLINK_MSG_ID_SYS_STATUS: self._sys_status,
            M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self._extended_sys_state,
            M.MAVLINK_MSG_ID_HOME_POSITION: self._home_position,
            M.MAVLINK_MSG_ID_BATTERY_STATUS: self._battery,
            M.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self._autopilot_version,
        }

    def _heartbeat(self, t: float) -> Any:
        M = mavlink
        base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.armed:
            base |= M.MAV_MODE_FLAG_SAFETY_ARMED
        if self.mode.value[0] in (4, 6):
            base |= M.MAV_MODE_FLAG_AUTO_ENABLED | M.MAV_MODE_FLAG_GUIDED_ENABLED | M.MAV_MODE_FLAG_STABILIZE_ENABLED
        status = M.MAV_STATE_ACTIVE if self.armed else M.MAV_STATE_STANDBY
        if self.failsafe is not None and self.armed:
            status = M.MAV_STATE_CRITICAL
        return M.MAVLink_heartbeat_message(
            M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, base, self.mode.custom_mode, status, 3
        )

    def _ned(self) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """(p_ned, v_ned, R_ned_frd, omega_frd) of the current state."""
        st = self.sim.state
        p = _T @ np.asarray(st.p_W, dtype=float)
        v = _T @ np.asarray(st.v_W, dtype=float)
        R = _T @ np.asarray(st.R_WB, dtype=float) @ _T
        w = _T @ np.asarray(st.omega_B, dtype=float)
        return p, v, R, w

    def _time_ms(self, t: float) -> int:
        return int(t * 1000) & 0xFFFFFFFF

    def _attitude(self, t: float) -> Any:
        _, _, R, w = self._ned()
        yaw, pitch, roll = Rotation.from_matrix(R).as_euler("ZYX")
        return mavlink.MAVLink_attitude_message(self._time_ms(t), roll, pitch, yaw, w[0], w[1], w[2])

    def _attitude_quaternion(self, t: float) -> Any:
        _, _, R, w = self._ned()
        x, y, z, qw = Rotation.from_matrix(R).as_quat()
        return mavlink.MAVLink_attitude_quaternion_message(self._time_ms(t), qw, x, y, z, w[0], w[1], w[2])

    def _global_position(self, t: float) -> Any:
        if not self.gps_ok(t):
            return None  # PX4 publishes no global position without a valid estimate
        p, v, R, _ = self._ned()
        lat, lon, alt = self.home.to_global(np.asarray(self.sim.state.p_W))
        yaw = math.degrees(Rotation.from_matrix(R).as_euler("ZYX")[0]) % 360.0
        return mavlink.MAVLink_global_position_int_message(
            self._time_ms(t), int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)),
            int(round((-p[2] + self.p_home_W[2]) * 1000)),
            int(round(v[0] * 100)), int(round(v[1] * 100)), int(round(v[2] * 100)), int(yaw * 100) % 36000,
        )

    def _local_position(self, t: float) -> Any:
        if not self.gps_ok(t):
            return None  # GPS is the only aiding source: no local position estimate either
        p, v, _, _ = self._ned()
        return mavlink.MAVLink_local_position_ned_message(self._time_ms(t), p[0], p[1], p[2], v[0], v[1], v[2])

    def _odometry(self, t: float) -> Any:
        if not self.gps_ok(t):
            return None
        p, v, R, w = self._ned()
        x, y, z, qw = Rotation.from_matrix(R).as_quat()
        v_body = R.T @ v  # PX4 sends the velocity in the body frame (FRD)
        nan21 = [math.nan] + [0.0] * 20
        return mavlink.MAVLink_odometry_message(
            int(t * 1e6), mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_FRD,
            p[0], p[1], p[2], [qw, x, y, z], v_body[0], v_body[1], v_body[2], w[0], w[1], w[2],
            nan21, nan21, 0, mavlink.MAV_ESTIMATOR_TYPE_GPS_INS if hasattr(mavlink, "MAV_ESTIMATOR_TYPE_GPS_INS") else 0, 100,
        )

    def _gps_raw(self, t: float) -> Any:
        ok = self.gps_ok(t)
        _, v, _, _ = self._ned()
        lat, lon, alt = self.home.to_global(np.asarray(self.sim.state.p_W))
        speed = math.hypot(v[0], v[1])
        cog = (math.degrees(math.atan2(v[1], v[0])) % 360.0) if speed > 0.1 else 0.0
        return mavlink.MAVLink_gps_raw_int_message(
            int(t * 1e6), mavlink.GPS_FIX_TYPE_3D_FIX if ok else mavlink.GPS_FIX_TYPE_NO_FIX,
            int(round(lat * 1e7)) if ok else 0, int(round(lon * 1e7)) if ok else 0,
            int(round(alt * 1000)) if ok else 0, 90 if ok else 65535, 120 if ok else 65535,
            int(round(speed * 100)), int(cog * 100), 12 if ok else 0,
            int(round(alt * 1000)) if ok else 0, 500 if ok else 0, 800 if ok else 0, 200 if ok else 0, 0, 0,
        )

    def _sys_status(self, t: float) -> Any:
        health = _SENSORS
        if not self.gps_ok(t):
            health &= ~mavlink.MAV_SYS_STATUS_SENSOR_GPS
        if not self._armable(t):
            health &= ~mavlink.MAV_SYS_STATUS_PREARM_CHECK
        volts, pct = self._battery_state()
        return mavlink.MAVLink_sys_status_message(
            _SENSORS, _SENSORS, health, 250, int(volts * 1000), 500 if self.armed else 50, pct, 0, 0, 0, 0, 0, 0
        )

    def _armable(self, t: float) -> bool:
        return t >= self.boot_delay_s and not self.faults.arming_denied and self.gps_ok(t)

    def _battery_state(self) -> tuple[float, int]:
        """(voltage_v, remaining_percent): a 4S pack draining linearly over 20 min armed."""
        armed_s = (self.t_phys_s - self.armed_at_s) if self.armed else 0.0
        frac = max(0.0, 1.0 - armed_s / 1200.0) if self.armed else 1.0
        frac = min(frac, self.faults.battery_cap(self.t_phys_s))  # injected battery drop
        return 4 * (3.5 + 0.7 * frac), int(round(100 * frac))

    def _battery(self, t: float) -> Any:
        volts, pct = self._battery_state()
        cell = int(volts / 4 * 1000)
        return mavlink.MAVLink_battery_status_message(
            0, mavlink.MAV_BATTERY_FUNCTION_ALL, mavlink.MAV_BATTERY_TYPE_LIPO, 2500,
            [cell] * 4 + [65535] * 6, 500 if self.armed else 50, -1, -1, pct,
        )

    def _extended_sys_state(self, t: float) -> Any:
        M = mavlink
        if not self.armed or (not self.taken_off and self.sim.on_ground and self.mode != Px4Mode.TAKEOFF):
            landed = M.MAV_LANDED_STATE_ON_GROUND
        elif self.mode == Px4Mode.TAKEOFF:
            landed = M.MAV_LANDED_STATE_TAKEOFF
        elif self.mode == Px4Mode.LAND or (self.mode == Px4Mode.RETURN and self.flight.rtl_phase == "land"):
            landed = M.MAV_LANDED_STATE_LANDING if self.taken_off else M.MAV_LANDED_STATE_ON_GROUND
        else:
            landed = M.MAV_LANDED_STATE_IN_AIR if self.taken_off else M.MAV_LANDED_STATE_ON_GROUND
        return M.MAVLink_extended_sys_state_message(M.MAV_VTOL_STATE_UNDEFINED, landed)

    def _home_position(self, t: float) -> Any:
        lat, lon, alt = self.home.lat_deg, self.home.lon_deg, self.home.alt_m
        h = _T @ self.p_home_W
        return mavlink.MAVLink_home_position_message(
            int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)), h[0], h[1], h[2],
            [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, int(t * 1e6),
        )

    def _autopilot_version(self, t: float) -> Any:
        M = mavlink
        caps = (
            M.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
            | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
            | M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
            | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
        )
        version = (1 << 24) | (16 << 16) | (0 << 8) | 255  # v1.16.0 release
        uid = int.from_bytes(b"DPFAKE", "big")
        return M.MAVLink_autopilot_version_message(
            caps, version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, uid,
        )


# --------------------------------------------------------------------------- helpers


def _as_int(x: float) -> int:
    """A MAVLink float parameter as an integer; NaN (unset) is -1."""
    return int(round(x)) if math.isfinite(x) else -1


def _yaw_of(R_WB: NDArray[np.float64]) -> float:
    R = np.asarray(R_WB)
    return float(math.atan2(R[1, 0], R[0, 0]))


# type-mask bits of POSITION_TARGET_TYPEMASK
_POS_BITS = (1, 2, 4)
_VEL_BITS = (8, 16, 32)
_ACC_BITS = (64, 128, 256)
_YAW_IGNORE = 1024
_YAW_RATE_IGNORE = 2048


def _masked(values: tuple[float, float, float], bits: tuple[int, int, int], mask: int) -> NDArray[np.float64]:
    return np.array([math.nan if mask & b else float(v) for v, b in zip(values, bits)])


def _setpoint_from_ned(msg: Any, state: Any) -> Setpoint | None:
    """SET_POSITION_TARGET_LOCAL_NED -> a Setpoint in F_W, type_mask honoured.

    Returns None for what PX4 ignores: unsupported frames and setpoints that control
    neither position, velocity nor acceleration.
    """
    M = mavlink
    mask = int(msg.type_mask)
    p = _masked((msg.x, msg.y, msg.z), _POS_BITS, mask)
    v = _masked((msg.vx, msg.vy, msg.vz), _VEL_BITS, mask)
    a = _masked((msg.afx, msg.afy, msg.afz), _ACC_BITS, mask)
    if mask & 512:  # FORCE_SET: PX4 does not take force setpoints
        a[:] = math.nan
    if np.isnan(p).all() and np.isnan(v).all() and np.isnan(a).all():
        return None
    yaw_ned = math.nan if mask & _YAW_IGNORE else float(msg.yaw)
    yaw_rate_ned = math.nan if mask & _YAW_RATE_IGNORE else float(msg.yaw_rate)
    frame = int(msg.coordinate_frame)
    R_WB = np.asarray(state.R_WB)
    if frame == M.MAV_FRAME_LOCAL_NED:
        pass
    elif frame in (M.MAV_FRAME_LOCAL_OFFSET_NED, M.MAV_FRAME_BODY_NED, M.MAV_FRAME_BODY_OFFSET_NED):
        if frame in (M.MAV_FRAME_BODY_NED, M.MAV_FRAME_BODY_OFFSET_NED):
            # body frames are yaw-aligned NED frames: rotate by the heading
            psi = -_yaw_of(R_WB)  # NED yaw
            c, s = math.cos(psi), math.sin(psi)
            Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
            p, v, a = Rz @ p, Rz @ v, Rz @ a
        p = p + _T @ np.asarray(state.p_W, dtype=float)  # positions are offsets here
    else:
        return None
    return Setpoint(
        p_W=_T @ p,
        v_W=_T @ v,
        a_W=_T @ a,
        yaw_rad=-yaw_ned if math.isfinite(yaw_ned) else math.nan,
        yaw_rate_rad_s=-yaw_rate_ned if math.isfinite(yaw_rate_ned) else math.nan,
    )
