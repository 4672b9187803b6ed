"""Run folders of the neural agents (``ppo``, ``dqn``): train into one, checkpoint, resume, load.

A neural run folder holds, beside what every run folder holds (:mod:`~fluxpilot.experiments.runs`)::

    scenario.toml        the fully resolved scenario
    run.json             "agent": "ppo" or "dqn", the resolved configuration (encoder, network,
                         hyperparameters), the torch version and thread count, timings, status,
                         the run's id and the SHA-256 of the other files
    weights.npz          the networks' state_dict arrays by name (ppo: actor.*, critic.*; dqn:
                         q.*, target.*), float32
    learning_curve.npz   returns: (episodes,) float64, the sum of rewards of every episode
    checkpoint.npz       while training: weights, Adam's moments, the replay buffer (dqn), the
                         returns so far, and a JSON 'meta' (episodes, RNG state, configuration,
                         run id, the scenario's SHA-256)

Nothing is pickled: arrays go in ``.npz`` by name and are read with ``allow_pickle=False``;
before loading, every array's name, shape and dtype is checked against the network that the
run's own configuration builds on its own scenario (:func:`load_neural`). The life cycle
(status, lock, Ctrl-C, resume) is that of the Q-learning runs.

This module does not import torch; the agents do, when a run is trained or its policy built.
"""

from __future__ import annotations

import contextlib

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fluxpilot.config.scenario import Scenario
from fluxpilot.errors import FluxpilotError, InputFileError, is_number, out_of_memory, quote
from fluxpilot.experiments.progress import Progress
from fluxpilot.experiments.runs import (RUN_FORMAT, RunFolder, _check_sha, _folder_scenario,
                                        check_checkpoint_digest, checkpoint_digest,
                                        _new_run_id, _nothing_to_resume, _rng_from, check_agent,
                                        check_complete_outputs, check_config_keys, check_format,
                                        check_registered_reward, check_complete_episodes,
                                        other_checkpoint, other_study_training, peak_rss_mb,
                                        refuse_complete, refuse_untold, reset_peak_rss,
                                        session_header, rate_value, settings_differences,
                                        take_over, utc_now, versions)
from fluxpilot.experiments.signals import StopRequest, stop_on_signals
from fluxpilot.files import load_npz, sha256_file, write_json, write_npz

__all__ = ["DEFAULT_EPISODES", "NEURAL_AGENTS", "NeuralStart", "agent_module", "config_from",
           "default_episodes", "load_neural",
           "neural_policy", "open_neural_training", "run_neural_training"]

NEURAL_AGENTS = ("ppo", "dqn")
"""Agent kinds whose run folders this module writes and reads."""
_WEIGHTS = {"ppo": ("actor.", "critic."), "dqn": ("q.", "target.")}
"""Prefixes of the arrays of weights.npz, by agent."""


def agent_module(agent: str):
    """The agent's module (:mod:`fluxpilot.agents.ppo` or ``dqn``); imports torch."""
    import importlib

    if agent not in NEURAL_AGENTS:
        raise FluxpilotError(f"unknown neural agent {agent!r}; choose one of: "
                             + ", ".join(NEURAL_AGENTS))
    return importlib.import_module(f"fluxpilot.agents.{agent}")


MAX_THREADS = 256
"""Most torch threads a training may ask for."""


