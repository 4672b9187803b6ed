"""Sweeps: many scenarios x agents x seeds, each cell a training (where needed) and an evaluation.

A sweep file names a base scenario, what to vary and what to evaluate::

    [sweep]
    name = "wind-noise"            # names the output folder (default: the file's name)
    base = "paper"                 # a built-in scenario (paper, survey), or a scenario file
                                   # (relative path: relative to this file)
    design = "grid"                # every combination of the scenario axes; or
                                   # "one-at-a-time": the base point, then each axis alone

    [scenario]                     # fixed overrides of the base, in every cell
    weather.wind_direction_deg = 300.0

    [axes]                         # lists of values: any scenario key, and agent, reward, seed
    weather.wind_speed_m_s = [2, 4, 8]
    sensor.noise_sd_ppm = [2, 8.66, 20]
    agent = ["qlearning", "tomax", "optimal"]   # trainable agents and baseline policies
    reward = ["crps"]              # what the trainable agents learn from (default crps)
    seed = [0, 1, 2]               # default [0]

    [evaluation]
    starts = ["upwind", "crosswind", "downwind"]   # default: every named start
    flights = 200                  # the same as scenario.evaluation.flights
    flux = 250.0                   # the same as scenario.evaluation.flux (mg m^-2 s^-1)

    [agents.qlearning]             # a trainable agent's hyperparameters (the axes set its
    episodes = 20000               # reward and seed)
    batch = 512

The cells are the scenario points x agents x rewards (trainable agents only: a baseline does
not learn) x seeds. Every cell's scenario is built and validated when the file is read, so a
bad key or value stops the sweep with one line naming it before anything runs.

Identity and seeds. A cell is identified by a hash of what it computes: its resolved scenario
(the content of its scenario TOML), its agent and the agent's full configuration, its seed
and its evaluation starts (:func:`cell_id`). A rerun skips the cells whose folder exists, so
a sweep resumes where it stopped, and a cell shared by two sweeps is computed once. The
training of seed ``s`` draws from ``default_rng(s)`` (exactly ``fluxpilot train --seed s``);
the flights from start cell (x, y) from ``SeedSequence(s, spawn_key=(1, x, y))``, the same
for every policy and scenario point of that seed (common random numbers: differences between
policies are paired). Nothing depends on the engine, the number of workers or the order in
which cells run.

Output folder::

    sweep.toml            the resolved sweep; `fluxpilot sweep OUT/sweep.toml --out OUT`
                          resumes the same cells
    base_scenario.toml    the base scenario, fully resolved
    sweep.json            this session: engine, versions, timings, failures
    results.csv           one row per cell, in the sweep's order (no timings: the same table
                          whatever the engine)
    results.json          the same with every cell's full evaluation
    plots.json            the figures ``--plot`` drew of this folder (path -> SHA-256): a
                          rerun redraws one that is unchanged without --force
    cells/<id>/           one folder per cell, written in cells/.tmp-<id>.<pid>.<token>/ and
                          renamed into place when complete: for a trainable agent an ordinary
                          run folder (scenario.toml, run.json, q_table.npz, ...), for a baseline
                          its scenario.toml; with cell.json (evaluation, timings, versions)
                          and evaluation.npz (every flight's final CRPS, RMSE, log-normal fit)

A trainable agent kind is one entry of :data:`AGENTS` (a typed configuration, a trainer that
writes a run folder and returns the :class:`~fluxpilot.experiments.runs.Run`, a label); every
registered baseline policy (:data:`fluxpilot.agents.POLICIES`) can be a sweep's agent as is.
"""

from __future__ import annotations

import csv
import functools
import hashlib
import io
import itertools
import json
import math
import os
import re
import shutil
import socket
import sys
import time
import traceback
import types
import typing
from contextlib import closing
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence, TextIO

import numpy as np

from fluxpilot.agents import POLICIES, get_policy
from fluxpilot.agents.base import check_policy_world
from fluxpilot.agents.qlearning import QLearningConfig, TrainingInterrupted
from fluxpilot.config.distributions import Distribution
from fluxpilot.config.scenario import BUILTIN, PAPER, SECTIONS, Scenario, resolve_start
from fluxpilot.config.stability import STABILITY_LETTERS, parse_stability
from fluxpilot.config.toml import (SCENARIO_HEADER, load_scenario, plain_values,
                                   scenario_differences, scenario_from_mapping, scenario_to_dict,
                                   scenario_to_toml, toml_string)
from fluxpilot.env.dynamics import (ONE_SOURCE, SamplingDynamics, check_one_source,
                                    check_reward)
from fluxpilot.env.rewards import REWARDS
from fluxpilot.errors import (FluxpilotError, InputFileError, ScenarioError, is_number, quote,
                              reduce_exception)
from fluxpilot.experiments.engines import (Completed, DaskEngine, LocalEngine, WorkerDied,
                                           available_cpus)
from fluxpilot.experiments.budget import evaluation_batch, require_policy_memory
from fluxpilot.experiments.evaluation import EvaluationResult, evaluate
from fluxpilot.experiments.neural import check_neural_config
from fluxpilot.experiments.progress import format_duration, format_rate, terminal_columns
from fluxpilot.experiments.runs import Run, RunFolder, load_run, run_training, utc_now, versions
from fluxpilot.experiments.signals import stop_on_signals
from fluxpilot.files import (OutputExistsError, begins_with, finite_json, folder_lock,
                             json_text, load_npz, os_error, read_json, refuse_links,
                             sha256_file, shown_path, write_json, write_npz, write_text,
                             write_texts)
from fluxpilot.model.footprint import build_footprint, scenario_footprint

__all__ = ["AGENTS", "CELL_FORMAT", "Axis", "Cell", "CellInterrupted", "CellTask",
           "EXAMPLE_SWEEP", "Sweep", "SweepInterrupted", "SweepReport", "TrainableAgent",
           "canonical", "cell_flights", "cell_id", "check_out", "done_cells", "load_sweep",
           "own_plot", "plugins_of", "record_plot", "run_cell",
           "run_sweep", "scenario_value", "sweep_from_mapping", "sweep_to_toml", "table_rows",
           "values_text", "warm_up"]

CELL_FORMAT = 1
"""Version of what a cell computes and writes; part of its identity."""
_FULL_BATCH = 8192
"""``evaluate``'s default batch, which every cell's evaluation used before it took
:func:`~fluxpilot.experiments.budget.evaluation_batch`'s."""
_EVALUATION_STREAM = 1
"""First word of the spawn key of the evaluation flights' seed sequence (training: none)."""
_TABLES = ("sweep", "scenario", "axes", "evaluation", "agents")
_SPECIAL_AXES = ("agent", "reward", "seed")
_DESIGNS = ("grid", "one-at-a-time")
_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


# -- trainable agents -------------------------------------------------------------------------

class CellInterrupted(Exception):
    """A signal stopped a cell's training (the cell stays to do; nothing of it is kept)."""


@dataclass(frozen=True)
class TrainableAgent:
    """A kind of agent that a sweep trains before it evaluates.

    Attributes
    ----------
    name : str
        The name a sweep file uses (``agent = ["qlearning"]``), and the run folder's kind.
    description : str
    config_path : str
        ``"module:Class"`` of a dataclass of hyperparameters with a default for every field,
        imported when a sweep uses the agent (the neural agents' modules import torch). A
        sweep's ``[agents.<name>]`` table sets any field but ``reward`` and ``seed``, which
        come from the axes.
    train : callable(folder, scenario, config, command) -> Run
        Trains into the empty :class:`~fluxpilot.experiments.runs.RunFolder` ``folder`` and
        returns the completed run (loadable by :func:`~fluxpilot.experiments.runs.load_run`);
        raises :class:`CellInterrupted` when a signal stopped the training.
    label : callable(config) -> str
        The policy's name in tables and legends, e.g. ``rl-crps``.
    install : str
        What to install when the config's module cannot be imported.
    check : callable(config, scenario), optional
        Raises (``ValueError``, ``FluxpilotError``) where the config cannot train in the
        cell's world (an unknown network or encoder part, a training that would not fit in
        memory), so that the sweep file is refused when it is read rather than every such
        cell failing when it runs.
    """

    name: str
    description: str
    config_path: str
    train: Callable[[RunFolder, Scenario, Any, str], Run]
    label: Callable[[Any], str]
    install: str = ""
    check: Callable[[Any, Scenario], Any] | None = None

    @property
    def config_type(self) -> type:
        import importlib

        module, cls = self.config_path.split(":")
        try:
            return getattr(importlib.import_module(module), cls)
        except ImportError as exc:
            raise ScenarioError("axes.agent", self.name, f"needs {exc.name}: "
                                f"{self.install or 'pip install ' + str(exc.name)}") from None

    def config(self, params: Mapping[str, Any], *, reward: str, seed: int):
        """The typed configuration of a cell."""
        return self.config_type(**params, reward=reward, seed=seed)


def _train_qlearning(folder: RunFolder, scenario: Scenario, config: QLearningConfig,
                     command: str) -> Run:
    folder.prepare(force=False)
    try:
        run_training(folder, scenario, config, progress=None, command=command,
                     checkpoint_every=max(config.episodes, 1))
    except TrainingInterrupted:
        raise CellInterrupted() from None
    return load_run(folder.path)


def _check_qlearning(config, scenario: Scenario) -> None:
    """A Q-learning cell's training fits in memory (as ``fluxpilot train`` checks)."""
    from fluxpilot.experiments.budget import require_memory, training_bytes

    require_memory(training_bytes(scenario, config.episodes, config.batch),
                   f"training {config.episodes:,} episodes, {config.batch:,} flights a batch")


def _check_neural(config, scenario: Scenario) -> None:
    """A PPO or DQN cell's configuration trains in the cell's world and fits in memory."""
    from fluxpilot.experiments.budget import require_memory
    from fluxpilot.experiments.neural import training_bytes

    config = check_neural_config(config, scenario)
    require_memory(training_bytes(config, scenario),
                   f"training {config.episodes:,} episodes with {config.flights:,} flights "
                   "an iteration")


def _train_neural(folder: RunFolder, scenario: Scenario, config, command: str, *,
                  agent: str) -> Run:
    from fluxpilot.experiments.neural import agent_module, run_neural_training

    folder.prepare(force=False)
    try:
        run_neural_training(folder, agent, scenario, config, progress=None, command=command,
                            checkpoint_every=max(config.episodes, 1))
    except agent_module(agent).TrainingInterrupted:
        raise CellInterrupted() from None
    return load_run(folder.path)


