"""fluxpilot: drone-based greenhouse-gas flux inference and flight planning.

The package is layered; each subpackage imports only those below it (its ``__init__`` says
which), so the drawn house has no circle:

==============  ===================================================================
``cli``         the ``fluxpilot`` command line (top)
``experiments`` run folders, closed-loop evaluation, the paper's reproduction, progress
``viz``         figures (PNG, units on every axis)
``survey``      field use: flight logs, inference from a log, flight plans
``agents``      the policy protocol, baselines and planners, Q-learning
``env``         the batched sampling dynamics, rewards, Gymnasium views
``inference``   ES-MDA, the exact posterior, scores
``model``       dispersion, the plume, footprints, the grid and moves, sensing
``config``      the scenario tree, TOML files, validation
``kernels``     compiled random streams and elementary functions
``errors``,     the foundation: domain errors; atomic, never-overwriting file output
``files``
==============  ===================================================================

``import fluxpilot`` loads only the configuration; the Gymnasium environments are registered
when :mod:`fluxpilot.env` is imported.
"""

from importlib.metadata import PackageNotFoundError, version as _version

try:
    __version__ = _version("fluxpilot")
except PackageNotFoundError:  # pragma: no cover - running from a source tree
    __version__ = "0.0.0+unknown"

from fluxpilot.config import PAPER, Scenario, load_scenario  # noqa: E402
from fluxpilot.errors import FluxpilotError, ScenarioError  # noqa: E402

__all__ = ["PAPER", "FluxpilotError", "Scenario", "ScenarioError", "__version__",
           "load_scenario"]
