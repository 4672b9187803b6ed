"""Experiments: run folders, closed-loop evaluation, the paper's reproduction, progress.

Holds :mod:`~fluxpilot.experiments.runs` (run folders of any agent kind: write, resume, load),
:mod:`~fluxpilot.experiments.policies` (a policy from a name, a path or a run folder),
:mod:`~fluxpilot.experiments.evaluation` (closed-loop evaluation through the dynamics' step),
:mod:`~fluxpilot.experiments.vanhove2023` (the reproduction of van Hove, Aalstad & Pirk 2023,
named after the paper), :mod:`~fluxpilot.experiments.sweep` (sweeps of scenarios x agents x
seeds: cells, identity, resume, tables), :mod:`~fluxpilot.experiments.engines` (local worker
processes or a Dask cluster), :mod:`~fluxpilot.experiments.sensitivity` (a sweep's final CRPS
against each axis), :mod:`~fluxpilot.experiments.neural` (run folders of the neural agents),
:mod:`~fluxpilot.experiments.survey_study` (neural policies against infotaxis on the survey
scenario), :mod:`~fluxpilot.experiments.progress` (progress bars),
:mod:`~fluxpilot.experiments.budget` (memory estimates, to refuse up front what cannot fit) and
:mod:`~fluxpilot.experiments.signals` (SIGINT and SIGTERM as a flag that long work reads at
its safe points).

May import: :mod:`fluxpilot.viz`, :mod:`fluxpilot.survey`, :mod:`fluxpilot.agents`,
:mod:`fluxpilot.env`, :mod:`fluxpilot.inference`, :mod:`fluxpilot.model`,
:mod:`fluxpilot.config`, :mod:`fluxpilot.files`, :mod:`fluxpilot.errors`. Not the command line.
"""
