"""Figures: PNGs with units on every axis, built on matplotlib's ``Figure`` without pyplot.

Holds :mod:`~fluxpilot.viz.figures` (fields, paths, learning curves, CRPS by step),
:mod:`~fluxpilot.viz.survey` (the figure of ``fluxpilot infer --plot``),
:mod:`~fluxpilot.viz.location` (a survey's location posterior maps and its scores after every
observation), :mod:`~fluxpilot.viz.sweep` (the sensitivity figure of ``fluxpilot sweep --plot``) and
:mod:`~fluxpilot.viz.worlds` (policies flown in the same example worlds, for the survey study).

May import: :mod:`fluxpilot.survey`, :mod:`fluxpilot.model`, :mod:`fluxpilot.config`,
:mod:`fluxpilot.files`, :mod:`fluxpilot.errors`.
"""
