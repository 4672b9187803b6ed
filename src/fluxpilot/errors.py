"""Domain errors.

Every error a user can cause by bad input derives from :class:`FluxpilotError`; the command line
prints its message and exits with status 2, without a traceback. Programming errors (a wrong
array shape passed by code) stay ordinary ``ValueError``/``TypeError``.
"""

from __future__ import annotations

import datetime
import json
import math
import numbers
import re

MAX_QUOTED = 200
"""Characters of a bad value that an error message quotes at most."""


def quote(value: object) -> str:
    """``repr(value)`` on one line, cut to :data:`MAX_QUOTED` characters.

    Examples
    --------
    >>> quote("x" * 500)[-20:]
    'xxxxx... (502 chars)'
    >>> quote(10 ** 5000)
    '<an integer of 5001 digits>'
    """
    if isinstance(value, int) and not isinstance(value, bool) and abs(value) >= 10 ** 300:
        return f"<an integer of {len(str(abs(value))) if abs(value) < 10 ** 4000 else _digits(value)} digits>"
    return _cut(repr(value))


def _cut(text: str) -> str:
    return text if len(text) <= MAX_QUOTED else text[:MAX_QUOTED - 20] + f"... ({len(text)} chars)"


def toml_quote(value: object) -> str:
    """``value`` as a TOML file writes it, on one line, cut as :func:`quote` cuts: what a
    message about a scenario or sweep file quotes (``true``, not ``True``; a date as
    written, not ``datetime.date(1979, 5, 27)``; ``[1.5, 0]``, not a tuple); what TOML
    cannot write, as :func:`quote` gives it.

    Examples
    --------
    >>> print(toml_quote([True, "B", 1.5, (1, 2)]), toml_quote({"uniform": [1.0, 6.0]}))
    [true, "B", 1.5, [1, 2]] { uniform = [1.0, 6.0] }
    >>> print(toml_quote(datetime.date(1979, 5, 27)), toml_quote(float("-inf")))
    1979-05-27 -inf
    """
    def key(k) -> str:           # bare where TOML allows it, else quoted as typed
        k = str(k)
        return k if re.fullmatch(r"[A-Za-z0-9_-]+", k) else json.dumps(k, ensure_ascii=False)

    def text(v) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, int) and abs(v) < 10 ** 300:
            return str(v)
        if isinstance(v, float):
            return repr(v) if math.isfinite(v) else str(v)
        if isinstance(v, str):
            return json.dumps(v, ensure_ascii=False)
        if isinstance(v, (datetime.date, datetime.time)):
            return v.isoformat()
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(text(x) for x in v) + "]"
        if isinstance(v, dict):
            return "{ " + ", ".join(f"{key(k)} = {text(x)}" for k, x in v.items()) + " }"
        return quote(v)
    return _cut(text(value))


def is_number(value: object) -> bool:
    """Whether ``value`` is a number as TOML and JSON write one: an int or a float, not a bool
    (``True`` is an ``int`` to Python, but ``flights = true`` is not a count).

    Examples
    --------
    >>> is_number(3), is_number(2.5), is_number(True), is_number("3")
    (True, True, False, False)

    numpy's scalars are numbers too (``numpy.int64(5)``, from Python: ``numbers.Real``).
    """
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def check_count(value: object, name: str, lo: int = 1) -> int:
    """``value`` as an int where it is a whole number >= ``lo`` (numpy's ints too), else a
    ValueError naming ``name``: ``int()`` had turned a 2.7 into 2 flights, or 2.5 ES-MDA
    iterations into 2, without a word.

    Examples
    --------
    >>> check_count(3, "flights")
    3
    >>> check_count(2.5, "iterations")
    Traceback (most recent call last):
    ...
    ValueError: `iterations` must be an integer >= 1, got 2.5
    """
    if (isinstance(value, (bool, float)) or not isinstance(value, numbers.Integral)
            or value < lo):
        raise ValueError(f"`{name}` must be an integer >= {lo}, got {quote(value)}")
    return int(value)


def _digits(value: int) -> int:
    # str() refuses integers over 4300 digits; count them from the bit length instead
    n = abs(value)
    d = int(n.bit_length() * 0.30102999566398) + 1
    return d if n >= 10 ** (d - 1) else d - 1


def printable(text: str) -> str:
    """``text`` if it is printable on one line, else its escaped form (newlines as \\n)."""
    text = str(text)
    return text if text.isprintable() else text.encode("unicode_escape").decode("ascii")


def _rebuilt(cls, args: tuple, attributes: dict) -> BaseException:
    """The exception of ``cls`` that :func:`reduce_exception` took apart."""
    exc = cls.__new__(cls, *args)
    exc.args = args
    exc.__dict__.update(attributes)
    return exc


