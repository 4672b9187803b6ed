"""The exact posterior of one source at an unknown cell and its flux, batched over flights.

Design note. A flight's observations are ``c_i = b + k_i(s) phi + e_i``, ``e_i ~ N(0, R_i)``,
for a source of flux ``phi > 0`` (mg m^-2 s^-1) at candidate cell ``s`` with footprint
``k_i(s) >= 0`` (ppm per mg m^-2 s^-1). The log-likelihood of candidate ``c`` is a quadratic in
the flux, ``log L_c(phi) = S phi - I phi^2 / 2`` up to a constant that is the same for every
candidate, so per flight and candidate two running sums carry all the data::

    I[f, c] = sum_i k_i(c)^2 / R_i            (ppm per mg m^-2 s^-1)^2 / ppm^2
    S[f, c] = sum_i k_i(c) (c_i - b) / R_i    (ppm per mg m^-2 s^-1) / ppm

With the prior ``u = ln phi ~ N(mu0, s0^2)`` and location weights ``pi_c`` (uniform unless
given), everything follows from one-dimensional integrals over ``u`` per candidate::

    g_c(u) = -(u - mu0)^2 / (2 s0^2) + S e^u - I e^{2u} / 2     (log prior + log likelihood)
    Z_c    = int N(u; mu0, s0^2) L_c(e^u) du = int e^{g_c(u)} du / sqrt(2 pi s0^2)
    p_c    = pi_c Z_c / sum_d pi_d Z_d                           (location posterior)

and the conditional moments ``E[u | c]``, ``Var[u | c]``, ``E[phi | c]``, ``Var[phi | c]`` are
ratios of such integrals. The joint posterior over (cell, u) is ``pi_c p0(u) L_c(u) / Z`` with
``Z = sum_c pi_c Z_c``, hence (all in nats)::

    KL(post || prior) = E_post[log L_c(u)] - log Z
                      = sum_c p_c (S_c E[phi | c] - I_c E[phi^2 | c] / 2) - log Z
    H(c, u)           = E_post[-log pi_c] + E_post[-log p0(u)] - KL
    E_post[-log p0(u)] = ln(2 pi s0^2) / 2 + sum_c p_c (Var[u | c] + (E[u | c] - mu0)^2) / (2 s0^2)
    H(c, phi)         = H(c, u) + E_post[u]          (flux in mg m^-2 s^-1: the density of phi
                                                       is that of u divided by phi)
    H(c)              = -sum_c p_c ln p_c

``H(c, phi)`` reduces, for one known cell, to the differential entropy of the flux, which for a
lognormal is the paper's entropy reward ``m + ln(2 pi e s^2) / 2``.

Quadrature. Per (flight, candidate) the mode of ``g`` is found by a safeguarded Newton iteration
on ``g'``, then ``int e^g`` is an adaptive Gauss-Hermite rule centred there with the width of
the curvature, ``sigma = (-g''(u*))^{-1/2}``::

    int e^{g(u)} du ~= sqrt(2) sigma sum_j W_j e^{x_j^2} e^{g(u* + sqrt(2) sigma x_j)}

``g`` need not be concave. ``g''(u) = -1/s0^2 + S x - 2 I x^2`` (``x = e^u``) is a concave
quadratic in ``x``, so where ``S^2 > 8 I / s0^2`` there are two inflection points
``x_{-+} = (S -+ sqrt(S^2 - 8 I / s0^2)) / (4 I)``, ``g'`` is decreasing, increasing,
decreasing, and ``g`` has at most two modes: one left of ``u_-`` and one right of ``u_+``
(prior against data far above it). All stationary points lie in
``[min(mu0, ln(S/I)), max(mu0, ln(S/I))]`` for ``S > 0``, and in ``[mu0 - ln(1 + A), mu0]``,
``A = s0^2 (|S| e^{mu0} + I e^{2 mu0})``, for ``S <= 0`` (then ``g`` is concave): each mode
is bracketed on an interval where ``g'`` is monotone, and a Newton step leaving the bracket is
replaced by bisection. Where a second mode carries mass (``g`` there within 36 nats of its
maximum), an inflection point's ``g`` is within those 36 nats (a shoulder the Gaussian shape
would miss), or ``e^g`` departs from a Gaussian at 3 sigma by more than :data:`DELTA` nats,
the integral is instead the segment rule: :data:`SEGMENT_NODES`-point Gauss-Legendre on each
of at most 5 segments, split at the modes and inflection points, over the range where ``g``
is within 36 nats of its maximum (its ends found within a window of 30 to 50). ``I = 0`` (no
footprint yet) is the prior exactly, whatever ``S``; a footprint whose square would underflow
enters the sums as 0 (:func:`add_observation`, :data:`~fluxpilot.inference.exact.FOOTPRINT_FLOOR`),
so that ``I`` never loses what ``S`` keeps.

The node counts (:data:`NODES`, :data:`SEGMENT_NODES`) were chosen against brute-force
quadrature (``benchmarks/bench_location.py --accuracy``): see :func:`location_posterior`.
Where the data are negligible (a plume's far tail) a first-order series about the prior is
exact to double precision and replaces the quadrature (:func:`_series`: with
``Y = S phi - I phi^2 / 2`` the remainder of ``e^Y = 1 + Y + (Y^2 / 2) e^xi`` is at most
``e^{max Y}`` times the second-order terms, ``max Y = S^2 / 2I``, so a data mode far out in
the prior's tail, e.g. a footprint of 1e-80 that alone would put the flux at 1e30, still takes
the series: 20 % of the survey benchmark's candidates, against 9 % under the bound
``max Y < 1e-9`` it replaced); where the flux is
known to better than 1e-9 relatively (narrower than nodes can be placed in double precision),
the Laplace limit is used.

:func:`location_posterior` is the compiled kernel (parallel over chunks of flights);
:func:`location_posterior_reference` the same algorithm in plain numpy, vectorised over
flights and candidates, for tests and the benchmark. The flux marginal (a mixture over the
candidates) has its CDF, quantiles and CRPS in :func:`flux_cdf`, :func:`flux_quantiles` and
:func:`crps_location` (slower: for the end of flights), and :func:`predictive_moments` gives
the moments of a next observation.

Notation: the public API says ``info``, ``score``, ``prior_log_mean``, ``prior_log_sd``; the
kernels use ``I``, ``S``, ``mu0``, ``s0``, ``q = 1 / s0^2``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit, prange

from fluxpilot.errors import PrecisionError
from fluxpilot.inference.exact import usable_footprint
from fluxpilot.kernels.fastmath import exp_into

PRIOR_CONFLICT_SDS = 4.0
"""A source at an unknown cell: a flux further than this many prior sds of ln flux from the
prior median (odds of 3e-5 under the prior) is warned of, by ``infer`` for its posterior
median and by ``evaluate`` for the truth, since where the readings leave the location open
it is the flux prior that picks the cell: at a true flux of 1e6 under the survey prior (8.4
sds), ``infotaxis-hop`` hovered at its start for the whole flight, and the posterior gave
the wrong cell P 0.999."""

__all__ = [
    "PRIOR_CONFLICT_SDS",
    "LocationPosterior",
    "add_observation",
    "cell_integrals",
    "changed_cells",
    "crps_location",
    "flux_cdf",
    "flux_quantiles",
    "location_posterior",
    "location_posterior_reference",
    "predictive_moments",
    "RATIO_LIMIT",
    "SIGNAL_LIMIT",
]

NODES = 16
"""Default Gauss-Hermite nodes per candidate (chosen by measurement, see the module notes)."""
SEGMENT_NODES = 20
"""Default Gauss-Legendre nodes per segment of the segment rule (module notes)."""
DELTA = 1e-3
"""Largest |g(u* +- 3 sigma) - g(u*) + 9/2| (nats) for which Gauss-Hermite is used."""
_TAIL = 36.0                     # nats below the maximum where the segment rule's range ends,
_TAIL_IN, _TAIL_OUT = 30.0, 50.0 # within this window
_EDGE_IT = 30                    # Newton/bisection steps of an edge, at most
_MAXSEG = 5                      # segments of the segment rule, at most
_CHUNK = 16                      # flights per parallel work item
_MAXIT = 200                     # Newton/bisection iterations per mode, at most
_TOL = 1e-6                      # Newton stops when a step is below _TOL curvature widths
_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)

# what _cell writes into its result row
_R_LOGINT, _R_MU, _R_VU, _R_MX, _R_VX, _R_KL, _R_U1, _R_S1, _R_U2, _R_S2, _R_METHOD = range(11)
_NRES = 11                       # the rows' columns (the kernel's tuple has a 12th: ln z)
METHOD_PRIOR, METHOD_HERMITE, METHOD_SEGMENTS, METHOD_SERIES, METHOD_LAPLACE = 0, 1, 2, 3, 4
_LAPLACE = 1e-9                  # below this width (in ln flux) the Laplace limit is exact
# reassociation lets LLVM vectorise the node sums (NaN and inf keep their meaning); not
# "contract": numba's JIT and the object code it caches fused multiply-adds differently, so
# a first run and a rerun from the cache differed in the last bits (and planners' near ties)
_FAST = {"reassoc"}
_SERIES = 1e-15                  # largest second-order term (relative) of the series path


def _hermite(nodes: int) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Hermite nodes ``x`` and ``log(W) + x^2`` (the weights of ``int f(u) du``)."""
    x, w = np.polynomial.hermite.hermgauss(int(nodes))
    return x, np.log(w) + x * x


