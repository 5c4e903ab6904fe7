"""The flight log writer: ``run.json`` (header) + ``log.jsonl`` (one record a line).

The format (``depthpilot.flightlog.v1``) is documented in ``docs/flight_log.md``.
Every record is one JSON object on one line with at least ``"t_s"`` (seconds on the
run's clock, the clock of the trajectories and telemetry stamps) and ``"type"``.
Vectors are JSON arrays in F_W (x toward the goal, y left, z up), metres, m/s, m/s^2.

The writer is a plain synchronous object: :meth:`FlightLogWriter.append` formats a
record and hands it to a buffered file (a fixed 64 KiB buffer, flushed every
``flush_every`` records and on :meth:`close`), so its memory stays bounded however
long the flight. The asyncio supervisor calls it from its tasks; a call costs
microseconds (one ``json.dumps``).
"""

from __future__ import annotations

import json
import math
import threading
from enum import Enum
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from app.errors import FlightLogError

__all__ = ["FORMAT", "FlightLogWriter", "to_jsonable"]

FORMAT = "depthpilot.flightlog.v1"
HEADER_NAME = "run.json"
LOG_NAME = "log.jsonl"
_DIGITS = 5  # 10 micrometres / 10 microseconds: below every sensor's resolution


def to_jsonable(value: Any) -> Any:
    """Numpy arrays, scalars, Enums, dataclasses' fields ... to plain JSON values.

    Floats are rounded to 5 decimals; NaN and infinities become ``null`` (JSON has
    neither).
    """
    if isinstance(value, (str, bool)) or value is None:
        return value
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        f = float(value)
        return round(f, _DIGITS) if math.isfinite(f) else None
    if isinstance(value, np.ndarray):
        return to_jsonable(value.tolist())
    if isinstance(value, Mapping):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    if isinstance(value, Enum):
        return to_jsonable(value.value)
    if hasattr(value, "model_dump"):  # pydantic
        return to_jsonable(value.model_dump(mode="json"))
    if hasattr(value, "__dataclass_fields__"):
        return {k: to_jsonable(getattr(value, k)) for k in value.__dataclass_fields__}
    raise FlightLogError(f"cannot log a value of type {type(value).__name__}")


