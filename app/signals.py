"""SIGTERM ended as Ctrl-C is: what a job scheduler's stop, ``timeout`` or ``kill`` sends.

Without it the process dies at once: a sweep leaves its worker processes running,
and ``depthpilot run`` leaves the built-in simulator (its own session) flying on.
"""

from __future__ import annotations

import asyncio
import contextlib
import signal
import threading
from typing import Any, Iterator

__all__ = ["raise_interrupt", "sigterm_as_interrupt", "sigterm_cancels", "sigterm_ignored"]


def raise_interrupt(signum: int, frame: Any) -> None:
    """A signal handler that raises KeyboardInterrupt, as SIGINT's default does."""
    raise KeyboardInterrupt


@contextlib.contextmanager
def _sigterm(handler: Any) -> Iterator[None]:
    if threading.current_thread() is not threading.main_thread():
        yield  # (signal handlers belong to the main thread)
        return
    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        # (None: a handler not set from Python, which cannot be put back; the default)
        signal.signal(signal.SIGTERM, signal.SIG_DFL if previous is None else previous)


def sigterm_as_interrupt() -> contextlib.AbstractContextManager[None]:
    """Within the body, SIGTERM raises KeyboardInterrupt; the handler before is put back after."""
    return _sigterm(raise_interrupt)


def sigterm_ignored() -> contextlib.AbstractContextManager[None]:
    """Within the body SIGTERM is ignored: clean-up that must finish (it is bounded), then the handler before."""
    return _sigterm(signal.SIG_IGN)


def sigterm_cancels(task: "asyncio.Task[Any]") -> contextlib.AbstractContextManager[None]:
    """Within the body (in ``task``'s running loop), SIGTERM is asyncio's Ctrl-C.

    The first cancels ``task`` (it makes its own orderly stop), any later one raises
    KeyboardInterrupt, as a second Ctrl-C does. The handler is a plain signal handler,
    not the loop's: a closing loop resets the signals it handled to their defaults,
    which would leave the clean-up after it open to SIGTERM's immediate kill.
    """
    loop = asyncio.get_running_loop()
    count = 0

    def handler(signum: int, frame: Any) -> None:
        nonlocal count
        count += 1
        if count > 1 or task.done():
            raise KeyboardInterrupt
        loop.call_soon_threadsafe(task.cancel)

    return _sigterm(handler)
