"""Configuration: the scenario tree, its TOML files and the validation of every key.

Holds :mod:`~fluxpilot.config.scenario` (the frozen dataclasses, the built-in ``paper``
scenario, named starts), :mod:`~fluxpilot.config.validation` (declared physical ranges, one
message style), :mod:`~fluxpilot.config.stability` (the names of the stability classes) and
:mod:`~fluxpilot.config.toml` (reading and writing scenario files),
:mod:`~fluxpilot.config.distributions` (keys that vary between flights).

May import: :mod:`fluxpilot.errors` only. Everything else builds on it.
"""

from fluxpilot.config.scenario import BUILTIN, PAPER, SURVEY, Scenario, resolve_start
from fluxpilot.config.toml import load_scenario, scenario_from_mapping, scenario_to_toml

__all__ = ["BUILTIN", "PAPER", "SURVEY", "Scenario", "load_scenario", "resolve_start", "scenario_from_mapping",
           "scenario_to_toml"]
