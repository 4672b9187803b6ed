"""The vocabulary of atmospheric stability: Pasquill-Gifford classes 1-6 by number, letter or name.

The dispersion coefficients of each class are physics and live in
:mod:`fluxpilot.model.dispersion`; this is only what a user may write in a scenario.
"""

from __future__ import annotations

import math
import numbers

from fluxpilot.config.validation import fail

__all__ = ["STABILITY_LETTERS", "STABILITY_NAMES", "parse_stability", "stability_label"]

STABILITY_LETTERS = {1: "A", 2: "B", 3: "C", 4: "D", 5: "E", 6: "F"}
"""Letter of each class number."""
STABILITY_NAMES = {1: "very unstable", 2: "moderately unstable", 3: "slightly unstable",
                   4: "neutral", 5: "moderately stable", 6: "very stable"}
"""Name of each class number."""

_LOOKUP = {}
for _n in STABILITY_LETTERS:
    _LOOKUP[STABILITY_LETTERS[_n].lower()] = _n
    _LOOKUP[STABILITY_NAMES[_n]] = _n
    _LOOKUP[str(_n)] = _n
_ALLOWED = ("must be 1-6 or A-F (" + ", ".join(
    f"{STABILITY_LETTERS[n]} = {n} {STABILITY_NAMES[n]}" for n in STABILITY_LETTERS) + ")")


def parse_stability(value, key: str = "weather.stability") -> int:
    """Stability class as an int 1-6 from 1-6, ``"A"``-``"F"`` or a class name.

    Examples
    --------
    >>> parse_stability("B"), parse_stability(4), parse_stability("very stable")
    (2, 4, 6)
    """
    if isinstance(value, bool):
        fail(key, value, _ALLOWED)
    # numpy's integers and floats too; no float() of an int: 1e400 as int
    if isinstance(value, numbers.Integral) and int(value) in STABILITY_LETTERS:
        return int(value)
    if (isinstance(value, numbers.Real) and not isinstance(value, numbers.Integral)
            and math.isfinite(value) and float(value).is_integer()
            and int(value) in STABILITY_LETTERS):
        return int(value)
    # inner spaces collapsed, as a gas's name's are: "Very  Stable" had been refused with
    # a message that showed it as "Very Stable", the name it lists as allowed
    name = " ".join(value.split()).lower() if isinstance(value, str) else None
    if name in _LOOKUP:
        return _LOOKUP[name]
    fail(key, value, _ALLOWED)


def stability_label(number: int) -> str:
    """``2 -> 'B (moderately unstable)'``."""
    return f"{STABILITY_LETTERS[number]} ({STABILITY_NAMES[number]})"