def check_neural_config(config, scenario: Scenario, *, new: bool = True):
    """The configuration resolved for ``scenario`` (its default encoder filled in), checked as
    a training would check it before writing anything: the reward scores the world's belief,
    the encoder's parts exist there and the network can read its rows; for a ``new``
    training (not a run folder's, which was trained as it says), also that a ``final``
    reward form scores a belief, not an increment (:data:`~fluxpilot.env.rewards.STEP_REWARDS`),
    and that one iteration's work ends (PPO's ``epochs`` at most
    :data:`~fluxpilot.agents.ppo.MAX_EPOCHS`, DQN's ``replay_ratio`` at most
    :data:`~fluxpilot.agents.dqn.MAX_REPLAY_RATIO`: a stop waits for it).

    Raises
    ------
    FluxpilotError, ValueError
        Naming what is wrong.
    """
    from fluxpilot.agents.encoders import Encoder
    from fluxpilot.agents.networks import check_network
    from fluxpilot.env.dynamics import check_one_source, check_reward

    from fluxpilot.env.rewards import STEP_REWARDS

    check_one_source(scenario)      # before any folder is prepared (or a run there removed)
    config = config.resolved(scenario)
    check_reward(scenario, config.reward)
    if new and config.reward_form == "final" and config.reward in STEP_REWARDS:
        raise FluxpilotError(f"reward_form 'final' scores the last belief, and {config.reward} "
                             "is an observation's increment: use reward_form 'sum' "
                             "(--reward-form sum; summed, the whole KL), or the reward kl")
    check_network(config.network, Encoder(config.encoder, scenario))
    if new:
        _check_iteration_work(config)
    if config.threads > MAX_THREADS:
        # torch took 120 s for what 1 thread does in 1 s at 5,000, and crashed at 100,000
        raise FluxpilotError(f"`threads` = {config.threads} is not allowed: at most "
                             f"{MAX_THREADS} (more threads than cores only slows these small "
                             "networks)")
    g = scenario.grid
    far = g.nx + g.ny - 2
    if getattr(config, "reach", 1) > far:
        raise FluxpilotError(f"`reach` = {config.reach} is not allowed: on a {g.nx} x {g.ny} "
                             f"grid the farthest cell is {far} cells away, so at most {far}")
    if new:             # a run's own teacher is checked where a resumed training flies it
        _check_teacher(config, scenario)
    return config


def _check_iteration_work(config) -> None:
    """Refuse a new training whose one iteration would not end in reasonable time."""
    from fluxpilot.agents.dqn import MAX_REPLAY_RATIO
    from fluxpilot.agents.ppo import MAX_EPOCHS

    epochs = getattr(config, "epochs", None)
    if epochs is not None and epochs > MAX_EPOCHS:
        raise FluxpilotError(f"`epochs` = {epochs} is not allowed: at most {MAX_EPOCHS} "
                             "(passes over one iteration's flights; a stop waits for the "
                             "iteration's end)")
    ratio = getattr(config, "replay_ratio", None)
    if ratio is not None and ratio > MAX_REPLAY_RATIO:
        raise FluxpilotError(f"`replay_ratio` = {ratio!r} is not allowed: at most "
                             f"{MAX_REPLAY_RATIO:g} (transitions learned from per transition "
                             "flown; a stop waits for the iteration's end)")


def _check_teacher(config, scenario: Scenario) -> None:
    """The teacher built as the training will build it (a planner for the wrong world is
    refused), and a hop further than the actor's reach refused, before any folder or work."""
    from fluxpilot.agents import get_policy
    from fluxpilot.agents.clairvoyant import CLAIRVOYANT
    from fluxpilot.agents.ppo import check_teacher_name, start_cells
    from fluxpilot.model.footprint import build_footprint

    name = getattr(config, "teacher", None)
    if name is None or name == CLAIRVOYANT:
        return
    check_teacher_name(name)
    # the footprint as the dynamics hold it: one for the paper's world, else per flight
    teacher = get_policy(name, scenario,
                         build_footprint(scenario) if scenario.paper_world else None)
    # a fixed path begins at its own first cell, not where the flight does: the training
    # would refuse it at its first batch
    how = getattr(config, "starts", "edges")
    if how == "edges" or scenario.starts:
        here = start_cells(scenario, how)
        if not np.array_equal(teacher.reset(here), here):
            raise FluxpilotError(f"teacher {name!r} does not start where the flight starts; "
                                 "name one that flies one-cell moves")
    hops = int(getattr(teacher, "reach", 1))     # the policies that hop say how far
    if hops > config.reach:
        raise FluxpilotError(f"teacher {name!r} hops up to {hops} cells and the actor's reach "
                             f"is {config.reach}: raise the reach to {hops} (train --reach "
                             f"{hops}, or reach = {hops} in a sweep's agent table), or name a "
                             "teacher that stays within it")


