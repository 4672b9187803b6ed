"""Training run folders: everything needed to reproduce, resume and use a training.

A run folder holds::

    scenario.toml        the fully resolved scenario
    run.json             agent kind, reward, seed, hyperparameters, versions, timings, status
    q_table.npz          q: (nx, ny, T, 5) float64, NaN for moves off the grid (qlearning)
    learning_curve.npz   returns: (episodes,) float64, the sum of rewards of every episode
    checkpoint.npz       the latest resumable state (table, returns, RNG state) while training

``run.json`` names the agent kind (``"agent": "qlearning"``); :func:`load_run` dispatches on
it through :data:`AGENT_KINDS`, so a new kind of agent is one more entry. A folder written
before the field existed (fluxpilot 0.1, ``format`` 1) is a Q-learning run.

Every file is written atomically; arrays are read with ``allow_pickle=False``.
"""

from __future__ import annotations

import json
import platform
import resource
import sys
from dataclasses import asdict, dataclass
from datetime import datetime, timezone
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

import numpy as np

from fluxpilot.agents.base import Policy
from fluxpilot.agents.qlearning import (QLearningConfig, QTablePolicy, TrainingInterrupted,
                                        TrainingState, greedy_path, train)
from fluxpilot.config.scenario import Scenario
from fluxpilot.config.toml import load_scenario, scenario_to_toml
from fluxpilot.errors import InputFileError, ScenarioError
from fluxpilot.experiments.progress import Progress
from fluxpilot.files import OutputExistsError, load_npz, read_json, write_json, write_npz, write_text
from fluxpilot.model.footprint import Footprint

__all__ = ["AGENT_KINDS", "AgentKind", "Run", "RunFolder", "load_run", "peak_rss_mb",
           "run_training", "utc_now", "versions"]

RUN_FORMAT = 2
"""2: run.json names its agent kind. 1 (fluxpilot 0.1): Q-learning runs without the field."""
_BIT_GENERATORS = ("PCG64", "PCG64DXSM", "Philox", "SFC64", "MT19937")
_FILES = ("scenario.toml", "run.json", "q_table.npz", "learning_curve.npz", "checkpoint.npz")


