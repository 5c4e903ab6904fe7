"""The notice that ``depthpilot run`` gives while its first import compiles (app/launch.py)."""

from __future__ import annotations

import threading
import time

from app.launch import notice_if_slow


def test_a_slow_body_is_announced_once_and_a_fast_one_not_at_all() -> None:
    said: list[float] = []
    done = threading.Event()

    def say() -> None:
        said.append(time.monotonic())
        done.set()

    t0 = time.monotonic()
    with notice_if_slow(say, 0.05):
        assert done.wait(10.0)  # the body outlasts the delay: the notice comes during it
    assert len(said) == 1 and said[0] - t0 >= 0.05
    with notice_if_slow(say, 5.0):
        pass
    time.sleep(0.1)
    assert len(said) == 1  # cancelled with the body


def test_the_notice_is_cancelled_when_the_body_raises() -> None:
    said: list[int] = []
    try:
        with notice_if_slow(lambda: said.append(1), 0.2):
            raise ValueError("import failed")
    except ValueError:
        pass
    time.sleep(0.4)
    assert said == []