AGENTS: dict[str, TrainableAgent] = {
    "qlearning": TrainableAgent(
        "qlearning", "tabular Q-learning (fluxpilot train)",
        "fluxpilot.agents.qlearning:QLearningConfig", train=_train_qlearning,
        label=lambda config: f"rl-{config.reward}", check=_check_qlearning),
    "ppo": TrainableAgent(
        "ppo", "PPO, a neural policy (fluxpilot train --agent ppo)",
        "fluxpilot.agents.ppo:PPOConfig", train=functools.partial(_train_neural, agent="ppo"),
        label=lambda config: f"ppo-{config.reward}", install="pip install 'fluxpilot[deep]'",
        check=_check_neural),
    "dqn": TrainableAgent(
        "dqn", "DQN, a neural Q-function (fluxpilot train --agent dqn)",
        "fluxpilot.agents.dqn:DQNConfig", train=functools.partial(_train_neural, agent="dqn"),
        label=lambda config: f"dqn-{config.reward}", install="pip install 'fluxpilot[deep]'",
        check=_check_neural),
}
"""Trainable agent kinds by name: a new kind is one entry. The registered baselines
(:data:`fluxpilot.agents.POLICIES`) need none."""


# -- the sweep and its cells ------------------------------------------------------------------

@dataclass(frozen=True)
class Axis:
    """One scenario key and its values (as given in the file)."""

    key: str
    values: tuple


@dataclass(frozen=True)
class Cell:
    """One training (if the agent needs one) and one evaluation.

    Attributes
    ----------
    id : str
        16 hex digits of :func:`cell_id`.
    index : int
        Position in the sweep's order.
    values : tuple of (str, object)
        The resolved value of each scenario axis in this cell's scenario.
    agent : str
        A key of :data:`AGENTS` or a registered baseline policy.
    reward : str or None
        What a trainable agent learns from; ``None`` for a baseline.
    seed : int
    config : dataclass or None
        The trainable agent's full configuration.
    scenario : Scenario
    starts : tuple of (str, (int, int))
        Evaluation starts: the name as given and the cell.
    policy : str
        The name in tables and legends (``rl-crps``, ``tomax``).
    """

    id: str
    index: int
    values: tuple
    agent: str
    reward: str | None
    seed: int
    config: Any
    scenario: Scenario
    starts: tuple
    policy: str

    @property
    def trainable(self) -> bool:
        return self.agent in AGENTS


@dataclass(frozen=True)
class Sweep:
    """A validated sweep: its settings and every cell (see the module notes).

    ``overrides`` and the axes' values are kept as given, so that :func:`sweep_to_toml`
    writes a file that gives the same cells.
    """

    name: str
    file: str | None
    base: Scenario
    design: str
    overrides: dict
    axes: tuple[Axis, ...]
    agents: tuple[str, ...]
    rewards: tuple[str, ...]
    seeds: tuple[int, ...]
    starts: tuple[str, ...]
    agent_params: dict
    cells: tuple[Cell, ...]
    base_point: Scenario
    base_file: str | None = None
    """The scenario file ``sweep.base`` names (None for a built-in base)."""

    def __len__(self) -> int:
        return len(self.cells)


