"""Figures: PNGs with units on every axis, built on matplotlib's ``Figure`` without pyplot.

Holds :mod:`~fluxpilot.viz.figures` (fields, paths, learning curves, CRPS by step) and
:mod:`~fluxpilot.viz.survey` (the figure of ``fluxpilot infer --plot``).

May import: :mod:`fluxpilot.survey`, :mod:`fluxpilot.model`, :mod:`fluxpilot.config`,
:mod:`fluxpilot.files`, :mod:`fluxpilot.errors`.
"""