def _legendre(nodes: int) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Legendre nodes on [-1, 1] and the logs of their weights."""
    x, w = np.polynomial.legendre.leggauss(int(nodes))
    return x, np.log(w)


# --------------------------------------------------------------------------------------------
# One (flight, candidate) integral: the compiled kernel
# --------------------------------------------------------------------------------------------
# Every rule integrates e^{g(u) - g(u_r)} over t = u - u_r around the dominant mode u_r, with
#   dg(t) = g(u_r + t) - g(u_r) = -q t^2 / 2 + q (u_r - mu0) (em - t) + r em - (I x_r^2 / 2) em^2
# where em = e^t - 1, x_r = e^{u_r} and r = g'(u_r) (~0): no term is large when g is, so the
# weights keep their precision for data far from the prior (g ~ S^2 / 2I ~ 1e13).

@njit(inline="always", error_model="numpy")
def _dg(t, em, q, d, r, hx):
    # hx = I x_r^2 / 2, d = u_r - mu0
    return -0.5 * q * t * t + q * d * (em - t) + r * em - hx * em * em


@njit(inline="always", error_model="numpy")
def _em(t):
    """e^t - 1: expm1 near 0, where it matters, the cheaper exp elsewhere."""
    return math.expm1(t) if abs(t) < 0.5 else math.exp(t) - 1.0


@njit(inline="always", error_model="numpy")
def _d1(u, I, S, mu0, q):
    x = math.exp(min(u, 709.0))
    return -q * (u - mu0) + x * (S - I * x)


@njit(inline="always", error_model="numpy")
def _mode(a, b, u, I, S, mu0, q):
    """The root of g' in [a, b], where g' is decreasing with g'(a) >= 0 >= g'(b).

    Newton from ``u``, kept in the bracket: a step that leaves it goes to the nearer end once
    (the root may sit at an end to rounding, e.g. for a negligible footprint), otherwise to the
    midpoint. Stops when a step is below 1e-6 of the curvature width ``(-g'')^{-1/2}``: the
    rules below use the mode only as a centre and carry ``g'`` there exactly.
    """
    if not (a < u < b):
        u = 0.5 * (a + b)
    clamped = False
    for _ in range(_MAXIT):
        x = math.exp(min(u, 709.0))
        d1 = -q * (u - mu0) + x * (S - I * x)
        d2 = -q + x * (S - 2.0 * I * x)
        if d1 > 0.0:
            a = u
        elif d1 < 0.0:
            b = u
        else:
            return u
        if d2 < 0.0:
            un = u - d1 / d2
            if (un - u) * (un - u) * -d2 <= _TOL * _TOL:
                return min(max(un, a), b)
        else:
            un = a - (b - a)
        if not (a < un < b):
            if not clamped and a - (b - a) < un < b + (b - a):
                un = min(max(un, a), b)
                clamped = True
            else:
                un = 0.5 * (a + b)
                clamped = False
        else:
            clamped = False
        u = un
    return u


@njit(inline="always", error_model="numpy")
def _lambert_w(z):
    """W(z) for z >= 0 to about 1 % (a starting point): ln(1 + z) with one correction."""
    w = math.log1p(z)
    return w * (1.0 - math.log1p(w) / (2.0 + w))


@njit(inline="always", error_model="numpy")
def _edge(side, to, so, v3, ur, xr, I, S, mu0, q, d, r, hx):
    """An end of the segment rule's range beyond the mode at ``to`` (relative to ``ur``).

    ``side`` is -1 or +1, ``so`` the mode's width and ``v3 = dg(to + 3 side so)``. Returns a
    ``t`` with ``dg(t)`` in [-_TAIL_OUT, -_TAIL_IN]: extrapolated from ``v3`` as if Gaussian,
    doubled while above, then Newton on ``ln(-dg) = ln(_TAIL)`` from outside (``ln(-dg)`` is
    nearly linear where the tail falls like ``exp(-I e^{2u})``), kept between the last points
    inside and outside.
    """
    inner = to
    t3 = to + 3.0 * side * so
    if v3 <= -_TAIL_IN:
        outer = t3
        v = v3
    else:
        inner = t3
        grow = math.sqrt(_TAIL / -v3) if v3 < -_TAIL / 400.0 else 20.0
        t = to + 3.0 * side * so * max(grow, 1.5)
        v = 0.0
        for _ in range(64):
            v = _dg(t, _em(t), q, d, r, hx)
            if v <= -_TAIL_IN:
                break
            inner = t
            t = to + 2.0 * (t - to)
        outer = t
    for _ in range(_EDGE_IT):
        if v >= -_TAIL_OUT:
            break
        slope = _d1(ur + outer, I, S, mu0, q)           # d dg / dt = g'
        cand = outer - math.log(-v / _TAIL) * v / slope if slope != 0.0 else inner
        if not (min(inner, outer) < cand < max(inner, outer)):
            cand = 0.5 * (inner + outer)
        vc = _dg(cand, _em(cand), q, d, r, hx)
        if vc > -_TAIL_IN:
            inner = cand
        else:
            outer = cand
            v = vc
    return outer


@njit(cache=True, error_model="numpy")
def _consts(mu0, s0):
    """What every candidate of a call shares: q, e^{mu0}, e^{2 mu0}, the prior's moments
    E phi^k = e^{k mu0 + k^2 s0^2 / 2} (k = 1..4), the series' thresholds and ln sqrt(2 pi) s0."""
    v = s0 * s0
    return (1.0 / v, math.exp(min(mu0, 709.0)), math.exp(min(2.0 * mu0, 709.0)),
            math.exp(min(mu0 + 0.5 * v, 709.0)), math.exp(min(2.0 * mu0 + 2.0 * v, 709.0)),
            math.exp(min(3.0 * mu0 + 4.5 * v, 709.0)), math.exp(min(4.0 * mu0 + 8.0 * v, 709.0)),
            math.exp(min(5.0 * v, 709.0)), math.exp(min(12.0 * v, 709.0)),
            _HALF_LOG_2PI + math.log(s0))


@njit(inline="always", error_model="numpy")
def _series(I, S, mu0, s0, K):
    """The first-order expansion in Y = S phi - I phi^2 / 2 about the prior, where it is exact
    to double precision (module notes); the row's method is METHOD_SERIES only then."""
    v = s0 * s0
    m1, m2, m3, m4 = K[3], K[4], K[5], K[6]
    a = abs(S) * m1
    b = I * m2
    # the remainder of e^Y = 1 + Y + (Y^2 / 2) e^xi is at most e^{max Y} times the second-order
    # terms bounded here; max Y = S^2 / 2I for S > 0 (the data's own mode), 0 otherwise
    ymax = 0.5 * S * S / I if S > 0.0 else 0.0
    grow = math.exp(ymax) if ymax < 700.0 else math.inf
    ok = a * a * K[7] * grow < _SERIES and b * b * K[8] * grow < _SERIES
    if not ok:
        return (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0)
    c1 = S * (m2 - m1 * m1) - 0.5 * I * (m3 - m1 * m2)      # Cov(phi, Y)
    c2 = S * (m3 - m1 * m2) - 0.5 * I * (m4 - m2 * m2)      # Cov(phi^2, Y)
    k2 = S * S * (m2 - m1 * m1) - S * I * (m3 - m1 * m2) + 0.25 * I * I * (m4 - m2 * m2)
    lev = S * m1 - 0.5 * I * m2                             # ln Z = E Y + O(Y^2)
    return (lev + K[9], mu0 + v * (S * m1 - I * m2),
            v + v * v * (S * m1 - 2.0 * I * m2), m1 + c1,
            m2 - m1 * m1 + c2 - 2.0 * m1 * c1, 0.5 * k2, mu0, s0, np.nan, np.nan,
            float(METHOD_SERIES), 0.0)


@njit(inline="always", error_model="numpy")
def _cell(I, S, mu0, s0, K, ghx, ghlw, glx, glw, nt, nw, ne, bits, pts):
    """Integrals of e^g over u for one (flight, candidate) with I > 0: the tuple of _R_* order.

    ``nt, nw, ne, bits``: scratch of at least max(len(ghx), _MAXSEG * len(glx)); ``pts`` of
    _MAXSEG + 1.
    """
    q = K[0]
    ser = _series(I, S, mu0, s0, K)
    if ser[10] == METHOD_SERIES:
        return ser
    # -- the modes, each in a bracket where g' is monotone (module notes)
    two = False
    um = np.nan
    up = np.nan
    u2 = np.nan
    if S > 0.0:
        rr = math.log(S / I)
        lo = min(mu0, rr)
        hi = max(mu0, rr)
        w = S * S / I                                       # Fisher information at ln(S/I)
        # the mode where the data dominate, and where the prior does
        ud = rr - q * (rr - mu0) / w if w > 0.0 else mu0
        upr = mu0 + (S * K[1] - I * K[2]) / q
        disc = S * S - 8.0 * I * q
        if disc > 0.0:
            sq = math.sqrt(disc)
            um = math.log(2.0 * q / (S + sq))               # x_- without cancellation
            up = math.log((S + sq) / (4.0 * I))
            left = _d1(um, I, S, mu0, q) < 0.0
            right = _d1(up, I, S, mu0, q) > 0.0 or not left
            if left:
                u1 = _mode(lo, um, upr, I, S, mu0, q)
                if right:
                    two = True
                    u2 = _mode(up, hi, ud, I, S, mu0, q)
            else:
                u1 = _mode(up, hi, ud, I, S, mu0, q)
        else:
            u1 = _mode(lo, hi, ud if w >= q else upr, I, S, mu0, q)
    else:
        B = -S * K[1] / q
        C = I * K[2] / q
        t0 = max(_lambert_w(B), 0.5 * _lambert_w(2.0 * C))
        u1 = _mode(mu0 - math.log1p(B + C), mu0, mu0 - t0, I, S, mu0, q)
    # -- the dominant mode is the reference point
    x1 = math.exp(min(u1, 709.0))
    g1 = -0.5 * q * (u1 - mu0) ** 2 + x1 * (S - 0.5 * I * x1)
    ur = u1
    if two:
        x2 = math.exp(min(u2, 709.0))
        g2 = -0.5 * q * (u2 - mu0) ** 2 + x2 * (S - 0.5 * I * x2)
        if g2 > g1:
            ur = u2
            u2 = u1
            g1, g2 = g2, g1
        two = g2 - g1 > -_TAIL                              # the minor mode matters
    xr = math.exp(min(ur, 709.0))
    d = ur - mu0
    r = -q * d + xr * (S - I * xr)
    hr = q - xr * (S - 2.0 * I * xr)                        # -g''(u_r) >= 0
    hx = 0.5 * I * xr * xr
    sig = 1.0 / math.sqrt(max(hr, 1e-300))
    if sig < _LAPLACE and not two:
        # narrower than quadrature nodes can resolve in double precision (ln flux to 1e-9):
        # the Laplace limit, exact to O(sigma)
        lh = 0.5 * math.log(2.0 * math.pi / hr)
        return (g1 + lh, ur, 1.0 / hr, xr, xr * xr / hr,
                0.5 * q * d * d - 0.5 + 0.5 * q / hr + 0.5 * math.log(hr * s0 * s0), ur, sig,
                np.nan, np.nan, float(METHOD_LAPLACE), lh)
    # -- Gauss-Hermite where e^g is Gaussian-like to 3 sigma and no inflection is in range
    seg = two or not hr > 1e-12 * q
    if not seg and um == um:
        tm = um - ur
        tp = up - ur
        seg = (_dg(tm, math.expm1(tm), q, d, r, hx) > -_TAIL
               or _dg(tp, math.expm1(tp), q, d, r, hx) > -_TAIL)
    t3 = 3.0 * sig
    e3 = math.exp(min(t3, 709.0))
    vp = _dg(t3, e3 - 1.0, q, d, r, hx)
    vm = _dg(-t3, 1.0 / e3 - 1.0, q, d, r, hx)
    if not seg:
        seg = not max(abs(vp + 4.5), abs(vm + 4.5)) < DELTA
    if not seg:
        n = ghx.shape[0]
        sc = math.sqrt(2.0) * sig
        for j in range(n):
            nt[j] = sc * ghx[j]
            nw[j] = ghlw[j]
        lscale = math.log(sc)
        ou2 = np.nan
        os2 = np.nan
        method = METHOD_HERMITE
    else:
        # -- Gauss-Legendre on the segments between the range's ends, the modes and the
        #    inflection points inside it (all relative to u_r)
        if two:
            x2 = math.exp(min(u2, 709.0))
            s2 = 1.0 / math.sqrt(max(q - x2 * (S - 2.0 * I * x2), 1e-300))
            t2 = u2 - ur
            side = 1.0 if t2 > 0.0 else -1.0
            tb3 = t2 + 3.0 * side * s2
            vb = _dg(tb3, math.expm1(tb3), q, d, r, hx)
            if side > 0.0:
                a = _edge(-1.0, 0.0, sig, vm, ur, xr, I, S, mu0, q, d, r, hx)
                b = _edge(1.0, t2, s2, vb, ur, xr, I, S, mu0, q, d, r, hx)
            else:
                a = _edge(-1.0, t2, s2, vb, ur, xr, I, S, mu0, q, d, r, hx)
                b = _edge(1.0, 0.0, sig, vp, ur, xr, I, S, mu0, q, d, r, hx)
            ou2 = u2
            os2 = s2
        else:
            t2 = 0.0
            a = _edge(-1.0, 0.0, sig, vm, ur, xr, I, S, mu0, q, d, r, hx)
            b = _edge(1.0, 0.0, sig, vp, ur, xr, I, S, mu0, q, d, r, hx)
            ou2 = np.nan
            os2 = np.nan
        npt = 0
        pts[npt] = a
        npt += 1
        for v in (um - ur, up - ur, 0.0, t2):
            if a < v < b:                               # insertion in order
                k = npt
                while pts[k - 1] > v:
                    pts[k] = pts[k - 1]
                    k -= 1
                pts[k] = v
                npt += 1
        pts[npt] = b
        npt += 1
        m = glx.shape[0]
        n = 0
        for k in range(npt - 1):
            left_edge = pts[k]
            w = pts[k + 1] - left_edge
            if not w > 0.0:
                continue
            lw = math.log(0.5 * w)
            for j in range(m):
                nt[n] = left_edge + 0.5 * w * (glx[j] + 1.0)
                nw[n] = glw[j] + lw
                n += 1
        lscale = 0.0
        method = METHOD_SEGMENTS
    # -- weights w_j = W_j e^{dg(t_j)} and the moments, in one pass (t and e^t - 1 are
    #    centred near 0, so the raw second moments lose nothing)
    tt = nt[:n]
    ee = ne[:n]
    ww = nw[:n]
    bb = bits[:n]
    exp_into(tt, ee, bb)
    for j in range(n):
        em = ee[j] - 1.0
        ee[j] = em
        dg = _dg(tt[j], em, q, d, r, hx)
        ww[j] += dg
    exp_into(ww, ww, bb)
    z = 0.0
    st = 0.0
    stt = 0.0
    se = 0.0
    see = 0.0
    sl = 0.0
    for j in range(n):
        wj = ww[j]
        t = tt[j]
        em = ee[j]
        z += wj
        st += wj * t
        stt += wj * t * t
        se += wj * em
        see += wj * em * em
        # log L(u_j) - log L(u_r) = dg + q t (d + t / 2)
        sl += wj * (_dg(t, em, q, d, r, hx) + q * t * (d + 0.5 * t))
    mt = st / z
    me = se / z
    vt = max(stt / z - mt * mt, 0.0)
    ve = max(see / z - me * me, 0.0)
    lz = math.log(z) + lscale
    return (g1 + lz, ur + mt, vt, xr * (1.0 + me), xr * xr * ve,
            sl / z + 0.5 * q * d * d - lz + K[9], ur, sig, ou2, os2, float(method), lz)


