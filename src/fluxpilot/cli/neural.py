"""The neural agents on the command line: ``train --agent ppo|dqn`` and ``reproduce --study survey``.

:func:`add_train_flags` adds the neural agents' flags to ``train``; :mod:`fluxpilot.cli.main`
hands a ``train`` with ``--agent ppo`` or ``dqn`` to :func:`cmd_train_neural` and a
``reproduce --study survey`` to :func:`cmd_reproduce_survey`. PyTorch is imported only
here, when one of them runs; without it they end with the line that says how to install it
(exit status 2).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from fluxpilot.cli.argtypes import positive_float as _positive_float
from fluxpilot.cli.argtypes import positive_int as _positive_int
from fluxpilot.errors import FluxpilotError

__all__ = ["NEURAL_FLAGS", "PPO_FLAGS", "add_train_flags", "cmd_reproduce_survey",
           "cmd_train_neural"]

NEURAL_FLAGS = {"encoder": "encoder", "network": "network", "hidden": "hidden",
                "flights": "flights", "learning_rate": "learning_rate", "threads": "threads",
                "reward_form": "reward_form", "teacher": "teacher",
                "teacher_episodes": "teacher_episodes", "reach": "reach", "starts": "starts",
                "critic_truth": "critic_truth", "epochs": "epochs", "minibatches": "minibatches"}
"""Flags of ``train`` that only the neural agents take, by their configuration field."""
PPO_FLAGS = ("teacher", "teacher_episodes", "reach", "critic_truth", "epochs", "minibatches")
"""Of these, the ones only PPO takes."""


def _hidden(text: str) -> tuple[int, ...]:
    from fluxpilot.agents.networks import MAX_LAYERS, MAX_WIDTH, check_hidden

    try:
        widths = tuple(int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected layer widths like 64,64, got {text!r}"
                                         ) from None
    try:
        return check_hidden(widths)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected 1-{MAX_LAYERS} widths of 1-{MAX_WIDTH}, "
                                         f"got {text!r}") from None


def add_train_flags(p: argparse.ArgumentParser) -> None:
    """The ``--agent`` choice and the neural agents' flags of ``train``."""
    p.add_argument("--agent", choices=("qlearning", "ppo", "dqn"), default=None,
                   help="learner: qlearning (tabular, the default), ppo or dqn (neural "
                   "networks; need PyTorch: pip install 'fluxpilot[deep]')")
    g = p.add_argument_group("neural agents (--agent ppo or dqn)")
    from fluxpilot.agents.encoders import ENCODERS, PARTS     # torch-free: names only

    g.add_argument("--encoder", default=None,
                   help="observation encoder: " + ", ".join(ENCODERS) + ", or parts joined "
                   "with '+' (" + ", ".join(PARTS) + "); default paper in the paper's world, "
                   "survey with the source at an unknown cell, cell+time+weather+flux with "
                   "a known source under varying weather")
    g.add_argument("--network", choices=("mlp", "cnn"), default=None,
                   help="network body (default mlp)")
    g.add_argument("--hidden", type=_hidden, default=None, metavar="W,W",
                   help="hidden layer widths (default 64,64)")
    g.add_argument("--flights", type=_positive_int, default=None,
                   help="flights flown together per iteration (default 4096 for ppo, 1024 "
                   "for dqn)")
    g.add_argument("--learning-rate", type=_positive_float, default=None,
                   help="Adam step size (default 0.003 for ppo, 0.001 for dqn)")
    g.add_argument("--threads", type=_positive_int, default=None,
                   help="torch CPU threads (default 1: fastest for these small networks)")
    g.add_argument("--teacher", default=None, metavar="POLICY",
                   help="ppo: a registered policy (e.g. infotaxis) whose moves the actor "
                   "imitates in the first --teacher-episodes, before PPO goes on; or "
                   "clairvoyant, a teacher that knows each flight's source and flux (survey "
                   "worlds with the source at an unknown cell)")
    g.add_argument("--teacher-episodes", type=_positive_int, default=None, metavar="N",
                   help="ppo: episodes flown by the --teacher")
    g.add_argument("--reach", type=_positive_int, default=None, metavar="CELLS",
                   help="ppo: the actor's actions, every cell within CELLS (Manhattan) flown "
                   "to by transit (default 1: the five one-cell moves; 3 is infotaxis-hop's "
                   "reach on the survey grid)")
    g.add_argument("--epochs", type=_positive_int, default=None,
                   help="ppo: passes over each rollout (default 2)")
    g.add_argument("--minibatches", type=_positive_int, default=None,
                   help="ppo: minibatches per pass (default 2)")
    g.add_argument("--critic-truth", action="store_true", default=None,
                   help="ppo, survey worlds with the source at an unknown cell: the critic also "
                   "sees the flight's truth (source cell, flux); the actor, the policy flown, "
                   "does not")
    g.add_argument("--starts", choices=("edges", "named"), default=None,
                   help="where the training flights start: edges, uniform over the grid's edge "
                   "cells (default); named, uniform over the scenario's named starts (where "
                   "the flights will be launched)")
    g.add_argument("--reward-form", choices=("sum", "final"), default=None,
                   help="sum: every observation's reward counts (the paper, default); final: "
                   "0 after every move but the last, whose reward scores the last belief")


