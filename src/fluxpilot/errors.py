"""Domain errors.

Every error a user can cause by bad input derives from :class:`FluxpilotError`; the command line
prints its message and exits with status 2, without a traceback. Programming errors (a wrong
array shape passed by code) stay ordinary ``ValueError``/``TypeError``.
"""

from __future__ import annotations


class FluxpilotError(Exception):
    """Base class of the errors caused by user input (files, flags, values)."""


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
        if self.key:
            return f"{where}{self.key} = {self.value!r} is not allowed: {self.allowed}"
        return f"{where}{self.allowed}"

    def located(self, file: str, line: int | None) -> "ScenarioError":
        """Return a copy of this error that names the file and line it came from."""
        return ScenarioError(self.key, self.value, self.allowed, file=file, line=line)


class InputFileError(FluxpilotError, ValueError):
    """A data file (flight log, run folder, output path) cannot be used.

    The message names the file, the line or column where it could be located, the value and
    what is allowed.
    """