def versions() -> dict[str, str]:
    """Versions of fluxpilot, Python and the numerical libraries, and the platform."""
    out = {"python": sys.version.split()[0], "platform": platform.platform()}
    for pkg in ("fluxpilot", "numpy", "scipy", "numba", "gymnasium", "matplotlib"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:  # pragma: no cover
            out[pkg] = "not installed"
    return out


def peak_rss_mb() -> float:
    """Peak resident memory of this process so far (MiB; Linux reports KiB)."""
    kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return kb / 1024.0 if sys.platform != "darwin" else kb / 2**20


def utc_now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def _config_from(data: dict, where: str) -> QLearningConfig:
    try:
        return QLearningConfig(**data)
    except (TypeError, ValueError) as exc:
        raise InputFileError(f"{where}: invalid training configuration ({exc})") from None


class RunFolder:
    """Writer of one run folder."""

    def __init__(self, path: str | Path):
        self.path = Path(path)

    def file(self, name: str) -> Path:
        return self.path / name

    def prepare(self, *, force: bool) -> None:
        """Create the folder; refuse an existing non-empty one unless ``force`` (then clear it
        of fluxpilot's files, leaving anything else)."""
        p = self.path
        if p.exists() and not p.is_dir():
            raise InputFileError(f"{p}: exists and is not a folder")
        if p.is_dir() and any(p.iterdir()):
            if not force:
                raise OutputExistsError(f"{p}: folder exists and is not empty; pass --force to "
                                        "overwrite it or --resume to continue its training")
            for name in _FILES:
                if (p / name).exists():
                    (p / name).unlink()
        try:
            p.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise InputFileError(f"{p}: cannot create the folder ({exc.strerror})") from None

    def write_header(self, scenario: Scenario, config: QLearningConfig, *, status: str,
                     extra: dict | None = None) -> dict:
        """Write scenario.toml and run.json (overwriting the run's own files)."""
        write_text(self.file("scenario.toml"), scenario_to_toml(scenario), force=True)
        info = {
            "format": RUN_FORMAT,
            "agent": "qlearning",
            "status": status,
            "reward": config.reward,
            "seed": config.seed,
            "batch": config.batch,
            "episodes": config.episodes,
            "learning_rate": config.learning_rate,
            "gamma": config.gamma,
            "epsilon": {"start": config.epsilon_start, "min": config.epsilon_min,
                        "decay": config.epsilon_decay,
                        "schedule": "max(min, start * decay**episode), episode from 0"},
            "config": asdict(config),
            "scenario": "scenario.toml",
            "versions": versions(),
        }
        info.update(extra or {})
        write_json(self.file("run.json"), info, force=True)
        return info

    def write_checkpoint(self, state: TrainingState, config: QLearningConfig) -> None:
        meta = {"episodes_done": state.episodes_done, "wall_time_s": state.wall_time_s,
                "rng_state": state.rng.bit_generator.state, "config": asdict(config),
                "written": utc_now()}
        write_npz(self.file("checkpoint.npz"), force=True, q=state.q, returns=state.returns,
                  meta=np.array(json.dumps(meta)))

    def read_checkpoint(self) -> tuple[TrainingState, QLearningConfig]:
        p = self.file("checkpoint.npz")
        if not p.exists():
            raise InputFileError(f"{self.path}: no checkpoint.npz to resume from")
        z = load_npz(p)
        try:
            meta = json.loads(str(z["meta"]))
            # rebuild the training's generator exactly where the checkpoint left it
            name = meta["rng_state"]["bit_generator"]
            if name not in _BIT_GENERATORS:
                raise ValueError(f"unknown bit generator {name!r}")
            rng = np.random.Generator(getattr(np.random, name)(0))
            rng.bit_generator.state = meta["rng_state"]
            state = TrainingState(q=z["q"].astype(float), returns=z["returns"].astype(float),
                                  episodes_done=int(meta["episodes_done"]), rng=rng,
                                  wall_time_s=float(meta["wall_time_s"]))
        except (KeyError, ValueError, TypeError, AttributeError) as exc:
            raise InputFileError(f"{p}: not a fluxpilot checkpoint ({exc})") from None
        if state.returns.shape != (state.episodes_done,):
            raise InputFileError(f"{p}: inconsistent checkpoint (returns vs episodes_done)")
        return state, _config_from(meta["config"], str(p))

    def write_final(self, state: TrainingState) -> None:
        write_npz(self.file("q_table.npz"), force=True, q=state.q)
        write_npz(self.file("learning_curve.npz"), force=True, returns=state.returns)
        ck = self.file("checkpoint.npz")
        if ck.exists():
            ck.unlink()


@dataclass(frozen=True)
class Run:
    """A completed training, loaded from its folder.

    Attributes
    ----------
    path : Path
    scenario : Scenario
    agent : str
        The agent kind (a key of :data:`AGENT_KINDS`).
    config : object
        The agent's typed configuration (e.g. :class:`QLearningConfig`).
    arrays : dict of str to ndarray
        The trained parameters (``{"q": ...}`` for Q-learning), checked against the scenario.
    info : dict
        The content of run.json.
    """

    path: Path
    scenario: Scenario
    agent: str
    config: object
    arrays: dict
    info: dict

    @property
    def name(self) -> str:
        return self.path.name

    @property
    def label(self) -> str:
        """Short name for tables and legends: the agent and its reward, e.g. ``rl-kl``."""
        return AGENT_KINDS[self.agent].label(self)

    def policy(self, footprint: Footprint | None = None) -> Policy:
        """The trained policy (greedy, for a Q-table)."""
        return AGENT_KINDS[self.agent].policy(self, footprint)

    def learning_curve(self) -> np.ndarray:
        """Sum of rewards of every episode, shape (episodes,)."""
        z = load_npz(self.path / "learning_curve.npz")
        if "returns" not in z:
            raise InputFileError(f"{self.path / 'learning_curve.npz'}: no 'returns' array")
        return z["returns"]


@dataclass(frozen=True)
class AgentKind:
    """How to load one kind of trained agent from its run folder.

    ``load(path, info, scenario) -> (config, arrays)`` reads and checks its files;
    ``policy(run, footprint)`` builds the acting policy; ``label(run)`` names it.
    """

    name: str
    load: object
    policy: object
    label: object


def _load_qlearning(p: Path, info: dict, scenario: Scenario):
    config = _config_from(info["config"], str(p / "run.json"))
    z = load_npz(p / "q_table.npz")
    q = z.get("q")
    g = scenario.grid
    expected = (g.nx, g.ny, scenario.flight.observations, 5)
    if q is None or q.shape != expected or not np.issubdtype(q.dtype, np.floating):
        raise InputFileError(f"{p / 'q_table.npz'}: expected a float array 'q' shaped "
                             f"{expected}, got {None if q is None else (q.shape, str(q.dtype))}")
    return config, {"q": q.astype(float)}


AGENT_KINDS: dict[str, AgentKind] = {
    "qlearning": AgentKind(
        "qlearning", _load_qlearning,
        policy=lambda run, footprint: QTablePolicy(run.arrays["q"], name=run.label),
        label=lambda run: f"rl-{run.config.reward}"),
}
"""Agent kinds by the name run.json gives them."""


def load_run(path: str | Path) -> Run:
    """Load a completed run folder of any agent kind; anything that is not one raises
    :class:`InputFileError`."""
    p = Path(path)
    if not p.is_dir():
        raise InputFileError(f"{p}: not a run folder (no such folder)")
    missing = [n for n in ("run.json", "scenario.toml") if not (p / n).exists()]
    if missing:
        raise InputFileError(f"{p}: not a complete fluxpilot run folder (missing "
                             f"{', '.join(missing)})")
    info = read_json(p / "run.json")
    if not isinstance(info, dict) or "config" not in info:
        raise InputFileError(f"{p / 'run.json'}: not a fluxpilot run.json (no 'config')")
    agent = info.get("agent", "qlearning")   # format 1 runs predate the field
    if agent not in AGENT_KINDS:
        raise InputFileError(f"{p / 'run.json'}: agent = {str(agent)[:60]!r} is not a known "
                             f"agent kind (known: {', '.join(AGENT_KINDS)})")
    if info.get("status", "complete") != "complete":
        hint = ""
        if (p / "checkpoint.npz").exists():
            hint = "; continue it with `fluxpilot train --resume --out " + str(p) + "`"
        raise InputFileError(f"{p}: its training did not finish (status "
                             f"{str(info.get('status'))[:40]!r}){hint}")
    try:
        scenario = load_scenario(p / "scenario.toml")
    except ScenarioError as exc:
        raise InputFileError(f"{p}: its scenario.toml is invalid: {exc}") from None
    try:
        config, arrays = AGENT_KINDS[agent].load(p, info, scenario)
    except FileNotFoundError as exc:
        raise InputFileError(f"{p}: not a complete run folder ({exc})") from None
    return Run(p, scenario, agent, config, arrays, info)


def run_training(folder: RunFolder, scenario: Scenario, config: QLearningConfig,
                 state: TrainingState | None = None, *, progress: Progress | None = None,
                 checkpoint_every: int = 100_000, command: str = "") -> tuple[TrainingState, dict]:
    """Train into a prepared run folder, writing its header, checkpoints and final files.

    Returns the final state and the run.json content. On Ctrl-C the last consistent state is
    saved as the checkpoint, run.json says "interrupted", and :class:`TrainingInterrupted`
    propagates.
    """
    header = dict(started=utc_now(), command=command)
    folder.write_header(scenario, config, status="running", extra=header)

    def on_progress(done, eps, recent):
        if progress is not None:
            progress.update(done, eps=f"{eps:.3f}", reward=f"{recent:.4g}")

    try:
        state = train(scenario, config, state, progress=on_progress,
                      checkpoint=lambda st: folder.write_checkpoint(st, config),
                      checkpoint_every=checkpoint_every)
    except TrainingInterrupted as exc:
        if progress is not None:
            progress.close()
        folder.write_checkpoint(exc.state, config)
        folder.write_header(scenario, config, status="interrupted", extra=dict(
            header, episodes_done=exc.state.episodes_done, interrupted=utc_now()))
        raise
    if progress is not None:
        progress.close()
    folder.write_final(state)
    paths = {name: [list(c) for c in greedy_path(state.q, cell)[0]]
             for name, cell in scenario.starts.items()}
    eps_s = state.episodes_done / state.wall_time_s if state.wall_time_s > 0 else float("nan")
    info = folder.write_header(scenario, config, status="complete", extra=dict(
        header, finished=utc_now(), episodes_done=state.episodes_done,
        wall_time_s=round(state.wall_time_s, 3), episodes_per_s=round(eps_s, 1),
        peak_rss_mb=round(peak_rss_mb(), 1), greedy_paths=paths))
    return state, info
