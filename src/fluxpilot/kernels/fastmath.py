"""Vectorisable elementary functions for the compiled kernels.

``math.exp`` in a compiled loop is a call into the C library, which the compiler cannot
vectorise; the assimilation kernel evaluates about 10^10 exponentials per training. Here exp
is a Cody-Waite range reduction and a degree-13 Taylor polynomial (|r| <= ln(2)/2, truncation
error < 2e-17), written so that LLVM vectorises the loop; the power of two is built from its
bit pattern. Accuracy: within 2 ulp of ``numpy.exp`` on [-708, 709] (tested); arguments
outside saturate at exp(-708) and exp(709).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["exp_into"]

_LOG2E = 1.4426950408889634
_LN2_HI = 6.93147180369123816490e-01  # high bits of ln 2: n * _LN2_HI is exact
_LN2_LO = 1.90821492927058770002e-10


@njit(inline="always")
def exp_into(x, out, bits):
    """``out[m] = exp(x[m])`` for 1-d float64 arrays; ``bits`` is int64 scratch of the same size."""
    n_el = x.shape[0]
    for m in range(n_el):
        v = min(max(x[m], -708.0), 709.0)
        n = math.floor(v * _LOG2E + 0.5)
        r = (v - n * _LN2_HI) - n * _LN2_LO
        p = 1.6059043836821613e-10          # 1/13!, Horner down to 1/0!
        p = p * r + 2.08767569878681e-09
        p = p * r + 2.505210838544172e-08
        p = p * r + 2.755731922398589e-07
        p = p * r + 2.7557319223985893e-06
        p = p * r + 2.48015873015873e-05
        p = p * r + 0.0001984126984126984
        p = p * r + 0.001388888888888889
        p = p * r + 0.008333333333333333
        p = p * r + 0.041666666666666664
        p = p * r + 0.16666666666666666
        p = p * r + 0.5
        p = p * r + 1.0
        p = p * r + 1.0
        out[m] = p
        bits[m] = (np.int64(n) + 1023) << 52  # the float64 2**n, as bits
    scale = bits.view(np.float64)
    for m in range(n_el):
        out[m] *= scale[m]
