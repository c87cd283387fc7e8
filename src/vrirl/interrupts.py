"""Ctrl-C held over a span that must not be cut: the one mechanism for it."""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager

__all__ = ["Terminated", "interrupts_held", "terminate_as_interrupt"]

# The signals held: Ctrl-C, and the polite kill that `kill`, `timeout`, systemd and batch
# schedulers send first.
_HELD = (signal.SIGINT, signal.SIGTERM)


class Terminated(KeyboardInterrupt):
    """A SIGTERM answered as Ctrl-C is (``terminate_as_interrupt``): the same clean-up
    (temporaries removed, workers stopped, the lock released), its own exit status."""


def terminate_as_interrupt() -> None:
    """Answer SIGTERM by raising ``Terminated`` in the main thread, as SIGINT raises
    ``KeyboardInterrupt``: without it the process ends at once, between two renames of a
    report's files too, with their temporaries and its lock left behind. For the console
    script alone: a library does not take over its host's signals."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _raise_terminated)


def _raise_terminated(signum: int, _frame: object) -> None:
    # One is answered: a second (schedulers send several) would cut the clean-up short,
    # in a ``finally`` or an exit handler, with a traceback.
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    raise Terminated


@contextmanager
def interrupts_held(mask: bool = False) -> Iterator[None]:
    """Hold a Ctrl-C (SIGINT) or a SIGTERM that arrives inside the block until it ends,
    then answer it as the handler in place before would have (Python's default for
    SIGINT: ``KeyboardInterrupt``; for SIGTERM: the process ends, or ``Terminated`` under
    ``terminate_as_interrupt``).

    Used where an interrupt between two steps would leave a state no one can use: between
    the renames of a report's files (``vrirl.report.atomic_group``), or between starting a
    worker process and recording it (``vrirl.experiments.jigsaws``). With ``mask`` SIGINT
    is also blocked in this thread's signal mask, which a process started inside the
    block inherits (it then finds the signal pending, to ignore or answer); SIGTERM is
    not, since ending a worker is what it is for. Only in the main thread, where Python
    runs signal handlers; a kill that cannot be caught (SIGKILL) is not held.
    """
    previous = {sig: signal.getsignal(sig) for sig in _HELD}
    masked = mask and hasattr(signal, "pthread_sigmask")  # signal masks are POSIX's
    if threading.current_thread() is not threading.main_thread() or None in previous.values():
        yield
        return
    caught: list[int] = []
    for sig in _HELD:
        signal.signal(sig, lambda signum, _frame: caught.append(signum))
    if masked:
        signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        if masked:
            signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})  # a pending one: now
        for sig in _HELD:
            signal.signal(sig, previous[sig])
    for sig in _HELD:
        if sig not in caught:
            continue
        if callable(previous[sig]):
            previous[sig](sig, None)
        elif previous[sig] == signal.SIG_DFL:
            signal.raise_signal(sig)
