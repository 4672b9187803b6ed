"""The forward model: dispersion curves, the Gaussian plume, footprints, the grid and sensing.

Holds :mod:`~fluxpilot.model.dispersion` (ISC3 coefficients of the stability classes),
:mod:`~fluxpilot.model.plume` (steady Gaussian plume with ground reflection, ppm),
:mod:`~fluxpilot.model.footprint` (the plume as a linear operator on the grid, built once per
weather state), :mod:`~fluxpilot.model.grid` (cells, moves, masks, with compiled twins) and
:mod:`~fluxpilot.model.sensing` (synthetic noisy observations) and
:mod:`~fluxpilot.model.weather` (weather drawn per flight, and the compiled plume kernels of
the cell offsets under it).

May import: :mod:`fluxpilot.config`, :mod:`fluxpilot.kernels`, :mod:`fluxpilot.errors`.
Pure numerics: no files, command line or plots.
"""