def _given(args) -> dict:
    out = {field: getattr(args, flag) for flag, field in NEURAL_FLAGS.items()
           if getattr(args, flag, None) is not None}
    for key in ("reward", "episodes", "seed"):
        if getattr(args, key, None) is not None:
            out[key] = getattr(args, key)
    return out


def _flag_words(text: str) -> str:
    """A configuration's refusal in the command line's words: `learning_rate` -> --learning-rate
    (the configuration names its fields, as a sweep file's ``[agents.ppo]`` table does)."""
    for field in (*NEURAL_FLAGS.values(), "episodes", "seed", "reward"):
        flag = "--" + field.replace("_", "-")
        text = text.replace(f"`{field}` = ", f"{flag} ").replace(f"`{field}`", flag)
    return text


def _check_resume(given: dict, base) -> None:
    for key, value in given.items():
        if key != "episodes" and getattr(base, key) != value:
            raise FluxpilotError(f"--{key.replace('_', '-')} {value} differs from the run being "
                                 f"resumed ({getattr(base, key)}); leave it out to resume")


def _require_training_memory(agent: str, config, scenario) -> None:
    from fluxpilot.experiments.budget import require_memory
    from fluxpilot.experiments.neural import training_bytes

    survey = "" if scenario.paper_world else " (each with its plume kernel and belief)"
    require_memory(training_bytes(config, scenario),
                   f"train --agent {agent} for {config.episodes:,} episodes with "
                   f"{config.flights:,} flights an iteration{survey} on a {scenario.grid.nx} "
                   f"x {scenario.grid.ny} grid")


