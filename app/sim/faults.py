"""Fault injection for the simulator's MAVLink link and its autopilot.

Faults are what a real vehicle meets and a ground test rarely shows: a lossy radio,
a slow link, a link that drops out for a while, an autopilot that refuses to arm,
a GPS that goes away. They are configured once, from the command line
(``--fault loss=0.2 --fault cut=5:2``) or from a YAML file (``--faults FILE``), and
applied by :class:`LinkFaults` to every datagram and by the fake PX4 to its checks.

Times are seconds since the simulator booted (its monotonic clock at start).

YAML form (every key optional)::

    loss_fraction: 0.2          # each datagram, each direction, dropped with this probability
    latency_s: 0.05             # added one-way delay, each direction
    link_cuts:                  # nothing passes in either direction during each window
      - {at_s: 12.0, duration_s: 2.0}
    arming_denied: true         # every arm request is TEMPORARILY_REJECTED
    gps_losses:                 # no fix, GPS unhealthy, no global position
      - {at_s: 20.0, duration_s: 5.0}
    battery_drops:              # from at_s on the battery reports at most this fraction
      - {at_s: 30.0, fraction: 0.15}
    takeovers:                  # a pilot (RC switch, ground station) selects a mode
      - {at_s: 25.0, mode: posctl}
    depth_losses:               # the camera publishes nothing during each window
      - {at_s: 15.0, duration_s: 1.0}
    seed: 0                     # seed of the loss draws

Command-line form (repeatable ``--fault``): ``loss=F``, ``latency=S``,
``cut=AT:DURATION``, ``arming-denied``, ``gps-loss=AT:DURATION``,
``battery=FRACTION@AT``, ``takeover=MODE@AT``, ``depth-loss=AT:DURATION``, ``seed=N``.
"""

from __future__ import annotations

import heapq
import itertools
import random
from pathlib import Path
from typing import Annotated, Iterable, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from app.config import _validate, load_yaml  # one YAML loader, with file:line errors
from app.errors import ConfigError, UsageError

__all__ = ["TimeWindow", "BatteryDrop", "Takeover", "FaultConfig", "LinkFaults", "load_faults", "parse_fault_args"]

#: modes a pilot may select in a takeover (the fake flies the manual ones as a
#: position hold: a pilot with centred sticks)
TAKEOVER_MODES = ("hold", "posctl", "altctl", "land", "return")


class TimeWindow(BaseModel):
    """A period ``[at_s, at_s + duration_s)`` of simulator time, seconds."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    at_s: Annotated[float, Field(ge=0)]
    duration_s: Annotated[float, Field(gt=0)]

    def contains(self, t_s: float) -> bool:
        return self.at_s <= t_s < self.at_s + self.duration_s


class BatteryDrop(BaseModel):
    """From ``at_s`` on, the battery reports at most ``fraction`` remaining (0-1)."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    at_s: Annotated[float, Field(ge=0)]
    fraction: Annotated[float, Field(ge=0, le=1)]


class Takeover(BaseModel):
    """At ``at_s`` a pilot selects ``mode`` (one of TAKEOVER_MODES)."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    at_s: Annotated[float, Field(ge=0)]
    mode: Literal["hold", "posctl", "altctl", "land", "return"]


class FaultConfig(BaseModel):
    """The faults the simulator injects; the default injects none."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    loss_fraction: Annotated[float, Field(ge=0, lt=1)] = 0.0
    latency_s: Annotated[float, Field(ge=0, le=5)] = 0.0
    link_cuts: tuple[TimeWindow, ...] = ()
    arming_denied: bool = False
    gps_losses: tuple[TimeWindow, ...] = ()
    battery_drops: tuple[BatteryDrop, ...] = ()
    takeovers: tuple[Takeover, ...] = ()
    depth_losses: tuple[TimeWindow, ...] = ()
    seed: int = 0

    def battery_cap(self, t_s: float) -> float:
        """The most the battery may report at ``t_s``, fraction 0-1 (1: no drop)."""
        caps = [d.fraction for d in self.battery_drops if t_s >= d.at_s]
        return min(caps) if caps else 1.0

    def depth_lost(self, t_s: float) -> bool:
        """True while the camera is silenced at simulator time ``t_s``."""
        return any(w.contains(t_s) for w in self.depth_losses)

    def link_cut(self, t_s: float) -> bool:
        """True while a link cut is active at simulator time ``t_s``."""
        return any(w.contains(t_s) for w in self.link_cuts)

    def gps_lost(self, t_s: float) -> bool:
        """True while a GPS loss is active at simulator time ``t_s``."""
        return any(w.contains(t_s) for w in self.gps_losses)

    @property
    def any(self) -> bool:
        return self != FaultConfig()


def load_faults(path: str | Path) -> FaultConfig:
    """Load a fault file (the keys of :class:`FaultConfig`); errors name file and line."""
    path = Path(path)
    data, lines = load_yaml(path)
    if data is None:
        return FaultConfig()
    if not isinstance(data, dict):
        raise ConfigError("a fault file must be a mapping of keys", str(path), 1)
    return _validate(FaultConfig, data, lines)


