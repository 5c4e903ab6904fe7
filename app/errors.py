"""The exception hierarchy of depthpilot.

Every error a user can cause or meet derives from :class:`DepthpilotError`; the CLI
prints ``depthpilot: <message>`` on one line and exits with the error's
``exit_code``. Library code raises these and never calls ``exit()``.
"""

from __future__ import annotations


class DepthpilotError(Exception):
    """Base of all depthpilot errors; ``str(err)`` is the user-facing message."""

    exit_code = 1


class ConfigError(DepthpilotError):
    """A config, mission or world file is unreadable or invalid.

    Parameters
    ----------
    message : str
        What is wrong, e.g. ``must be > t_safety_s``.
    path : str, optional
        The file.
    line : int, optional
        1-based line of the offending node, when known.
    field : str, optional
        Dotted path of the field, e.g. ``planner.t_h_s``.
    """

    exit_code = 2

    def __init__(
        self,
        message: str,
        path: str | None = None,
        line: int | None = None,
        field: str | None = None,
    ) -> None:
        self.message = message
        self.path = path
        self.line = line
        self.field = field
        where = ""
        if path is not None:
            where = path if line is None else f"{path}:{line}"
        head = " ".join(part for part in (where, field) if part)
        super().__init__(f"{head}: {message}" if head else message)


class UsageError(DepthpilotError):
    """A command line argument is invalid (bad URL, bad seed range, ...)."""

    exit_code = 2


class DepthFrameError(DepthpilotError):
    """A depth message or frame is malformed (size, dtype, header, values)."""


class PerceptionError(DepthpilotError):
    """A perception query is malformed (array shape, non-finite points, camera mismatch)."""


class PlanningError(DepthpilotError):
    """A planner was given invalid input (non-finite state, bad horizon, wrong goal)."""


class VehicleError(DepthpilotError):
    """The autopilot refused, timed out or misbehaved (connect, arm, offboard...)."""


class SetpointError(DepthpilotError):
    """A trajectory patch or setpoint handed to the streamer is invalid (NaN, times)."""


class FlightLogError(DepthpilotError):
    """A flight log cannot be written, or a run directory is missing or malformed."""


class MissionAborted(DepthpilotError):
    """The mission was aborted by the operator or a failsafe."""


class SimulationError(DepthpilotError):
    """A simulator query is malformed (e.g. a point that is not a 3-vector)."""


class OperatorError(DepthpilotError):
    """The operator's control socket: no server, no answer, a refused request or key."""
