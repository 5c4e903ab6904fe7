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
    seed: 0                     # seed of the loss draws

Command-line form (repeatable ``--fault``): ``loss=F``, ``latency=S``,
``cut=AT:DURATION``, ``arming-denied``, ``gps-loss=AT:DURATION``, ``seed=N``.
"""

from __future__ import annotations

import heapq
import itertools
import random
from pathlib import Path
from typing import Annotated, Iterable

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from app.config import _validate, load_yaml  # one YAML loader, with file:line errors
from app.errors import ConfigError, UsageError

__all__ = ["TimeWindow", "FaultConfig", "LinkFaults", "load_faults", "parse_fault_args"]


class TimeWindow(BaseModel):
    """A period ``[at_s, at_s + duration_s)`` of simulator time, seconds."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    at_s: Annotated[float, Field(ge=0)]
    duration_s: Annotated[float, Field(gt=0)]

    def contains(self, t_s: float) -> bool:
        return self.at_s <= t_s < self.at_s + self.duration_s


class FaultConfig(BaseModel):
    """The faults the simulator injects; the default injects none."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    loss_fraction: Annotated[float, Field(ge=0, lt=1)] = 0.0
    latency_s: Annotated[float, Field(ge=0, le=5)] = 0.0
    link_cuts: tuple[TimeWindow, ...] = ()
    arming_denied: bool = False
    gps_losses: tuple[TimeWindow, ...] = ()
    seed: int = 0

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
            elif name == "arming-denied":
                data["arming_denied"] = value.strip().lower() not in ("0", "false", "no", "off")
            elif name == "seed":
                data["seed"] = int(value)
            else:
                raise UsageError(
                    f"--fault {item!r}: unknown fault (loss=F, latency=S, cut=AT:DUR,"
                    " arming-denied, gps-loss=AT:DUR, seed=N)"
                )
        except ValueError:
            raise UsageError(f"--fault {item!r}: not a number") from None
    data["link_cuts"] = cuts
    data["gps_losses"] = gps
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