def training_bytes(config, scenario: Scenario) -> int:
    """A lower bound of the memory a neural training holds at once: one iteration's rollout
    (float32 features, the actions' masks and logits, a few scalars per transition, twice for
    the minibatch copies), the flights' beliefs (as an evaluation of that many flights, in
    one batch), DQN's replay of ``buffer_episodes`` episodes, and the learning curve and its
    checkpoint copy (8 + 8 bytes per episode)."""
    from fluxpilot.agents.encoders import Encoder
    from fluxpilot.agents.infotaxis import reach_offsets
    from fluxpilot.experiments.budget import evaluation_bytes

    T = int(scenario.flight.observations)
    features = Encoder(config.encoder, scenario).size
    actions = len(reach_offsets(getattr(config, "reach", 1)))
    per_transition = 4 * features + 5 * actions + 48
    episodes = int(config.flights) + int(getattr(config, "buffer_episodes", 0))
    return (2 * episodes * T * per_transition + 16 * int(config.episodes)
            + evaluation_bytes(scenario, config.flights, batch=config.flights))


def config_from(agent: str, data, where: str):
    """The agent's typed configuration from run.json's ``config`` table; anything it refuses
    is an :class:`InputFileError` naming the file."""
    module = agent_module(agent)
    cls = module.PPOConfig if agent == "ppo" else module.DQNConfig
    if not isinstance(data, dict):
        raise InputFileError(f"{where}: invalid training configuration (expected a table, "
                             f"got {quote(data)})")
    check_registered_reward(data, where)
    check_config_keys(data, agent, where)
    try:
        return cls(**data)
    except (TypeError, ValueError, OverflowError, FluxpilotError) as exc:
        raise InputFileError(f"{where}: invalid {agent} configuration ({str(exc)[:200]})"
                             ) from None


def folder_config(agent: str, data, where: str, scenario: Scenario):
    """:func:`config_from`, then checked against the run's scenario as a training is before it
    starts (:func:`check_neural_config`: the thread cap, the reach, the encoder and network):
    a hand-edited file is one line naming it, not a crash in torch."""
    config = config_from(agent, data, where)
    try:
        check_neural_config(config, scenario, new=False)
    except (FluxpilotError, ValueError) as exc:
        raise InputFileError(f"{where}: invalid {agent} configuration for its scenario "
                             f"({str(exc)[:200]})") from None
    return config


_EXTRA_COUNTS = ("iterations", "updates", "stored", "nonfinite_flights")


_EXTRA_NEEDED = {"ppo": ("iterations",), "dqn": ("updates", "stored")}
_PER_EPISODE = ("iterations", "stored", "nonfinite_flights")   # at most one per episode


def _check_extra(extra, bad: str, agent: str, done: int) -> dict:
    """A checkpoint's ``extra`` table after ``done`` episodes: the agents' counters
    (integers >= 0; those counted per episode at most ``done``) and the reward scale they
    fixed at the first batch (a finite number > 0), each one the training reads present:
    a missing one had crashed DQN's resume (KeyError) and made PPO fix another scale."""
    if not isinstance(extra, dict):
        raise InputFileError(f"{bad} ('extra' is not a table)")
    needed = _EXTRA_NEEDED[agent] + (("reward_scale",) if done > 0 else ())
    missing = [k for k in needed if k not in extra]
    if missing:
        raise InputFileError(f"{bad} ('extra' has no {', '.join(missing)})")
    for k, v in extra.items():
        if k in _EXTRA_COUNTS:
            ok = (isinstance(v, int) and not isinstance(v, bool)
                  and 0 <= v <= (done if k in _PER_EPISODE else 2**62))
        elif k == "reward_scale":
            ok = is_number(v) and math.isfinite(v) and v > 0
        else:
            raise InputFileError(f"{bad} ('extra' has an unknown key {quote(k)[:40]})")
        if not ok:
            raise InputFileError(f"{bad} (extra.{k} = {quote(v)[:40]} is not allowed: "
                                 + (f"a count, an integer from 0 to {done:,}, the episodes "
                                    "done)" if k in _PER_EPISODE else
                                    "a count, an integer >= 0)" if k in _EXTRA_COUNTS else
                                    "a finite number > 0)"))
    return extra


