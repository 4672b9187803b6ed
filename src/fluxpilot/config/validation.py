"""Declarative validation of the scenario's numbers.

A section of the scenario is a frozen dataclass whose numeric fields are declared with
:func:`number`, which records the key's physical range in the field's metadata;
:class:`Section` checks every such field once, when the section is built, and stores it as a
float (or an int). One rule, one message style::

    weather.wind_speed_m_s = -3.0 is not allowed: must be a number >= 0.1 and <= 50 (m/s)

The ranges are what the models can compute with (a cell of 1e300 m or a sensor noise of
1e-300 ppm passes no physical test and overflows later), not what is typical.
"""

from __future__ import annotations

import math
import re
import sys
from dataclasses import dataclass, field, fields
from typing import Mapping

from fluxpilot.errors import ScenarioError, is_number

__all__ = ["Range", "Section", "check_number", "check_registry_name", "check_replace", "fail",
           "field_range", "number", "registered_by_fluxpilot"]

_REGISTRY_NAME = re.compile(r"[a-z][a-z0-9_-]{0,63}")


def check_registry_name(kind: str, name: object) -> None:
    """Refuse (``ValueError``) a name a registry (rewards, policies) cannot hold: up to 64
    lower-case letters, digits, ``-`` or ``_``, starting with a letter, as ``--reward`` and
    ``--policy`` take them."""
    if not isinstance(name, str) or not _REGISTRY_NAME.fullmatch(name):
        raise ValueError(f"{kind} name {name!r} is not allowed: up to 64 lower-case letters, "
                         "digits, '-' or '_', starting with a letter")


def fail(key: str, value: object, allowed: str):
    """Raise the :class:`ScenarioError` of one bad key."""
    raise ScenarioError(key, value, allowed)


@dataclass(frozen=True)
class Range:
    """Allowed values of one number: ``lo <= v <= hi`` (or strict), optionally an integer."""

    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    integer: bool = False
    unit: str = ""
    note: str = ""
    """Said after the range in a refusal (the unit alone labels figures' axes)."""

    def describe(self) -> str:
        parts = []
        if self.lo is not None:
            parts.append(f"{'>' if self.lo_open else '>='} {_bound(self.lo)}")
        if self.hi is not None:
            parts.append(f"{'<' if self.hi_open else '<='} {_bound(self.hi)}")
        what = "an integer" if self.integer else "a number"
        return (f"must be {what} " + " and ".join(parts) if parts else f"must be {what}") + (
            f" ({self.unit}{'; ' + self.note if self.note else ''})" if self.unit
            else f" ({self.note})" if self.note else "")


def _bound(v: float) -> str:
    """A range's end as a refusal writes it: ``:g``, but a whole number of a million and
    more in full (``10,000,000``, not ``1e+07``: a count's ceiling read as a float).

    >>> _bound(150.0), _bound(0.1), _bound(10_000_000), _bound(1e300)
    ('150', '0.1', '10,000,000', '1e+300')
    """
    if 1e6 <= abs(v) < 1e16 and float(v).is_integer():
        return f"{int(v):,}"
    return f"{v:g}"


def check_number(key: str, value, rule: Range):
    """Validate one scalar against ``rule``; return it as float (or int for integers)."""
    if not is_number(value):
        fail(key, value, rule.describe())
    if isinstance(value, int) and not -2**63 <= value < 2**63:  # float() would overflow
        fail(key, value, rule.describe() + ", a 64-bit integer as TOML allows")
    if not math.isfinite(value):
        fail(key, value, rule.describe() + "; it must be finite")
    if rule.integer and not float(value).is_integer():
        fail(key, value, rule.describe())
    v = int(value) if rule.integer else float(value)
    if rule.lo is not None and (v <= rule.lo if rule.lo_open else v < rule.lo):
        fail(key, value, rule.describe())
    if rule.hi is not None and (v >= rule.hi if rule.hi_open else v > rule.hi):
        fail(key, value, rule.describe())
    return v


def number(default, *, lo=None, hi=None, lo_open=False, hi_open=False, integer=False,
           unit: str = "", optional: bool = False, varies: bool = False,
           circular: bool = False, note: str = ""):
    """A dataclass field holding a number of the given range (``None`` allowed if optional).

    ``varies``: the key may instead hold a distribution over flights
    (:mod:`fluxpilot.config.distributions`); ``circular``: its values are degrees on a circle;
    ``note``: said after the range when a value is refused.
    """
    rule = Range(lo, hi, lo_open, hi_open, integer, unit, note)
    return field(default=default, metadata={"range": rule, "optional": optional,
                                            "varies": varies, "circular": circular})


def field_range(section: type, name: str) -> Range:
    """The :class:`Range` that :func:`number` declared for field ``name`` of the table class
    ``section`` (``field_range(Evaluation, "flights").hi``): a bound said or checked elsewhere
    is the key's own."""
    return next(f for f in fields(section) if f.name == name).metadata["range"]


class Section:
    """Base of the scenario's tables: checks every :func:`number` field when built.

    Subclasses name their table in ``_table`` (e.g. ``"weather"``) and may add a
    ``_check(self)`` method for rules across fields; it runs after the numbers are checked.
    """

    _table = ""

    def __post_init__(self):
        # distributions build on this module's rules, so they are imported where used
        from fluxpilot.config.distributions import Distribution, parse_distribution

        for f in fields(self):
            rule = f.metadata.get("range")
            if rule is None:
                continue
            v = getattr(self, f.name)
            if v is None and f.metadata.get("optional"):
                continue
            key = f"{self._table}.{f.name}"
            if f.metadata.get("varies") and isinstance(v, (Mapping, list, tuple, Distribution)):
                # a Distribution built in Python is checked as its TOML form is (a speed
                # uniform on [-5, 3] had been flown, a normal far below 0.1 m/s hung)
                v = parse_distribution(key, v.to_toml() if isinstance(v, Distribution) else v,
                                       rule, circular=f.metadata.get("circular"))
                object.__setattr__(self, f.name, v)
                continue
            object.__setattr__(self, f.name, check_number(key, v, rule))
        self._check()

    def _check(self) -> None:
        """Rules across fields; nothing by default."""


def registered_by_fluxpilot(depth: int = 2) -> bool:
    """Whether the code ``depth`` frames up (a ``register_*`` call's caller) is fluxpilot's
    own: its registrations are the built-in names, which ``replace=True`` never replaces."""
    name = sys._getframe(depth).f_globals.get("__name__", "")
    return name == "fluxpilot" or name.startswith("fluxpilot.")


def check_replace(kind: str, name: str, own: bool, replace: bool) -> None:
    """Refuse (ValueError) to register ``name`` again unless ``replace``, and never over
    one of fluxpilot's own (``own``: fluxpilot registered it)."""
    if own:
        raise ValueError(f"{kind} {name!r} is one of fluxpilot's own: register yours under "
                         "another name")
    if not replace:
        raise ValueError(f"{kind} {name!r} is already registered: pass replace=True to "
                         "register it again (a notebook cell run again)")
