"""Interrupts that stop long work at a consistent point: SIGINT and SIGTERM as a flag.

Python turns SIGINT into a ``KeyboardInterrupt`` raised wherever the main thread happens to
be, which may be halfway through writing a checkpoint or inside the ``except`` block that
handles an earlier interrupt. While :func:`stop_on_signals` is active, SIGINT (Ctrl-C) and
SIGTERM (``kill``, a batch scheduler's time limit) only record that a stop was asked for;
the work asks :meth:`StopRequest.__bool__` at its own safe points (after each training batch,
after each evaluation row or step) and stops there, with its files consistent. The previous handlers
come back on exit.

A signal that the process inherited as ignored (``nohup``, a background job of a
non-interactive shell) stays ignored. Off the main thread, where Python cannot install
handlers, nothing is installed and the request is never set.
"""

from __future__ import annotations

import contextlib
import os
import signal
import threading
from typing import Iterator

from fluxpilot.files import defer_signal, signals_held_now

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

    def cancel_if_set(self) -> None:
        """Raise ``KeyboardInterrupt`` (:class:`Terminated` for SIGTERM) where a stop has
        come before the work began, so that the command ends before it changes anything: a
        Ctrl-C while ``train --force`` waited for its folder's lock had still had the
        finished run there removed, and an empty checkpoint written in its place."""
        if self.signum is not None:
            exc = Terminated if self.signum == signal.SIGTERM else KeyboardInterrupt
            raise exc("before it changed anything")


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
    handler.defers_held = True        # it only records: nothing to hold back

    with _handlers(handler, {s: lambda old: old is not signal.SIG_IGN for s in signals}):
        yield request


class Terminated(KeyboardInterrupt):
    """SIGTERM outside :func:`stop_on_signals`: handled where Ctrl-C is (exit status 143)."""


@contextlib.contextmanager
def interrupts_recorded(request: StopRequest | None = None) -> Iterator[StopRequest]:
    """Within the block SIGINT raises ``KeyboardInterrupt`` and SIGTERM :class:`Terminated`
    (instead of ending the process at once), and both are recorded in the request.

    The record matters because an interrupt can surface as another exception (raised inside
    a library, it may come out as that library's error). A caller that finds ``request`` set
    knows such an exception for what it is. Only handlers at their defaults, on the main
    thread, are replaced; the previous ones come back.

    A signal that lands while a module is being imported, inside llvmlite while numba
    compiles or loads a kernel, or while a temporary output file is being made
    (:func:`fluxpilot.files.signals_held_now`), is raised only once that is over: inside the
    import system the exception could be swallowed (a weakref callback of the module lock
    reports it as "Exception ignored" and the command goes on as if no signal had come) or
    leave a module half-initialised, inside llvmlite's callbacks from C it was swallowed the
    same way, or freeing the half-done compilation crashed the process, and a temporary file
    was left behind. Until then the signal is delivered again every ``RETRY_S`` seconds.
    """
    request = StopRequest() if request is None else request
    if threading.current_thread() is not threading.main_thread():
        yield request
        return

    def handler(signum, frame):
        request.set(signum)
        if signals_held_now():        # raised again as the block ends
            defer_signal(signum)
            return
        if _held_back(frame):
            _deliver_again(signum, active)
            return
        raise Terminated() if signum == signal.SIGTERM else KeyboardInterrupt()
    handler.defers_held = True        # fluxpilot.files._signals_held needs no recorder

    active = threading.Event()
    active.set()
    with _handlers(handler, {signal.SIGINT: lambda old: old is signal.default_int_handler,
                             signal.SIGTERM: lambda old: old is signal.SIG_DFL}):
        try:
            yield request
        finally:
            active.clear()


RETRY_S = 0.05
"""Seconds between deliveries of a signal that :func:`interrupts_recorded` holds back."""


_COMPILERS = ("llvmlite",)
"""Packages whose frames a signal must not raise in: numba compiling or loading a kernel
calls Python from C (llvmlite's ctypes callbacks), where an exception is reported as
"Exception ignored" and the command went on to exit 0, or freeing the half-built
compilation segfaulted (3 of 40 interrupts of a first ``evaluate`` went one of these ways;
0 of 40 held back here). numba's own frames are not held: a chain of compilations returns
to ours only after seconds (Ctrl-C took 4-7 s to stop a first run, against 0.2 s)."""


def _held_back(frame) -> bool:
    """Whether the interrupted ``frame`` runs inside an import (the import system's frames are
    the frozen ``importlib._bootstrap`` modules, also for an ``import`` statement) or inside
    llvmlite (:data:`_COMPILERS`)."""
    while frame is not None:
        if frame.f_code.co_filename.startswith("<frozen importlib"):
            return True
        if str(frame.f_globals.get("__name__", "")).partition(".")[0] in _COMPILERS:
            return True
        frame = frame.f_back
    return False


def _deliver_again(signum: int, active: threading.Event) -> None:
    """Send ``signum`` to this process after ``RETRY_S`` seconds if the block is still
    ``active`` (after it the signal is not ours to repeat). A handler installed meanwhile
    inside the block (:func:`stop_on_signals`'s) gets it."""
    def again():
        if active.is_set():
            os.kill(os.getpid(), signum)

    timer = threading.Timer(RETRY_S, again)
    timer.daemon = True
    timer.start()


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
