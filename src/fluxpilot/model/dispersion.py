"""Dispersion coefficients: the EPA ISC3 (Pasquill-Gifford) curves of the six stability classes.

``sigma_z = a (x/1000)^b`` with ``(a, b)`` from the last bin whose lower edge is strictly below
the downwind distance ``x`` (m), capped at 5000 m for classes A-C; ``sigma_y = 465.11628
(x/1000) tan(theta)``, ``theta = 0.017453293 (c - d ln(x/1000))`` radians, with the
coefficients of the authors' implementation (:data:`STABILITY_CLASSES`).
The names of the classes are configuration vocabulary (:mod:`fluxpilot.config.stability`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fluxpilot.config.stability import STABILITY_LETTERS, STABILITY_NAMES

__all__ = ["STABILITY_CLASSES", "StabilityClass", "check_stability", "dispersion_sigmas",
           "sigmas"]


@dataclass(frozen=True)
class StabilityClass:
    """ISC3 dispersion parameters of one Pasquill-Gifford stability class.

    ``sigma_z = a * (x/1000)**b`` with ``(a, b)`` from the last bin whose lower edge is strictly
    below the downwind distance ``x`` (m); ``sigma_y = 465.11628 (x/1000) tan(theta)`` with
    ``theta = 0.017453293 (c - d ln(x/1000))`` radians.
    """

    number: int
    sz_edges_m: tuple[float, ...]
    a: tuple[float, ...]
    b: tuple[float, ...]
    c: float
    d: float
    sz_cap_m: float | None  # classes A-C cap sigma_z at 5000 m

    @property
    def letter(self) -> str:
        return STABILITY_LETTERS[self.number]

    @property
    def name(self) -> str:
        return STABILITY_NAMES[self.number]


STABILITY_CLASSES: dict[int, StabilityClass] = {
    1: StabilityClass(
        1,
        (0, 100, 150, 200, 250, 300, 400, 500),
        (122.800, 158.080, 170.220, 179.520, 217.410, 258.89, 346.75, 453.85),
        (0.94470, 1.05420, 1.09320, 1.12620, 1.26440, 1.40940, 1.7283, 2.1166),
        24.1670, 2.5334, 5000.0),
    2: StabilityClass(
        2,
        (0, 200, 400),
        (90.673, 98.483, 109.3),
        (0.93198, 0.98332, 1.09710),
        18.3330, 1.8096, 5000.0),
    3: StabilityClass(
        3,
        (0,), (61.141,), (0.91465,),
        12.5, 1.0857, 5000.0),
    4: StabilityClass(
        4,
        (0, 300, 1000, 3000, 10000, 30000),
        (34.459, 32.093, 32.093, 33.504, 36.650, 44.053),
        (0.86974, 0.81066, 0.64403, 0.60486, 0.56589, 0.51179),
        8.3330, 0.72382, None),
    5: StabilityClass(
        5,
        (0, 100, 300, 1000, 2000, 4000, 10000, 20000, 40000),
        (24.26, 23.331, 21.628, 21.628, 22.534, 24.703, 26.970, 35.420, 47.618),
        (0.83660, 0.81956, 0.75660, 0.63077, 0.57154, 0.50527, 0.46713, 0.37615, 0.29592),
        6.25, 0.54287, None),
    6: StabilityClass(
        6,
        (0, 200, 700, 1000, 2000, 3000, 7000, 15000, 30000, 60000),
        (15.209, 14.457, 13.953, 13.953, 14.823, 16.187, 17.836, 22.651, 27.074, 34.219),
        (0.81558, 0.78407, 0.68465, 0.63227, 0.54503, 0.46490, 0.41507, 0.32681, 0.27436,
         0.21716),
        4.1667, 0.36191, None),
}


def check_stability(stability) -> StabilityClass:
    """The class of an int 1-6 (numpy ints too); anything else is a ``ValueError``."""
    if isinstance(stability, (bool, np.bool_)) or not isinstance(stability, (int, np.integer)):
        raise ValueError(f"`stability` must be an int 1-6, got {stability!r}")
    if int(stability) not in STABILITY_CLASSES:
        raise ValueError(f"`stability` must be an int 1-6, got {stability!r}")
    return STABILITY_CLASSES[int(stability)]


def sigmas(x: np.ndarray, cls: StabilityClass) -> tuple[np.ndarray, np.ndarray]:
    """``(sigma_y, sigma_z)`` (m) at downwind distances ``x`` > 0 (m); no checks."""
    edges = np.asarray(cls.sz_edges_m, dtype=float)
    # number of lower edges strictly below x, minus one: the "last bin whose edge is < x"
    idx = np.searchsorted(edges, x, side="left") - 1
    idx = np.clip(idx, 0, len(edges) - 1)
    a = np.asarray(cls.a)[idx]
    b = np.asarray(cls.b)[idx]
    xkm = x / 1000.0
    sz = a * xkm**b
    if cls.sz_cap_m is not None:
        sz = np.minimum(sz, cls.sz_cap_m)
    theta = 0.017453293 * (cls.c - cls.d * np.log(xkm))
    sy = 465.11628 * xkm * np.tan(theta)
    return sy, sz


def dispersion_sigmas(downwind_m, stability: int) -> tuple[np.ndarray, np.ndarray]:
    """ISC3 dispersion coefficients ``(sigma_y, sigma_z)`` in m.

    Parameters
    ----------
    downwind_m : array_like
        Downwind distance from the source (m), > 0.
    stability : int
        Pasquill-Gifford class 1 (A, very unstable) to 6 (F, very stable).

    Returns
    -------
    sigma_y, sigma_z : ndarray
        Crosswind and vertical standard deviations of the plume (m), shaped like ``downwind_m``.

    Examples
    --------
    >>> sy, sz = dispersion_sigmas(500.0, 4)   # textbook neutral case
    >>> round(float(sy), 1), round(float(sz), 1)
    (36.1, 18.3)
    """
    cls = check_stability(stability)
    x = np.asarray(downwind_m, dtype=float)
    if np.any(~(x > 0)):
        raise ValueError("`downwind_m` must be > 0 everywhere")
    return sigmas(x, cls)