def canonical(obj) -> str:
    """Canonical JSON of a value: sorted keys, no spaces (for hashes and comparisons)."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False)


def cell_id(scenario: Scenario, agent: str, config, seed: int, starts) -> str:
    """The identity of a cell: 16 hex digits of the SHA-256 of what it computes.

    Hashes the content of the cell's resolved scenario TOML (not its formatting), the agent,
    its full configuration, the seed, the evaluation starts and :data:`CELL_FORMAT`. A new
    scenario key or configuration field (a fluxpilot upgrade) gives new ids: such cells are
    computed again rather than trusted.

    Examples
    --------
    >>> a = cell_id(PAPER, "tomax", None, 0, [("upwind", (0, 9))])
    >>> len(a), a == cell_id(PAPER, "tomax", None, 0, [("upwind", (0, 9))])
    (16, True)
    >>> a == cell_id(PAPER, "tomax", None, 1, [("upwind", (0, 9))])
    False
    """
    return _cell_id(_scenario_content(scenario), agent, config, seed, starts,
                    evaluation_batch(scenario))


def _scenario_content(scenario: Scenario) -> dict:
    content = scenario_to_dict(scenario)
    # the TOML names a stability class by its letter; ids hash its number, as they did
    # before, so that cells computed then are still found
    w = content.get("weather", {})
    if isinstance(w.get("stability"), str):
        w["stability"] = parse_stability(w["stability"])
    elif isinstance(w.get("stability"), dict):
        w["stability"] = {k: [parse_stability(x) for x in v] for k, v in w["stability"].items()}
    return content


def _cell_id(content: dict, agent: str, config, seed: int, starts, batch: int) -> str:
    what = {"cell_format": CELL_FORMAT, "scenario": content, "agent": agent,
            "config": None if config is None else asdict(config), "seed": int(seed),
            "starts": [[n, int(c[0]), int(c[1])] for n, c in starts]}
    if batch != _FULL_BATCH:
        # the flights step evaluation_batch at a time (a large ensemble or survey world),
        # as `evaluate` steps them, which draws other flights than the cells computed
        # before at 8192: those are computed again, the others keep their ids
        what["batch"] = int(batch)
    return hashlib.sha256(canonical(what).encode()).hexdigest()[:16]


_AXIS_EXAMPLES = {"weather": "wind_speed_m_s", "sensor": "noise_sd_ppm", "grid": "nx",
                  "source": "x_m", "flight": "observations", "prior": "median",
                  "starts": "upwind", "evaluation": "flux", "training": "source_flux",
                  "assimilation": "members", "site": "origin_lat_deg", "gas": "molar_mass_g_mol"}


def scenario_value(scenario: Scenario, key: str):
    """The resolved value of a dotted scenario key (``weather.stability`` -> 2, the class's
    number; tables show its letter; ``assimilation.inflation`` left at its default, the
    iterations)."""
    parts = key.split(".")
    if parts[0] == "starts":
        return list(scenario.starts[parts[1]])
    obj = scenario
    for p in parts:
        obj = getattr(obj, p)
    if obj is None and key == "assimilation.inflation":
        # the default, the iterations: an axis's base point had been labelled None, and its
        # plot drawn categorical (4, 100, None)
        return scenario.assimilation.alpha
    return obj


# -- reading a sweep file ---------------------------------------------------------------------

def _locate(text: str, key: str) -> int | None:
    r"""1-based line of a dotted key (``axes.weather.wind_speed_m_s``) in TOML text, whether
    written under ``[axes]`` as a dotted key, under ``[axes.weather]``, quoted, or in an
    inline table (``weather = { wind_speed_m_s = [2, 4] }``); else the line of the longest
    enclosing table header; None if neither is found.

    Examples
    --------
    >>> _locate('[axes]\nweather = { wind_speed_m_s = [2, 99] }\n', "axes.weather.wind_speed_m_s")
    2
    >>> _locate('[scenario]\nx = 1\nweather.wind_speed_m_s.uniform = [8, 2]\n',
    ...         "scenario.weather.wind_speed_m_s")
    3
    """
    if not text or not key:
        return None
    text = text.removeprefix("\ufeff")    # as the reader skips it

    def split(k: str) -> list[str]:
        out = []
        for part in re.findall(r'"[^"]*"|\'[^\']*\'|[^.]+', k):
            part = part.strip().strip("\"'").strip()
            out.extend(part.split("."))
        return out

    target = split(key)
    header = re.compile(r"^\s*\[\s*([^\]]+?)\s*\]")
    assign = re.compile(r"^\s*((?:\"[^\"]*\"|'[^']*'|[A-Za-z0-9_.\- ])+?)\s*=")
    current: list[str] = []
    best, best_len = None, 0
    for lineno, line in enumerate(text.splitlines(), start=1):
        m = header.match(line)
        if m and not line.lstrip().startswith("[["):
            current = split(m.group(1))
            if current == target[:len(current)] and len(current) > best_len:
                best, best_len = lineno, len(current)
            continue
        m = assign.match(line)
        if not m:
            continue
        path = current + split(m.group(1))
        # the key itself, or a dotted key inside it (wind_direction_deg.uniform = [10, 5])
        # where no [table] header names it
        if path == target or (path[:len(target)] == target and best_len < len(target)):
            return lineno
        # an inline table, weather = { wind_speed_m_s = [2, 4] }: one line in TOML
        rest = line[m.end():].split("#")[0]
        if (path == target[:len(path)] and "{" in rest
                and re.search(rf"(^|[{{,\s]){re.escape(target[len(path)])}\s*=", rest)):
            return lineno
    return best


def _flatten(table: Mapping, prefix: str = "", section: str = "") -> dict[str, Any]:
    """``{"weather": {"wind_speed_m_s": [2, 4]}}`` -> ``{"weather.wind_speed_m_s": [2, 4]}``;
    quoted dotted keys (``"weather.wind_speed_m_s"``) give the same, so a key written both
    ways is refused (named with its ``section``, e.g. ``axes.``), in either order."""
    out: dict[str, Any] = {}
    for k, v in table.items():
        key = f"{prefix}{k}"
        items = _flatten(v, key + ".", section).items() if isinstance(v, Mapping) else [(key, v)]
        for key, v in items:
            if key in out:
                raise ScenarioError(section + key, v, "is given twice (once as a quoted "
                                    "dotted key, once as a table or dotted key): give it once")
            out[key] = v
    return out


def _nest(flat: Mapping[str, Any]) -> dict:
    out: dict = {}
    for key, v in flat.items():
        *head, last = key.split(".")
        d = out
        for h in head:
            d = d.setdefault(h, {})
        d[last] = v
    return out


def _check_table(data: Mapping, where: str, allowed: Sequence[str]) -> None:
    import difflib

    for k, v in data.items():
        if k not in allowed:
            near = difflib.get_close_matches(str(k), list(allowed), n=1, cutoff=0.6)
            hint = f"; did you mean '{where}{near[0]}'?" if near else ""
            raise ScenarioError(f"{where}{k}", v, f"unknown key{hint} (allowed: "
                                f"{', '.join(allowed)})")


def _scenario_key_ok(key: str, value, where: str, extra: Sequence[str] = ()) -> None:
    """The first part of a key names a scenario table (the scenario checks the rest)."""
    _check_table({key.split(".")[0]: value}, where, ("name", "starts", *SECTIONS, *extra))


def _describe(kind) -> str:
    """An annotation in words: ``int``, ``one of 'sum', 'final'``, ``a list of int``."""
    origin, args = typing.get_origin(kind), typing.get_args(kind)
    if origin is typing.Literal:
        return "one of " + ", ".join(repr(a) for a in args)
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_describe(a) for a in args if a is not type(None))
    if origin is tuple:
        return f"a list of {_describe(args[0])}"
    return getattr(kind, "__name__", str(kind))


def _coerce(kind, v):
    """``v`` (a TOML value) as the annotation ``kind`` wants it; TypeError if it cannot be."""
    origin, args = typing.get_origin(kind), typing.get_args(kind)
    if origin is typing.Literal:
        if any(type(v) is type(a) and v == a for a in args):
            return v
    elif origin in (typing.Union, types.UnionType):
        for a in args:
            try:
                return _coerce(a, v)
            except TypeError:
                continue
    elif origin is tuple:
        if isinstance(v, list):
            each = args[0] if len(args) == 2 and args[1] is Ellipsis else None
            if each is not None or len(args) == len(v):
                return tuple(_coerce(each or a, x) for a, x in zip(args * len(v), v))
    elif kind is bool:
        if isinstance(v, bool):
            return v
    elif kind is int:
        if isinstance(v, int) and not isinstance(v, bool):
            return v
    elif kind is float:
        if is_number(v):
            return float(v)
    elif kind is str:
        if isinstance(v, str):
            return v
    raise TypeError(_describe(kind))


def _typed(config_type: type, name: str, params: Mapping[str, Any],
           fixed: Sequence[str] = ("reward", "seed")) -> dict[str, Any]:
    """Check ``[agents.<name>]`` against the fields of the config dataclass and their
    annotations (numbers, strings, booleans, ``Literal``, ``X | None``, ``tuple[int, ...]``
    from a list); ints given for float fields become floats."""
    hints = typing.get_type_hints(config_type)
    allowed = [f.name for f in fields(config_type) if f.name not in fixed]
    out = {}
    for key, v in params.items():
        where = f"agents.{name}.{key}"
        if key in fixed:
            raise ScenarioError(where, v, f"set by the sweep's axes (axes.{key}), not here")
        _check_table({key: v}, f"agents.{name}.", allowed)
        try:
            out[key] = _coerce(hints[key], v)
        except TypeError:
            raise ScenarioError(where, v, f"must be {_describe(hints[key])}") from None
    return out


def _config_error(agent: str, params: Mapping[str, Any], exc: Exception) -> ScenarioError:
    """A config's refusal as the sweep file's error: on the key it names (a message that
    is about that key alone, or an unknown network, encoder or teacher name) when
    the file sets that key, so that the message points at its line; else on the agent's
    table."""
    text = str(exc)
    from fluxpilot.agents.encoders import TorchMissing

    if isinstance(exc, TorchMissing):
        # nothing in the agent's table is wrong: the agent itself cannot run here
        return ScenarioError("axes.agent", agent, text)
    # "`clip_coef` must be ...", about that field alone (not "`gamma` and `gae_lambda`...")
    named = re.fullmatch(r"`(\w+)` (must [^`]*)", text, flags=re.S)
    key = named.group(1) if named else next(
        (k for k in ("network", "encoder", "teacher") if k in params and
         repr(params[k]) in text), None)
    if key is not None and key in params:
        return ScenarioError(f"agents.{agent}.{key}", params[key],
                             named.group(2) if named else text)
    return ScenarioError(f"agents.{agent}", dict(params), text)


def _list(key: str, value, what: str = "a list of values, e.g. [2, 4, 8]") -> list:
    if not isinstance(value, list):
        raise ScenarioError(key, value, f"must be {what}")
    if not value:
        raise ScenarioError(key, value, "an axis needs at least one value")
    return value


def _distinct(key: str, values: Sequence, resolved: Sequence) -> None:
    seen: dict[str, Any] = {}
    for v, r in zip(values, resolved):
        k = canonical(r if not isinstance(r, tuple) else list(r))
        if k in seen:
            raise ScenarioError(key, v, f"gives the same value as {quote(seen[k])}; give each "
                                "value once")
        seen[k] = v


def load_sweep(path: str | os.PathLike) -> Sweep:
    """Read and validate a sweep file, building every cell's scenario.

    Raises
    ------
    ScenarioError
        One line naming the file, the line, the key and the value: an unknown key, an empty
        or repeated axis value, a value the scenario rejects (also in combination with the
        other axes), an unknown agent, reward or start.
    """
    from fluxpilot.config.toml import parse_toml, read_text

    shown = str(path)
    text = read_text(path, what="sweep")
    data = parse_toml(text, file=shown)
    if all(t in _TABLES and (data[t] == {} or t == "sweep" and isinstance(data[t], Mapping)
                             and set(data[t]) <= {"name", "base", "design"}) for t in data):
        # every key has a default, so an empty file was the paper's whole 1.5-million-episode
        # training in every cell: almost surely a file written wrong, not a wish. So is one
        # of empty tables, or of a name alone ([axes] with nothing under it had run it)
        raise ScenarioError("", None, "the sweep file " + (
            "is empty (no tables or keys)" if not data else "sets no axis, scenario key, "
            "evaluation or agent setting (every table it has is empty, or holds only the "
            "sweep's name, base or design): its one cell would be the base point's "
            "1.5-million-episode Q-learning training; give [axes] their values")
            + "; fluxpilot sweep --example prints one to start from", file=shown)
    try:
        return sweep_from_mapping(data, file=shown, base_dir=Path(path).parent,
                                  default_name=Path(path).stem)
    except ScenarioError as exc:
        if exc.file is not None:       # an error in the base scenario file: already located
            raise
        raise exc.located(shown, _locate(text, exc.key)) from None


def sweep_from_mapping(data: Mapping[str, Any], *, file: str | None = None,
                       base_dir: str | os.PathLike = ".", default_name: str = "sweep") -> Sweep:
    """Build and validate a sweep from a mapping (as read from a sweep TOML file; numpy
    numbers are taken as Python's, :func:`~fluxpilot.config.toml.plain_values`)."""
    if not isinstance(data, Mapping):
        raise ScenarioError("", data, "a sweep must be a table of tables")
    data = plain_values(data)
    _check_table(data, "", _TABLES)
    for t in _TABLES:
        if t in data and not isinstance(data[t], Mapping):
            raise ScenarioError(t, data[t], f"must be a table: write [{t}] and its keys below it")
    head = dict(data.get("sweep", {}))
    _check_table(head, "sweep.", ("name", "base", "design"))
    name = head.get("name", re.sub(r"[^A-Za-z0-9_.-]", "-", default_name) or "sweep")
    rule = ("a sweep name is 1-64 letters, digits, '.', '_' or '-', beginning with a letter "
            "or digit (it names the output folder)")
    if "name" not in head and not _NAME_RE.match(name):
        raise ScenarioError("sweep.name", None, f"the file's name gives the sweep's default "
                            f"name {name!r}, which is not one: {rule}; give [sweep] name = "
                            "\"...\"")
    if not isinstance(name, str) or not _NAME_RE.match(name):
        raise ScenarioError("sweep.name", name, rule)
    design = head.get("design", "grid")
    if design not in _DESIGNS:
        raise ScenarioError("sweep.design", design, f"must be one of {', '.join(_DESIGNS)}")
    base_spec = head.get("base", "paper")
    if not isinstance(base_spec, str) or not base_spec:
        raise ScenarioError("sweep.base", base_spec, "must be a built-in scenario ("
                            + ", ".join(BUILTIN) + ") or a scenario file path")
    base_file = None
    if base_spec in BUILTIN:
        if (Path(base_dir) / base_spec).is_file():      # as --scenario refuses it
            raise ScenarioError("sweep.base", base_spec, f"names both the built-in scenario "
                                f"{base_spec} and the file {Path(base_dir) / base_spec}: write "
                                f"./{base_spec} for the file, or rename it")
        base = BUILTIN[base_spec]
    else:
        p = Path(base_spec)
        p = p if p.is_absolute() else Path(base_dir) / p
        if not p.exists():     # said at the sweep file's key, the same from any folder
            import difflib
            near = difflib.get_close_matches(base_spec, list(BUILTIN), n=1, cutoff=0.6)
            raise ScenarioError("sweep.base", base_spec, f"is neither a built-in scenario "
                                f"({', '.join(BUILTIN)}) nor a scenario file (no {p}; a path "
                                "is read relative to the sweep file)"
                                + (f"; did you mean '{near[0]}'?" if near else ""))
        if p.is_dir():         # said at the key too: the folder's own error named no sweep
            raise ScenarioError("sweep.base", base_spec, f"is a folder ({p}), not a scenario "
                                "file (a path is read relative to the sweep file)")
        base, base_file = load_scenario(p), str(p)

    # -- fixed overrides, with [evaluation] flights and flux as scenario.evaluation.* --------
    overrides = _flatten(data.get("scenario", {}), section="scenario.")
    for key, v in overrides.items():
        if key.split(".")[0] in _SPECIAL_AXES:
            raise ScenarioError(f"scenario.{key}", v, "is not a scenario key; agent, reward "
                                "and seed are axes: put them in [axes]")
        _scenario_key_ok(key, v, "scenario.")
    ev = dict(data.get("evaluation", {}))
    _check_table(ev, "evaluation.", ("starts", "flights", "flux"))
    for k in ("flights", "flux"):
        if k in ev:
            if f"evaluation.{k}" in overrides:
                raise ScenarioError(f"evaluation.{k}", ev[k], "is also given as scenario."
                                    f"evaluation.{k}; give it once")
            overrides[f"evaluation.{k}"] = ev[k]
    try:
        base_point = scenario_from_mapping(_nest(overrides), base)
    except ScenarioError as exc:
        where = ("evaluation." + exc.key.split(".", 1)[1]
                 if exc.key in ("evaluation.flights", "evaluation.flux")
                 and exc.key.split(".", 1)[1] in ev else f"scenario.{exc.key}")
        raise ScenarioError(where, exc.value, exc.allowed) from None

    # -- axes -------------------------------------------------------------------------------
    flat = _flatten(data.get("axes", {}), section="axes.")
    axes: list[Axis] = []
    special: dict[str, list] = {}
    for key, values in flat.items():
        where = f"axes.{key}"
        _scenario_key_ok(key, values, "axes.", _SPECIAL_AXES)
        if ((key in SECTIONS or key == "starts") and isinstance(values, list)
                and any(isinstance(v, dict) for v in values)):
            # a list of tables: one axis would vary several settings at once, unnamed
            example = _AXIS_EXAMPLES.get(key, "KEY")
            raise ScenarioError(where, values, f"is a whole [{key}] table: an axis is one "
                                f"setting, e.g. axes.{key}.{example} = [...] (several such "
                                "axes make a grid of them)")
        values = _list(where, values)
        if key in _SPECIAL_AXES:
            special[key] = values
            continue
        if key.split(".")[0] in _SPECIAL_AXES:
            _check_table({key: values}, "axes.", _SPECIAL_AXES)
        if key in overrides:
            raise ScenarioError(where, values, f"is also a fixed override (scenario.{key}); "
                                "give it once")
        if key.startswith("starts.") and key.split(".", 1)[1] not in base_point.starts:
            # a start of its own on every cell, which no evaluation flies unless it is named
            raise ScenarioError(where, values, "an axis moves one of the base's starts ("
                                + ", ".join(base_point.starts) + "); this one it has not")
        resolved = []
        for v in values:       # each value alone on the base point: clear per-value errors
            try:
                alone = scenario_from_mapping(_nest({**overrides, key: v}), base)
            except ScenarioError as exc:
                if exc.key == key:
                    raise ScenarioError(where, v, exc.allowed) from None
                raise ScenarioError(where, v, f"with it, {exc}") from None
            value = scenario_value(alone, key)
            if isinstance(value, Distribution):
                # an axis is a line of values in tables and figures; a distribution is one
                # point's weather, drawn per flight
                raise ScenarioError(where, v, "an axis value is one value, not a distribution: "
                                    "give the distribution in [scenario] (one for the whole "
                                    "sweep), or sweep over the values themselves")
            resolved.append(value)
        _distinct(where, values, resolved)
        at_base = scenario_value(base_point, key) if design == "one-at-a-time" else None
        if isinstance(at_base, Distribution):
            # the base cell would sit on the axis at a distribution, no point of its line
            raise ScenarioError(where, values, f"one-at-a-time flies the base point, whose "
                                f"{key} is drawn per flight ({_distribution_words(key, at_base)}"
                                f"), not a value of the axis: use design = \"grid\", or a base "
                                f"scenario file that fixes {key}")
        axes.append(Axis(key, tuple(values)))

    agents = special.get("agent", ["qlearning"])
    known = list(AGENTS) + [p for p in POLICIES if p not in AGENTS]
    for a in agents:
        if not isinstance(a, str) or a not in known:
            raise ScenarioError("axes.agent", a, "unknown agent; choose from "
                                + ", ".join(known))
    rewards = special.get("reward", ["crps"])
    if rewards != ["crps"] and not any(a in AGENTS for a in agents):
        # as an [agents.X] table no cell reads: a reward only a training uses (the default,
        # which the resolved copy writes, is no choice of the user's)
        raise ScenarioError("axes.reward", rewards, "is read by no cell: no agent of this "
                            f"sweep trains ({', '.join(AGENTS)} do), and the others fly the "
                            "same path whatever the reward; leave it out")
    for r in rewards:
        if not isinstance(r, str) or r not in REWARDS:
            raise ScenarioError("axes.reward", r, "unknown reward; choose from "
                                + ", ".join(REWARDS))
    seeds = special.get("seed", [0])
    for seed in seeds:
        if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**63:
            raise ScenarioError("axes.seed", seed, "a seed is an integer, 0 to 2**63 - 1")
    for key, vals in (("axes.agent", agents), ("axes.reward", rewards), ("axes.seed", seeds)):
        _distinct(key, vals, vals)

    # -- agents' hyperparameters ----------------------------------------------------------------
    params_all = data.get("agents", {})
    agent_params: dict[str, dict] = {}
    for aname, params in params_all.items():
        if aname not in AGENTS:
            raise ScenarioError(f"agents.{aname}", params, "not a trainable agent (trainable: "
                                f"{', '.join(AGENTS)}; baselines need no settings)")
        if not isinstance(params, Mapping):
            raise ScenarioError(f"agents.{aname}", params, f"must be a table: write "
                                f"[agents.{aname}] and its keys below it")
        agent_params[aname] = _typed(AGENTS[aname].config_type, aname, params)
    configs: dict[tuple[str, str, int], Any] = {}
    for a in agents:
        if a not in AGENTS:
            continue
        for r in rewards:
            for seed in seeds:
                try:
                    configs[(a, r, seed)] = AGENTS[a].config(agent_params.get(a, {}),
                                                             reward=r, seed=seed)
                except ScenarioError:
                    raise
                except (TypeError, ValueError, FluxpilotError) as exc:
                    raise _config_error(a, agent_params.get(a, {}), exc) from None

    # -- starts -----------------------------------------------------------------------------
    starts = ev.get("starts", list(base_point.starts))
    starts = _list("evaluation.starts", starts, "a list of start names or \"X,Y\" cells")
    for st in starts:
        if not isinstance(st, str):
            raise ScenarioError("evaluation.starts", st, "a start is a name of the scenario's "
                                "[starts] or \"X,Y\" cell indices")
    _distinct("evaluation.starts", starts, starts)

    # -- every cell, validated ----------------------------------------------------------------
    # before building the points, their least number (a grid's product; one at a time, an
    # axis's values but one may be the base's); exact after
    least = (math.prod(len(a.values) for a in axes) if design == "grid"
             else 1 + sum(len(a.values) - 1 for a in axes))
    _check_cell_count(least, design, axes, agents, rewards, seeds, at_least=design != "grid")
    scenarios: dict[str, tuple[Scenario, dict]] = {}
    for point in _points(axes, design):
        try:
            s = scenario_from_mapping(_nest({**overrides, **point}), base)
        except ScenarioError as exc:
            shown = ", ".join(f"{k} = {quote(v)}" for k, v in point.items())
            raise ScenarioError("", None, f"the cell with {shown}: {exc}") from None
        content = _scenario_content(s)
        # one-at-a-time: an axis value equal to the base's gives the base point again
        scenarios.setdefault(canonical(content), (s, content))
    _check_cell_count(len(scenarios), design, axes, agents, rewards, seeds)
    cells: list[Cell] = []
    trained = list(rewards) if any(a in AGENTS for a in agents) else []
    for s, content in scenarios.values():
        try:                           # no flight is flown over several sources
            check_one_source(s)
        except FluxpilotError as exc:
            shown = values_text(tuple((a.key, scenario_value(s, a.key)) for a in axes))
            given = [k for k in ("source.count", "source.cells") if k in overrides]
            if not {a.key for a in axes} & {"source.count", "source.cells"}:
                # not an axis's doing: blamed on the first cell's values, it had named a
                # wind speed; the sweep file's own key is named with its line
                if given:
                    raise ScenarioError(f"scenario.{given[0]}", overrides[given[0]],
                                        ONE_SOURCE) from None
                raise ScenarioError("", None, f"the base scenario "
                                    f"{base_file or repr(base.name)}: {exc}") from None
            raise ScenarioError("", None, (f"the cell with {shown}" if shown
                                           else "the base point") + f": {exc}") from None
        for r in trained:              # the reward must score the belief of the cell's world
            try:
                check_reward(s, r)
            except FluxpilotError as exc:
                raise ScenarioError("axes.reward", r, str(exc)) from None
        resolved_starts = []
        for st in starts:
            try:
                resolved_starts.append((st, tuple(resolve_start(s, st))))
            except ScenarioError as exc:
                raise ScenarioError("evaluation.starts", st, exc.allowed) from None
        seen: dict[tuple, str] = {}
        for st, c in resolved_starts:
            if c in seen:       # the same flights twice, taken for two independent strata
                shown = values_text(tuple((a.key, scenario_value(s, a.key)) for a in axes))
                raise ScenarioError("evaluation.starts", starts,
                                    f"{seen[c]!r} and {st!r} are the same cell {c}"
                                    + (f" in the cell with {shown}" if shown else "")
                                    + ": its flights would count twice; give it once")
            seen[c] = st
        values = tuple((a.key, scenario_value(s, a.key)) for a in axes)
        # a planner this world cannot fly is refused before any work (its tables unbuilt)
        for a in agents:
            if a not in AGENTS:
                try:
                    check_policy_world(a, s)
                    require_policy_memory(a, s)      # as evaluate refuses it
                except FluxpilotError as exc:
                    shown = values_text(values)
                    raise ScenarioError("axes.agent", a, (f"in the cell with {shown}" if shown
                                                          else "in the base point")
                                        + f": {exc}") from None
        for a in agents:
            for r in (rewards if a in AGENTS else [None]):
                for seed in seeds:
                    config = configs.get((a, r, seed)) if r is not None else None
                    if config is not None and AGENTS[a].check is not None and seed == seeds[0]:
                        try:            # the seed changes nothing the check looks at
                            AGENTS[a].check(config, s)
                        except (ValueError, FluxpilotError) as exc:
                            raise _config_error(a, agent_params.get(a, {}), exc) from None
                    label = AGENTS[a].label(config) if a in AGENTS else a
                    cid = _cell_id(content, a, config, seed, resolved_starts,
                                   evaluation_batch(s))
                    cells.append(Cell(cid, len(cells), values, a, r, int(seed), config, s,
                                      tuple(resolved_starts), label))
    ids = [c.id for c in cells]
    if len(set(ids)) != len(ids):  # pragma: no cover - excluded by the distinct values above
        raise ScenarioError("axes", None, "two cells are identical; give each value once")
    for aname, params in params_all.items():
        if aname not in agents:          # it would be read and never used
            raise ScenarioError(f"agents.{aname}", dict(params), "sets an agent the sweep does "
                                f"not train (axes.agent: {', '.join(agents)}): add "
                                f"{aname!r} to axes.agent, or leave the table out")
    return Sweep(name=name, file=file, base=base, design=design, overrides=overrides,
                 axes=tuple(axes), agents=tuple(agents), rewards=tuple(rewards),
                 seeds=tuple(int(s) for s in seeds), starts=tuple(starts),
                 agent_params=agent_params, cells=tuple(cells), base_point=base_point,
                 base_file=base_file)


def _distribution_words(key: str, d: Distribution) -> str:
    """A distribution as a scenario file writes it, e.g. ``{choice = ["B", "C", "D"]}``."""
    vals = [_named(key, int(v)) if key == "weather.stability" else v for v in d.params]
    return f"{{{d.kind} = {_toml_value(vals)}}}"


MAX_CELLS = 20_000
"""The most cells one sweep file may give. Each cell trains or evaluates thousands of flights,
so more is a mistyped axis more often than a plan; and validating every cell (a scenario each)
takes ~0.5 ms and ~11 kB a cell before anything runs. Split a larger study into several files."""


def _check_cell_count(points: int, design: str, axes: Sequence[Axis], agents: Sequence[str],
                      rewards: Sequence[str], seeds: Sequence[int], *,
                      at_least: bool = False) -> None:
    """Refuse a sweep of more than :data:`MAX_CELLS` cells: ``points`` scenario points (or
    at least that many) times the agent, reward and seed cells of each."""
    per_point = sum(len(rewards) if a in AGENTS else 1 for a in agents) * len(seeds)
    n = points * per_point
    if n > MAX_CELLS:
        sizes = [f"{a.key} ({len(a.values)})" for a in axes]
        shown = (" x ".join(sizes) if design == "grid"
                 else "the base point and " + ", ".join(sizes)) if sizes else "the base point"
        raise ScenarioError("", None,
                            f"the axes give {'at least ' if at_least else ''}{n:,} cells "
                            f"({points:,} scenario points from {shown}, "
                            f"times {per_point} agent, reward and seed cells each); a sweep "
                            f"has at most {MAX_CELLS:,}: give fewer values, or split it into "
                            "several sweep files")


def _points(axes: Sequence[Axis], design: str) -> list[dict[str, Any]]:
    """The scenario points: every combination (grid), or the base point followed by each
    axis's values with the other axes at the base (one-at-a-time)."""
    if design == "grid":
        return [dict(zip([a.key for a in axes], combo))
                for combo in itertools.product(*(a.values for a in axes))]
    return [{}] + [{a.key: v} for a in axes for v in a.values]


# -- writing the resolved sweep ---------------------------------------------------------------

def _toml_key(key: str) -> str:
    return ".".join(p if re.fullmatch(r"[A-Za-z0-9_-]+", p) else toml_string(p)
                    for p in key.split("."))


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(float(v)) if isinstance(v, float) else str(v)
    if isinstance(v, str):
        return toml_string(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def sweep_to_toml(sweep: Sweep, base_file: str = "base_scenario.toml") -> str:
    """The resolved sweep as a sweep file over ``base_file`` (the base scenario, written
    beside it): every setting explicit, the agents' full configurations, the same cells."""
    lines = [f"# fluxpilot sweep (resolved): {len(sweep)} cells",
             "[sweep]", f"name = {_toml_value(sweep.name)}", f"base = {_toml_value(base_file)}",
             f"design = {_toml_value(sweep.design)}", ""]
    if sweep.overrides:
        lines.append("[scenario]")
        lines += [f"{_toml_key(k)} = {_toml_value(v)}" for k, v in sweep.overrides.items()]
        lines.append("")
    lines.append("[axes]")
    lines += [f"{_toml_key(a.key)} = {_toml_value(list(a.values))}" for a in sweep.axes]
    lines += [f"agent = {_toml_value(list(sweep.agents))}",
              f"reward = {_toml_value(list(sweep.rewards))}",
              f"seed = {_toml_value(list(sweep.seeds))}", "",
              "[evaluation]", f"starts = {_toml_value(list(sweep.starts))}", ""]
    for a in sweep.agents:
        if a not in AGENTS:
            continue
        config = next(c.config for c in sweep.cells if c.agent == a)
        lines.append(f"[agents.{a}]")
        for f in fields(config):
            v = getattr(config, f.name)
            if f.name in ("reward", "seed") or v is None:
                continue
            lines.append(f"{f.name} = {_toml_value(v)}")
        lines.append("")
    return "\n".join(lines)


# -- one cell (runs in a worker process) ------------------------------------------------------

@dataclass(frozen=True)
class CellTask:
    """What a worker needs: the cell, where to write it, and whether to replace it."""

    cell: Cell
    cells_dir: str
    replace: bool = False
    command: str = ""

    @property
    def key(self) -> str:
        return self.cell.id


def _evaluation_rng(seed: int, start) -> np.random.Generator:
    ss = np.random.SeedSequence(int(seed), spawn_key=(_EVALUATION_STREAM, int(start[0]),
                                                      int(start[1])))
    return np.random.default_rng(ss)


def warm_up(threads: int | None = None, agents: Sequence[str] = (),
            planners: Sequence[str] = ()) -> float:
    """Load the compiled kernels of training and evaluation, and the modules of the trainable
    ``agents`` (torch for the neural ones), in this process: once per worker, so that no
    cell's own time includes it (a cold cache compiles them: minutes in a survey world).
    ``planners`` (policy names) are flown too, two flights each on the built-in survey
    where they can act there. With ``threads``, numba's parallel kernels run on that many
    threads. Returns the seconds it took.

    A failure here is left to the cells, which report it as their own error.
    """
    import importlib

    t0 = time.perf_counter()
    if threads is not None:
        import numba
        numba.set_num_threads(max(1, min(int(threads), numba.config.NUMBA_NUM_THREADS)))
    try:
        from fluxpilot.agents.qlearning import train

        train(PAPER, QLearningConfig(episodes=4, batch=4, seed=0))
        footprint = build_footprint(PAPER)
        dyn = SamplingDynamics(PAPER, reward=None, footprint=footprint)
        evaluate(get_policy("optimal", PAPER, footprint), dyn, (0, 0), flights=2, flux=250.0,
                 rng=np.random.default_rng(0))
        for name in agents:
            importlib.import_module(AGENTS[name].config_path.split(":")[0])
        if planners:
            survey = SamplingDynamics(BUILTIN["survey"], reward=None)
        for name in planners:
            try:
                check_policy_world(name, survey.scenario)
            except FluxpilotError:
                continue
            evaluate(get_policy(name, survey.scenario, None), survey, (0, 0), flights=2,
                     flux=250.0, rng=np.random.default_rng(0))
    except Exception:  # noqa: BLE001 - an optimisation only; the cells report the error
        pass
    return time.perf_counter() - t0


def _summary(results: Mapping[str, EvaluationResult]) -> dict:
    """Pooled scores of a cell's starts: the mean and sd over all flights, and the standard
    error of the mean over starts, sqrt(sum_k sem_k^2) / K (starts differ systematically)."""
    crps = np.concatenate([r.final_crps for r in results.values()])
    sems = np.array([r.crps_summary["sem"] for r in results.values()])
    with np.errstate(invalid="ignore", over="ignore"):   # overflowed scores: the cell warns
        return {"final_crps": {"mean": float(crps.mean()),
                               "std": float(crps.std(ddof=1)) if crps.size > 1 else 0.0,
                               "sem": float(np.sqrt(np.sum(sems**2)) / len(sems))},
                "final_rmse": float(np.concatenate([r.final_rmse
                                                    for r in results.values()]).mean()),
                "flights": int(crps.size)}


def _move_into_place(tmp: Path, final: Path, replace: bool) -> None:
    """Rename the finished temporary folder to the cell's folder (atomic on one filesystem).

    If the cell's folder appeared meanwhile (the same cell computed elsewhere: the same
    content) ours is dropped; with ``replace``, or where the folder there is a damaged cell
    (:func:`_read_record`: the sweep's own output, which a rerun redoes), it takes the old
    one's place.
    """
    try:
        os.rename(tmp, final)
        return
    except OSError:
        if not final.exists() and not final.is_symlink():
            raise
    if not replace and _read_record(final) is not None:
        shutil.rmtree(tmp, ignore_errors=True)
        return
    if not final.is_dir() or final.is_symlink():
        # not a folder (a file, a link): --force replaces cell folders only, so it is named
        raise InputFileError(f"{final}: exists and is not a cell folder (a file or a link); "
                             "remove it and rerun")
    old = final.with_name(f".old-{tmp.name[5:]}")
    os.rename(final, old)
    os.rename(tmp, final)
    shutil.rmtree(old, ignore_errors=True)


def plugins_of(cell: Cell) -> list[str]:
    """The policies and rewards of ``cell`` registered from outside fluxpilot (its agent,
    reward, PPO teacher), as ``"policy 'name'"`` / ``"reward 'name'"``: code its id does not
    hash."""
    said = []
    for name in ([] if cell.trainable else [cell.agent]) + [getattr(cell.config, "teacher",
                                                                    None)]:
        entry = POLICIES.get(name) if name is not None else None
        if entry is not None and not entry.builtin:
            said.append(f"policy {name!r}")
    reward = REWARDS.get(cell.reward) if cell.reward is not None else None
    if reward is not None and not reward.builtin:
        said.append(f"reward {cell.reward!r}")
    return said


def _check_registered(cell: Cell) -> None:
    """Refuse, saying why, a cell whose policy or reward this process does not know: the
    sweep's process took the name (registered there from Python), its workers did not."""
    missing = ([f"policy {cell.agent!r}"] if not cell.trainable and cell.agent not in POLICIES
               else []) + ([f"reward {cell.reward!r}"] if cell.reward is not None
                           and cell.reward not in REWARDS else [])
    if missing:
        raise FluxpilotError(
            f"the {' and '.join(missing)} {'is' if len(missing) == 1 else 'are'} not "
            "registered in this worker process: one "
            "registered from Python in the sweep's process reaches local workers when the "
            "script registers it at its top level (they import it again), Dask workers when "
            "they start with `dask worker --preload MODULE`")


def run_cell(task: CellTask) -> dict:
    """Train (if the agent needs it) and evaluate one cell; write its folder; return its record.

    Everything is written to ``cells/.tmp-<id>.<pid>.<token>`` and renamed to
    ``cells/<id>`` when complete, so a worker killed mid-cell leaves no half cell. An
    exception inside the cell is returned as ``{"status": "failed", "error": ...}``.
    """
    cell = task.cell
    t_cell = time.perf_counter()
    started = utc_now()
    cells_dir = Path(task.cells_dir)
    tmp = cells_dir / f".tmp-{cell.id}.{os.getpid()}.{os.urandom(3).hex()}"
    try:
        _check_registered(cell)
        tmp.mkdir(parents=False)
        s = cell.scenario
        footprint = scenario_footprint(s)        # None in a survey: per-flight kernels
        timings: dict[str, float] = {}
        if cell.trainable:
            t0 = time.perf_counter()
            command = f"{task.command} (cell {cell.id})".strip()
            run = AGENTS[cell.agent].train(RunFolder(tmp), s, cell.config, command)
            policy = run.policy(footprint)
            timings["train"] = round(time.perf_counter() - t0, 4)
        else:
            write_text(tmp / "scenario.toml", scenario_to_toml(s))
            policy = get_policy(cell.agent, s, footprint)
        t0 = time.perf_counter()
        dyn = SamplingDynamics(s, reward=None, footprint=footprint)
        results = {name: evaluate(policy, dyn, start, flights=s.evaluation.flights,
                                  flux=s.evaluation.flux, rng=_evaluation_rng(cell.seed, start),
                                  start_name=name, batch=evaluation_batch(s))
                   for name, start in cell.starts}
        timings["evaluate"] = round(time.perf_counter() - t0, 4)
        write_npz(tmp / "evaluation.npz", starts=np.array(list(results)),
                  **{f"{k}": np.stack([getattr(r, k) for r in results.values()])
                     for k in ("final_crps", "final_rmse", "final_log_mean", "final_log_sd")})
        timings["cell"] = round(time.perf_counter() - t_cell, 4)
        record = {
            "format": CELL_FORMAT, "kind": "fluxpilot sweep cell", "id": cell.id,
            "agent": cell.agent, "trainable": cell.trainable, "policy": cell.policy,
            "reward": cell.reward, "seed": cell.seed,
            "config": None if cell.config is None else asdict(cell.config),
            "scenario": "scenario.toml",
            "evaluation": {"flights": s.evaluation.flights, "flux": s.evaluation.flux,
                           "seeds": f"SeedSequence({cell.seed}, spawn_key=({_EVALUATION_STREAM}"
                                    ", x, y)) for the start cell (x, y)",
                           "starts": {n: r.to_dict() for n, r in results.items()}},
            "summary": _summary(results), "timings_s": timings,
            "worker": {"host": socket.gethostname(), "pid": os.getpid()},
            "started": started, "finished": utc_now(), "versions": versions(),
            "files": _cell_files(tmp),
        }
        record["record_sha256"] = _record_sha256(record)
        write_json(tmp / "cell.json", record)
        _move_into_place(tmp, cells_dir / cell.id, task.replace)
        return {"status": "done", "record": record}
    except CellInterrupted:       # SIGINT/SIGTERM reached the worker: not the cell's fault
        shutil.rmtree(tmp, ignore_errors=True)
        return {"status": "interrupted", "timings_s": {
            "cell": round(time.perf_counter() - t_cell, 4)}}
    except Exception as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        # the temporary folder is gone: name the cell's own (a full disk at cell.json)
        final = cells_dir / cell.id
        where = getattr(exc, "path", None)
        if isinstance(where, Path) and tmp in where.parents and hasattr(exc, "reason"):
            # from os_error: rebuilt, for a long path is shown cut in the middle
            error = (f"{type(exc).__name__}: {shown_path(final / where.relative_to(tmp))}: "
                     f"{exc.reason}")
        else:
            error = f"{type(exc).__name__}: {exc}".replace(str(tmp), str(final))
        return {"status": "failed", "error": error,
                "traceback": traceback.format_exc(),
                "timings_s": {"cell": round(time.perf_counter() - t_cell, 4)}}
    except BaseException:      # Ctrl-C, SystemExit: leave nothing half written
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _worker_check(cells_dir: str, version: str) -> str | None:
    """On a Dask worker: can it write the cells folder, and does it run our fluxpilot?"""
    import fluxpilot

    if fluxpilot.__version__ != version:
        return (f"runs fluxpilot {fluxpilot.__version__}, the sweep {version}; install the "
                "same version on every worker")
    p = Path(cells_dir)
    if not p.is_dir() or not os.access(p, os.W_OK):
        return (f"cannot write {p}: the sweep folder must be on a filesystem every worker "
                "shares (give an --out there)")
    return None


# -- the whole sweep (runs in the client) -----------------------------------------------------

@dataclass
class SweepReport:
    """What one session of :func:`run_sweep` did.

    ``records`` maps the id of every done cell (before or now) to its cell.json content;
    ``failed`` the id of each failed cell to its error; ``pending`` lists the cells not run
    (after an interrupt).
    """

    out: Path
    sweep: Sweep
    done_before: list[str]
    computed: list[str]
    failed: dict[str, str]
    pending: list[str]
    records: dict[str, dict]
    wall_s: float
    engine: dict
    stale: list[str] = field(default_factory=list)
    """Done cells computed by another fluxpilot version."""
    plugins_kept: list[str] = field(default_factory=list)
    """The registered plug-ins (``"policy 'mine'"``, ``"reward 'r'"``) whose cells were done
    before and kept: a cell's id holds a plug-in's name, not its code."""


class SweepInterrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM stopped the sweep after its running cells; the tables are written.

    ``exit_status`` is the shell's 128 + signal number (130, 143).
    """

    __reduce__ = reduce_exception      # pickled whole: its __init__ takes no message

    def __init__(self, signal_name: str, exit_status: int):
        super().__init__(f"stopped by {signal_name}")
        self.signal_name = signal_name
        self.exit_status = exit_status


class _Progress:
    """``sweep NAME: 12/72 cells done, 2 running, 1 failed; 4.5 cells/min, ETA 3:12`` (a
    line redrawn on a terminal, a line every ``interval`` s elsewhere). The rate counts the
    cells finished in this session, failed ones included, over its time so far."""

    def __init__(self, name: str, total: int, done_before: int, *, stream: TextIO | None,
                 enabled: bool, interval: float | None = None):
        self.name, self.total, self.before = name, total, done_before
        self.stream = sys.stderr if stream is None else stream
        self.enabled = enabled
        self.tty = (bool(getattr(self.stream, "isatty", lambda: False)())
                    and os.environ.get("TERM") != "dumb")
        self.interval = interval if interval is not None else (0.5 if self.tty else 5.0)
        self.t0 = time.perf_counter()
        self.last = -math.inf
        self._open = False

    def update(self, done: int, running: int, failed: int, *, force: bool = False,
               workers: bool = True) -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        if not force and now - self.last < self.interval:
            return
        self.last = now
        finished = done - self.before + failed
        left = self.total - done - failed
        eta = (now - self.t0) / finished * left if finished > 0 else math.inf
        # per minute: a cell takes seconds to minutes, so cells/s would read 0.0x
        per_min = (60.0 * finished / (now - self.t0) if finished > 0 and now > self.t0
                   else math.nan)
        line = (f"sweep {self.name}: {done}/{self.total} cells done, {running} running, "
                f"{failed} failed; {format_rate(per_min)} cells/min, "
                f"ETA {format_duration(eta) if left else '0:00'}"
                + ("" if workers else "; no workers: waiting for the cluster to start some"))
        if self.tty:
            width = terminal_columns(self.stream, 100)
            self.stream.write("\r" + line[:max(width - 1, 20)] + "\x1b[K")
            self._open = True
        else:
            self.stream.write(line + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self.enabled and self._open:
            self.stream.write("\n")
            self.stream.flush()
            self._open = False


def _scores_complete(rec: dict) -> bool:
    """Whether a cell record has the scores the tables read (:func:`table_rows`)."""
    s, ev = rec.get("summary"), rec.get("evaluation")
    if not (isinstance(s, dict) and isinstance(ev, dict) and isinstance(ev.get("starts"), dict)
            and ev["starts"]):
        return False
    def score(v) -> bool:          # a number, or null: a score that was not finite
        return v is None or is_number(v)

    fc = s.get("final_crps")
    if not (isinstance(fc, dict) and all(k in fc and score(fc[k]) for k in ("mean", "std", "sem"))
            and "final_rmse" in s and score(s["final_rmse"])):
        return False
    return all(isinstance(r, dict) and isinstance(r.get("final_crps"), dict)
               and all(k in r["final_crps"] and score(r["final_crps"][k]) for k in ("mean", "sem"))
               for r in ev["starts"].values())


def _cell_files(folder: Path) -> dict[str, str]:
    """SHA-256 of every file of a cell's folder, by its path in the folder (cell.json aside)."""
    return {f.relative_to(folder).as_posix(): sha256_file(f)
            for f in sorted(folder.rglob("*")) if f.is_file() and f.name != "cell.json"}


def _record_sha256(record: dict, *, strict: bool = True) -> str:
    """SHA-256 of a cell record's content, its own ``record_sha256`` aside: the tables read
    their scores from the record, so a record edited or damaged in place must not pass.

    Taken over the strict JSON the record is written as (a nan score is read back as null);
    ``strict=False`` as it was taken before the cell files were strict JSON (NaN and
    Infinity written as such), so that such a cell whose scores were not finite is still
    done, not computed again."""
    rest = {k: v for k, v in record.items() if k != "record_sha256"}
    return hashlib.sha256(json.dumps(finite_json(rest) if strict else rest, sort_keys=True,
                                     separators=(",", ":"), ensure_ascii=False,
                                     allow_nan=not strict).encode()).hexdigest()


def cell_warnings(record: dict, exact: Callable[[str], str] | None = None) -> list[str]:
    """What a done cell's evaluations warned of (their numbers not to be trusted: an
    ensemble that overflowed, a truth far in the prior's tail), one line per start that
    warned: ``start NAME: WARNING`` (its first; "+ N more" where it gave several).

    ``exact(NAME)``, where given, is the command that scores the exact posterior from start
    NAME: it replaces the evaluation's "(evaluate --exact)", a flag a sweep has not."""
    out = []
    for name, start in record.get("evaluation", {}).get("starts", {}).items():
        said = list(start.get("warnings") or [])
        if exact is not None:
            said = [w.replace("(evaluate --exact)", f"(`{exact(name)}`)") for w in said]
        if not said and not start.get("assimilation", {}).get("trusted", True):
            said = ["its ES-MDA scores are not to be trusted"]
        if said:
            more = f" (+ {len(said) - 1} more)" if len(said) > 1 else ""
            out.append(f"start {name}: {said[0]}{more}")
    return out


def _read_record(folder: Path) -> dict | None:
    """A done cell's cell.json, or None if the folder is missing, incomplete or damaged: a
    record without the scores the tables read, of another cell, whose own content is not
    what its ``record_sha256`` says, or whose files (their SHA-256s in ``files``; cells
    written before those, their evaluation.npz) are missing or changed. Such a cell is
    computed again and replaces its folder."""
    p = folder / "cell.json"
    if not p.is_file():
        return None
    try:
        rec = read_json(p)
    except InputFileError:
        return None
    if not (isinstance(rec, dict) and rec.get("kind") == "fluxpilot sweep cell"
            and rec.get("id") == folder.name and _scores_complete(rec)):
        return None
    if "record_sha256" in rec and rec["record_sha256"] not in (
            _record_sha256(rec), _record_sha256(rec, strict=False)):
        return None
    files = rec.get("files")
    if files is None:
        return rec if (folder / "evaluation.npz").is_file() else None
    if not (isinstance(files, dict) and "evaluation.npz" in files):
        return None
    for name, sha in files.items():
        # a path in the folder, as _cell_files writes it: "../x" or "/x" had had files
        # outside the sweep opened and hashed
        parts = Path(str(name)).parts
        if not parts or Path(str(name)).is_absolute() or ".." in parts:
            return None
        f = folder / str(name)
        if not (isinstance(sha, str) and f.is_file() and not f.is_symlink()
                and sha256_file(f) == sha):
            return None
    return rec


def done_cells(sweep: Sweep, out: str | os.PathLike) -> dict[str, dict]:
    """The cells of ``sweep`` already done in the folder ``out``: id -> cell.json content."""
    cells_dir = Path(out) / "cells"
    if not cells_dir.is_dir():
        return {}
    found = {}
    for c in sweep.cells:
        rec = _read_record(cells_dir / c.id)
        if rec is not None:
            found[c.id] = rec
    return found


def cell_flights(out: str | os.PathLike, ids) -> dict[str, dict[str, np.ndarray]]:
    """Every flight's final CRPS of the done cells ``ids`` in the folder ``out`` (their
    ``evaluation.npz``, read without pickle): id -> start name -> (flights,) array."""
    cells_dir = Path(out) / "cells"
    found = {}
    for cid in ids:
        arrays = load_npz(cells_dir / cid / "evaluation.npz")
        found[cid] = {str(name): np.asarray(crps, dtype=float)
                      for name, crps in zip(arrays["starts"], arrays["final_crps"])}
    return found


def _plots(out: Path) -> dict:
    f = out / "plots.json"
    try:
        data = read_json(f) if f.is_file() else {}
    except InputFileError:
        return {}                 # damaged: no plot is taken for the sweep's own
    plots = data.get("plots") if isinstance(data, dict) else None
    return plots if isinstance(plots, dict) else {}


def own_plot(out: str | os.PathLike, path: str | os.PathLike) -> bool:
    """Whether ``path`` is a figure that ``--plot`` drew of the sweep folder ``out`` and that
    is unchanged since (its SHA-256 in ``plots.json``): the sweep's own output, which a rerun
    (a failed cell retried) may redraw without ``--force``."""
    p = Path(path)
    sha = _plots(Path(out)).get(os.path.realpath(p))
    return (isinstance(sha, str) and p.is_file() and not p.is_symlink()
            and sha256_file(p) == sha)


def record_plot(out: str | os.PathLike, path: str | os.PathLike) -> None:
    """Record in ``out/plots.json`` that ``path``, as it is now, is a figure of the sweep."""
    out = Path(out)
    plots = dict(_plots(out))
    plots[os.path.realpath(path)] = sha256_file(path)
    write_json(out / "plots.json", {"kind": "fluxpilot sweep plots", "plots": plots},
               force=True)


_RESOLVED_COPIES = {"sweep.toml": b"# fluxpilot sweep (resolved)",
                    "base_scenario.toml": SCENARIO_HEADER.encode()}
"""The files a sweep rewrites in its folder, by the first line each begins with."""


def check_out(out: Path, sweep: Sweep, force: bool) -> None:
    """The output folder may be used: missing, empty, or this sweep's (unless ``force``)."""
    if out.is_symlink() and not out.exists():
        raise InputFileError(f"{out}: exists and is not a folder (a link to nothing)")
    if out.exists() and not out.is_dir():
        raise InputFileError(f"{out}: exists and is not a folder")
    refuse_links([out / "cells"], "the sweep's cells")
    if not out.exists():
        # the first existing folder above must take it (a dry run refuses what the run would)
        above = next((p for p in out.absolute().parents if p.exists()), None)
        if above is not None and not above.is_dir():
            raise InputFileError(f"{out}: cannot create the folder ({above} is not a folder)")
        if above is not None and not os.access(above, os.W_OK | os.X_OK):
            raise InputFileError(f"{out}: cannot create the folder ({above} cannot be "
                                 "written)")
        return
    if force or not any(out.iterdir()):
        return
    record = out / "sweep.json"
    try:
        info = read_json(record) if record.exists() else None
        damaged = None
    except InputFileError as exc:
        info, damaged = None, exc
    if info is None:
        # sweep.json only records the sessions (rewritten by every run): a damaged or lost
        # one had left the done cells reachable only by --force, which computes them
        # again; the folder's resolved sweep.toml beside its cells/ says whose sweep it is
        try:
            info = {"name": load_sweep(out / "sweep.toml").name} if (
                (out / "cells").is_dir()
                and begins_with(out / "sweep.toml", _RESOLVED_COPIES["sweep.toml"])) else None
        except (FluxpilotError, OSError):
            info = None
        if info is None and damaged is not None:
            raise damaged
        if info is None:
            raise OutputExistsError(f"{out}: folder exists, is not empty and holds no sweep; "
                                    "give another --out or pass --force")
    if isinstance(info, dict) and info.get("name") not in (None, sweep.name):
        raise OutputExistsError(f"{out}: holds the sweep {str(info.get('name'))[:64]!r}, "
                                f"not {sweep.name!r}; give another --out or pass --force")
    # the resolved copies are rewritten by every run: a file of the user's under one of
    # their names (a hand-written sweep file resumed from OUT) would lose its text
    for name, header in _RESOLVED_COPIES.items():
        p = out / name
        try:
            ours = begins_with(p, header)
        except FileNotFoundError:
            continue
        except OSError as exc:
            raise os_error(p, exc, "cannot be read") from None
        if not ours:
            raise OutputExistsError(
                f"{p}: is not the sweep's resolved copy (its first line is not "
                f"{header.decode()!r}), and the sweep writes that copy there: move your file "
                f"out of {out} (the cells done are kept), or pass --force, which replaces it "
                "and computes every cell again")
    _check_same_sweep(out, sweep)


def _check_same_sweep(out: Path, sweep: Sweep) -> None:
    """Refuse a sweep of other settings than the one the folder holds (its resolved
    ``sweep.toml``: evaluation.flights, the base scenario, the design, the starts, an
    agent's budget) that shares no cell with it while that one has cells done: its table
    would replace the folder's. A sweep whose axes' values, seeds or agents change (added,
    dropped or replaced) runs, as does one that shares cells."""
    try:
        old = load_sweep(out / "sweep.toml")
    except (FluxpilotError, OSError):
        return                     # none, or damaged: the run rewrites it
    if {c.id for c in old.cells} & {c.id for c in sweep.cells}:
        return
    changed = _changed_settings(old, sweep)
    if not changed:
        return
    done = done_cells(old, out)
    if not done:
        return
    shown = "; ".join(changed[:3]) + (f"; {len(changed) - 3} more" if len(changed) > 3 else "")
    raise OutputExistsError(
        f"{out}: holds {len(done)} done cell{'s' if len(done) > 1 else ''} of the sweep "
        f"{sweep.name!r} with other settings ({shown}), and this file shares no cell with "
        "it, so its table would replace theirs: give another --out, or pass --force (the "
        "old cells stay under cells/)")


def _changed_settings(old: Sweep, new: Sweep) -> list[str]:
    """What differs between two sweeps besides their axes (keys and values), seeds and
    agents, as 'key: a in the folder's sweep, b given' (the scenario's keys as in scenario
    files)."""
    # the name too: the cells' ids hash it, so another name had computed every cell again
    # without a word
    out = [f"{k}: {a!r} in the folder's sweep, {b!r} given"
           for k, a, b in scenario_differences(old.base_point, new.base_point)]
    for key, a, b in (("design", old.design, new.design), ("starts", old.starts, new.starts)):
        if a != b:
            out.append(f"{key}: {list(a) if isinstance(a, tuple) else a!r} in the folder's "
                       f"sweep, {list(b) if isinstance(b, tuple) else b!r} given")

    def configs(sw: Sweep) -> dict[str, dict]:      # each agent's resolved budget
        found: dict[str, dict] = {}
        for c in sw.cells:
            if c.config is not None and c.agent not in found:
                found[c.agent] = {k: v for k, v in asdict(c.config).items()
                                  if k not in ("seed", "reward")}
        return found

    ca, cb = configs(old), configs(new)
    for agent in [a for a in ca if a in cb]:        # in the folder's order, every run
        a, b = ca[agent], cb[agent]
        out += [f"agents.{agent}.{k}: {a.get(k)!r} in the folder's sweep, {b.get(k)!r} given"
                for k in dict.fromkeys([*a, *b]) if a.get(k) != b.get(k)]
    return out


def _remove_stale(cells_dir: Path) -> None:
    """Remove the temporary folders of cells whose worker died (this session holds the lock)."""
    for p in cells_dir.iterdir():
        if p.is_dir() and (p.name.startswith(".tmp-") or p.name.startswith(".old-")):
            shutil.rmtree(p, ignore_errors=True)


def _engine(jobs: int | None, dask: str | None, cells_dir: Path, todo: Sequence[Cell]):
    agents = tuple(sorted({c.agent for c in todo if c.trainable}))
    # the planners of cells off the paper's world (their kernels differ from its own)
    planners = tuple(sorted({c.agent for c in todo if not c.trainable
                             and not c.scenario.paper_world}))
    if dask is not None:
        import fluxpilot
        return DaskEngine(dask, initializer=warm_up, initargs=(None, agents, planners),
                          check=_worker_check,
                          check_args=(str(cells_dir.resolve()), fluxpilot.__version__))
    cpus = available_cpus()
    n = jobs if jobs is not None else cpus     # a worker process starts with its first cell
    # the cells are the parallel work: numba's kernels get the CPUs left per worker (1 when
    # there are as many workers as CPUs, which is fastest for small batches on a busy machine)
    return LocalEngine(n, initializer=warm_up, initargs=(max(1, cpus // n), agents, planners))


STATUS_EVERY_S = 5.0
"""While cells finish, sweep.json is written again at most this often (seconds)."""


@dataclass
class _Session:
    """What one run of :func:`run_sweep` did so far, and how to write it down."""

    out: Path
    sweep: Sweep
    command: str
    done: dict[str, dict]
    t0: float = field(default_factory=time.perf_counter)
    started: str = field(default_factory=utc_now)
    status: str = "running"
    engine: dict = field(default_factory=lambda: {"kind": "none"})
    computed: list[str] = field(default_factory=list)
    failures: dict[str, dict] = field(default_factory=dict)
    timings: dict[str, dict] = field(default_factory=dict)
    written: float = -math.inf
    """When sweep.json was last written (time.monotonic())."""

    @property
    def pending(self) -> list[str]:
        return [c.id for c in self.sweep.cells
                if c.id not in self.done and c.id not in self.failures]

    def collect(self, ev: Completed) -> None:
        """Record one finished task of the engine."""
        cell = ev.task.cell
        if isinstance(ev.error, KeyboardInterrupt):   # Ctrl-C reached the worker too
            return
        if ev.error is not None:
            err = ev.error
            msg = f"{err}" if isinstance(err, WorkerDied) else f"{type(err).__name__}: {err}"
            self.failures[cell.id] = {"error": msg, "worker": ev.worker}
            return
        res = ev.result
        if res["status"] == "interrupted":        # a signal reached the worker: still to do
            return
        if res["status"] == "done":
            rec = res["record"]
            self.done[cell.id] = rec
            self.computed.append(cell.id)
            where = ev.worker or f"{rec['worker']['host']}:{rec['worker']['pid']}"
            self.timings[cell.id] = dict(rec["timings_s"], worker=where)
        else:
            self.failures[cell.id] = {"error": res["error"], "traceback": res["traceback"],
                                      "worker": ev.worker}
            self.timings[cell.id] = res["timings_s"]

    def write(self, *, tables: bool) -> None:
        """sweep.json (and, with ``tables``, results.csv and results.json)."""
        if tables:
            _write_tables(self.out, self.sweep, self.done, self.failures)
        self.written = time.monotonic()
        write_json(self.out / "sweep.json", {
            "format": CELL_FORMAT, "kind": "fluxpilot sweep", "name": self.sweep.name,
            "file": self.sweep.file, "command": self.command, "status": self.status,
            # who writes it: a "running" sweep whose process is gone (killed) is told apart
            "client": {"host": socket.gethostname(), "pid": os.getpid()},
            "engine": self.engine, "cells": len(self.sweep), "done": len(self.done),
            "computed": self.computed,
            "failed": [{"id": k, **v} for k, v in self.failures.items()],
            "pending": self.pending, "started": self.started, "finished": utc_now(),
            "wall_s": round(time.perf_counter() - self.t0, 3), "timings_s": self.timings,
            "versions": versions()}, force=True)


def run_sweep(sweep: Sweep, out: str | os.PathLike, *, jobs: int | None = None,
              dask: str | None = None, force: bool = False, stream: TextIO | None = None,
              show_progress: bool = True, command: str = "") -> SweepReport:
    """Run the cells of ``sweep`` that are not done yet and write the tables.

    Parameters
    ----------
    sweep : Sweep
    out : path
        The sweep's folder (module notes); reused to resume, created if missing. One sweep
        process at a time writes it (:func:`fluxpilot.files.folder_lock`).
    jobs : int, optional
        Local worker processes (default: one per CPU); each runs numba's parallel kernels on
        ``cpus // jobs`` threads (at least 1).
    dask : str, optional
        Run on this Dask scheduler (address or scheduler file) instead of locally.
    force : bool
        Recompute every cell, replacing its folder; write into a non-empty foreign folder.
    stream : text stream, optional
        Where the progress line goes (stderr by default).
    show_progress : bool
        Draw the progress line at all.
    command : str
        The command line that ran the sweep, recorded in its trainings' run folders.

    Returns
    -------
    SweepReport
        Failed cells are reported there (and in sweep.json), not raised.

    Raises
    ------
    FluxpilotError
        The folder cannot be used, the engine cannot start.
    SweepInterrupted
        After SIGINT or SIGTERM: no more cells started, the running ones were collected
        and the tables of the cells done so far written.
    """
    import fluxpilot
    import multiprocessing

    if getattr(multiprocessing.current_process(), "_inheriting", False):
        # a worker process (spawn, forkserver) running the main script's top level again,
        # as it does to find the script's registrations: a sweep started there would start
        # again in every worker, and each met the first one's folder lock
        raise FluxpilotError("a sweep's worker process, importing the main script again, "
                             "reached this sweep at the script's top level: start the sweep "
                             "under `if __name__ == \"__main__\":` (registrations stay at "
                             "the top level, where the workers see them)")
    out = Path(out)
    cells_dir = out / "cells"
    done = {} if force else done_cells(sweep, out)
    done_before = list(done)
    todo = [c for c in sweep.cells if c.id not in done]
    engine = _engine(jobs, dask, cells_dir, todo) if todo else None  # fails without Dask
    session = _Session(out, sweep, command, done)
    try:
        if engine is not None:
            engine.connect()                # a bad address fails before anything is written
        check_out(out, sweep, force)
        new = [p for p in (*reversed(out.parents), out, cells_dir) if not p.exists()]
        with folder_lock(out):
            cells_dir.mkdir(exist_ok=True)
            if engine is not None:
                # the workers (their fluxpilot, the folder they must see) are checked before
                # anything is written: a refused run leaves a finished sweep's tables as
                # they were, and no folder where there was none
                try:
                    engine.start()
                except BaseException:
                    for p in reversed(new):
                        _remove_empty(p)
                    raise
            try:
                _remove_stale(cells_dir)
                write_text(out / "base_scenario.toml", scenario_to_toml(sweep.base),
                           force=True)
                write_text(out / "sweep.toml", sweep_to_toml(sweep), force=True)
                session.write(tables=False)
                if engine is not None:
                    _run_cells(engine, session, todo, cells_dir, force, stream, show_progress)
                    if engine.kind == "local":
                        # every local worker has finished or died: a folder left is a dead
                        # attempt's (a Dask worker the scheduler lost may still be writing)
                        _remove_stale(cells_dir)
                session.status = "failed cells" if session.failures else "complete"
            except BaseException as exc:
                session.status = ("interrupted" if isinstance(exc, KeyboardInterrupt)
                                  else f"stopped: {type(exc).__name__}: {str(exc)[:200]}")
                raise
            finally:
                session.write(tables=True)
    finally:
        if engine is not None:
            engine.close()
    stale = [i for i, r in done.items()
             if r.get("versions", {}).get("fluxpilot") != fluxpilot.__version__]
    by_id = {c.id: c for c in sweep.cells}
    kept = sorted({p for i in done_before if i in by_id for p in plugins_of(by_id[i])})
    return SweepReport(out=out, sweep=sweep, done_before=done_before,
                       computed=session.computed,
                       failed={k: v["error"] for k, v in session.failures.items()},
                       pending=session.pending, records=done,
                       wall_s=time.perf_counter() - session.t0, engine=session.engine,
                       stale=stale, plugins_kept=kept)


def _remove_empty(path: Path) -> None:
    """Remove the folder ``path`` if it is empty (best effort)."""
    try:
        path.rmdir()
    except OSError:
        pass


def _run_cells(engine, session: _Session, todo: Sequence[Cell], cells_dir: Path, force: bool,
               stream: TextIO | None, show_progress: bool) -> None:
    session.engine = engine.describe()
    bar = _Progress(session.sweep.name, len(session.sweep), len(session.done), stream=stream,
                    enabled=show_progress)
    where = str(cells_dir.resolve())       # the workers may run in another folder
    tasks = [CellTask(c, where, replace=force, command=session.command) for c in todo]
    # SIGINT/SIGTERM: start no more cells, collect the running ones, then stop
    with stop_on_signals() as stop:
        try:
            with closing(engine.run(run_cell, tasks, stop=stop)) as events:
                for ev in events:
                    if ev is not None:
                        session.collect(ev)
                        # the counts as cells finish, for whoever watches from elsewhere
                        # (a cluster's login node): not only at the start and the end
                        if time.monotonic() - session.written >= STATUS_EVERY_S:
                            session.write(tables=False)
                    bar.update(len(session.done), engine.running, len(session.failures),
                               force=ev is not None and bar.tty, workers=engine.slots > 0)
        finally:
            bar.update(len(session.done), 0, len(session.failures), force=True)
            bar.close()
    if stop:
        raise SweepInterrupted(stop.name, stop.exit_status)


# -- the results table ------------------------------------------------------------------------

def _columns(sweep: Sweep) -> list[str]:
    cols = ["cell", "status", "policy", "agent", "reward", "seed",
            *[a.key for a in sweep.axes], "flights", "flux",
            "final_crps_mean", "final_crps_std", "final_crps_sem", "final_rmse_mean"]
    for st in sweep.starts:
        cols += [f"final_crps_mean[{st}]", f"final_crps_sem[{st}]"]
    return cols + ["error"]


def _named(key: str, v):
    """A table's value as the user writes it: a stability class by its letter (``B``), not
    the number the scenario keeps."""
    if key == "weather.stability" and isinstance(v, int) and v in STABILITY_LETTERS:
        return STABILITY_LETTERS[v]
    return v


def values_text(values: Sequence[tuple[str, Any]]) -> str:
    """A cell's axis values as the sweep file writes them: ``weather.stability = A, ...``."""
    return ", ".join(f"{k} = {_csv_value(_named(k, v))}" for k, v in values)


def _csv_value(v) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, (list, tuple)):
        return json.dumps(list(v))
    return str(v)


def table_rows(sweep: Sweep, records: Mapping[str, dict],
               failures: Mapping[str, dict] | None = None) -> list[dict]:
    """One row per cell in the sweep's order: its axes, its scores (done cells) or error."""
    failures = failures or {}
    rows = []
    for c in sweep.cells:
        rec = records.get(c.id)
        row = {"cell": c.id, "status": "done" if rec else ("failed" if c.id in failures
                                                           else "pending"),
               "policy": c.policy, "agent": c.agent, "reward": c.reward, "seed": c.seed,
               **dict(c.values), "flights": c.scenario.evaluation.flights,
               "flux": c.scenario.evaluation.flux}
        if rec:
            s = rec["summary"]
            row.update(final_crps_mean=_score(s["final_crps"]["mean"]),
                       final_crps_std=_score(s["final_crps"]["std"]),
                       final_crps_sem=_score(s["final_crps"]["sem"]),
                       final_rmse_mean=_score(s["final_rmse"]))
            for st in sweep.starts:
                fc = rec["evaluation"]["starts"][st]["final_crps"]
                row[f"final_crps_mean[{st}]"] = _score(fc["mean"])
                row[f"final_crps_sem[{st}]"] = _score(fc["sem"])
        elif c.id in failures:
            # whole, as the command line prints an error (a cut at 300 had dropped the
            # remedy of a PrecisionError), and marked where even that is too long
            text = " ".join(str(failures[c.id]["error"]).split())
            row["error"] = text if len(text) <= 2000 else text[:1997] + "..."
        rows.append(row)
    return rows


def _score(v) -> float:
    """A done cell's score: a number, nan where it is not finite (a record read back from
    its strict JSON holds null there, one just computed inf or nan): the same table either
    way."""
    return v if v is not None and math.isfinite(v) else float("nan")


def _write_tables(out: Path, sweep: Sweep, records, failures) -> None:
    rows = table_rows(sweep, records, failures)
    cols = _columns(sweep)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    for r in rows:
        w.writerow([_csv_value(_named(k, r.get(k))) for k in cols])
    cells = []
    for c, row in zip(sweep.cells, rows):
        rec = records.get(c.id)
        cells.append({"cell": c.id, "status": row["status"], "policy": c.policy,
                      "agent": c.agent, "reward": c.reward, "seed": c.seed,
                      "values": {k: _named(k, v) for k, v in c.values},
                      "config": None if c.config is None else asdict(c.config),
                      "folder": f"cells/{c.id}",
                      "summary": rec["summary"] if rec else None,
                      "evaluation": rec["evaluation"] if rec else None,
                      "error": row.get("error")})
    write_texts({out / "results.csv": buf.getvalue(),
                 out / "results.json": json_text({"format": CELL_FORMAT, "sweep": sweep.name,
                                                  "design": sweep.design, "columns": cols,
                                                  "cells": cells})}, force=True)


# -- the built-in example ---------------------------------------------------------------------

EXAMPLE_SWEEP = """\
# fluxpilot example sweep: how accurate is one drone flight of the paper's experiment when
# the wind, the atmospheric stability, the sensor noise or the battery change?
#
# One-at-a-time around the paper scenario: the base point, then each axis's values with the
# others at the paper's; 10 scenario points x 4 policies x 2 seeds = 80 cells, 20 of them
# trainings. Run it with
#
#     fluxpilot sweep --example > sweep.toml
#     fluxpilot sweep sweep.toml --plot sweep.png
#
# (a few minutes on 2 cores). A rerun skips the cells already done; --dask ADDRESS runs the
# same cells on a Dask cluster.

[sweep]
name = "example"
base = "paper"
design = "one-at-a-time"

[axes]
weather.wind_speed_m_s = [2.0, 4.0, 8.0]   # m/s (paper: 4)
weather.stability = ["A", "B", "D", "F"]   # Pasquill-Gifford class (paper: B)
sensor.noise_sd_ppm = [10.0, 30.0, 60.0]   # ppm per reading, 12 readings per observation (30)
flight.observations = [8, 16, 24]          # the battery: observations per flight (16)
agent = ["qlearning", "tomax", "optimal", "grid"]
reward = ["crps"]
seed = [0, 1]

[evaluation]
starts = ["upwind", "crosswind", "downwind"]
flights = 300

[agents.qlearning]
episodes = 100000                          # fluxpilot reproduce --quick's budget
batch = 512
"""
"""The sweep of ``fluxpilot sweep --example``."""
