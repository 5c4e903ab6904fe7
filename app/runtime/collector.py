"""Python's cycle collector, kept out of the flight.

The collector's full pass visits every object the process tracks, with the
interpreter lock held, so nothing else in the process runs meanwhile: not the event
loop, not the streamer's thread. By the time a flight starts the process holds the
whole startup heap (numpy, scipy, MAVSDK, pydantic, the compiled loops): measured
on 2 cores, about 218 000 objects when the loops load from their cache and 406 000
on a fresh install, where numba has just compiled them and its compiler's objects
stay alive. A full pass then takes 130-145 ms and 300-330 ms, and 0.48 s in a
flight, where the streamer went that long without a setpoint and the loop watchdog
took offboard away.

:func:`freeze_heap`, called once when everything is built and before the flight,
collects once and then moves every object alive into the collector's permanent
generation (``gc.freeze``), which its passes never visit: a full pass then visits
only what was made since. Frozen objects are still freed when nothing refers to
them; only a cycle among them is never reclaimed. :class:`CollectorWatch` records
the passes of the flight, for the run's result.
"""

from __future__ import annotations

import gc
import time
from dataclasses import dataclass
from typing import Any, Callable

__all__ = ["CollectorWatch", "FrozenHeap", "freeze_heap"]


@dataclass(frozen=True)
class FrozenHeap:
    """What :func:`freeze_heap` did: the objects it froze, and its collection's cost."""

    frozen_objects: int
    collected: int  # unreachable objects the collection freed first
    collect_ms: float


def freeze_heap(clock: Callable[[], float] = time.perf_counter) -> FrozenHeap:
    """Collect every generation once, then freeze what is alive (see the module's text)."""
    t0 = clock()
    collected = gc.collect()
    gc.freeze()
    return FrozenHeap(gc.get_freeze_count(), int(collected), (clock() - t0) * 1e3)


class CollectorWatch:
    """The collector's passes while installed: how many of each generation, the longest.

    ``with CollectorWatch() as w: ...``, or :meth:`start` and :meth:`stop`; each pass
    costs the watch two calls of a few microseconds.
    """

    def __init__(self, clock: Callable[[], float] = time.perf_counter) -> None:
        self._clock = clock
        self._t0: float | None = None
        self.passes = [0, 0, 0]  # per generation
        self.longest_ms = [0.0, 0.0, 0.0]
        self.total_ms = 0.0
        self._installed = False

    def _callback(self, phase: str, info: dict[str, Any]) -> None:
        if phase == "start":
            self._t0 = self._clock()
            return
        if self._t0 is None:  # installed during a pass
            return
        ms = (self._clock() - self._t0) * 1e3
        self._t0 = None
        g = int(info["generation"])
        self.passes[g] += 1
        self.longest_ms[g] = max(self.longest_ms[g], ms)
        self.total_ms += ms

    def start(self) -> "CollectorWatch":
        if not self._installed:
            gc.callbacks.append(self._callback)
            self._installed = True
        return self

    def stop(self) -> None:
        if self._installed:
            gc.callbacks.remove(self._callback)
            self._installed = False

    def __enter__(self) -> "CollectorWatch":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def summary(self) -> dict[str, Any]:
        """For the run's result: passes per generation, the longest of each, the total."""
        return {
            "passes": list(self.passes),
            "longest_ms": [round(v, 3) for v in self.longest_ms],
            "total_ms": round(self.total_ms, 3),
        }