def _header(folder: RunFolder, agent: str, scenario: Scenario, config, *, status: str,
            run_id: str, extra: dict | None = None, arrays: dict | None = None) -> dict:
    """Write scenario.toml and run.json (the run's own files are overwritten)."""
    from fluxpilot.agents.encoders import Encoder
    from fluxpilot.agents.networks import torch_info

    folder.write_scenario(scenario, run_id)
    enc = Encoder(config.encoder, scenario)
    info = {
        "format": RUN_FORMAT,
        "agent": agent,
        "run_id": run_id,
        "status": status,
        "reward": config.reward,
        "seed": config.seed,
        "episodes": config.episodes,
        "config": config.to_dict(),
        "encoder": {"name": config.encoder, "spec": enc.spec, "features": enc.size,
                    "parts": enc.describe()},
        "scenario": "scenario.toml",
        "sha256": {"scenario.toml": sha256_file(folder.file("scenario.toml")),
                   **(arrays or {})},
        "versions": {**versions(), **torch_info(config.threads)},
    }
    info.update(extra or {})
    write_json(folder.file("run.json"), info, force=True)
    return info


def _write_checkpoint(folder: RunFolder, agent: str, state, config, run_id: str,
                      scenario_sha256: str | None = None) -> None:
    """The resumable state; ``scenario_sha256`` as in :meth:`RunFolder.write_checkpoint`."""
    meta = {"agent": agent, "episodes_done": state.episodes_done,
            "wall_time_s": state.wall_time_s, "rng_state": state.rng.bit_generator.state,
            "config": config.to_dict(), "extra": state.extra, "run_id": run_id,
            "scenario_sha256": scenario_sha256 or sha256_file(folder.file("scenario.toml")),
            "written": utc_now()}
    arrays = {"returns": state.returns, **{"a." + k: v for k, v in state.arrays.items()}}
    meta["digest"] = checkpoint_digest(meta, arrays)
    write_npz(folder.file("checkpoint.npz"), force=True, meta=np.array(json.dumps(meta)),
              **arrays)


