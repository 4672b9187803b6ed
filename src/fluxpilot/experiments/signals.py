"""Interrupts that stop long work at a consistent point: SIGINT and SIGTERM as a flag.

Python turns SIGINT into a ``KeyboardInterrupt`` raised wherever the main thread happens to
be, which may be halfway through writing a checkpoint or inside the ``except`` block that
handles an earlier interrupt. While :func:`stop_on_signals` is active, SIGINT (Ctrl-C) and
SIGTERM (``kill``, a batch scheduler's time limit) only record that a stop was asked for;
the work asks :meth:`StopRequest.__bool__` at its own safe points (after each training batch,
after each evaluation row) and stops there, with its files consistent. The previous handlers
come back on exit.

A signal that the process inherited as ignored (``nohup``, a background job of a
non-interactive shell) stays ignored. Off the main thread, where Python cannot install
handlers, nothing is installed and the request is never set.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from typing import Iterator

__all__ = ["EXIT_STATUS", "StopRequest", "Terminated", "interrupts_recorded",
           "stop_on_signals"]

EXIT_STATUS = {signal.SIGINT: 130, signal.SIGTERM: 143}
"""Exit status of a command stopped by each signal: 128 + the signal number, as shells do."""


class StopRequest:
    """Whether (and by which signal) a stop was asked for; true once one arrived."""

    def __init__(self) -> None:
        self.signum: int | None = None

    def __bool__(self) -> bool:
        return self.signum is not None

    def __call__(self) -> bool:
        """The same as ``bool(self)``, for APIs that take a ``stop()`` callable."""
        return self.signum is not None

    @property
    def name(self) -> str:
        """``"SIGINT"``, ``"SIGTERM"`` or ``""``."""
        return "" if self.signum is None else signal.Signals(self.signum).name

    @property
    def exit_status(self) -> int:
        """130 for SIGINT, 143 for SIGTERM (0 when no signal arrived)."""
        return 0 if self.signum is None else EXIT_STATUS.get(self.signum, 128 + self.signum)

    def set(self, signum: int) -> None:
        """Record a stop request (the first signal wins)."""
        if self.signum is None:
            self.signum = int(signum)


@contextlib.contextmanager
def stop_on_signals(request: StopRequest | None = None,
                    signals: tuple[int, ...] = (signal.SIGINT, signal.SIGTERM)
                    ) -> Iterator[StopRequest]:
    """Within the block, the given signals set ``request`` instead of raising.

    Parameters
    ----------
    request : StopRequest, optional
        The request to set (a new one by default); nesting with the outer block's request
        keeps one flag for the whole command.
    signals : tuple of int
        Signal numbers to defer (SIGINT and SIGTERM).

    Examples
    --------
    >>> import os, signal
    >>> with stop_on_signals() as stop:
    ...     os.kill(os.getpid(), signal.SIGTERM)   # delivered, but only recorded
    ...     bool(stop), stop.name, stop.exit_status
    (True, 'SIGTERM', 143)
    """
    request = StopRequest() if request is None else request
    if threading.current_thread() is not threading.main_thread():
        yield request
        return

    def handler(signum, frame):
        request.set(signum)

    with _handlers(handler, {s: lambda old: old is not signal.SIG_IGN for s in signals}):
        yield request


class Terminated(KeyboardInterrupt):
    """SIGTERM outside :func:`stop_on_signals`: handled where Ctrl-C is (exit status 143)."""


@contextlib.contextmanager
def interrupts_recorded(request: StopRequest | None = None) -> Iterator[StopRequest]:
    """Within the block SIGINT raises ``KeyboardInterrupt`` and SIGTERM :class:`Terminated`
    (instead of ending the process at once), and both are recorded in the request.

    The record matters because an interrupt can surface as another exception: one that lands
    inside the import of a compiled module makes that import fail with ``ImportError``. A
    caller that finds ``request`` set knows such an exception for what it is. Only handlers
    at their defaults, on the main thread, are replaced; the previous ones come back.
    """
    request = StopRequest() if request is None else request
    if threading.current_thread() is not threading.main_thread():
        yield request
        return

    def handler(signum, frame):
        request.set(signum)
        raise Terminated() if signum == signal.SIGTERM else KeyboardInterrupt()

    with _handlers(handler, {signal.SIGINT: lambda old: old is signal.default_int_handler,
                             signal.SIGTERM: lambda old: old is signal.SIG_DFL}):
        yield request


@contextlib.contextmanager
def _handlers(handler, replace: dict) -> Iterator[None]:
    """Install ``handler`` for each signal whose current handler ``replace[signal]`` accepts,
    and put the previous ones back at the end (a handler installed from C, which Python
    sees as None, comes back as the default)."""
    previous = {}
    try:
        for s, accept in replace.items():
            old = signal.getsignal(s)
            if accept(old):
                previous[s] = signal.SIG_DFL if old is None else old
                signal.signal(s, handler)
        yield
    finally:
        for s, old in previous.items():
            signal.signal(s, old)
