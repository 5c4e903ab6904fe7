"""SIGTERM ended as Ctrl-C is: what a job scheduler's stop, ``timeout`` or ``kill`` sends.

Without it the process dies at once: a sweep leaves its worker processes running,
and ``depthpilot run`` leaves the built-in simulator (its own session) flying on.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from typing import Any, Iterator

__all__ = ["raise_interrupt", "sigterm_as_interrupt"]


def raise_interrupt(signum: int, frame: Any) -> None:
    """A signal handler that raises KeyboardInterrupt, as SIGINT's default does."""
    raise KeyboardInterrupt


@contextlib.contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """Within the body, SIGTERM raises KeyboardInterrupt; the handler before is put back after.

    Signal handlers belong to the main thread: elsewhere the body runs unchanged.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, raise_interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)
