"""Policies named on the command line: a registered name, a user's path, or a run folder.

``POLICY`` is one of

* a registered policy (:data:`fluxpilot.agents.POLICIES`): ``grid``, ``tomax``, ``random``,
  ``optimal``, ...;
* ``path:FILE`` or ``path:x,y;x,y;...``: a user's own flight (a plan written by ``fluxpilot
  plan``, GeoJSON or CSV, or cells as text; :func:`fluxpilot.survey.plans.read_path`);
* a run folder written by ``fluxpilot train`` (any agent kind), which brings its own
  scenario.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from fluxpilot.agents import POLICIES, Policy, get_policy
from fluxpilot.agents.baselines import PathPolicy
from fluxpilot.config.scenario import PAPER, Scenario
from fluxpilot.config.toml import scenario_differences
from fluxpilot.errors import FluxpilotError
from fluxpilot.experiments.runs import Run, load_run
from fluxpilot.model.footprint import Footprint, scenario_footprint
from fluxpilot.survey.plans import read_path

__all__ = ["ResolvedPolicy", "resolve_policy"]


@dataclass(frozen=True)
class ResolvedPolicy:
    """A policy with the scenario and footprint it acts on (and its run, if trained)."""

    policy: Policy
    scenario: Scenario
    footprint: Footprint | None
    """The paper world's shared footprint; ``None`` in a survey (one kernel per flight)."""
    run: Run | None = None


def _shown(v) -> str:
    """A scenario value in a message: TOML-like, at most 40 characters."""
    text = "none" if v is None else repr(v) if isinstance(v, str) else str(v)
    return text if len(text) <= 40 else text[:37] + "..."


def resolve_policy(spec: str, scenario: Scenario | None = None,
                   footprint: Footprint | None = None) -> ResolvedPolicy:
    """The policy ``spec`` names (module notes), on ``scenario`` (default: the paper's, or the
    run's own).

    Raises
    ------
    FluxpilotError
        Unknown name, a bad path, or a run trained on a different scenario than the one given.
    """
    if spec.startswith("path:"):
        s = scenario or PAPER
        source = spec[len("path:"):]
        cells = read_path(source)
        try:
            policy = PathPolicy(cells, s, name="path")
        except FluxpilotError as exc:     # name the file the cells came from
            if not Path(source).is_file():
                raise
            raise FluxpilotError(f"{source}: {exc}") from None
        k = footprint or scenario_footprint(s)
        return ResolvedPolicy(policy, s, k)
    if spec in POLICIES and (Path(spec) / "run.json").is_file():
        # a run trained into ./grid would otherwise be the built-in grid without a word
        raise FluxpilotError(f"{spec!r} names both the policy {spec} and the run folder "
                             f"{spec}/ here: write ./{spec} for the run folder, or run from "
                             "another folder for the policy")
    if spec in POLICIES:
        s = scenario or PAPER
        k = footprint or scenario_footprint(s)
        return ResolvedPolicy(get_policy(spec, s, k), s, k)
    p = Path(spec)
    if p.is_dir() or any(sep in spec for sep in ("/", "\\")):
        run = load_run(p)
        if scenario is not None and scenario != run.scenario:
            diff = scenario_differences(run.scenario, scenario)
            what = "; ".join(f"{k}: {_shown(a)} in the run, {_shown(b)} given"
                             for k, a, b in diff[:3])
            more = f"; {len(diff) - 3} more" if len(diff) > 3 else ""
            raise FluxpilotError(f"{p}: the run was trained on scenario {run.scenario.name!r}, "
                                 "which differs from the --scenario given"
                                 f"{f' ({what}{more})' if what else ''}; leave --scenario out")
        k = footprint or scenario_footprint(run.scenario)
        return ResolvedPolicy(run.policy(k), run.scenario, k, run)
    raise FluxpilotError(f"unknown policy {spec[:80]!r}: give a run folder written by "
                         f"`fluxpilot train`, path:FILE (or path:x,y;x,y;...) or one of: "
                         f"{', '.join(POLICIES)}")