def _read_checkpoint(folder: RunFolder, agent: str, scenario: Scenario, run_id: str | None):
    """The checkpoint's state, configuration and run id, every array checked against the state
    a fresh training of that configuration holds."""
    p = folder.file("checkpoint.npz")
    bad = f"{p}: not a fluxpilot {agent} checkpoint"
    z = load_npz(p, max_bytes=2**33)
    if "meta" not in z or "returns" not in z:
        raise InputFileError(f"{bad} (no 'meta' or 'returns' array)")
    m = z["meta"]
    if m.shape != () or m.dtype.kind != "U":
        raise InputFileError(f"{bad} ('meta' is {m.dtype} shaped {m.shape}, expected JSON)")
    try:
        meta = json.loads(str(m))
    except (ValueError, RecursionError):
        raise InputFileError(f"{bad} ('meta' is not JSON)") from None
    if not isinstance(meta, dict) or meta.get("agent") != agent:
        raise InputFileError(f"{bad} (it is not a checkpoint of a {agent} training)")
    config = folder_config(agent, meta.get("config"), f"{p} ('meta')", scenario)
    done = meta.get("episodes_done")
    if isinstance(done, bool) or not isinstance(done, int) or not 0 <= done <= config.episodes:
        raise InputFileError(f"{bad} (episodes_done = {quote(done)}, expected 0 to "
                             f"{config.episodes:,})")
    wall = meta.get("wall_time_s", 0.0)
    if isinstance(wall, bool) or not isinstance(wall, (int, float)) or not 0 <= wall < 1e10:
        raise InputFileError(f"{bad} (wall_time_s = {quote(wall)})")
    extra = _check_extra(meta.get("extra", {}), bad, agent, done)
    returns = z["returns"]
    if returns.dtype != np.float64 or returns.shape != (done,) or not np.isfinite(returns).all():
        raise InputFileError(f"{p}: 'returns' is {returns.dtype} shaped {returns.shape}, "
                             f"expected {done:,} finite float64 values")
    ck_id = meta.get("run_id")
    if run_id is not None and ck_id is not None and ck_id != run_id:
        raise InputFileError(f"{p}: belongs to run {quote(ck_id)}, not to the run "
                             f"{quote(run_id)} of the run.json beside it; start over with --force")
    sha = meta.get("scenario_sha256")
    if sha is not None and sha != sha256_file(folder.file("scenario.toml")):
        raise InputFileError(f"{p}: was written for another scenario.toml than the one in its "
                             "folder (SHA-256 differs); start over with --force")
    arrays = {k[2:]: v for k, v in z.items() if k.startswith("a.")}
    template = agent_module(agent).new_training(scenario, config).arrays
    for k, ref in template.items():
        a = arrays.get(k)
        if a is None or a.shape != ref.shape or a.dtype != ref.dtype:
            got = "missing" if a is None else f"{a.dtype} shaped {a.shape}"
            raise InputFileError(f"{p}: array {k!r} is {got}, expected {ref.dtype} shaped "
                                 f"{ref.shape} for this run's configuration")
    from fluxpilot.agents.networks import NeuralTrainingState

    extra_arrays = sorted(k for k in arrays if k not in template and not k.startswith("opt."))
    if extra_arrays:
        raise InputFileError(f"{p}: unexpected array{'s' if len(extra_arrays) > 1 else ''} "
                             f"{', '.join(repr(k) for k in extra_arrays)[:160]} for this run's "
                             "configuration")
    state = NeuralTrainingState(arrays=arrays, returns=np.array(returns), episodes_done=done,
                                rng=_rng_from(meta.get("rng_state"), bad),
                                wall_time_s=float(wall), extra=extra)
    # the networks and the optimiser built and loaded once, so that a damaged array is
    # refused here, naming the file, before the run's folder is marked as running
    agent_module(agent).restore(scenario, config, state, where=str(p))
    # last: what the checks above name (a shape, a NaN, a setting) is said as that; what
    # they let through (a weight or a setting changed to another valid one) is caught here
    check_checkpoint_digest(p, meta, z)
    return state, config, ck_id if isinstance(ck_id, str) else (run_id or _new_run_id())


def _write_final(folder: RunFolder, agent: str, state) -> dict[str, str]:
    weights = {k: v for k, v in state.arrays.items() if k.startswith(_WEIGHTS[agent])}
    write_npz(folder.file("weights.npz"), force=True, **weights)
    write_npz(folder.file("learning_curve.npz"), force=True, returns=state.returns)
    return {n: sha256_file(folder.file(n)) for n in ("weights.npz", "learning_curve.npz")}


# -- loading (AGENT_KINDS of experiments.runs) ----------------------------------------------------

def load_neural(agent: str, p: Path, info: dict, scenario: Scenario):
    """Configuration and weights of a complete ``ppo`` / ``dqn`` run folder, every array
    checked by name, shape and dtype against the network of its configuration."""
    from fluxpilot.agents.encoders import Encoder

    config = folder_config(agent, info.get("config"), str(p / "run.json"), scenario)
    # the network is rebuilt from the configuration's encoder name; the features it was
    # trained on are recorded beside it (an edited name of the same width, its parts in
    # another order, had flown the weights on the wrong inputs: CRPS 35.8 for 6.1)
    recorded = info.get("encoder")
    if isinstance(recorded, dict) and "spec" in recorded:
        enc = Encoder(config.encoder, scenario)
        if (recorded.get("spec"), recorded.get("features")) != (enc.spec, enc.size):
            raise InputFileError(
                f"{p / 'run.json'}: config.encoder = {config.encoder!r} builds "
                f"{enc.spec!r} ({enc.size} features), but the run was trained on "
                f"{recorded.get('spec')!r} ({recorded.get('features')} features, "
                "encoder.spec): the file was edited; restore its encoder")
    _check_sha(p, info, "weights.npz")
    if not (p / "weights.npz").exists():
        raise InputFileError(f"{p}: not a complete run folder (no weights.npz)")
    z = load_npz(p / "weights.npz", max_bytes=2**31)
    module = agent_module(agent)
    template = module.new_training(scenario, config).arrays
    expected = {k: v for k, v in template.items() if k.startswith(_WEIGHTS[agent])}
    missing = sorted(set(expected) - set(z))
    extra = sorted(set(z) - set(expected))
    if missing or extra:
        def names(keys):               # the first three, and how many more
            return ("none" if not keys else ", ".join(keys[:3])
                    + (f" and {len(keys) - 3} more" if len(keys) > 3 else ""))

        raise InputFileError(f"{p / 'weights.npz'}: its arrays are not those of the run's "
                             f"{agent} network (missing {names(missing)}; unexpected "
                             f"{names(extra)})")
    for k, ref in expected.items():
        a = z[k]
        if a.shape != ref.shape or a.dtype != ref.dtype:
            raise InputFileError(f"{p / 'weights.npz'}: {k} is {a.dtype} shaped {a.shape}, "
                                 f"expected {ref.dtype} shaped {ref.shape} for the run's "
                                 f"encoder {config.encoder!r} and network {config.network!r}")
        if not np.isfinite(a).all():
            raise InputFileError(f"{p / 'weights.npz'}: {k} holds non-finite values")
    return config, dict(z)