def _window(text: str, what: str) -> dict[str, float]:
    at, sep, dur = text.partition(":")
    try:
        if not sep:
            raise ValueError
        return {"at_s": float(at), "duration_s": float(dur)}
    except ValueError:
        raise UsageError(f"--fault {what}=AT:DURATION wants two numbers in seconds, got {text!r}") from None


def parse_fault_args(items: Iterable[str], base: FaultConfig | None = None) -> FaultConfig:
    """Apply ``--fault`` items (see the module doc) on top of ``base``.

    Raises
    ------
    UsageError
        An unknown fault name or a malformed value.
    """
    data = (base or FaultConfig()).model_dump()
    cuts = list(data["link_cuts"])
    gps = list(data["gps_losses"])
    drops = list(data["battery_drops"])
    takeovers = list(data["takeovers"])
    depth = list(data["depth_losses"])
    for item in items:
        name, _, value = item.partition("=")
        name = name.strip().replace("_", "-")
        try:
            if name == "loss":
                data["loss_fraction"] = float(value)
            elif name == "latency":
                data["latency_s"] = float(value)
            elif name == "cut":
                cuts.append(_window(value, name))
            elif name == "gps-loss":
                gps.append(_window(value, name))
            elif name == "depth-loss":
                depth.append(_window(value, name))
            elif name == "battery":
                frac, sep, at = value.partition("@")
                if not sep:
                    raise UsageError(f"--fault {item!r}: battery=FRACTION@AT, e.g. battery=0.15@20")
                drops.append({"at_s": float(at), "fraction": float(frac)})
            elif name == "takeover":
                mode, sep, at = value.partition("@")
                if not sep or mode not in TAKEOVER_MODES:
                    raise UsageError(
                        f"--fault {item!r}: takeover=MODE@AT with MODE one of {', '.join(TAKEOVER_MODES)}"
                    )
                takeovers.append({"at_s": float(at), "mode": mode})
            elif name == "arming-denied":
                data["arming_denied"] = value.strip().lower() not in ("0", "false", "no", "off")
            elif name == "seed":
                data["seed"] = int(value)
            else:
                raise UsageError(
                    f"--fault {item!r}: unknown fault (loss=F, latency=S, cut=AT:DUR,"
                    " arming-denied, gps-loss=AT:DUR, battery=F@AT, takeover=MODE@AT,"
                    " depth-loss=AT:DUR, seed=N)"
                )
        except ValueError:
            raise UsageError(f"--fault {item!r}: not a number") from None
    data["link_cuts"] = cuts
    data["gps_losses"] = gps
    data["battery_drops"] = drops
    data["takeovers"] = takeovers
    data["depth_losses"] = depth
    try:
        return FaultConfig.model_validate(data)
    except ValidationError as err:
        first = err.errors(include_url=False)[0]
        field = ".".join(str(part) for part in first["loc"])
        raise UsageError(f"--fault: {field}: {first['msg']}") from None


class LinkFaults:
    """Loss, latency and cuts applied to datagrams of one link, both directions.

    A datagram offered at ``t_s`` is dropped with probability ``loss_fraction``, or
    while a cut is active; otherwise it is released ``latency_s`` later (order kept).
    A datagram still in flight when a cut starts is lost too, as on a real radio.
    """

    def __init__(self, cfg: FaultConfig) -> None:
        self.cfg = cfg
        self._rng = random.Random(cfg.seed)
        self._queue: list[tuple[float, int, str, bytes]] = []
        self._order = itertools.count()
        self.dropped = {"out": 0, "in": 0}
        self.passed = {"out": 0, "in": 0}

    def offer(self, direction: str, data: bytes, t_s: float) -> list[bytes]:
        """Offer one datagram; return the datagrams of this direction due now.

        Parameters
        ----------
        direction : {"out", "in"}
        data : bytes
        t_s : float
            Simulator time, seconds.
        """
        if self.cfg.link_cut(t_s) or (
            self.cfg.loss_fraction > 0 and self._rng.random() < self.cfg.loss_fraction
        ):
            self.dropped[direction] += 1
            return self.due(direction, t_s)
        if self.cfg.latency_s <= 0:
            self.passed[direction] += 1
            return [data]
        heapq.heappush(self._queue, (t_s + self.cfg.latency_s, next(self._order), direction, data))
        return self.due(direction, t_s)

    def due(self, direction: str, t_s: float) -> list[bytes]:
        """Datagrams of ``direction`` whose added latency has elapsed at ``t_s``."""
        out: list[bytes] = []
        keep: list[tuple[float, int, str, bytes]] = []
        while self._queue and self._queue[0][0] <= t_s:
            item = heapq.heappop(self._queue)
            if item[2] != direction:
                keep.append(item)
            elif self.cfg.link_cut(t_s):
                self.dropped[direction] += 1
            else:
                self.passed[direction] += 1
                out.append(item[3])
        for item in keep:
            heapq.heappush(self._queue, item)
        return out