@njit(cache=True, error_model="numpy")
def _prior_row(mu0, s0):
    """The _cell tuple of a candidate without footprint: the prior itself."""
    return (_HALF_LOG_2PI + math.log(s0), mu0, s0 * s0, math.exp(mu0 + 0.5 * s0 * s0),
            math.expm1(s0 * s0) * math.exp(2.0 * mu0 + s0 * s0), 0.0, mu0, s0, np.nan, np.nan,
            float(METHOD_PRIOR), 0.0)

@njit(cache=True, error_model="numpy")
def _flight_summary(logpi, lev, mu, vu, kl, mu0, s0, p_out, fl):
    """Location posterior and the joint summaries of one flight (module notes).

    ``fl``: [kl, entropy H(c, phi), location entropy, marginal mean ln phi, marginal sd,
    log Z].
    """
    C = logpi.shape[0]
    top = -np.inf
    for c in range(C):
        a = logpi[c] + lev[c]
        if a > top:
            top = a
    tot = 0.0
    for c in range(C):
        e = math.exp(logpi[c] + lev[c] - top)
        p_out[c] = e
        tot += e
    logz = top + math.log(tot)
    inv = 1.0 / tot
    e_kl = 0.0
    e_pi = 0.0
    e_p0 = 0.0
    m = 0.0
    hloc = 0.0
    for c in range(C):
        lp = logpi[c] + lev[c] - logz                       # ln p_c
        pc = p_out[c] * inv                                 # = e^{lp}, one exp per cell
        p_out[c] = pc
        if pc > 0.0:
            e_kl += pc * (kl[c] + lp - logpi[c])            # KL = KL(cell) + E KL(flux | cell)
            e_pi -= pc * logpi[c]
            dd = mu[c] - mu0
            e_p0 += pc * (vu[c] + dd * dd)
            m += pc * mu[c]
            hloc -= pc * lp
    v = 0.0
    for c in range(C):
        if p_out[c] > 0.0:
            dd = mu[c] - m
            v += p_out[c] * (vu[c] + dd * dd)
    e_p0 = _HALF_LOG_2PI + math.log(s0) + e_p0 / (2.0 * s0 * s0)
    fl[0] = e_kl
    fl[1] = e_pi + e_p0 - e_kl + m
    fl[2] = hloc
    fl[3] = m
    fl[4] = math.sqrt(max(v, 0.0))
    fl[5] = logz


@njit(cache=True, error_model="numpy", fastmath=_FAST)
def _cells_row(I, S, mu0, s0, ghx, ghlw, glx, glw, use_mask, mask, rows):
    """``rows[i]`` = the _cell tuple of (I[i], S[i]) (1-d inputs), where ``mask[i]`` or
    everywhere unless ``use_mask``. The one place _cell is compiled: kernels call this once per
    flight, so a call's overhead (its array arguments) is paid per flight, not per candidate."""
    n = max(ghx.shape[0], _MAXSEG * glx.shape[0])
    nt = np.empty(n)
    nw = np.empty(n)
    ne = np.empty(n)
    bits = np.empty(n, dtype=np.int64)
    pts = np.empty(_MAXSEG + 1)
    prior = _prior_row(mu0, s0)
    K = _consts(mu0, s0)
    for i in range(I.shape[0]):
        if use_mask and not mask[i]:
            continue
        if I[i] > 0.0:
            res = _cell(I[i], S[i], mu0, s0, K, ghx, ghlw, glx, glw, nt, nw, ne, bits, pts)
        else:
            res = prior
        for k in range(12):
            rows[i, k] = res[k]


@njit(parallel=True, cache=True, error_model="numpy")
def _location_kernel(info, score, logpi, mu0, s0, ghx, ghlw, glx, glw, incremental, changed,
                     old, cells, p, fl):
    """``cells[k]`` (k: ln Z, E u, Var u, E phi, Var phi, KL given the cell) for every (f, c),
    recomputed where ``changed`` (or everywhere unless ``incremental``), else copied from
    ``old``; then each flight's summaries."""
    F, C = info.shape
    nchunks = (F + _CHUNK - 1) // _CHUNK
    half_log = _HALF_LOG_2PI + math.log(s0)
    for ch in prange(nchunks):
        rows = np.empty((C, 12))
        for f in range(ch * _CHUNK, min(F, (ch + 1) * _CHUNK)):
            _cells_row(info[f], score[f], mu0, s0, ghx, ghlw, glx, glw, incremental,
                       changed[f] if incremental else changed[0], rows)
            for c in range(C):
                if incremental and not changed[f, c]:
                    for k in range(6):
                        cells[k, f, c] = old[k, f, c]
                else:
                    cells[0, f, c] = rows[c, 0] - half_log
                    for k in range(1, 6):
                        cells[k, f, c] = rows[c, k]
            _flight_summary(logpi, cells[0, f], cells[1, f], cells[2, f], cells[5, f], mu0, s0,
                            p[f], fl[f])


def _cells_kernel(info, score, mu0, s0, ghx, ghlw, glx, glw, out):
    """Every cell's _cell row (1-d inputs) into ``out`` (n, _NRES)."""
    rows = np.empty((info.shape[0], 12))
    _cells_row(info, score, mu0, s0, ghx, ghlw, glx, glw, False, np.zeros(1, dtype=np.bool_),
               rows)
    out[:] = rows[:, :_NRES]


def _rules(nodes: int, segment_nodes: int):
    nodes, segment_nodes = int(nodes), int(segment_nodes)
    if not 1 <= nodes <= 200:
        raise ValueError(f"`nodes` must be in 1..200, got {nodes}")
    if not 2 <= segment_nodes <= 200:
        raise ValueError(f"`segment_nodes` must be in 2..200, got {segment_nodes}")
    return _hermite(nodes) + _legendre(segment_nodes)


def cell_integrals(info, score, *, prior_log_mean: float, prior_log_sd: float,
                   nodes: int = NODES, segment_nodes: int = SEGMENT_NODES) -> np.ndarray:
    """The per-candidate integrals of the compiled kernel, one row per element (diagnostics).

    Returns an array shaped ``info.shape + (11,)``: ``ln int e^g du``, ``E[u]``, ``Var[u]``,
    ``E[phi]``, ``Var[phi]``, ``KL(flux posterior || prior)`` given the cell, the dominant
    mode, its curvature width, the other mode (NaN if none), its width, and the rule used
    (0 prior, 1 Gauss-Hermite, 2 segments, 3 series, 4 Laplace limit).
    """
    I = np.ascontiguousarray(np.asarray(info, dtype=float).ravel())
    S = np.ascontiguousarray(np.asarray(score, dtype=float).ravel())
    out = np.empty((I.size, _NRES))
    _cells_kernel(I, S, float(prior_log_mean), float(prior_log_sd), *_rules(nodes, segment_nodes),
                  out)
    return out.reshape(np.shape(info) + (_NRES,))


# --------------------------------------------------------------------------------------------
# The same algorithm in plain numpy (the reference of tests and the benchmark)
# --------------------------------------------------------------------------------------------

def _np_d1(u, I, S, mu0, q):
    x = np.exp(np.minimum(u, 709.0))
    return -q * (u - mu0) + x * (S - I * x)


def _np_dg(t, em, q, d, r, hx):
    return -0.5 * q * t * t + q * d * (em - t) + r * em - hx * em * em


def _np_lambert_w(z):
    w = np.log1p(z)
    return w * (1.0 - np.log1p(w) / (2.0 + w))


def _np_series(I, S, mu0, s0):
    """:func:`_series` for arrays: rows (n, _NRES); method -1 where the series is not used."""
    v = s0 * s0
    m1 = math.exp(mu0 + 0.5 * v)
    m2 = math.exp(min(2.0 * mu0 + 2.0 * v, 709.0))
    m3 = math.exp(min(3.0 * mu0 + 4.5 * v, 709.0))
    m4 = math.exp(min(4.0 * mu0 + 8.0 * v, 709.0))
    a = np.abs(S) * m1
    b = I * m2
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        ymax = np.where(S > 0.0, 0.5 * S * S / I, 0.0)
        grow = np.where(ymax < 700.0, np.exp(np.minimum(ymax, 700.0)), np.inf)
        ok = ((a * a * math.exp(min(5.0 * v, 709.0)) * grow < _SERIES)
              & (b * b * math.exp(min(12.0 * v, 709.0)) * grow < _SERIES))
    c1 = S * (m2 - m1 * m1) - 0.5 * I * (m3 - m1 * m2)
    c2 = S * (m3 - m1 * m2) - 0.5 * I * (m4 - m2 * m2)
    k2 = S * S * (m2 - m1 * m1) - S * I * (m3 - m1 * m2) + 0.25 * I * I * (m4 - m2 * m2)
    rows = np.stack([S * m1 - 0.5 * I * m2 + _HALF_LOG_2PI + math.log(s0),
                     mu0 + v * (S * m1 - I * m2), v + v * v * (S * m1 - 2.0 * I * m2),
                     m1 + c1, m2 - m1 * m1 + c2 - 2.0 * m1 * c1, 0.5 * k2,
                     np.full(I.shape, mu0), np.full(I.shape, s0), np.full(I.shape, np.nan),
                     np.full(I.shape, np.nan), np.where(ok, float(METHOD_SERIES), -1.0)], axis=1)
    return rows


