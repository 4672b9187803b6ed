"""argparse value types shared by the command-line modules (one-line errors, exit status 2)."""

from __future__ import annotations

import argparse
import math
import re

__all__ = ["amsl_m", "decay", "flux", "flux_or_prior", "non_negative_int", "origin",
           "positive_float", "positive_int", "rotation", "seed", "stability"]


def _shown(text: str) -> str:
    """``text`` quoted for a message, at most about 80 characters."""
    return repr(text) if len(text) <= 80 else repr(text[:60]) + f"... ({len(text)} chars)"


def _integer(text: str) -> int:
    """An integer written with optional thousands separators: ``1,500,000`` or ``1_500_000``
    (the form ``--help`` prints). A separator must sit between groups of three digits."""
    t = text.strip()
    if "," in t and not re.fullmatch(r"[+-]?\d{1,3}(,\d{3})+", t):
        raise ValueError(t)
    if len(t) > 40:
        raise ValueError(t)
    return int(t.replace(",", "").replace("_", ""))


def positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {_shown(text)}") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {_shown(text)}")
    return v


def positive_int(text: str) -> int:
    """An integer >= 1; ``1,500,000`` and ``1_500_000`` are accepted.

    Examples
    --------
    >>> positive_int("1,500,000"), positive_int("1_500_000"), positive_int("42")
    (1500000, 1500000, 42)
    """
    try:
        v = _integer(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1 (e.g. 1500000 or "
                                         f"1,500,000), got {_shown(text)}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {_shown(text)}")
    return v


def non_negative_int(text: str) -> int:
    """An integer >= 0 (a count where 0 means none); separators as in :func:`positive_int`."""
    try:
        v = _integer(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {_shown(text)}") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {_shown(text)}")
    return v


def seed(text: str) -> int:
    try:
        v = _integer(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got "
                                         f"{_shown(text)}") from None
    if v < 0 or v >= 2**128:
        raise argparse.ArgumentTypeError(f"expected an integer from 0 to 2**128 - 1, got "
                                         f"{_shown(text)}")
    return v


def decay(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number in (0, 1], got "
                                         f"{_shown(text)}") from None
    if not 0 < v <= 1:
        raise argparse.ArgumentTypeError(f"expected a number in (0, 1], got {_shown(text)}")
    return v


def origin(text: str) -> tuple[float, float]:
    """``LAT,LON`` in WGS84 degrees: the grid's (0, 0) corner (latitude -89.9 to 89.9)."""
    parts = text.split(",")
    try:
        if len(parts) != 2:
            raise ValueError
        lat, lon = float(parts[0]), float(parts[1])
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected LAT,LON in degrees, e.g. 59.94,10.72, got "
                                         f"{text[:80]!r}") from None
    if not (math.isfinite(lat) and -89.9 <= lat <= 89.9):
        raise argparse.ArgumentTypeError(f"expected a latitude from -89.9 to 89.9 degrees, got "
                                         f"{parts[0][:40]!r}")
    if not (math.isfinite(lon) and -180 <= lon <= 180):
        raise argparse.ArgumentTypeError(f"expected a longitude from -180 to 180 degrees, got "
                                         f"{parts[1][:40]!r}")
    return lat, lon


def rotation(text: str) -> float:
    """Degrees clockwise from north, -360 to 360."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected degrees from -360 to 360, got "
                                         f"{text[:80]!r}") from None
    if not (math.isfinite(v) and -360 <= v <= 360):
        raise argparse.ArgumentTypeError(f"expected degrees from -360 to 360, got {text[:80]!r}")
    return v


def amsl_m(text: str) -> float:
    """Metres above mean sea level, -500 to 9000."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected metres above sea level, -500 to 9000, got "
                                         f"{text[:80]!r}") from None
    if not (math.isfinite(v) and -500 <= v <= 9000):
        raise argparse.ArgumentTypeError(f"expected metres above sea level, -500 to 9000, got "
                                         f"{text[:80]!r}")
    return v


def flux(text: str, *, prior: bool = False) -> float:
    """A true flux in mg m^-2 s^-1 within the range ``evaluation.flux`` allows (1e-6 to 1e9,
    what floating point can simulate; the plain ES-MDA update stops following the truth far
    sooner, which ``evaluate`` warns of, and overflows from about 1e5)."""
    from fluxpilot.config.scenario import TRUE_FLUX

    try:
        v = float(text)
    except ValueError:
        v = math.nan
    if not (math.isfinite(v) and TRUE_FLUX.lo <= v <= TRUE_FLUX.hi):
        raise argparse.ArgumentTypeError(f"expected a flux in mg m^-2 s^-1 from "
                                         f"{TRUE_FLUX.lo:g} to {TRUE_FLUX.hi:g}"
                                         f"{', or prior' if prior else ''}, got {_shown(text)}")
    return v


def flux_or_prior(text: str):
    """A flux (:func:`flux`), or ``prior``: drawn from the scenario's prior per flight."""
    if text.strip().lower() == "prior":
        return "prior"
    return flux(text, prior=True)


def stability(text: str) -> int:
    """A Pasquill-Gifford class, ``A``-``F`` (or a class name, or 1-6), as its number."""
    from fluxpilot.config.stability import STABILITY_LETTERS, STABILITY_NAMES, parse_stability
    from fluxpilot.errors import FluxpilotError

    try:
        return parse_stability(text, "--stability")
    except FluxpilotError:
        classes = ", ".join(f"{STABILITY_LETTERS[n]} = {n} {STABILITY_NAMES[n]}"
                            for n in STABILITY_LETTERS)
        raise argparse.ArgumentTypeError(f"expected a class A-F, 1-6 or its name ({classes}), "
                                         f"got {_shown(text)}") from None