def neural_policy(run, footprint=None):
    """The acting policy of a loaded neural run (greedy over the available moves)."""
    module = agent_module(run.agent)
    build = module.ppo_policy if run.agent == "ppo" else module.dqn_policy
    return build(run.scenario, run.config, run.arrays, name=run.label)


# -- training into a folder -----------------------------------------------------------------

@dataclass(frozen=True)
class NeuralStart:
    """How a neural training into a folder begins (:func:`open_neural_training`)."""

    scenario: Scenario
    config: object
    state: object | None = None
    run_id: str | None = None
    note: str = ""
    complete: bool = False


def _budget_schedule(agent: str, config) -> str | None:
    """What of a configuration is scheduled over its episode budget (None: nothing): PPO's
    learning rate with ``anneal_lr``, DQN's epsilon where it starts and ends apart."""
    if agent == "ppo" and config.anneal_lr:
        return "learning rate"
    if agent == "dqn" and config.epsilon_start != config.epsilon_end:
        return "exploration (epsilon)"
    return None


def open_neural_training(folder: RunFolder, agent: str, *, scenario: Scenario | None = None,
                         config=None, resume: bool = False, force: bool = False,
                         episodes: int | None = None, reuse_complete: bool = False
                         ) -> NeuralStart:
    """Decide, and prepare the folder for, how a neural training into ``folder`` begins.

    The caller holds the folder's lock. With ``resume``: the folder's own scenario and
    configuration, from its checkpoint or from episode 0 (``episodes`` may set another budget,
    except for a checkpointed run whose learning rate or epsilon is scheduled over its own).
    Otherwise ``scenario`` and ``config`` are trained: an unfinished training of the same
    scenario and configuration is continued from its checkpoint, one without a (readable)
    checkpoint started over, one whose checkpoint is of other settings or a complete one
    refused unless ``force`` (``reuse_complete``, a study's own folder: a complete one kept
    when it is the same training; one of other settings, complete or checkpointed, refused
    unless ``force``, and a broken one trained again).
    """
    from dataclasses import replace

    contents = folder.inspect()
    info = contents.info
    if info is not None and (resume or not force):
        check_format(folder.file("run.json"), info)
    if info is not None and resume:
        check_agent(folder, info, agent)
    if info is not None and info.get("agent", "qlearning") != agent and not force and \
            contents.complete:
        raise InputFileError(f"{folder.path}: holds a {info.get('agent', 'qlearning')} run, not "
                             f"a {agent} one; choose another --out or pass --force")
    if resume:
        # an unreadable run.json beside a checkpoint: the checkpoint records the settings
        if (not contents.exists or "scenario.toml" not in contents.ours
                or (info is None and not contents.has_checkpoint)):
            raise InputFileError(_nothing_to_resume(folder, contents))
        scen = _folder_scenario(folder, info)
        # a run.json without a status is complete, as policy and evaluate read it (it had
        # been trained again here, then refused as complete, in two contradictory lines)
        if info is not None and contents.complete:
            cfg = folder_config(agent, info.get("config"), str(folder.file("run.json")), scen)
            check_complete_episodes(folder, cfg.episodes, episodes)
            check_complete_outputs(folder, info, scen, agent)
            return NeuralStart(scen, cfg, complete=True,
                               note=f"{folder.path}: training is already complete; nothing "
                                    "to resume")
        run_id = info.get("run_id") if info is not None else None
        if contents.has_checkpoint:
            state, cfg, run_id = _read_checkpoint(folder, agent, scen, run_id)
            note = ""
        else:
            state = None
            cfg = folder_config(agent, info.get("config"), str(folder.file("run.json")), scen)
            note = (f"{folder.path}: {contents.describe()}; no checkpoint was written yet, so "
                    "it trains again from episode 0 with its recorded settings")
        if episodes is not None:
            if state is not None and episodes < state.episodes_done:
                raise InputFileError(f"--episodes {episodes:,} is below the "
                                     f"{state.episodes_done:,} episodes already trained")
            scheduled = _budget_schedule(agent, cfg)
            if state is not None and episodes != cfg.episodes and scheduled:
                # another budget would bend the schedule mid-training: DQN's epsilon had
                # gone from 0.27 back to 0.93 at the resume, a run neither of the two
                raise InputFileError(
                    f"--episodes {episodes:,} differs from the run's budget of "
                    f"{cfg.episodes:,}: {agent}'s {scheduled} is scheduled over its budget, so "
                    "a training resumed from its checkpoint keeps it (leave --episodes out); "
                    "train another run for another budget")
            try:
                cfg = replace(cfg, episodes=episodes)
            except ValueError as exc:   # below the run's learning_starts or teacher_episodes
                raise InputFileError(f"--episodes {episodes:,} does not fit the run's "
                                     f"settings: {exc}") from None
        teacher = getattr(cfg, "teacher", None)
        if teacher is not None and (state is None or state.episodes_done < cfg.teacher_episodes):
            # it flies again: a name this process has not registered is refused here, before
            # the run's files are touched (in the training it had marked the run failed)
            agent_module(agent).check_teacher_name(teacher)
        folder.clear_strays()
        return NeuralStart(scen, cfg, state, run_id or _new_run_id(), note)
    if scenario is None or config is None:
        raise TypeError("open_neural_training needs scenario and config unless resume is true")
    config = config.resolved(scenario)
    if reuse_complete and contents.complete and not force:
        from fluxpilot.experiments.runs import readable_complete_run

        run = readable_complete_run(folder)
        if run is not None and run.agent == agent and run.scenario == scenario \
                and run.config == config:
            return NeuralStart(scenario, config, run_id=info.get("run_id"), complete=True,
                               note=f"{folder.path}: complete training reused")
        if run is not None:
            raise other_study_training(folder, "a complete training", settings_differences(
                run.scenario, run.config, scenario, config))
        force = True                  # a broken training in our own folder: redo it
    if not force and not reuse_complete:
        refuse_untold(folder, contents)
    if contents.unfinished and not force and contents.has_checkpoint:
        def read(scen):
            theirs = info.get("agent", "qlearning") if info is not None else agent
            if theirs != agent:                           # kept, not read as ours
                raise other_checkpoint(folder, contents, theirs=theirs, agent=agent)
            return _read_checkpoint(folder, agent, scen,
                                    info.get("run_id") if info is not None else None)

        kept = take_over(folder, contents, scenario, config, read, own=reuse_complete)
        if kept is not None:
            return NeuralStart(scenario, config, *kept)
    if contents.unfinished and not force:
        folder.prepare(force=True)
        return NeuralStart(scenario, config, note=f"{folder.path}: holds {contents.describe()}; "
                           "starting it over with the settings given")
    folder.prepare(force=force)
    return NeuralStart(scenario, config)