def _np_mode(a, b, u, I, S, mu0, q):
    """:func:`_mode` for arrays of brackets, all iterated together."""
    a, b = a.copy(), b.copy()
    u = np.where((a < u) & (u < b), u, 0.5 * (a + b))
    out = u.copy()
    clamped = np.zeros(u.shape, dtype=bool)
    active = np.ones(u.shape, dtype=bool)
    for _ in range(_MAXIT):
        if not active.any():
            break
        x = np.exp(np.minimum(u, 709.0))
        d1 = -q * (u - mu0) + x * (S - I * x)
        d2 = -q + x * (S - 2.0 * I * x)
        a = np.where(active & (d1 > 0.0), u, a)
        b = np.where(active & (d1 < 0.0), u, b)
        zero = active & (d1 == 0.0)
        out = np.where(zero, u, out)
        active &= ~zero
        neg = d2 < 0.0
        safe = np.where(neg, d2, -1.0)
        un = np.where(neg, u - d1 / safe, a - (b - a))
        conv = active & neg & (np.abs(un - u) <= _TOL / np.sqrt(-safe))
        out = np.where(conv, np.minimum(np.maximum(un, a), b), out)
        active &= ~conv
        inside = (a < un) & (un < b)
        clamp = ~inside & ~clamped & (a - (b - a) < un) & (un < b + (b - a))
        un = np.where(inside, un, np.where(clamp, np.minimum(np.maximum(un, a), b), 0.5 * (a + b)))
        clamped = np.where(active, clamp, clamped)
        u = np.where(active, un, u)
    return np.where(active, u, out)


def _np_edge(side, to, so, v3, ur, I, S, mu0, q, d, r, hx):
    """:func:`_edge` for arrays."""
    t3 = to + 3.0 * side * so
    direct = v3 <= -_TAIL_IN
    inner = np.where(direct, to, t3)
    with np.errstate(divide="ignore", invalid="ignore"):
        grow = np.where(v3 < -_TAIL / 400.0, np.sqrt(_TAIL / np.where(v3 < 0, -v3, 1.0)), 20.0)
    t = to + 3.0 * side * so * np.maximum(grow, 1.5)
    v = np.where(direct, v3, 0.0)
    outer = np.where(direct, t3, t)
    searching = ~direct
    for _ in range(64):
        if not searching.any():
            break
        vt = _np_dg(t, np.expm1(t), q, d, r, hx)
        v = np.where(searching, vt, v)
        done = searching & (vt <= -_TAIL_IN)
        outer = np.where(done, t, outer)
        searching &= ~done
        inner = np.where(searching, t, inner)
        t = np.where(searching, to + 2.0 * (t - to), t)
    outer = np.where(searching, t, outer)
    active = v < -_TAIL_OUT
    for _ in range(_EDGE_IT):
        if not active.any():
            break
        slope = _np_d1(ur + outer, I, S, mu0, q)
        with np.errstate(divide="ignore", invalid="ignore"):
            cand = np.where(slope != 0.0, outer - np.log(-v / _TAIL) * v / slope, inner)
        lo_, hi_ = np.minimum(inner, outer), np.maximum(inner, outer)
        cand = np.where((lo_ < cand) & (cand < hi_), cand, 0.5 * (inner + outer))
        vc = _np_dg(cand, np.expm1(cand), q, d, r, hx)
        up = active & (vc > -_TAIL_IN)
        dn = active & ~(vc > -_TAIL_IN)
        inner = np.where(up, cand, inner)
        outer = np.where(dn, cand, outer)
        v = np.where(dn, vc, v)
        active &= ~(v >= -_TAIL_OUT)
    return outer


def _cells_reference(I, S, mu0, s0, ghx, ghlw, glx, glw):
    """The rows of :func:`_cells_kernel` (1-d inputs), vectorised over the cells."""
    out = np.empty((I.size, _NRES))
    out[:] = np.array(_prior_row(mu0, s0))[:_NRES]
    ser = _np_series(I, S, mu0, s0)
    k = np.flatnonzero(I > 0.0)
    serk = ser[k, 10] == METHOD_SERIES
    out[k[serk]] = ser[k[serk]]
    k = k[~serk]
    if k.size == 0:
        return out
    I, S = I[k], S[k]
    q = 1.0 / (s0 * s0)
    nan = np.full(I.shape, np.nan)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        pos = S > 0.0
        rr = np.where(pos, np.log(np.where(pos, S, 1.0) / I), nan)
        lo, hi = np.minimum(mu0, rr), np.maximum(mu0, rr)
        w = S * S / I
        ud = np.where(w > 0.0, rr - q * (rr - mu0) / w, mu0)
        upr = mu0 + (S * math.exp(mu0) - I * math.exp(min(2.0 * mu0, 709.0))) / q
        disc = S * S - 8.0 * I * q
        infl = pos & (disc > 0.0)
        sq = np.sqrt(np.maximum(disc, 0.0))
        um = np.where(infl, np.log(2.0 * q / (S + sq)), nan)
        up = np.where(infl, np.log((S + sq) / (4.0 * I)), nan)
        left = infl & (_np_d1(um, I, S, mu0, q) < 0.0)
        right = infl & ((_np_d1(up, I, S, mu0, q) > 0.0) | ~left)
        two = left & right
        e0 = math.exp(mu0)
        B = -S * e0 / q
        C = I * e0 * e0 / q
        t0 = np.maximum(_np_lambert_w(B), 0.5 * _np_lambert_w(2.0 * C))
        neg_lo = mu0 - np.log1p(B + C)
    a1 = np.where(~pos, neg_lo, np.where(infl & left, lo, np.where(infl, up, lo)))
    b1 = np.where(~pos, mu0, np.where(infl & left, um, hi))
    s1 = np.where(~pos, mu0 - t0, np.where(infl & left, upr,
                                           np.where(infl | (w >= q), ud, upr)))
    u1 = _np_mode(a1, b1, s1, I, S, mu0, q)
    u2 = nan.copy()
    if two.any():
        j = np.flatnonzero(two)
        u2[j] = _np_mode(up[j], hi[j], ud[j], I[j], S[j], mu0, q)
    # the dominant mode is the reference point
    x1 = np.exp(np.minimum(u1, 709.0))
    g1 = -0.5 * q * (u1 - mu0) ** 2 + x1 * (S - 0.5 * I * x1)
    x2 = np.exp(np.minimum(u2, 709.0))
    g2 = -0.5 * q * (u2 - mu0) ** 2 + x2 * (S - 0.5 * I * x2)
    swap = two & (g2 > g1)
    ur = np.where(swap, u2, u1)
    u2 = np.where(swap, u1, u2)
    g1, g2 = np.where(swap, g2, g1), np.where(swap, g1, g2)
    two = two & (g2 - g1 > -_TAIL)
    xr = np.exp(np.minimum(ur, 709.0))
    d = ur - mu0
    r = -q * d + xr * (S - I * xr)
    hr = q - xr * (S - 2.0 * I * xr)
    hx = 0.5 * I * xr * xr
    sig = 1.0 / np.sqrt(np.maximum(hr, 1e-300))
    lap = (sig < _LAPLACE) & ~two
    seg = two | ~(hr > 1e-12 * q)
    with np.errstate(invalid="ignore", over="ignore"):
        tm, tp = um - ur, up - ur
        rel = (_np_dg(tm, np.expm1(tm), q, d, r, hx) > -_TAIL) | (
            _np_dg(tp, np.expm1(tp), q, d, r, hx) > -_TAIL)
    seg |= ~seg & infl & rel
    t3 = 3.0 * sig
    e3 = np.exp(np.minimum(t3, 709.0))
    vp = _np_dg(t3, e3 - 1.0, q, d, r, hx)
    vm = _np_dg(-t3, 1.0 / e3 - 1.0, q, d, r, hx)
    seg |= ~(np.maximum(np.abs(vp + 4.5), np.abs(vm + 4.5)) < DELTA)
    res = np.empty((I.size, _NRES))
    res[:, 6] = ur
    res[:, 7] = sig
    res[:, 8] = np.where(seg & two, u2, np.nan)
    res[:, 9] = np.nan
    res[:, 10] = np.where(lap, METHOD_LAPLACE, np.where(seg, METHOD_SEGMENTS, METHOD_HERMITE))
    if lap.any():
        j = np.flatnonzero(lap)
        h = hr[j]
        res[j, 0] = g1[j] + 0.5 * np.log(2.0 * math.pi / h)
        res[j, 1] = ur[j]
        res[j, 2] = 1.0 / h
        res[j, 3] = xr[j]
        res[j, 4] = xr[j] ** 2 / h
        res[j, 5] = 0.5 * q * d[j] ** 2 - 0.5 + 0.5 * q / h + 0.5 * np.log(h * s0 * s0)
    seg &= ~lap
    gh = np.flatnonzero(~seg & ~lap)
    if gh.size:
        sc = math.sqrt(2.0) * sig[gh, None]
        _np_moments(res, gh, sc * ghx, np.broadcast_to(ghlw, (gh.size, ghx.size)),
                    np.log(sc[:, 0]), q, d, r, hx, xr, g1, mu0, s0)
    sg = np.flatnonzero(seg)
    if sg.size:
        i = sg
        x2 = np.exp(np.minimum(u2[i], 709.0))
        s2 = 1.0 / np.sqrt(np.maximum(q - x2 * (S[i] - 2.0 * I[i] * x2), 1e-300))
        tw = two[i]
        t2 = np.where(tw, u2[i] - ur[i], 0.0)
        side = np.where(t2 > 0.0, 1.0, -1.0)
        with np.errstate(invalid="ignore", over="ignore"):
            tb3 = t2 + 3.0 * side * s2
            vb = _np_dg(tb3, np.expm1(tb3), q, d[i], r[i], hx[i])
        right2 = tw & (side > 0.0)
        left2 = tw & ~(side > 0.0)
        args = (ur[i], I[i], S[i], mu0, q, d[i], r[i], hx[i])
        a = _np_edge(-1.0, np.where(left2, t2, 0.0), np.where(left2, s2, sig[i]),
                     np.where(left2, vb, vm[i]), *args)
        b = _np_edge(1.0, np.where(right2, t2, 0.0), np.where(right2, s2, sig[i]),
                     np.where(right2, vb, vp[i]), *args)
        res[i, 9] = np.where(tw, s2, np.nan)
        cand = np.stack([um[i] - ur[i], up[i] - ur[i], np.zeros(i.size), t2], axis=1)
        inside = (a[:, None] < cand) & (cand < b[:, None])
        pts = np.sort(np.concatenate([a[:, None], np.where(inside, cand, b[:, None]),
                                      b[:, None]], axis=1), axis=1)
        left_edge, width = pts[:, :-1], np.diff(pts, axis=1)            # (n, _MAXSEG)
        t = (left_edge[:, :, None] + 0.5 * width[:, :, None] * (glx + 1.0)).reshape(i.size, -1)
        with np.errstate(divide="ignore"):
            lw = (glw + np.log(0.5 * width)[:, :, None]).reshape(i.size, -1)
        _np_moments(res, i, t, lw, np.zeros(i.size), q, d, r, hx, xr, g1, mu0, s0)
    out[k] = res
    return out