def cmd_train_neural(args) -> int:
    """``fluxpilot train --agent ppo|dqn``: train into a run folder (as Q-learning does)."""
    from fluxpilot.cli.main import check_train_args, print_json, training_json, warnings_said
    from fluxpilot.files import read_json
    from fluxpilot.config.toml import load_scenario
    from fluxpilot.experiments.neural import (agent_module, default_episodes,
                                              open_neural_training, run_neural_training)
    from fluxpilot.experiments.progress import (FIRST_BATCH_NOTE, Progress, format_duration,
                                                format_rate)
    from fluxpilot.experiments.runs import RunFolder
    from fluxpilot.experiments.signals import StopRequest, stop_on_signals

    agent = args.agent
    for flag in ("batch", "epsilon_decay"):
        if getattr(args, flag, None) is not None:
            raise FluxpilotError(f"--{flag.replace('_', '-')} is a qlearning flag; --agent "
                                 f"{agent} takes --flights and --learning-rate instead")
    check_train_args(args, f"runs/{agent}-{{reward}}-seed{{seed}}")
    ppo_only = [f"--{f.replace('_', '-')}" for f in PPO_FLAGS if getattr(args, f) is not None]
    if agent != "ppo" and ppo_only:
        raise FluxpilotError(f"{' and '.join(ppo_only)} "
                             f"{'is a flag' if len(ppo_only) == 1 else 'are flags'} of --agent "
                             f"ppo, not {agent}")
    module = agent_module(agent)                        # imports torch, or says how to install it
    cls = module.PPOConfig if agent == "ppo" else module.DQNConfig
    given = _given(args)
    scenario = config = None
    if not args.resume:
        scenario = load_scenario(args.scenario)
        given.setdefault("episodes", default_episodes(agent, scenario))
        from fluxpilot.experiments.neural import check_neural_config

        try:
            config = check_neural_config(cls(**given), scenario)
        except (ValueError, FluxpilotError) as exc:
            raise FluxpilotError(f"train --agent {agent}: {_flag_words(str(exc))}") from None
        _require_training_memory(agent, config, scenario)
        from fluxpilot.cli.main import warn
        from fluxpilot.experiments.runs import training_warnings
        for w in training_warnings(scenario):
            warn(args, w)
    folder = RunFolder(args.out)
    command_line = args._command_line
    with stop_on_signals(StopRequest()) as stop, folder.lock():
        stop.cancel_if_set()     # a stop while the lock was awaited: --force removes nothing
        start = open_neural_training(folder, agent, scenario=scenario, config=config,
                                     resume=args.resume, force=args.force,
                                     episodes=args.episodes if args.resume else None)
        if args.resume:
            _check_resume(given, start.config)
        json_out = getattr(args, "json", False)
        if start.note:     # with --json, stdout holds only the JSON
            print(start.note, file=sys.stdout if start.complete and not json_out else sys.stderr)
        if start.complete:
            if json_out:
                print_json(training_json(folder.path, read_json(folder.file("run.json")),
                                         agent, trained=False, warnings=warnings_said(args),
                                         scenario=start.scenario))
            return 0
        scenario, config, state = start.scenario, start.config, start.state
        if args.resume:                  # the run's own budget: checked as a new one is
            _require_training_memory(agent, config, scenario)
        done0 = 0 if state is None else state.episodes_done
        bar = Progress(config.episodes, desc=f"train {agent} {config.reward}", unit="ep",
                       start=done0, enabled=not args.quiet, waiting=FIRST_BATCH_NOTE)
        try:
            state, info = run_neural_training(folder, agent, scenario, config, state,
                                              progress=bar,
                                              checkpoint_every=args.checkpoint_every,
                                              command=command_line, run_id=start.run_id,
                                              stop=stop)
        except module.TrainingInterrupted as exc:
            why = f"stopped by {stop.name}" if stop else "interrupted"
            n = exc.state.episodes_done
            print(f"fluxpilot train: {why} after {n:,} episode{'' if n == 1 else 's'}; "
                  f"checkpoint saved. Continue with: fluxpilot train --agent {agent} --resume "
                  f"--out {folder.path}", file=sys.stderr)
            return stop.exit_status or 130
        finally:
            bar.close()     # where the training failed before taking it: no note after
    paths = info["greedy_paths"]
    if getattr(args, "json", False):
        print_json(training_json(folder.path, info, agent, trained=True,
                                 warnings=warnings_said(args), scenario=scenario))
        return 0
    eps_s = info["episodes_per_s"] or 0.0
    print(f"trained {agent} {config.reward!r} ({config.encoder} encoder, {config.network} "
          f"{'x'.join(map(str, config.hidden))}): {state.episodes_done:,} "
          f"episode{'' if state.episodes_done == 1 else 's'} in "
          f"{format_duration(state.wall_time_s)} ({format_rate(eps_s)} episodes/s, measured, "
          f"{info['versions']['torch_threads']} torch thread(s)); peak memory "
          f"{info['peak_rss_mb']:.0f} MiB -> {Path(folder.path)}")
    for name, cells in paths.items():
        print(f"  path from {name:>9} {tuple(cells[0])} (one flight): "
              + " ".join(f"({x},{y})" for x, y in cells[1:]))
    return 0


def cmd_reproduce_survey(args) -> int:
    """``fluxpilot reproduce --study survey``: the survey study (:mod:`fluxpilot.experiments.survey_study`)."""
    from fluxpilot.cli.main import report_stopped, report_written
    from fluxpilot.experiments.signals import StopRequest
    from fluxpilot.experiments.survey_study import StudySettings, StudyStopped, run_study

    if args.out == "-":
        raise FluxpilotError("--out -: a report folder cannot go to standard output")
    # an --out given is taken as it is, "reproduction" too
    out = Path("survey-study" if args.out is None else args.out)
    settings = StudySettings.quick(args.seed) if args.quick else StudySettings(seed=args.seed)
    stop = StopRequest()
    try:
        data = run_study(out, settings=settings, force=args.force,
                         show_progress=not args.quiet, stop=stop, command=args._command_line)
    except StudyStopped as exc:
        return report_stopped(stop, f"during {exc.stage}", out, args.force)
    if report_written(args, data, out, "survey study"):
        return 0
    for line in data["summary"]:
        print(line)
    return 0
