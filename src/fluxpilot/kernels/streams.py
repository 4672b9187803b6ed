"""Random streams for the compiled kernels.

The hot kernels draw about 10^10 normal deviates per training, one independent stream per
flight so that the numbers do not depend on how many threads run. Each stream is an
xoshiro256++ generator whose 256-bit state is expanded by splitmix64 from one 64-bit seed, and
the seeds themselves are drawn from the single ``numpy.random.Generator`` the caller passes
down (:func:`draw_seeds`). Normal deviates come from a 256-layer ziggurat
(Marsaglia & Tsang 2000), the method numpy uses too.

References: Blackman & Vigna, "Scrambled linear pseudorandom number generators", ACM TOMS 2021;
Marsaglia & Tsang, "The ziggurat method for generating random variables", JSS 2000.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange, uint64, float64, int64

__all__ = ["check_generator", "draw_seeds", "normals_for_seeds", "standard_normal", "uniform"]


def _ziggurat_tables(n: int = 256, r: float = 3.6541528853610088, v: float = 0.00492867323399):
    """Layer edges ``x[0..n]`` (x[0] = v / f(r) is the base strip's virtual width) and f(x)."""
    f = lambda t: math.exp(-0.5 * t * t)  # noqa: E731 - unnormalised normal density
    x = np.zeros(n + 1)
    x[0] = v / f(r)
    x[1] = r
    for i in range(2, n):
        x[i] = math.sqrt(-2.0 * math.log(v / x[i - 1] + f(x[i - 1])))
    x[n] = 0.0
    return x, np.exp(-0.5 * x * x)


_ZX, _ZF = _ziggurat_tables()
_TWO53 = 1.0 / 9007199254740992.0


@njit(inline="always")
def _rotl(x, k):
    return (x << uint64(k)) | (x >> uint64(64 - k))


@njit(inline="always")
def seed_state(seed, s):
    """Fill the 4-word xoshiro state ``s`` from a 64-bit seed by splitmix64."""
    z = uint64(seed)
    for j in range(4):
        z += uint64(0x9E3779B97F4A7C15)
        w = z
        w = (w ^ (w >> uint64(30))) * uint64(0xBF58476D1CE4E5B9)
        w = (w ^ (w >> uint64(27))) * uint64(0x94D049BB133111EB)
        s[j] = w ^ (w >> uint64(31))


@njit(inline="always")
def _u64(s0, s1, s2, s3):
    """xoshiro256++ step of a state held in four scalars: (output, the new state).

    The generators below run on scalars so that a loop of draws keeps the state in
    registers; through the 4-word array, every draw stored and reloaded it (the compiler
    cannot tell that the kernel's float arrays do not alias it)."""
    result = _rotl(s0 + s3, 23) + s0
    t = s1 << uint64(17)
    s2 ^= s0
    s3 ^= s1
    s1 ^= s2
    s0 ^= s3
    s2 ^= t
    s3 = _rotl(s3, 45)
    return result, s0, s1, s2, s3


@njit(inline="always")
def _unit(r):
    """The top 53 bits of ``r`` as a uniform on [0, 1). Converted as a signed integer, which
    is exact below 2**53 and one instruction; x86 without AVX-512 has no unsigned one."""
    return float64(int64(r >> uint64(11))) * _TWO53


@njit(inline="always")
def _uniform(s0, s1, s2, s3):
    r, s0, s1, s2, s3 = _u64(s0, s1, s2, s3)
    return _unit(r), s0, s1, s2, s3


@njit(inline="always")
def _normal(s0, s1, s2, s3):
    """Standard normal deviate by the ziggurat method: (deviate, the new state)."""
    X = _ZX
    FX = _ZF
    while True:
        r, s0, s1, s2, s3 = _u64(s0, s1, s2, s3)
        i = int64(r & uint64(255))
        x = _unit(r) * X[i]
        if x < X[i + 1]:
            break  # inside the layer's rectangle: ~98.5 % of draws
        if i == 0:  # base strip beyond r: sample the tail exactly
            while True:
                u, s0, s1, s2, s3 = _uniform(s0, s1, s2, s3)
                xx = -math.log(1.0 - u) / X[1]
                u, s0, s1, s2, s3 = _uniform(s0, s1, s2, s3)
                yy = -math.log(1.0 - u)
                if 2.0 * yy > xx * xx:
                    break
            x = X[1] + xx
            break
        u, s0, s1, s2, s3 = _uniform(s0, s1, s2, s3)
        if FX[i] + u * (FX[i + 1] - FX[i]) < math.exp(-0.5 * x * x):
            break
    # the sign by a multiplication (exactly x or -x): a branch on a random bit is
    # mispredicted half the time, and had cost about as much as the rest of the draw
    sign = 1.0 - 2.0 * float64(int64(((r >> uint64(8)) & uint64(1)) ^ uint64(1)))
    return x * sign, s0, s1, s2, s3


@njit(inline="always")
def next_u64(s):
    """xoshiro256++ step of the 4-word state ``s`` (updated in place)."""
    r, s[0], s[1], s[2], s[3] = _u64(s[0], s[1], s[2], s[3])
    return r


@njit(inline="always")
def next_uniform(s):
    """Uniform on [0, 1) with 53 random bits."""
    u, s[0], s[1], s[2], s[3] = _uniform(s[0], s[1], s[2], s[3])
    return u


@njit(inline="always")
def next_normal(s):
    """Standard normal deviate by the ziggurat method."""
    x, s[0], s[1], s[2], s[3] = _normal(s[0], s[1], s[2], s[3])
    return x


@njit(inline="always")
def normals_into(s, out):
    """``out[:] =`` the next ``len(out)`` normal deviates of the stream ``s``, in order (the
    numbers ``next_normal`` would give one by one), the state kept in registers between them."""
    s0, s1, s2, s3 = s[0], s[1], s[2], s[3]
    for m in range(out.shape[0]):
        x, s0, s1, s2, s3 = _normal(s0, s1, s2, s3)
        out[m] = x
    s[0], s[1], s[2], s[3] = s0, s1, s2, s3


@njit(inline="always")
def next_below(s, n):
    """Uniform integer in [0, n) for small n (Lemire's multiply-shift, bias < n / 2**32)."""
    return int64(((next_u64(s) >> uint64(32)) * uint64(n)) >> uint64(32))


def check_generator(rng, name: str = "rng") -> None:
    """Refuse anything but a ``numpy.random.Generator`` (TypeError naming the argument): the
    package passes one generator down and never seeds a fresh one, so an int seed or None
    here is a caller's mistake (it had been an AttributeError from inside the draw)."""
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"`{name}` must be a numpy.random.Generator, passed down from the "
                        f"caller (numpy.random.default_rng(seed) once), got "
                        f"{type(rng).__name__}")