def _np_moments(res, i, t, lw, lscale, q, d, r, hx, xr, g1, mu0, s0):
    """Fill rows ``i`` of ``res`` from nodes ``t`` and log weights ``lw`` (both (n, nodes))."""
    d, r, hx, xr, g1 = d[i, None], r[i, None], hx[i, None], xr[i], g1[i]
    with np.errstate(over="ignore", invalid="ignore"):
        _np_moments_fill(res, i, t, lw, lscale, q, d, r, hx, xr, g1, s0)


def _np_moments_fill(res, i, t, lw, lscale, q, d, r, hx, xr, g1, s0):
    em = np.exp(t) - 1.0
    dg = _np_dg(t, em, q, d, r, hx)
    w = np.exp(lw + dg)
    z = w.sum(axis=1)
    mt = (w * t).sum(axis=1) / z
    me = (w * em).sum(axis=1) / z
    vt = np.maximum((w * t * t).sum(axis=1) / z - mt * mt, 0.0)
    ve = np.maximum((w * em * em).sum(axis=1) / z - me * me, 0.0)
    sl = (w * (dg + q * t * (d + 0.5 * t))).sum(axis=1) / z
    lz = np.log(z) + lscale
    res[i, 0] = g1 + lz
    res[i, 1] = res[i, 6] + mt
    res[i, 2] = vt
    res[i, 3] = xr * (1.0 + me)
    res[i, 4] = xr * xr * ve
    res[i, 5] = sl + 0.5 * q * d[:, 0] ** 2 - lz + _HALF_LOG_2PI + math.log(s0)


# --------------------------------------------------------------------------------------------
# The public result and functions
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class LocationPosterior:
    """Exact joint posterior of (cell, flux) for one source, for a batch of flights.

    Shapes: flights axis first, ``C`` candidate cells last. Fluxes in mg m^-2 s^-1; ``u`` is
    ln(flux). Formulas in the module notes.

    Attributes
    ----------
    p : ndarray, shape (flights, C)
        Posterior probability of each candidate cell (sums to 1 over C).
    log_evidence : ndarray, shape (flights, C)
        ``ln Z_c = ln int N(u; mu0, s0^2) exp(S e^u - I e^{2u} / 2) du`` (nats): the likelihood
        of candidate ``c`` relative to that of a zero flux.
    mean_log, var_log : ndarray, shape (flights, C)
        ``E[u | c]`` and ``Var[u | c]``.
    mean_flux, var_flux : ndarray, shape (flights, C)
        ``E[phi | c]`` (mg m^-2 s^-1) and ``Var[phi | c]``.
    kl_flux : ndarray, shape (flights, C)
        ``KL(p(u | c) || p0(u))`` (nats): what the data taught about the flux, were the source
        at ``c``.
    kl : ndarray, shape (flights,)
        ``KL(posterior || prior)`` of the joint (cell, u) (nats, >= 0 up to round-off),
        ``= sum_c p_c (ln(p_c / pi_c) + kl_flux_c)``.
    entropy : ndarray, shape (flights,)
        Joint entropy ``H(c, phi) = H(c, u) + E[u]`` (nats, flux in mg m^-2 s^-1).
    location_entropy : ndarray, shape (flights,)
        ``H(c) = -sum_c p_c ln p_c`` (nats).
    marginal_mean_log, marginal_sd_log : ndarray, shape (flights,)
        Mean and sd of ln(flux) under the flux marginal (the mixture over cells).
    log_marginal : ndarray, shape (flights,)
        ``ln sum_c pi_c Z_c``: the log evidence of each flight's data (relative to zero flux).
    settings : tuple
        ``(prior_log_mean, prior_log_sd, nodes, segment_nodes)``, checked when this posterior
        is passed as ``previous``.
    log_prior : ndarray, shape (C,)
        The normalised log location prior ``ln pi_c``.
    cells : ndarray, shape (6, flights, C)
        ``log_evidence, mean_log, var_log, mean_flux, var_flux, kl_flux`` stacked: those six
        attributes are views of it.
    """

    p: np.ndarray
    log_evidence: np.ndarray
    mean_log: np.ndarray
    var_log: np.ndarray
    mean_flux: np.ndarray
    var_flux: np.ndarray
    kl_flux: np.ndarray
    kl: np.ndarray
    entropy: np.ndarray
    location_entropy: np.ndarray
    marginal_mean_log: np.ndarray
    marginal_sd_log: np.ndarray
    log_marginal: np.ndarray
    settings: tuple
    log_prior: np.ndarray
    cells: np.ndarray

    @property
    def map_cell(self) -> np.ndarray:
        """Index of each flight's most probable candidate, shape (flights,) int."""
        return np.argmax(self.p, axis=1)

    @property
    def marginal_mean_flux(self) -> np.ndarray:
        """Mean flux of the marginal, ``sum_c p_c E[phi | c]`` (mg m^-2 s^-1), (flights,)."""
        return np.sum(self.p * self.mean_flux, axis=1)

    def _cells(self) -> np.ndarray:
        return self.cells

    def select(self, mask) -> "LocationPosterior":
        """A copy holding the flights ``mask`` selects (boolean or indices over flights)."""
        fl = np.stack([getattr(self, name)[mask] for name in _SUMMARIES], axis=1)
        return _result(np.ascontiguousarray(self.cells[:, mask]), self.p[mask], fl,
                       self.settings, self.log_prior)

    def assign(self, mask, other: "LocationPosterior") -> None:
        """Replace the flights ``mask`` selects with ``other``'s, in place (the per-cell
        attributes are views of ``cells``, so they follow)."""
        if other.settings != self.settings or not np.array_equal(other.log_prior,
                                                                 self.log_prior):
            raise ValueError(f"cannot assign a posterior computed with settings "
                             f"{other.settings} to one with {self.settings} (or another "
                             "location prior)")
        self.cells[:, mask] = other.cells
        self.p[mask] = other.p
        for name in _SUMMARIES:
            getattr(self, name)[mask] = getattr(other, name)


# the per-flight summaries, in the order of the kernel's ``fl`` columns
_SUMMARIES = ("kl", "entropy", "location_entropy", "marginal_mean_log", "marginal_sd_log",
              "log_marginal")


def _check_sums(info, score) -> tuple[np.ndarray, np.ndarray]:
    I = np.asarray(info, dtype=float)
    S = np.asarray(score, dtype=float)
    if I.ndim != 2 or I.shape != S.shape:
        raise ValueError("`info` and `score` must both be shaped (flights, candidates), got "
                         f"{I.shape} and {S.shape}")
    if I.shape[1] < 1:
        raise ValueError(f"need at least one candidate cell, got shape {I.shape}")
    if not (np.all(np.isfinite(I)) and np.all(np.isfinite(S))):
        raise ValueError("`info` and `score` must be finite")
    if np.any(I < 0):
        raise ValueError(f"`info` must be >= 0 (a sum of k^2 / R), got min {I.min()!r}")
    return np.ascontiguousarray(I), np.ascontiguousarray(S)


SIGNAL_LIMIT = 1e13
"""Largest ``S^2 / I`` (the best fit's chi-square against a zero flux, one candidate's) of a
flight in which another candidate comes near the best (:func:`_check_resolution`): its log
evidence carries that many nats, and rounding moves cells' probabilities by about 1e-17 of
it (against a 60-digit computation: 4e-7 at 1e12, 1e-4 at 1e13, 1e-3 at 1e14, 0.09 at 1e16;
at 1e18 two cells had swapped). A cell far ahead of the others (or far behind) is
unaffected: a 16-reading flight of a source of 1e9 is 1e17, and exact. A 0.1 ppm CO2 sensor
over a 3 % plume, or a 1 ppb CH4 analyser over 300 ppm, is 1e12."""
RATIO_LIMIT = 1e154
"""Largest ``S / I`` (the flux, mg m^-2 s^-1, that would explain a candidate's data) taken:
``e^{2u}`` overflows past 1.34e154, which had made every probability NaN. With footprints
floored at 1e-150 (:data:`~fluxpilot.inference.exact.FOOTPRINT_FLOOR`) it takes readings over
10,000 ppm above the background at a candidate's far edge to pass it."""


@njit(cache=True, parallel=True, fastmath=_FAST)
def _past_limits(I, S, signal, ratio, out):
    """Per flight, whether a candidate seen (``I > 0``, ``S > 0``) has ``S^2 / I > signal``
    (``out[f, 0]``) or ``S / I > ratio`` (``out[f, 1]``), by products, not quotients: the
    checks cost a fraction of a millisecond of a 4096-flight step's ~46 ms."""
    F, C = I.shape
    for f in prange(F):
        a, b = 0, 0
        for c in range(C):
            seen = (I[f, c] > 0.0) & (S[f, c] > 0.0)
            a |= seen & (S[f, c] * S[f, c] > signal * I[f, c])
            b |= seen & (S[f, c] > ratio * I[f, c])
        out[f, 0] = a
        out[f, 1] = b


def _limits(I: np.ndarray, S: np.ndarray) -> np.ndarray:
    """:func:`_past_limits` of the sums: bool (flights, 2), past :data:`SIGNAL_LIMIT` and
    :data:`RATIO_LIMIT`."""
    out = np.zeros((I.shape[0], 2), dtype=np.bool_)
    _past_limits(np.ascontiguousarray(I), np.ascontiguousarray(S), SIGNAL_LIMIT, RATIO_LIMIT,
                 out)
    return out


def _quotients(I_f: np.ndarray, S_f: np.ndarray, power: int) -> np.ndarray:
    """One flight's ``S^power / I`` over its candidates seen, -inf elsewhere."""
    seen = (I_f > 0) & (S_f > 0)
    return np.where(seen, S_f**power / np.where(seen, I_f, 1.0), -np.inf)


def _check_ratio(I: np.ndarray, S: np.ndarray, past: np.ndarray) -> None:
    """Refuse sums whose integrals overflow (:data:`RATIO_LIMIT`; ``past`` from
    :func:`_limits`) with a :class:`~fluxpilot.errors.PrecisionError` naming the flight and
    candidate."""
    if past[:, 1].any():
        f = int(np.argmax(past[:, 1]))
        q = _quotients(I[f], S[f], 1)
        c = int(np.argmax(q))
        raise PrecisionError(
            f"candidate {c} (flight {f}) sees the readings so faintly that only a flux of "
            f"{q[c]:.3g} mg m^-2 s^-1 would explain them there, beyond {RATIO_LIMIT:g}, "
            "where its integrals overflow double precision: readings this far above the "
            "background at a plume's far edge cannot be inferred (check the readings' unit "
            "and the background)")


