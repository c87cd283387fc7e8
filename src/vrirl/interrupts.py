"""Ctrl-C held over a span that must not be cut: the one mechanism for it."""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager

__all__ = ["interrupts_held"]


@contextmanager
def interrupts_held(mask: bool = False) -> Iterator[None]:
    """Hold a Ctrl-C (SIGINT) that arrives inside the block until it ends, then answer it
    as the handler in place before would have (Python's default: ``KeyboardInterrupt``).

    Used where an interrupt between two steps would leave a state no one can use: between
    the renames of a report's files (``vrirl.report.atomic_group``), or between starting a
    worker process and recording it (``vrirl.experiments.jigsaws``). With ``mask`` the
    signal is also blocked in this thread's signal mask, which a process started inside
    the block inherits (it then finds the signal pending, to ignore or answer). Only in
    the main thread, where Python runs signal handlers; a kill that cannot be caught
    (SIGKILL) is not held.
    """
    previous = signal.getsignal(signal.SIGINT)
    masked = mask and hasattr(signal, "pthread_sigmask")  # signal masks are POSIX's
    if threading.current_thread() is not threading.main_thread() or previous is None:
        yield
        return
    caught: list[int] = []
    signal.signal(signal.SIGINT, lambda signum, _frame: caught.append(signum))
    if masked:
        signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        if masked:
            signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})  # a pending one: now
        signal.signal(signal.SIGINT, previous)
    if caught:
        if callable(previous):
            previous(signal.SIGINT, None)
        elif previous == signal.SIG_DFL:
            signal.raise_signal(signal.SIGINT)
