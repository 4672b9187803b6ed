"""Values drawn afresh for every flight: the vocabulary of a varying scenario key.

A scenario key that may vary (the wind speed, its direction, the stability class) takes a
fixed value, as in the paper, or a distribution written as a one-key TOML table::

    wind_speed_m_s = { uniform = [2.0, 8.0] }       # m/s, every value equally likely
    wind_direction_deg = { normal = [320.0, 15.0] }  # degrees; circular (wrapped mod 360)
    stability = ["B", "C", "D"]                       # one of these, equally likely
    stability = { choice = ["B", "C"] }               # the same, written as a table

A ``normal`` of a non-circular key is truncated to the key's range (values outside are drawn
again), so at least :data:`MIN_NORMAL_MASS` of it must lie in that range. The draws
themselves are :func:`fluxpilot.model.weather.draw_weather`'s; this module only validates
and stores what the user wrote.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping

from fluxpilot.config.validation import Range, check_number, fail
from fluxpilot.errors import ScenarioError

__all__ = ["KINDS", "MIN_NORMAL_MASS", "Distribution", "normal_mass", "parse_distribution",
           "wrap_degrees"]


def _toml_scalar(v) -> str:
    return f'"{v}"' if isinstance(v, str) else repr(v)


def wrap_degrees(x):
    """Angles (degrees) onto [0, 360), as a float or an array like ``x``.

    ``x % 360`` alone gives 360.0 for a tiny negative ``x`` (the remainder rounds up), a
    direction that every check of [0, 360) refuses.

    >>> wrap_degrees(-1e-14), wrap_degrees(725.0)
    (0.0, 5.0)
    """
    import numpy as np

    r = np.mod(x, 360.0)
    if np.ndim(r):
        return np.where(r >= 360.0, 0.0, r)
    return 0.0 if r >= 360.0 else float(r)

KINDS = ("uniform", "normal", "choice")
"""The distributions a varying key may take."""
MIN_NORMAL_MASS = 0.01
"""Least probability a truncated normal must keep in its key's range (draws outside are
drawn again: with 1 % kept, 100 tries a value on average)."""


def normal_mass(mean: float, sd: float, lo: float, hi: float) -> float:
    """The probability a normal of ``mean`` and ``sd`` puts between ``lo`` and ``hi`` (either
    may be infinite).

    >>> round(normal_mass(0.0, 1.0, -1.0, 1.0), 4)
    0.6827
    """
    r = sd * math.sqrt(2.0)
    return 0.5 * (math.erf((hi - mean) / r) - math.erf((lo - mean) / r))


@dataclass(frozen=True)
class Distribution:
    """A distribution of one scenario key over flights.

    Attributes
    ----------
    kind : str
        ``"uniform"`` (params: low, high), ``"normal"`` (mean, sd) or ``"choice"`` (the values).
    params : tuple of float
    circular : bool
        Values live on a circle of 360 degrees (wind direction): draws are wrapped mod 360.
    """

    kind: str
    params: tuple
    circular: bool = False

    def to_toml(self) -> dict:
        """The one-key table this distribution was read from, e.g. ``{"uniform": [2.0, 8.0]}``."""
        return {self.kind: list(self.params)}

    @property
    def support(self) -> tuple[float, float]:
        """Smallest and largest value of the distribution itself (before wrapping a circular
        one): a normal's is unbounded, and the draws are then truncated to the key's
        declared range (:func:`~fluxpilot.model.weather.draw_weather`)."""
        if self.kind == "uniform":
            return self.params[0], self.params[1]
        if self.kind == "choice":
            return min(self.params), max(self.params)
        m, s = self.params
        return (-math.inf, math.inf) if not self.circular else (0.0, 360.0)


def parse_distribution(key: str, value, rule: Range, *, circular: bool = False,
                       parse_value=None) -> Distribution:
    """Validate a distribution written for ``key`` whose fixed values obey ``rule``.

    Parameters
    ----------
    key : str
        Dotted key, for messages.
    value : mapping or list
        ``{"uniform": [lo, hi]}``, ``{"normal": [mean, sd]}``, ``{"choice": [...]}`` or a
        plain list (a choice).
    rule : Range
        The range of one value of the key.
    circular : bool
        Degrees on a circle: a uniform range may cross north (``[300, 400]``, ``hi - lo <=
        360``), a normal's sd is at most 180.
    parse_value : callable, optional
        Turns one value of a choice into a number (e.g. stability letters into classes).

    Raises
    ------
    ScenarioError
        Naming the key, the value and what is allowed: an unknown kind, an empty or reversed
        range, values outside the key's range, an empty choice.
    """
    forms = ("{ uniform = [low, high] }, { normal = [mean, sd] }, { choice = [v1, v2, ...] } "
             "or a list of values")
    given = value       # what a message quotes: the list as written, not the choice made of it
    if isinstance(value, (list, tuple)):
        value = {"choice": list(value)}
    if not isinstance(value, Mapping) or len(value) != 1:
        fail(key, given, f"must be a number or a distribution: {forms}")
    (kind, params), = value.items()
    if kind not in KINDS:
        fail(key, given, f"unknown distribution {str(kind)[:40]!r}; write {forms}")
    if not isinstance(params, (list, tuple)):
        fail(key, given, f"{kind} takes a list: {forms}")
    check = parse_value or (lambda v, k: check_number(k, v, rule))
    if kind == "choice":
        if not params:
            fail(key, given, "an empty choice: give at least one value")
        vals = tuple(check(v, f"{key}.choice") for v in params)
        if len(set(vals)) == 1:
            # nothing varies, yet every command would treat the key as drawn per flight
            fail(key, given, f"a choice of one value only: write the fixed value, "
                             f"{key.rsplit('.', 1)[-1]} = {_toml_scalar(params[0])}")
        return Distribution("choice", vals, circular)
    if len(params) != 2:
        fail(key, given, f"{kind} takes two numbers: " + ("[low, high]" if kind == "uniform"
                                                           else "[mean, sd]"))
    a, b = (check_number(f"{key}.{kind}", v, Range()) for v in params)
    if kind == "uniform":
        if not a < b:
            # directions: a range across north is written past 360 (or below 0)
            across = (f"; a range of directions across north is written past 360: "
                      f"[{a:g}, {b + 360.0:g}] (or [{a - 360.0:g}, {b:g}])"
                      if circular and 0.0 <= b < a <= 360.0 else "")
            fail(key, given, f"an empty or reversed range: uniform needs low < high, got "
                 f"[{a:g}, {b:g}]{across}")
        if circular:
            if b - a > 360.0 or not -360.0 <= a <= 360.0:
                fail(key, given, "a range of directions spans at most 360 degrees, its low end "
                     "within -360 to 360 (draws are wrapped into [0, 360))")
        else:
            check_number(f"{key}.uniform", a, rule)
            check_number(f"{key}.uniform", b, rule)
        return Distribution("uniform", (a, b), circular)
    if not b > 0:
        fail(key, given, f"normal needs a standard deviation > 0, got {b:g}")
    if circular:
        if b > 180.0:
            fail(key, given, "a circular normal's sd is at most 180 degrees")
        return Distribution("normal", (wrap_degrees(a), b), circular)
    try:
        check_number(f"{key}.normal", a, rule)
    except ScenarioError as exc:     # say which of the two numbers it is
        fail(f"{key}.normal", a, f"a normal's mean (its first number) {exc.allowed}")
    # draws outside the key's range are drawn again; a normal that mostly falls outside would
    # take for ever (sd 1e12 m/s for a wind speed of at most 50)
    lo = -math.inf if rule.lo is None else rule.lo
    hi = math.inf if rule.hi is None else rule.hi
    inside = normal_mass(a, b, lo, hi)
    if inside < MIN_NORMAL_MASS:
        # digits enough to show it below the minimum (0.995% had read "only 1% ... at least 1%")
        digits = 2
        shown = f"{100 * inside:.2g}"
        while float(shown) >= 100 * MIN_NORMAL_MASS and digits < 15:
            digits += 1
            shown = f"{100 * inside:.{digits}g}"
        fail(key, given, f"only {shown}% of this normal lies in the key's range "
             f"({rule.describe().removeprefix('must be a number ')}), where draws are kept: "
             f"give an sd that keeps at least {100 * MIN_NORMAL_MASS:g}% in it")
    return Distribution("normal", (a, b), circular)