def _checked_sums(info, score) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`_check_sums`, then the overflow refusal (:func:`_check_ratio`): the sums ``I``,
    ``S`` and :func:`_limits`' flags, which :func:`_check_resolution` takes after the
    kernel."""
    I, S = _check_sums(info, score)
    past = _limits(I, S)
    _check_ratio(I, S, past)
    return I, S, past


def _check_resolution(I: np.ndarray, S: np.ndarray, past: np.ndarray, log_z: np.ndarray,
                      logpi: np.ndarray) -> None:
    """Refuse a posterior in which two candidates are within reach of each other while one
    has a log evidence past :data:`SIGNAL_LIMIT` (``past`` from :func:`_limits`): its
    rounding (about 2e-15 of ``S^2 / I`` nats, and 7 more for a probability of 1e-3) may
    have moved or even swapped them (at ``S^2 / I`` = 1e18, [0.645, 0.355] had come out
    [1.6e-28, 1]). ``log_z``: each candidate's ln Z, shaped like ``I``."""
    for f in np.flatnonzero(past[:, 0]):
        chi2 = _quotients(I[f], S[f], 2)
        w = log_z[f] + logpi
        near = (np.nanmax(w) - w) < 7.0 + 2e-15 * chi2.max()
        if near.sum() >= 2:
            c = int(np.argmax(np.where(near, chi2, -np.inf)))
            raise PrecisionError(
                f"the data's signal reaches a chi-square of {chi2[c]:.3g} against a zero flux "
                f"at candidate {c} (flight {f}), which another candidate nearly matches: "
                f"beyond {SIGNAL_LIMIT:g} rounding in double precision moves such cells' "
                "probabilities by 1e-4 and more (0.09 at 1e16). The noise sd is too small "
                "against the observations' excess over the background (sensor.noise_sd_ppm "
                "or a log's sigma_ppm; the flights a command simulates take the scenario's): "
                "give the sensor's realistic noise, model error included")


def _check_prior(prior_log_mean, prior_log_sd, log_prior, C) -> tuple[float, float, np.ndarray]:
    mu0, s0 = float(prior_log_mean), float(prior_log_sd)
    if not math.isfinite(mu0):
        raise ValueError(f"`prior_log_mean` must be finite, got {mu0}")
    if not (s0 > 0 and math.isfinite(s0)):
        raise ValueError(f"`prior_log_sd` must be > 0, got {s0}")
    if log_prior is None:
        return mu0, s0, np.full(C, -math.log(C))
    lp = np.asarray(log_prior, dtype=float)
    if lp.shape != (C,):
        raise ValueError(f"`log_prior` must be shaped (candidates,) = ({C},), got {lp.shape}")
    if np.any(np.isnan(lp)) or np.any(lp == np.inf) or not np.any(np.isfinite(lp)):
        raise ValueError("`log_prior` must be finite or -inf, with at least one finite entry")
    top = lp[np.isfinite(lp)].max()
    return mu0, s0, np.ascontiguousarray(lp - (top + math.log(np.sum(np.exp(lp - top)))))


def _result(cells, p, fl, settings, logpi) -> LocationPosterior:
    return LocationPosterior(p, *cells, *(np.ascontiguousarray(fl[:, k]) for k in range(6)),
                             settings=settings, log_prior=logpi, cells=cells)


def location_posterior(info, score, *, prior_log_mean: float, prior_log_sd: float,
                       log_prior=None, nodes: int = NODES, segment_nodes: int = SEGMENT_NODES,
                       previous: LocationPosterior | None = None, changed=None
                       ) -> LocationPosterior:
    """Exact posterior of (source cell, flux) from each flight's running sums, compiled.

    Parameters
    ----------
    info : array_like, shape (flights, C)
        ``I[f, c] = sum_i k_i(c)^2 / R_i`` over the flight's observations so far, >= 0.
    score : array_like, shape (flights, C)
        ``S[f, c] = sum_i k_i(c) (c_i - b) / R_i``; any sign.
    prior_log_mean, prior_log_sd : float
        The lognormal flux prior: ln(flux / (mg m^-2 s^-1)) ~ N(mu0, s0^2).
    log_prior : array_like, shape (C,), optional
        Log prior weights of the candidates (normalised here; -inf excludes a cell); uniform
        by default.
    nodes, segment_nodes : int
        Gauss-Hermite nodes per candidate, and Gauss-Legendre nodes per segment of the
        segment rule (module notes). With the defaults (16, 20) every per-candidate quantity
        (ln Z absolute, the moments relative, E u in sd) was within 1e-5 of brute-force
        quadrature, 99 % of the candidates within 1e-6 and the median 1e-10, on the survey
        and adversarial sets of ``benchmarks/bench_location.py --accuracy`` (1500 candidates
        each; 12 segment nodes: 7e-4, 16: 3e-5).
    previous : LocationPosterior, optional
        The posterior before the last observation, with the same settings: candidates not
        flagged in ``changed`` keep its per-candidate results (their sums did not change), so
        one observation costs what its footprint touches.
    changed : array_like of bool, shape (flights, C), optional
        Where the sums changed since ``previous`` (e.g. ``footprint > 0``); required with it.

    Returns
    -------
    LocationPosterior
        Inputs are not modified.

    Raises
    ------
    PrecisionError
        Sums past what double precision resolves (:data:`SIGNAL_LIMIT` with two candidates
        within reach of each other, or :data:`RATIO_LIMIT`): a refusal, not wrong numbers.

    Examples
    --------
    Three candidates, one observation that only the first one sees (footprint 0.8 ppm per
    mg m^-2 s^-1, 200 ppm above background, R = 75 ppm^2):

    >>> k = np.array([[0.8, 0.0, 0.0]])
    >>> post = location_posterior(k**2 / 75.0, k * 200.0 / 75.0,
    ...                           prior_log_mean=np.log(100.0), prior_log_sd=np.log(3.0))
    >>> np.round(post.p, 4)
    array([[1., 0., 0.]])
    >>> round(float(np.exp(post.mean_log[0, 0])), 1)      # ~ 200 / 0.8 = 250
    248.9

    Where no candidate is seen, the posterior is the prior: uniform cells, the lognormal flux.

    >>> post = location_posterior(np.zeros((1, 4)), np.zeros((1, 4)),
    ...                           prior_log_mean=np.log(100.0), prior_log_sd=np.log(3.0))
    >>> post.p[0], round(float(post.kl[0]), 12)
    (array([0.25, 0.25, 0.25, 0.25]), 0.0)
    """
    I, S, past = _checked_sums(info, score)
    F, C = I.shape
    mu0, s0, logpi = _check_prior(prior_log_mean, prior_log_sd, log_prior, C)
    rules = _rules(nodes, segment_nodes)
    settings = (mu0, s0, int(nodes), int(segment_nodes))
    cells = np.empty((6, F, C))
    if previous is None:
        # the same argument types either way: one compiled kernel, the same numbers
        incremental, mask, old = False, np.zeros((1, 1), dtype=np.bool_), np.zeros((6, 1, 1))
    else:
        if changed is None:
            raise ValueError("`changed` (flights, C) is required with `previous`")
        mask = np.ascontiguousarray(changed, dtype=np.bool_)
        if mask.shape != (F, C) or previous.p.shape != (F, C):
            raise ValueError(f"`changed` {mask.shape} and `previous` {previous.p.shape} must be "
                             f"shaped like `info` {(F, C)}")
        if previous.settings != settings or not np.array_equal(previous.log_prior, logpi):
            raise ValueError(f"`previous` was computed with settings {previous.settings}, not "
                             f"{settings} (or another location prior)")
        incremental, old = True, np.ascontiguousarray(previous._cells())
    p = np.empty((F, C))
    fl = np.empty((F, 6))
    _location_kernel(I, S, logpi, mu0, s0, *rules, incremental, mask, old, cells, p, fl)
    _check_resolution(I, S, past, cells[0], logpi)
    return _result(cells, p, fl, settings, logpi)


def _summaries_reference(cells, logpi, mu0, s0):
    """The flight summaries of :func:`_flight_summary` in numpy, vectorised over flights."""
    lev, mu, vu, kl = cells[0], cells[1], cells[2], cells[5]
    a = logpi + lev
    top = a.max(axis=1, keepdims=True)
    logz = top[:, 0] + np.log(np.exp(a - top).sum(axis=1))
    lp = a - logz[:, None]
    e = np.exp(a - top)
    p = e * (1.0 / e.sum(axis=1, keepdims=True))     # as the kernel: e^{a - top} / total
    pos = p > 0.0
    with np.errstate(invalid="ignore"):
        e_kl = np.where(pos, p * (kl + lp - logpi), 0.0).sum(axis=1)
        e_pi = -np.where(pos, p * logpi, 0.0).sum(axis=1)
        e_p0 = np.where(pos, p * (vu + (mu - mu0) ** 2), 0.0).sum(axis=1)
        m = np.where(pos, p * mu, 0.0).sum(axis=1)
        hloc = -np.where(pos, p * lp, 0.0).sum(axis=1)
        v = np.where(pos, p * (vu + (mu - m[:, None]) ** 2), 0.0).sum(axis=1)
    e_p0 = _HALF_LOG_2PI + math.log(s0) + e_p0 / (2.0 * s0 * s0)
    fl = np.stack([e_kl, e_pi + e_p0 - e_kl + m, hloc, m, np.sqrt(np.maximum(v, 0.0)), logz],
                  axis=1)
    return p, fl


def location_posterior_reference(info, score, *, prior_log_mean: float, prior_log_sd: float,
                                 log_prior=None, nodes: int = NODES,
                                 segment_nodes: int = SEGMENT_NODES, chunk: int = 8192
                                 ) -> LocationPosterior:
    """:func:`location_posterior` written in plain numpy (the same algorithm), for tests and
    the benchmark: vectorised over flights and candidates, ``chunk`` candidates at a time
    (peak memory about ``chunk * 5 * segment_nodes * 80`` bytes beside the result)."""
    I, S, past = _checked_sums(info, score)
    F, C = I.shape
    mu0, s0, logpi = _check_prior(prior_log_mean, prior_log_sd, log_prior, C)
    rules = _rules(nodes, segment_nodes)
    flat_I, flat_S = I.ravel(), S.ravel()
    rows = np.empty((flat_I.size, 6))
    for k in range(0, flat_I.size, int(chunk)):
        sl = slice(k, k + int(chunk))
        rows[sl] = _cells_reference(flat_I[sl], flat_S[sl], mu0, s0, *rules)[:, :6]
    cells = np.ascontiguousarray(rows.T.reshape(6, F, C))
    cells[0] -= _HALF_LOG_2PI + math.log(s0)
    p, fl = _summaries_reference(cells, logpi, mu0, s0)
    _check_resolution(I, S, past, cells[0], logpi)
    return _result(cells, p, fl, (mu0, s0, int(nodes), int(segment_nodes)), logpi)


def add_observation(info, score, footprint, excess_ppm, obs_var) -> None:
    """Add one observation per flight to the running sums, in place.

    ``info += k^2 / R`` and ``score += k (c - b) / R`` for every candidate, footprints below
    :data:`~fluxpilot.inference.exact.FOOTPRINT_FLOOR` counting as 0.

    Parameters
    ----------
    info, score : ndarray, shape (flights, C), float64
        Running sums, updated in place.
    footprint : array_like, shape (flights, C)
        ``k(c)`` at this observation's receptor (ppm per mg m^-2 s^-1), >= 0.
    excess_ppm : array_like, shape (flights,)
        ``c - b``: the observation above background (ppm).
    obs_var : float or array_like, shape (flights,)
        Its error variance R (ppm^2), > 0.

    Examples
    --------
    >>> I, S = np.zeros((1, 2)), np.zeros((1, 2))
    >>> add_observation(I, S, [[0.5, 0.0]], [10.0], 25.0)
    >>> I, S
    (array([[0.01, 0.  ]]), array([[0.2, 0. ]]))
    """
    _check_running_sums(info, score)
    k = usable_footprint(footprint)
    if k.shape != info.shape or score.shape != info.shape:
        raise ValueError(f"`footprint` {k.shape}, `info` {info.shape} and `score` "
                         f"{score.shape} must all be shaped (flights, candidates)")
    w = _add_score(score, k, excess_ppm, obs_var)
    w *= k
    info += w


