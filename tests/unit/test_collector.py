"""The cycle collector kept out of the flight (app/runtime/collector.py)."""

from __future__ import annotations

import gc
import weakref
from collections.abc import Iterator

import pytest

from app.runtime.collector import CollectorWatch, freeze_heap


@pytest.fixture
def unfrozen() -> Iterator[None]:
    gc.unfreeze()
    yield
    gc.unfreeze()


class Node:
    def __init__(self) -> None:
        self.other: object = None


def _cycles(n: int) -> list[Node]:
    out = []
    for _ in range(n):
        a, b = Node(), Node()
        a.other, b.other = b, a
        out.append(a)
    return out


def test_freezing_leaves_a_full_pass_only_what_was_made_after(unfrozen: None) -> None:
    alive = _cycles(50_000)  # 100 000 objects a pass would visit, and their dicts
    _cycles(1_000)  # garbage: 1 000 unreachable cycles
    solo = Node()
    before = len(gc.get_objects())
    assert before > 100_000
    heap = freeze_heap()
    # the garbage was collected first, not frozen: 2 nodes a cycle
    assert heap.collected >= 2_000
    # every live node was frozen (objects freed by the collection's finalisers and
    # reference counts are not in its count, so the heap's total is not exact)
    assert heap.frozen_objects == gc.get_freeze_count() >= 100_000
    assert heap.collect_ms >= 0.0
    # a pass now visits what was made since, not the frozen nodes
    assert len(gc.get_objects()) < 1_000
    later = _cycles(10)
    tracked = {id(o) for o in gc.get_objects()}
    assert id(alive[0]) not in tracked and id(later[0]) in tracked
    # a frozen object outside a cycle is still freed by its reference count
    ref = weakref.ref(solo)
    del solo
    assert ref() is None


def test_the_watch_counts_each_generations_passes_while_installed() -> None:
    watch = CollectorWatch()
    with watch:
        assert watch._callback in gc.callbacks
        gc.collect(0)
        gc.collect(2)
        gc.collect(2)
    assert watch._callback not in gc.callbacks
    assert watch.passes[0] >= 1 and watch.passes[2] == 2
    assert watch.longest_ms[2] > 0.0
    assert watch.total_ms >= watch.longest_ms[2]
    # passes after it stopped are not counted
    gc.collect(2)
    assert watch.passes[2] == 2
    s = watch.summary()
    assert s["passes"] == watch.passes and len(s["longest_ms"]) == 3
    watch.stop()  # stopping twice is harmless