class FlightLogWriter:
    """Writes one run directory.

    Parameters
    ----------
    run_dir : str or Path
        Directory to create (parents too); if it exists it must be empty.
    header : Mapping
        What ``run.json`` records besides the format: by convention ``mission`` (the
        mission config as JSON), ``world`` (the world config), ``command`` (the command
        line) and anything else the caller wants to keep.
    flush_every : int
        Records between flushes to the OS.

    Records may come from several threads (the setpoint streamer has its own): each
    is written whole, under one lock.

    Raises
    ------
    FlightLogError
        The directory is not empty, is a file, or cannot be written.
    """

    def __init__(self, run_dir: str | Path, header: Mapping[str, Any], flush_every: int = 200) -> None:
        self.run_dir = Path(run_dir)
        if (self.run_dir / LOG_NAME).exists():
            raise FlightLogError(f"{self.run_dir}: already holds a flight log ({LOG_NAME})")
        if self.run_dir.exists() and not self.run_dir.is_dir():
            raise FlightLogError(f"{self.run_dir}: is a file, not a directory")
        try:
            held = self.run_dir.is_dir() and any(self.run_dir.iterdir())
        except OSError as err:
            raise self._cannot_write(err) from None
        if held:
            # a run writes run.json, log.jsonl and more: nothing already there is overwritten
            raise FlightLogError(f"{self.run_dir}: is not empty; a run directory must be new or empty")
        try:
            self.run_dir.mkdir(parents=True, exist_ok=True)
            head = {"format": FORMAT, **to_jsonable(dict(header))}
            (self.run_dir / HEADER_NAME).write_text(json.dumps(head, indent=2) + "\n", encoding="utf-8")
            self._file = open(self.run_dir / LOG_NAME, "w", encoding="utf-8", buffering=65536)
        except OSError as err:
            raise self._cannot_write(err) from None
        self.flush_every = max(1, int(flush_every))
        self._lock = threading.Lock()
        self.records = 0
        self._since_flush = 0
        self.closed = False

    # ------------------------------------------------------------- generic

    def append(self, type_: str, t_s: float, **fields: Any) -> None:
        """Write one record ``{"t_s": t_s, "type": type_, **fields}``.

        Raises
        ------
        FlightLogError
            The writer is closed, or a field cannot be represented in JSON.
        """
        rec = {"t_s": to_jsonable(float(t_s)), "type": str(type_)}
        for key, value in fields.items():
            rec[key] = to_jsonable(value)
        line = json.dumps(rec, separators=(",", ":")) + "\n"
        with self._lock:
            if self.closed:
                raise FlightLogError("flight log is closed")
            try:
                self._file.write(line)
                self.records += 1
                self._since_flush += 1
                if self._since_flush >= self.flush_every:
                    self._flush()
            except OSError as err:
                raise self._cannot_write(err) from None

    def flush(self) -> None:
        with self._lock:
            try:
                self._flush()
            except OSError as err:
                raise self._cannot_write(err) from None

    def _flush(self) -> None:
        if not self.closed:
            self._file.flush()
            self._since_flush = 0

    def close(self) -> None:
        """Flush and close; safe to call twice."""
        with self._lock:
            if not self.closed:
                try:
                    self._file.flush()
                finally:
                    self._file.close()
                    self.closed = True

    def _cannot_write(self, err: OSError) -> FlightLogError:
        return FlightLogError(f"{self.run_dir}: cannot write the flight log: {err.strerror}")

    def __enter__(self) -> "FlightLogWriter":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------- typed records

    def setpoint(self, t_s: float, p_W: Any, v_W: Any, a_W: Any, yaw_rad: float, source: str = "plan") -> None:
        """A setpoint as sent (``source``: ``plan``, ``brake`` or ``hold``)."""
        self.append("setpoint", t_s, p_W=p_W, v_W=v_W, a_W=a_W, yaw_rad=yaw_rad, source=source)

    def telemetry(self, state: Any) -> None:
        """A :class:`app.state.VehicleState` sample (stamped by its ``stamp_s``)."""
        self.append(
            "telemetry",
            state.stamp_s,
            p_W=state.p_W,
            v_W=state.v_W,
            yaw_rad=state.yaw_rad,
            armed=state.armed,
            flight_mode=state.flight_mode,
            landed_state=state.landed_state,
        )

    def depth(self, t_s: float, frame: Any) -> None:
        """A depth frame's arrival at ``t_s``: its stamp, sequence and pose (not its pixels)."""
        self.append("depth", t_s, stamp_s=frame.stamp_s, seq=frame.seq, p_WB_W=frame.p_WB_W)

    def trajectory(self, t_s: float, traj: Any, kind: str = "queued", **extra: Any) -> None:
        """A trajectory handed to the streamer (``kind``: ``queued``, ``patch``, ...)."""
        self.append(
            "trajectory",
            t_s,
            kind=kind,
            t0_s=float(traj.t_s[0]),
            dt_s=float(traj.t_s[1] - traj.t_s[0]) if len(traj) > 1 else 0.0,
            p_W=traj.p_W,
            **extra,
        )

    def collision_check(self, t_s: float, q_W: Any, result: str, **extra: Any) -> None:
        """A collision check of the planner: the point and P(q) (``free``, ``collision``, ``out_of_view``)."""
        self.append("collision_check", t_s, q_W=q_W, result=result, **extra)

    def mode_switch(self, t_s: float, source: str, target: str, **extra: Any) -> None:
        """A jump of the hybrid automaton (``extra``: the Lyapunov values, the reference)."""
        self.append("mode_switch", t_s, source=source, target=target, **extra)

    def event(self, t_s: float, kind: str, **data: Any) -> None:
        """Anything else: phase changes, detections, operator commands, failsafes."""
        self.append("event", t_s, kind=kind, data=data)