def _check_running_sums(info, score) -> None:
    """Refuse (TypeError) running sums that cannot take an update in place: both must be
    writeable float64 numpy arrays, checked before either is written. In float32 the sums of
    a 0.1 ppm sensor lose the digits that tell cells apart (the most probable cell had
    changed); a sum that refuses the write after the other took it counts the observation
    twice when it is added again. Shared with the pair sums."""
    for name, a in (("info", info), ("score", score)):
        if not isinstance(a, np.ndarray) or a.dtype != np.float64 or not a.flags.writeable:
            what = (type(a).__name__ if not isinstance(a, np.ndarray) else
                    f"an array of {a.dtype}" if a.dtype != np.float64 else
                    "a read-only array")
            raise TypeError(f"`{name}` must be a writeable float64 numpy array (the running "
                            f"sums are updated in place), got {what}")


def _add_score(score, k, excess_ppm, obs_var) -> np.ndarray:
    """``score += k (c - b) / R`` in place (``k``, ``score``: (flights, C)); returns ``k / R``,
    from which the caller forms its information term. Shared with the pair sums."""
    F = score.shape[0]
    d = np.broadcast_to(np.asarray(excess_ppm, dtype=float), (F,))
    R = np.broadcast_to(np.asarray(obs_var, dtype=float), (F,))
    if np.any(~(R > 0)):
        raise ValueError("`obs_var` must be > 0")
    # a negative footprint would add information the plume cannot give (and the running
    # sums are the whole belief: nothing downstream could tell)
    if not np.all(k >= 0) or not np.all(np.isfinite(k)):
        raise ValueError("`footprint` must be finite and >= 0 (ppm per mg m^-2 s^-1)")
    if not np.all(np.isfinite(d)):
        raise ValueError("`excess_ppm` must be finite")
    w = k / R[:, None]
    score += w * d[:, None]
    return w


def changed_cells(info, score, footprint, excess_ppm, obs_var, *, prior_log_mean: float,
                  prior_log_sd: float, rtol: float = 1e-14) -> np.ndarray:
    """Where one observation changes the running sums by more than ``rtol``, relatively.

    The ``changed`` mask for :func:`location_posterior`'s ``previous=``: an increment
    ``dI = k^2 / R`` counts if ``dI > rtol (I + 1 / E phi^2)`` and ``dS = k (c - b) / R`` if
    ``|dS| > rtol (|S| + sqrt(I) + 1 / E phi)`` (prior moments), so candidates the footprint only
    grazes keep their results; ``rtol=0`` flags every ``k > 0``. Call it with the sums before
    the observation is added.

    Returns
    -------
    ndarray of bool, shape (flights, C)

    Examples
    --------
    >>> I, S = np.zeros((1, 3)), np.zeros((1, 3))
    >>> changed_cells(I, S, [[0.5, 1e-30, 0.0]], [10.0], 75.0, prior_log_mean=np.log(100.0),
    ...               prior_log_sd=np.log(3.0)).tolist()
    [[True, False, False]]
    """
    I = np.asarray(info, dtype=float)
    S = np.asarray(score, dtype=float)
    k = usable_footprint(footprint)
    F = I.shape[0]
    d = np.broadcast_to(np.asarray(excess_ppm, dtype=float), (F,))[:, None]
    R = np.broadcast_to(np.asarray(obs_var, dtype=float), (F,))[:, None]
    v = float(prior_log_sd) ** 2
    m1 = math.exp(float(prior_log_mean) + 0.5 * v)
    m2 = math.exp(min(2.0 * float(prior_log_mean) + 2.0 * v, 709.0))
    dI = k * k / R
    dS = k * d / R
    return (dI > rtol * (I + 1.0 / m2)) | (np.abs(dS) > rtol * (np.abs(S) + np.sqrt(I) + 1.0 / m1))


def predictive_moments(post: LocationPosterior, footprint, *, obs_var=0.0):
    """Moments of a next observation's excess ``k_r(c) phi (+ e)`` under the joint posterior.

    Parameters
    ----------
    post : LocationPosterior
    footprint : array_like, shape (flights, C) or (flights, A, C)
        ``k_r(c)``: footprint of each candidate at the receptor (or at each of ``A``
        candidate receptors), ppm per mg m^-2 s^-1.
    obs_var : float or array_like broadcasting to the receptors' shape, optional
        Observation error variance R (ppm^2) to add to the variances; 0 gives the moments of
        the noise-free excess.

    Returns
    -------
    mean_cell, var_cell : ndarray, shape of ``footprint``
        ``k E[phi | c]`` and ``k^2 Var[phi | c] + R``: given the source at ``c`` (ppm, ppm^2).
    mean, var : ndarray, shape (flights,) or (flights, A)
        Mixed over the cells: ``m = sum_c p_c k E[phi | c]`` and
        ``sum_c p_c (k^2 Var[phi | c] + (k E[phi | c] - m)^2) + R``.

    Examples
    --------
    >>> k = np.array([[0.8, 0.0]])
    >>> post = location_posterior(k**2 / 75.0, k * 200.0 / 75.0,
    ...                           prior_log_mean=np.log(100.0), prior_log_sd=np.log(3.0))
    >>> mc, vc, m, v = predictive_moments(post, k, obs_var=75.0)
    >>> bool(np.isclose(m[0], 0.8 * post.mean_flux[0, 0]))
    True
    """
    k = np.asarray(footprint, dtype=float)
    F, C = post.p.shape
    if k.ndim == 2 and k.shape == (F, C):
        p, m, v = post.p, post.mean_flux, post.var_flux
    elif k.ndim == 3 and k.shape[0] == F and k.shape[2] == C:
        p, m, v = post.p[:, None, :], post.mean_flux[:, None, :], post.var_flux[:, None, :]
    else:
        raise ValueError(f"`footprint` must be shaped (flights, C) = {(F, C)} or (flights, A, "
                         f"C), got {k.shape}")
    R = np.asarray(obs_var, dtype=float)
    if not (np.all(R >= 0) and np.all(np.isfinite(R))):
        raise ValueError("`obs_var` must be a finite variance >= 0 (ppm^2)")
    if not (np.all(k >= 0) and np.all(np.isfinite(k))):
        raise ValueError("`footprint` must be finite and >= 0 (ppm per mg m^-2 s^-1)")
    mean_cell = k * m
    var_cell = k * k * v
    mean = np.sum(p * mean_cell, axis=-1)
    var = np.sum(p * (var_cell + (mean_cell - mean[..., None]) ** 2), axis=-1) + R
    return mean_cell, var_cell + R[..., None] if R.ndim else var_cell + R, mean, var


# --------------------------------------------------------------------------------------------
# The flux marginal: CDF, quantiles and CRPS on a per-flight grid (evaluation, slower)
# --------------------------------------------------------------------------------------------
# Each flight's grid of u = ln(flux) is the union, over the candidates with p_c > 1e-15, of
# 121 points at 1/6 of a width over +-10 widths around each mode (its curvature width) and
# around the conditional mean (the conditional sd), thinned where candidates overlap to at most
# 1.5 of the finest spacing required there, plus the points asked for. The mixture density
# sum_c p_c p(u | c) is evaluated exactly at the points and the midpoints; the CDF integrates
# the quadratic through them (exact for quadratics), quantiles invert that cubic, and the CRPS
# int (F(phi) - 1{phi >= y})^2 dphi = int (F(u) - 1{u >= ln y})^2 e^u du is Simpson's rule on
# the grid with ln y inserted, each interval cut into steps of at most 0.02 (e^u varies there).

_GRID_HALF = 10.0                # widths each side
_GRID_STEP = 6.0                 # points per width
_GRID_PMIN = 1e-15               # candidates below this probability are left out
_CRPS_STEP = 0.02                # longest Simpson step of the CRPS integral in u


@njit(inline="always", error_model="numpy")
def _log_density(u, I, S, mu0, s0, q, method, ur, lz, logint):
    """ln p(u | c) of one candidate: exact, from its _cell results."""
    if method == METHOD_PRIOR:
        z = (u - mu0) / s0
        return -0.5 * z * z - (_HALF_LOG_2PI + math.log(s0))
    if method == METHOD_SERIES:
        x = math.exp(min(u, 709.0))
        return -0.5 * q * (u - mu0) ** 2 + x * (S - 0.5 * I * x) - logint
    xr = math.exp(min(ur, 709.0))
    d = ur - mu0
    r = -q * d + xr * (S - I * xr)
    t = u - ur
    return _dg(t, math.expm1(t), q, d, r, 0.5 * I * xr * xr) - lz


