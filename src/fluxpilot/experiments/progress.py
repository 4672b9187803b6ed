"""Progress reporting for long work: a bar on a terminal, a line every few seconds elsewhere."""

from __future__ import annotations

import contextlib
import os
import shutil
import sys
import threading
import time
from typing import TextIO

__all__ = ["FIRST_BATCH_NOTE", "FIRST_RUN_NOTE", "Progress", "ReportingPolicy",
           "format_duration", "format_rate", "terminal_columns", "timings_line", "working_note"]

FIRST_BATCH_NOTE = ("the first batch is still running (on a first run after an install, the "
                    "numerical kernels compile in it: a minute or two)")
"""A long command's ``waiting`` note (:class:`Progress`)."""

FIRST_RUN_NOTE = ("still working (on a first run after an install, the numerical kernels "
                  "compile first: a minute or two)")
"""The note of a command that has no bar (:func:`working_note`)."""

WAITING_NOTE_S = 5.0
"""Seconds (or the bar's ``delay``, where longer) after which a bar given ``waiting`` says so
if no unit of work has been reported yet."""


def terminal_columns(stream: TextIO, fallback: int = 80) -> int:
    """The width of the terminal ``stream`` draws on: ``COLUMNS`` where set (as
    ``shutil.get_terminal_size`` reads it), else the stream's own terminal's, else
    ``fallback``. The bar is drawn on stderr, and ``shutil`` measures stdout's: with stdout
    redirected (``--json > out.json``) it had been 80 columns on a 40-column terminal, and
    every redraw wrapped."""
    try:
        columns = int(os.environ.get("COLUMNS", ""))
    except ValueError:
        columns = 0
    if columns > 0:
        return columns
    try:
        columns = os.get_terminal_size(stream.fileno()).columns
    except (AttributeError, OSError, ValueError):   # no descriptor (StringIO), not a terminal
        return shutil.get_terminal_size((fallback, 24)).columns
    # a pseudo-terminal with no size set reports 0 (script, some containers): the bar had
    # been cut to one character; shutil takes 0 as unknown too
    return columns if columns > 0 else fallback


