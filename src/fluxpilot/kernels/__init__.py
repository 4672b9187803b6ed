"""Compiled building blocks of the hot kernels: per-flight random streams and a vectorisable exp.

Holds :mod:`~fluxpilot.kernels.streams` (xoshiro256++ streams seeded from the caller's
``numpy.random.Generator``, ziggurat normals) and :mod:`~fluxpilot.kernels.fastmath`.

May import: nothing from fluxpilot.
"""