@njit(parallel=True, cache=True, error_model="numpy")
def _marginal_kernel(info, score, logpi, mu0, s0, ghx, ghlw, glx, glw, xs, qs, ylog,
                     cdf_out, q_out, crps_out):
    F, C = info.shape
    q = 1.0 / (s0 * s0)
    half_log = _HALF_LOG_2PI + math.log(s0)
    npg = int(2 * _GRID_HALF * _GRID_STEP) + 1
    for f in prange(F):
        rows = np.empty((C, 12))
        _cells_row(info[f], score[f], mu0, s0, ghx, ghlw, glx, glw, False, np.zeros(1, np.bool_),
                   rows)
        top = -np.inf
        for c in range(C):
            top = max(top, logpi[c] + rows[c, 0] - half_log)
        tot = 0.0
        for c in range(C):
            tot += math.exp(logpi[c] + rows[c, 0] - half_log - top)
        lzt = top + math.log(tot)
        pc = np.empty(C)
        nkeep = 0
        for c in range(C):
            pc[c] = math.exp(logpi[c] + rows[c, 0] - half_log - lzt)
            if pc[c] > _GRID_PMIN:
                nkeep += 1
        # -- candidate grid points (position, required spacing; 0 = a point asked for)
        nx = xs.shape[1]
        n = nkeep * 3 * npg + nx + 1
        pos = np.empty(n)
        req = np.empty(n)
        lo_c = np.full(C, np.inf)
        hi_c = np.full(C, -np.inf)
        m = 0
        for c in range(C):
            if not pc[c] > _GRID_PMIN:
                continue
            for k in range(3):
                if k == 0:
                    centre, w = rows[c, _R_U1], rows[c, _R_S1]
                elif k == 1:
                    centre, w = rows[c, _R_U2], rows[c, _R_S2]
                else:
                    centre, w = rows[c, _R_MU], math.sqrt(rows[c, _R_VU])
                if not (w > 0.0 and centre == centre):
                    continue
                h = w / _GRID_STEP
                a = centre - _GRID_HALF * w
                lo_c[c] = min(lo_c[c], a)
                hi_c[c] = max(hi_c[c], centre + _GRID_HALF * w)
                for j in range(npg):
                    pos[m] = a + j * h
                    req[m] = h
                    m += 1
        for j in range(nx):
            if xs[f, j] == xs[f, j]:
                pos[m] = xs[f, j]
                req[m] = 0.0
                m += 1
        if ylog[f] == ylog[f]:
            pos[m] = ylog[f]
            req[m] = 0.0
            m += 1
        order = np.argsort(pos[:m])
        grid = np.empty(m)
        G = 0
        for i in range(m):
            v = pos[order[i]]
            hreq = req[order[i]]
            if G == 0:
                grid[0] = v
                G = 1
            elif v > grid[G - 1] and (hreq == 0.0 or v - grid[G - 1] >= 0.5 * hreq):
                grid[G] = v
                G += 1
        grid = grid[:G]
        # -- the mixture density at the points and the midpoints
        dens = np.zeros(G)
        densm = np.zeros(max(G - 1, 0))
        for c in range(C):
            if not pc[c] > _GRID_PMIN:
                continue
            i0 = np.searchsorted(grid, lo_c[c])
            i1 = np.searchsorted(grid, hi_c[c], side="right")
            meth = rows[c, _R_METHOD]
            ur = rows[c, _R_U1]
            lz = rows[c, 11]
            li = rows[c, 0]
            for i in range(max(i0 - 1, 0), min(i1 + 1, G)):
                dens[i] += pc[c] * math.exp(_log_density(grid[i], info[f, c], score[f, c], mu0,
                                                         s0, q, meth, ur, lz, li))
                if i + 1 < G:
                    um_ = 0.5 * (grid[i] + grid[i + 1])
                    densm[i] += pc[c] * math.exp(_log_density(um_, info[f, c], score[f, c],
                                                              mu0, s0, q, meth, ur, lz, li))
        # -- CDF at the points (quadratic through point, midpoint, point) and midpoints
        cdf = np.zeros(G)
        cdfm = np.zeros(max(G - 1, 0))
        for i in range(G - 1):
            h = grid[i + 1] - grid[i]
            cdfm[i] = cdf[i] + h / 24.0 * (5.0 * dens[i] + 8.0 * densm[i] - dens[i + 1])
            cdf[i + 1] = cdf[i] + h / 6.0 * (dens[i] + 4.0 * densm[i] + dens[i + 1])
        total = cdf[G - 1] if G > 1 else 1.0
        for i in range(G):
            cdf[i] /= total
        for i in range(G - 1):
            cdfm[i] /= total
            densm[i] /= total
        for i in range(G):
            dens[i] /= total
        for j in range(nx):
            x = xs[f, j]
            if not x == x:
                cdf_out[f, j] = np.nan
            elif x < grid[0]:
                cdf_out[f, j] = 0.0
            elif x > grid[G - 1]:
                cdf_out[f, j] = 1.0
            else:
                cdf_out[f, j] = cdf[np.searchsorted(grid, x)]
        # -- quantiles: invert the cubic CDF of the interval by Newton from the linear guess
        for j in range(qs.shape[0]):
            target = qs[j]
            i = np.searchsorted(cdf, target, side="right") - 1
            if i < 0:
                q_out[f, j] = math.exp(grid[0])
                continue
            if i >= G - 1:
                q_out[f, j] = math.exp(grid[G - 1])
                continue
            h = grid[i + 1] - grid[i]
            # density on the interval as a quadratic in s = t / h: a0 + a1 s + a2 s^2
            a0 = dens[i]
            a1 = -3.0 * dens[i] + 4.0 * densm[i] - dens[i + 1]
            a2 = 2.0 * dens[i] - 4.0 * densm[i] + 2.0 * dens[i + 1]
            span = cdf[i + 1] - cdf[i]
            s = (target - cdf[i]) / span if span > 0.0 else 0.5
            for _ in range(8):
                val = cdf[i] + h * (a0 * s + 0.5 * a1 * s * s + a2 * s * s * s / 3.0) - target
                der = h * (a0 + a1 * s + a2 * s * s)
                if not der > 0.0:
                    break
                sn = min(max(s - val / der, 0.0), 1.0)
                if abs(sn - s) < 1e-13:
                    s = sn
                    break
                s = sn
            q_out[f, j] = math.exp(grid[i] + s * h)
        # -- CRPS against the truth: Simpson on sub-intervals of at most _CRPS_STEP in u, the
        #    CDF inside an interval from the quadratic density through its three values
        y = ylog[f]
        if y == y:
            acc = 0.0
            for i in range(G - 1):
                a = grid[i]
                h = grid[i + 1] - a
                right = a >= y                               # the interval lies right of ln y
                a0 = dens[i]
                a1 = -3.0 * dens[i] + 4.0 * densm[i] - dens[i + 1]
                a2 = 2.0 * dens[i] - 4.0 * densm[i] + 2.0 * dens[i + 1]
                nsub = max(1, int(math.ceil(h / _CRPS_STEP)))
                ds = 1.0 / nsub
                for k in range(nsub):
                    sub = 0.0
                    for jj in range(3):
                        sv = (k + 0.5 * jj) * ds
                        fv = cdf[i] + h * sv * (a0 + sv * (0.5 * a1 + sv * a2 / 3.0))
                        if right:
                            fv -= 1.0
                        wgt = 4.0 if jj == 1 else 1.0
                        sub += wgt * fv * fv * math.exp(a + sv * h)
                    acc += h * ds / 6.0 * sub
            ey = math.exp(y)
            if y < grid[0]:
                acc += math.exp(grid[0]) - ey
            elif y > grid[G - 1]:
                acc += ey - math.exp(grid[G - 1])
            crps_out[f] = acc
        else:
            crps_out[f] = np.nan


def _marginal(info, score, prior_log_mean, prior_log_sd, log_prior, nodes, segment_nodes,
              xs=None, qs=None, ylog=None):
    I, S, _ = _checked_sums(info, score)
    F, C = I.shape
    mu0, s0, logpi = _check_prior(prior_log_mean, prior_log_sd, log_prior, C)
    rules = _rules(nodes, segment_nodes)
    xs = np.zeros((F, 0)) if xs is None else np.ascontiguousarray(xs, dtype=float)
    qs = np.zeros(0) if qs is None else np.ascontiguousarray(qs, dtype=float)
    ylog = np.full(F, np.nan) if ylog is None else np.ascontiguousarray(ylog, dtype=float)
    cdf = np.empty(xs.shape)
    quant = np.empty((F, qs.size))
    crps = np.empty(F)
    _marginal_kernel(I, S, logpi, mu0, s0, *rules, xs, qs, ylog, cdf, quant, crps)
    return cdf, quant, crps


def flux_cdf(info, score, flux, *, prior_log_mean: float, prior_log_sd: float, log_prior=None,
             nodes: int = NODES, segment_nodes: int = 24) -> np.ndarray:
    """CDF of each flight's flux marginal (the mixture over candidate cells) at ``flux``.

    Parameters
    ----------
    info, score : array_like, shape (flights, C)
        The running sums (:func:`location_posterior`).
    flux : array_like, shape (n,) or (flights, n)
        Fluxes (mg m^-2 s^-1, > 0) at which to evaluate it.
    prior_log_mean, prior_log_sd, log_prior, nodes, segment_nodes
        As in :func:`location_posterior` (more segment nodes by default: evaluation).

    Returns
    -------
    ndarray, shape (flights, n)
        ``P(phi <= flux)``; within 1e-6 of brute-force quadrature in the tests. Its
        components span their modes (and mean) +- 10 widths, so a prior-shaped lower tail
        of a weak footprint reading many noise sds, which is no mode, is cut: 5.1e-4 of CDF
        (and the 0.001 quantile 0.49 off) for a cell whose data flux is 3 prior sds above
        the median at 5 noise sds (2026-12-15). :mod:`fluxpilot.inference.marginal`'s
        tables, which end where the density has fallen 46 nats, keep it (4e-7 there).

    Examples
    --------
    With no data the marginal is the lognormal prior, whose median is e^{mu0}:

    >>> round(float(flux_cdf(np.zeros((1, 3)), np.zeros((1, 3)), [100.0],
    ...                      prior_log_mean=np.log(100.0), prior_log_sd=np.log(3.0))[0, 0]), 9)
    0.5
    """
    I = np.asarray(info)
    x = np.asarray(flux, dtype=float)
    if x.ndim == 1:
        x = np.broadcast_to(x, (I.shape[0], x.size))
    if x.ndim != 2 or x.shape[0] != I.shape[0]:
        raise ValueError(f"`flux` must be shaped (n,) or (flights, n) with flights = "
                         f"{I.shape[0]}, got {np.shape(flux)}")
    if np.any(~(x > 0)):
        raise ValueError("`flux` must be > 0")
    return _marginal(info, score, prior_log_mean, prior_log_sd, log_prior, nodes,
                     segment_nodes, xs=np.log(x))[0]


def flux_quantiles(info, score, q, *, prior_log_mean: float, prior_log_sd: float,
                   log_prior=None, nodes: int = NODES, segment_nodes: int = 24) -> np.ndarray:
    """Quantiles (mg m^-2 s^-1) of each flight's flux marginal.

    Parameters
    ----------
    q : array_like, shape (nq,)
        Probabilities in (0, 1), e.g. ``[0.05, 0.95]`` for the 90 % interval.

    Other parameters as in :func:`flux_cdf`.

    Returns
    -------
    ndarray, shape (flights, nq)

    Examples
    --------
    >>> lo, hi = flux_quantiles(np.zeros((1, 2)), np.zeros((1, 2)), [0.05, 0.95],
    ...                         prior_log_mean=np.log(100.0), prior_log_sd=np.log(3.0))[0]
    >>> round(float(lo), 2), round(float(hi), 2)    # 100 * 3 ** (-+1.6449)
    (16.41, 609.25)
    """
    qs = np.atleast_1d(np.asarray(q, dtype=float))
    if qs.ndim != 1 or np.any(~((qs > 0) & (qs < 1))):
        raise ValueError(f"`q` must be probabilities in (0, 1), got {q!r}")
    return _marginal(info, score, prior_log_mean, prior_log_sd, log_prior, nodes,
                     segment_nodes, qs=qs)[1]


def crps_location(info, score, truth, *, prior_log_mean: float, prior_log_sd: float,
                  log_prior=None, nodes: int = NODES, segment_nodes: int = 24) -> np.ndarray:
    """CRPS (mg m^-2 s^-1) of each flight's flux marginal against the true flux.

    ``CRPS = int (F(phi) - 1{phi >= y})^2 dphi`` with ``F`` the marginal's CDF (the mixture
    over candidate cells; notes above this function's source).

    Parameters
    ----------
    truth : float or array_like, shape (flights,)
        True flux (mg m^-2 s^-1, > 0).

    Other parameters as in :func:`flux_cdf`.

    Returns
    -------
    ndarray, shape (flights,)

    Examples
    --------
    For one candidate it is the CRPS of the known-location exact posterior:

    >>> from fluxpilot.inference.exact import crps_exact
    >>> I, S = np.array([[0.02]]), np.array([[4.0]])
    >>> a = crps_location(I, S, 180.0, prior_log_mean=np.log(100.0), prior_log_sd=np.log(3.0))
    >>> b = crps_exact(I[:, 0], S[:, 0], 180.0, prior_log_mean=np.log(100.0),
    ...                prior_log_sd=np.log(3.0), points=20001)
    >>> bool(np.isclose(a[0], b[0], rtol=1e-4))
    True
    """
    I = np.asarray(info)
    y = np.broadcast_to(np.asarray(truth, dtype=float), (I.shape[0],))
    if np.any(~(y > 0)):
        raise ValueError("`truth` must be > 0")
    return _marginal(info, score, prior_log_mean, prior_log_sd, log_prior, nodes,
                     segment_nodes, ylog=np.log(y))[2]