def format_duration(seconds: float) -> str:
    """``75 -> '1:15'``, ``3725 -> '1:02:05'``."""
    if seconds != seconds or seconds == float("inf"):
        return "?"
    s = int(round(seconds))
    h, rem = divmod(s, 3600)
    m, s = divmod(rem, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"


def format_rate(rate: float) -> str:
    """A rate for a progress line: ``?`` when unknown (NaN), whole numbers from 10 (and 0),
    two significant digits below (an evaluation's rows, a sweep's cells: seconds each).

    >>> format_rate(float("nan")), format_rate(8328.4), format_rate(4.53), format_rate(0.0)
    ('?', '8,328', '4.5', '0')
    """
    return ("?" if rate != rate else f"{rate:,.0f}" if rate >= 10 or rate == 0
            else f"{rate:.2g}")


def timings_line(started: str, finished: str, timings_s: dict, reused=()) -> str:
    """The first line of a study's report: when it ran and where the time went.

    ``timings_s`` holds ``total``, ``evaluate``, ``figures`` and one ``train_<name>`` per
    training, in seconds; ``reused``: the names of the trainings kept from an earlier run
    (their time is not in the total, and is said so).
    """
    t = timings_s
    kept = set(reused)
    return (f"Run {started} to {finished}; total wall time **{format_duration(t['total'])}** "
            f"({t['total']:.0f} s: training "
            + ", ".join(f"{k.removeprefix('train_')} "
                        + ("kept from an earlier run" if k.removeprefix("train_") in kept
                           else f"{v:.0f} s")
                        for k, v in t.items() if k.startswith("train_"))
            + f", evaluation {t['evaluate']:.0f} s, figures {t['figures']:.0f} s).")


class Progress:
    """Report progress of ``total`` units of work on ``stream`` (stderr by default).

    On a terminal, a bar redrawn at most every 0.2 s with count, rate and ETA, never wider
    than the terminal (:func:`terminal_columns`: the bar shrinks, then the extra fields
    go, so that a narrow window never wraps it into a cascade); off a terminal (CI, logs) or
    on one with ``TERM=dumb`` (no cursor control), one plain line every ``interval`` seconds
    and at the end. Extra fields (epsilon, mean
    reward, ...) are passed to :meth:`update` as keywords and printed as ``key value``.
    With ``delay`` nothing is printed until the work has run that many seconds (work whose
    length is not known beforehand shows a bar only when it is long). With ``waiting``, that
    text is printed once, after :data:`WAITING_NOTE_S` (or ``delay``) seconds, where no
    :meth:`update` has come by then: a first run compiles the kernels inside the first unit
    of work, and a survey's evaluation had sat silent for over 100 s.
    """

    def __init__(self, total: int, *, desc: str, unit: str = "it", stream: TextIO | None = None,
                 interval: float | None = None, start: int = 0, enabled: bool = True,
                 delay: float = 0.0, waiting: str | None = None):
        self.total = max(int(total), 1)
        self.desc = desc
        self.unit = unit
        self.stream = sys.stderr if stream is None else stream
        self.enabled = enabled
        try:
            self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        except (OSError, ValueError):  # a closed stream
            self.tty = False
        if os.environ.get("TERM", "") == "dumb":
            self.tty = False
        self.interval = interval if interval is not None else (0.2 if self.tty else 5.0)
        self.start_count = int(start)
        self.delay = float(delay)
        self.t0 = time.perf_counter()
        self.last = -float("inf")
        self.done = int(start)
        self._first: tuple[float, int] | None = None   # (time, count) of the first update
        self._open = False
        self._lock = threading.RLock()         # the waiting note's thread writes too
        self._timer = None
        if enabled and waiting:
            self._timer = threading.Timer(max(self.delay, WAITING_NOTE_S), self._waiting,
                                          args=(waiting,))
            self._timer.daemon = True
            self._timer.start()

    def _waiting(self, note: str) -> None:
        """Print ``note`` where no update has come yet (the timer's thread)."""
        with self._lock:
            if self._first is not None or not self.enabled or self._timer is None:
                return
            # a whole line, on a terminal too (cut to its width, it had lost its reason):
            # the bar then begins below it
            self._write(f"{self.desc}: {note}\n")

    def rate(self, now: float | None = None) -> float:
        """Units per second since the first update: the time before it (imports, loading
        the compiled kernels, the first batch's set-up) is not the work's pace, and counted
        in it made the first ETAs several times too long. Until a later update (or when the
        work is done at the first) it is the rate since the start; NaN when none can be told.
        """
        now = time.perf_counter() if now is None else now
        if self._first is not None and self.done > self._first[1] and now > self._first[0]:
            return (self.done - self._first[1]) / (now - self._first[0])
        if self._first is not None and self.done < self.total:
            return float("nan")               # one update: its pace is not known yet
        dt = now - self.t0
        return (self.done - self.start_count) / dt if dt > 0 else 0.0

    def _line(self, fields: dict, now: float) -> str:
        rate = self.rate(now)
        eta = (self.total - self.done) / rate if rate > 0 else float("inf")
        pct = 100.0 * self.done / self.total
        extra = "".join(f"  {k} {v}" for k, v in fields.items())
        counts = f"{self.done:,}/{self.total:,} {self.unit}"
        timing = f"{format_rate(rate)} {self.unit}/s  ETA {format_duration(eta)}"
        if self.tty:
            return "\r" + self._fit(pct, counts, timing, extra) + "\x1b[K"
        return f"{self.desc}: {counts} ({pct:.0f}%), {timing}{extra}\n"

    def _fit(self, pct: float, counts: str, timing: str, extra: str) -> str:
        """The bar's line in at most the terminal's width - 1 columns: the bar shrinks (to 8)
        or goes first; then the count (the percentage says as much), then the extra fields,
        then the timing, then the count."""
        columns = terminal_columns(self.stream) - 1
        tails = (f" {pct:5.1f}% {counts}  {timing}{extra}", f" {pct:5.1f}%  {timing}{extra}",
                 f" {pct:5.1f}% {counts}  {timing}", f" {pct:5.1f}% {counts}", f" {pct:5.1f}%")
        if not extra:
            tails = tails[2:]
        for tail in tails:
            width = min(24, columns - len(self.desc) - len(tail) - 3)
            if width >= 8:
                fill = int(width * self.done / self.total)
                return f"{self.desc} |{'#' * fill}{'-' * (width - fill)}|{tail}"
            if len(self.desc) + len(tail) <= columns:
                return f"{self.desc}{tail}"
        return f"{self.desc}{tails[-1]}"[:max(columns, 1)]

    def update(self, done: int, **fields) -> None:
        """Record that ``done`` units are complete (absolute count) and maybe print."""
        self.done = int(done)
        if not self.enabled:
            return
        now = time.perf_counter()
        if self._first is None:
            self._first = (now, self.done)
        if now - self.t0 < self.delay:
            return
        if now - self.last >= self.interval or self.done >= self.total:
            self.last = now
            self._write(self._line(fields, now))
            self._open = self.tty

    def close(self, message: str | None = None) -> None:
        """End the bar's line; print ``message`` if given."""
        with self._lock:
            if self._timer is not None:
                self._timer.cancel()
                self._timer = None
            if not self.enabled:
                return
            if self._open:
                self._write("\n")
                self._open = False
            if message:
                self._write(message + "\n")

    def _write(self, text: str) -> None:
        """Write to the stream; where it cannot take it (a pipe whose reader left, a full
        disk), the bar goes quiet and the work goes on: a progress line is never worth the
        training it reports on (a broken pipe had stopped one midway)."""
        with self._lock:
            try:
                self.stream.write(text)
                self.stream.flush()
            except (OSError, ValueError, AttributeError):
                self.enabled = False


@contextlib.contextmanager
def working_note(desc: str, *, stream: TextIO | None = None, enabled: bool = True):
    """Say once on a terminal, after :data:`WAITING_NOTE_S` seconds, that ``desc`` is still
    at the work inside, if it is (:data:`FIRST_RUN_NOTE`); nothing otherwise.

    For a command with no bar: on a first run after an install, ``infer`` of a source at an
    unknown cell sat silent for over a minute while its kernels compiled. Only on a
    terminal: off one, a script that reads the command's warnings on stderr gets no more
    lines than before.
    """
    stream = sys.stderr if stream is None else stream
    try:
        tty = bool(stream.isatty()) and os.environ.get("TERM", "") != "dumb"
    except (AttributeError, OSError, ValueError):
        tty = False
    bar = Progress(1, desc=desc, stream=stream, enabled=enabled and tty,
                   waiting=FIRST_RUN_NOTE)
    try:
        yield
    finally:
        bar.close()


class ReportingPolicy:
    """A policy that advances a :class:`Progress` by one step each time it acts.

    Evaluation steps every batch of flights through ``act`` once per observation, so a bar
    of ``ceil(flights / batch) * (observations - 1)`` steps follows a long evaluation without
    a hook inside it. Everything else is the wrapped policy's.
    """

    def __init__(self, policy, progress: Progress):
        self._policy = policy
        self._progress = progress
        self._steps = 0

    def __getattr__(self, name):
        return getattr(self._policy, name)

    def reset(self, starts, mask=None):
        # a policy may take the starts alone (as callers without a mask call it)
        if mask is None:
            return self._policy.reset(starts)
        return self._policy.reset(starts, mask)

    def act(self, observation, action_mask, rng):
        actions = self._policy.act(observation, action_mask, rng)
        self._steps += 1
        self._progress.update(self._steps)
        return actions