def run_neural_training(folder: RunFolder, agent: str, scenario: Scenario, config,
                        state=None, *, progress: Progress | None = None,
                        checkpoint_every: int = 100_000, command: str = "",
                        run_id: str | None = None, stop: StopRequest | None = None):
    """Train a neural agent into a prepared, locked run folder (as
    :func:`fluxpilot.experiments.runs.run_training` does for Q-learning).

    SIGINT and SIGTERM only set ``stop``: the training stops after its current iteration,
    saves the checkpoint, marks run.json "interrupted" and raises the agent's
    ``TrainingInterrupted``. Returns ``(state, run.json content)``.
    """
    module = agent_module(agent)
    config = config.resolved(scenario)
    refuse_complete(folder)
    run_id = run_id or _new_run_id()
    header = session_header(folder, command, state, run_id)

    def on_progress(done, fields):
        if progress is not None:
            progress.update(done, **{"return": f"{fields['return']:.4g}"})

    with stop_on_signals(stop) as stop:
        folder.clear_strays()
        reset_peak_rss()
        _header(folder, agent, scenario, config, status="running", run_id=run_id, extra=header)
        sha = sha256_file(folder.file("scenario.toml"))   # the text this run wrote

        def checkpoint(st):
            _write_checkpoint(folder, agent, st, config, run_id, scenario_sha256=sha)

        try:
            state = module.train(scenario, config, state, progress=on_progress,
                                 checkpoint=checkpoint, checkpoint_every=checkpoint_every,
                                 stop=stop)
            if progress is not None:
                progress.close()
            arrays = _write_final(folder, agent, state)
        except module.TrainingInterrupted as exc:
            if progress is not None:
                progress.close()
            checkpoint(exc.state)
            _header(folder, agent, scenario, config, status="interrupted", run_id=run_id,
                    extra=dict(header, episodes_done=exc.state.episodes_done,
                               interrupted=utc_now(), signal=stop.name or "KeyboardInterrupt"))
            raise
        except Exception as exc:     # also out of memory, or a bug: not "running" for ever
            if progress is not None:
                progress.close()
            error = str(out_of_memory(exc) or exc)[:500]    # a kernel's, not numba's words
            with contextlib.suppress(FluxpilotError):   # the first error is the one to report
                _header(folder, agent, scenario, config, status="failed", run_id=run_id,
                        extra=dict(header, failed=utc_now(), error=error))
            raise
        eps_s = state.episodes_done / state.wall_time_s if state.wall_time_s > 0 else None
        info = _header(folder, agent, scenario, config, status="complete", run_id=run_id,
                       arrays=arrays, extra=dict(
            header, finished=utc_now(), episodes_done=state.episodes_done,
            wall_time_s=round(state.wall_time_s, 3),
            episodes_per_s=rate_value(eps_s),
            peak_rss_mb=round(peak_rss_mb(), 1), reward_scale=state.extra.get("reward_scale"),
            greedy_paths=_paths(agent, scenario, config, state)))
        folder.file("checkpoint.npz").unlink(missing_ok=True)
    return state, info