def seeded_generator(rng, name: str = "rng") -> np.random.Generator:
    """``rng`` itself, or ``numpy.random.default_rng(rng)`` for an integer seed (or a
    ``SeedSequence`` or bit generator); anything else
    (None, which would draw fresh, unrepeatable entropy; a float; ``random.Random``) is a
    TypeError naming the argument (numpy's "SeedSequence expects int" had named none)."""
    if isinstance(rng, np.random.Generator):
        return rng
    if isinstance(rng, (int, np.integer)) and not isinstance(rng, (bool, np.bool_)) and rng >= 0:
        return np.random.default_rng(int(rng))
    if isinstance(rng, (np.random.SeedSequence, np.random.BitGenerator)):
        return np.random.default_rng(rng)          # seeded too, as default_rng takes them
    raise TypeError(f"`{name}` must be a numpy.random.Generator or an integer seed >= 0, got "
                    + ("None (a seed is required: the same seed gives the same numbers)"
                       if rng is None else f"{type(rng).__name__} {rng!r}"))


def draw_seeds(rng: np.random.Generator, n: int) -> np.ndarray:
    """``n`` independent 64-bit stream seeds drawn from ``rng``, shape (n,) uint64."""
    check_generator(rng)
    return rng.integers(0, np.iinfo(np.uint64).max, size=n, dtype=np.uint64, endpoint=True)


@njit(parallel=True, cache=True)
def _fill_rows(seeds, cols, normal):
    """Row i holds the first ``cols`` normals (or uniforms) of the stream seeded by seeds[i]."""
    n = seeds.shape[0]
    out = np.empty((n, cols))
    for i in prange(n):
        s = np.empty(4, dtype=np.uint64)
        seed_state(seeds[i], s)
        if normal:
            normals_into(s, out[i])
        else:
            for j in range(cols):
                out[i, j] = next_uniform(s)
    return out


def normals_for_seeds(seeds: np.ndarray, count: int) -> np.ndarray:
    """The first ``count`` normals of each seed's stream, shape (len(seeds), count).

    A kernel that seeds flight ``f`` with ``seeds[f]`` and draws ``count`` normals consumes
    exactly row ``f``; tests use this to replay a kernel's randomness in plain numpy.
    """
    return _fill_rows(np.ascontiguousarray(seeds, dtype=np.uint64), int(count), True)


def _rows(shape) -> tuple[int, int]:
    shape = (shape,) if np.isscalar(shape) else tuple(shape)
    size = int(np.prod(shape)) if shape else 1
    cols = shape[-1] if shape and shape[-1] > 0 else 1
    return (size // cols if cols else 0), cols


def standard_normal(rng: np.random.Generator, shape) -> np.ndarray:
    """Standard normal deviates of the given shape, seeded from ``rng`` (fast, parallel).

    One stream per row of the last axis, so the values do not depend on the thread count.
    """
    shape = (shape,) if np.isscalar(shape) else tuple(shape)
    rows, cols = _rows(shape)
    return _fill_rows(draw_seeds(rng, rows), cols, True).reshape(shape)


def uniform(rng: np.random.Generator, shape) -> np.ndarray:
    """Uniform deviates on [0, 1) of the given shape, seeded from ``rng``."""
    shape = (shape,) if np.isscalar(shape) else tuple(shape)
    rows, cols = _rows(shape)
    return _fill_rows(draw_seeds(rng, rows), cols, False).reshape(shape)
