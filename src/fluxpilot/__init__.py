"""fluxpilot: drone-based greenhouse-gas flux inference and flight planning.

The numerical core flows one way: :mod:`~fluxpilot.config.scenario` -> :mod:`~fluxpilot.model.plume`
(footprint) -> :mod:`~fluxpilot.inference.assimilation` and :mod:`~fluxpilot.inference.scores` ->
environment -> agents -> evaluation -> report.
"""

from importlib.metadata import PackageNotFoundError, version as _version

try:
    __version__ = _version("fluxpilot")
except PackageNotFoundError:  # pragma: no cover - running from a source tree
    __version__ = "0.0.0+unknown"

from fluxpilot.errors import FluxpilotError, ScenarioError  # noqa: E402
from fluxpilot.config.scenario import PAPER, Scenario, load_scenario  # noqa: E402

__all__ = ["PAPER", "FluxpilotError", "Scenario", "ScenarioError", "__version__",
           "load_scenario"]


def _register_gymnasium_env() -> None:
    # Registering needs only the entry-point strings: fluxpilot.env.dynamics is imported on first make().
    import gymnasium

    if "fluxpilot/DroneFlux-v0" not in gymnasium.registry:
        gymnasium.register(id="fluxpilot/DroneFlux-v0", entry_point="fluxpilot.env.dynamics:DroneFluxEnv",
                           vector_entry_point="fluxpilot.env.dynamics:DroneFluxVectorEnv")


_register_gymnasium_env()