def _paths(agent: str, scenario: Scenario, config, state) -> dict:
    """One flight of the trained policy from every named start, at the evaluation flux (seed
    0; the policy acts on the belief too, so another flight may differ)."""
    from fluxpilot.env.dynamics import SamplingDynamics
    from fluxpilot.experiments.evaluation import rollout

    module = agent_module(agent)
    build = module.ppo_policy if agent == "ppo" else module.dqn_policy
    policy = build(scenario, config, state.arrays)
    dyn = SamplingDynamics(scenario, reward=None)
    flux = scenario.evaluation.flux
    return {name: [list(c) for c in rollout(policy, dyn, cell, flux=flux,
                                             rng=np.random.default_rng(0))]
            for name, cell in scenario.starts.items()}


DEFAULT_EPISODES = {("ppo", "paper"): 300_000, ("ppo", "survey"): 400_000,
                    ("dqn", "paper"): 300_000, ("dqn", "survey"): 200_000}
"""Training budgets of ``fluxpilot train`` by agent and world (paper's, or a survey), chosen
by measurement (README, Neural policies)."""


def default_episodes(agent: str, scenario: Scenario) -> int:
    """The default budget of ``agent`` on ``scenario`` (:data:`DEFAULT_EPISODES`)."""
    return DEFAULT_EPISODES[(agent, "paper" if scenario.paper_world else "survey")]