def reduce_exception(exc: BaseException):
    """``__reduce__`` of an exception whose ``__init__`` takes other arguments than its
    ``args`` (its message): pickle's default calls ``cls(*args)``, which fails there, and
    a process pool whose worker raised one broke (``BrokenProcessPool``) or hung instead of
    handing the error back. It is rebuilt without ``__init__``, its attributes as they were.
    A class whose ``__init__`` is the built-in one keeps pickle's default (``cls(*args)``):
    ``MemoryError.__new__`` refuses to make a subclass's instance (``MemoryBudgetError``).

    Examples
    --------
    >>> import pickle
    >>> e = pickle.loads(pickle.dumps(ScenarioError("flight.observations", 0, "1 to 10000")))
    >>> e.key, e.value, str(e)
    ('flight.observations', 0, 'flight.observations = 0 is not allowed: 1 to 10000')
    """
    cls = type(exc)
    if all("__init__" not in k.__dict__ for k in cls.__mro__
           if k.__module__.startswith("fluxpilot")):
        return cls, exc.args, dict(exc.__dict__)
    return _rebuilt, (cls, exc.args, dict(exc.__dict__))


def out_of_memory(exc: BaseException) -> MemoryError | None:
    """The ``MemoryError`` that ``exc`` is or carries: a compiled (numba) kernel's failed
    allocation comes out as a ``SystemError`` ("returned a result with an exception set")
    caused by it. None for any other exception."""
    if isinstance(exc, MemoryError):
        return exc
    if isinstance(exc, SystemError) and isinstance(exc.__cause__, MemoryError):
        return exc.__cause__
    return None


class FluxpilotError(Exception):
    """Base class of the errors caused by user input (files, flags, values)."""

    __reduce__ = reduce_exception


class FluxpilotWarning(UserWarning):
    """A warning fluxpilot gives about the user's input (a scenario's near-calm wind, an
    inflation that spends the observations more than once), raised with ``warnings.warn``
    from the library; the command line prints it as one of its own warnings, without a
    category name (a registered reward's own ``UserWarning`` keeps one)."""


class ContractError(FluxpilotError, ValueError):
    """A registered reward or a policy returned what its contract does not allow (a shape,
    a type): the user's code is at fault, and the message names the reward or policy.
    ``of`` says what broke it: ``"reward"`` or ``"actions"`` (a policy's, or a caller's of
    ``step``)."""

    def __init__(self, message: str, of: str = "reward"):
        super().__init__(message)
        self.of = of


class PolicyTypeError(ContractError, TypeError):
    """A registered policy's factory built something that is not a Policy."""

    def __init__(self, message: str):
        super().__init__(message, of="policy")


class PrecisionError(FluxpilotError, ValueError):
    """Numbers the exact posteriors cannot compute in double precision: the data's signal is
    so large against the noise, or a candidate so weak against the data, that the result
    would be wrong; the message says what in the input makes it so."""


class ScenarioError(FluxpilotError, ValueError):
    """A scenario value or file is not allowed.

    Parameters
    ----------
    key : str
        Dotted key, e.g. ``"weather.wind_speed_m_s"``.
    value : object
        The offending value (``None`` when the key is missing or the file is unreadable).
    allowed : str
        What is allowed, in words.
    file : str, optional
        Path of the scenario file, when the value came from one.
    line : int, optional
        1-based line of the key in that file, when it could be located.
    """

    def __init__(self, key: str, value: object, allowed: str, *, file: str | None = None,
                 line: int | None = None):
        self.key = key
        self.value = value
        self.allowed = allowed
        self.file = file
        self.line = line
        super().__init__(self._message())

    def _message(self) -> str:
        where = ""
        if self.file is not None:
            where = f"{self.file}"
            if self.line is not None:
                where += f", line {self.line}"
            where += ": "
        # a key that is no plain dotted name is quoted: "wind_speed_m_s " (a space) had read
        # as the key it resembles
        key = (self.key if re.fullmatch(r"[\w\-\[\]]+(\.[\w\-\[\]]+)*", self.key, re.ASCII)
               else repr(self.key))
        if self.key and self.value is None:     # a key not given: no value to quote
            return f"{where}{printable(key)} is not set: {printable(self.allowed)}"
        if self.key:
            # a value from a file as the file spells it; from code or a flag, as Python does
            shown = toml_quote(self.value) if self.file is not None else quote(self.value)
            return (f"{where}{printable(key)} = {printable(shown)} is not allowed: "
                    f"{printable(self.allowed)}")
        return f"{where}{printable(self.allowed)}"

    def located(self, file: str, line: int | None) -> "ScenarioError":
        """Return a copy of this error that names the file and line it came from."""
        return ScenarioError(self.key, self.value, self.allowed, file=file, line=line)


class InputFileError(FluxpilotError, ValueError):
    """A data file (flight log, run folder, output path) cannot be used.

    The message names the file, the line or column where it could be located, the value and
    what is allowed.
    """
