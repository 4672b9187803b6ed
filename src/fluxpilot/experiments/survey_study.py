"""The survey study: neural policies against infotaxis and the baselines, in one command.

``fluxpilot reproduce --study survey`` trains PPO and DQN on the built-in ``survey`` scenario
(a hotspot at an unknown cell of the grid, the wind from 280-360 degrees and stability B-D
drawn for every flight, true fluxes from the prior), flies them and the planners from the
three named starts on held-out seeds, measures what a policy trained on one range of wind
directions loses on an unseen range, and writes a report folder::

    report.md              the table, the targets checked, the generalisation, the settings
    table.csv              one row per (policy, scenario range, start)
    results.json           settings, versions, timings, every row with its metrics by step
    scenario.toml          the study's scenario, fully resolved (the generalisation run's
                           narrower winds are in its own run folder)
    learning_curves.png    sum of rewards per episode of every training
    metrics_<start>.png    flux CRPS, P(true cell), location error, coverage by observation
    example_worlds.png     one flight of every policy in the same example worlds
    runs/<name>/           the training run folders (ppo, dqn, ppo-<lo>-<hi>)

Paired evaluation. All policies from one start fly the same flights: the same held-out
random stream (seeded apart from every training's), hence the same true fluxes, weather,
source cells and first observation; only what the policies' moves change differs. The
metrics are those of :func:`fluxpilot.experiments.evaluation.step_scores` (scored with a
stream of their own, so that scoring leaves the flights' stream alone): the final ones over
every flight, the curves by observation over the first ``curve_flights`` of them (the flux
marginal's CRPS costs about as much as flying, so scoring all 16 observations of every
flight would take most of the study's time).

An interrupted study is continued by running the same command again: finished trainings
are kept (same settings and scenario), an interrupted one goes on from its checkpoint, and
the evaluation is redone; a training of other settings is refused, not discarded.
``--force`` starts over (the old trainings cleared at once).
"""

from __future__ import annotations

import csv
import io
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TextIO

import numpy as np

from fluxpilot.agents import get_policy
from fluxpilot.agents.base import first_cells
from fluxpilot.agents import infotaxis as _infotaxis  # noqa: F401 - registers the planners
from fluxpilot.agents.dqn import DQNConfig
from fluxpilot.agents.ppo import PPOConfig
from fluxpilot.config.distributions import Distribution
from fluxpilot.config.scenario import SURVEY, Scenario
from fluxpilot.config.stability import STABILITY_LETTERS
from fluxpilot.config.toml import scenario_to_toml
from fluxpilot.errors import reduce_exception
from fluxpilot.env.dynamics import SamplingDynamics
from fluxpilot.model.weather import draw_weather
from fluxpilot.experiments.evaluation import step_scores
from fluxpilot.experiments.neural import open_neural_training, run_neural_training
from fluxpilot.experiments.progress import Progress, timings_line
from fluxpilot.experiments.runs import (RunFolder, load_run, prepare_report_folder, utc_now,
                                        versions)
from fluxpilot.experiments.signals import StopRequest, stop_on_signals
from fluxpilot.files import folder_lock, write_json, write_text

__all__ = ["StudySettings", "StudyStopped", "run_study", "wind_range"]

START_ORDER = ("upwind", "crosswind", "downwind")
RANGES = ("all", "seen", "unseen")      # the rows' wind ranges: the scenario's, and the
                                        # generalisation's training and unseen ones
METRICS = ("crps", "p_true_cell", "map_correct", "location_error_m", "coverage_90")


class StudyStopped(Exception):
    """SIGINT or SIGTERM during the study (a training keeps its checkpoint)."""

    __reduce__ = reduce_exception      # pickled whole: its __init__ takes no message

    def __init__(self, stage: str):
        super().__init__(f"stopped during {stage}")
        self.stage = stage


def wind_range(scenario: Scenario, lo: float, hi: float) -> Scenario:
    """``scenario`` with the wind direction drawn uniformly from [lo, hi) degrees, flown from
    the same start cells: the generalisation compares one policy in two ranges of wind, not
    two sets of starts."""
    return scenario.replace(weather=replace(scenario.weather,
                                            wind_direction_deg={"uniform": [lo, hi]}),
                            starts=scenario.starts)


def _ppo(episodes: int = 400_000, teacher_episodes: int = 40_960) -> PPOConfig:
    # infotaxis's flights first (behaviour cloning), then PPO; the encoder carries each move's
    # expected information (infotaxis's criterion), so the actor can represent its teacher
    # and learn where to depart from it. Without the teacher, 300,000 episodes of PPO on
    # survey-plume stayed 4-61% above infotaxis's CRPS. The reward is ln P(true cell) after
    # the last observation: the final flux CRPS is mostly a localisation score (93-97% of
    # infotaxis's comes from flights whose MAP cell is wrong) and its returns are dominated
    # by the few largest true fluxes. On the same budget and starts, PPO trained on the CRPS
    # itself localised less from every start and scored a higher CRPS from two of the three
    # (README). Training flights start where the study flies them. The critic sees the
    # flight's truth (the actor does not): on the variant flights its PPO was 4% lower in
    # CRPS from two starts than with a blind critic, 3% higher from the third (README).
    return PPOConfig(reward="location", reward_form="final", encoder="survey-info",
                     hidden=(128, 128), episodes=episodes, epochs=4, minibatches=4,
                     teacher="infotaxis", teacher_episodes=teacher_episodes, starts="named",
                     critic_truth=True)


def _dqn() -> DQNConfig:
    return DQNConfig(reward="location", reward_form="final", encoder="survey-plume",
                     hidden=(128, 128), episodes=150_000, starts="named")


@dataclass(frozen=True)
class StudySettings:
    """Budget and design of a survey study."""

    ppo: PPOConfig = field(default_factory=_ppo)
    """The PPO training on the whole scenario."""
    dqn: DQNConfig | None = field(default_factory=_dqn)
    """The DQN training on the whole scenario (None: no DQN)."""
    generalisation: PPOConfig | None = field(default_factory=lambda: _ppo(150_000))
    """The PPO training on ``train_range`` only (None: no generalisation study)."""
    train_range: tuple[float, float] = (280.0, 320.0)
    """Wind directions (degrees from) of the generalisation training."""
    test_range: tuple[float, float] = (320.0, 360.0)
    """The unseen wind directions it is evaluated on."""
    planners: tuple[str, ...] = ("infotaxis", "infotaxis-path", "infotaxis-hop", "tomax", "grid",
                                 "random")
    """Registered policies flown beside the neural ones."""
    flights: int = 5000
    """Flights per (policy, start) on the whole scenario."""
    curve_flights: int = 1000
    """Of these, the flights scored after every observation (the metric curves)."""
    generalisation_flights: int = 2000
    """Flights per (policy, start) of the generalisation rows."""
    examples: int = 3
    """Example worlds drawn in example_worlds.png."""
    seed: int = 0
    """Seed of the trainings; the evaluation's streams are seeded apart from them."""

    def __post_init__(self):
        object.__setattr__(self, "ppo", replace(self.ppo, seed=self.seed))
        if self.dqn is not None:
            object.__setattr__(self, "dqn", replace(self.dqn, seed=self.seed))
        if self.generalisation is not None:
            object.__setattr__(self, "generalisation", replace(self.generalisation,
                                                               seed=self.seed))

    @classmethod
    def quick(cls, seed: int = 0) -> "StudySettings":
        """A first look in about a minute: small trainings, 300 flights per row (200 for the
        generalisation rows)."""
        return cls(ppo=replace(_ppo(16_384, 4096), flights=2048),
                   dqn=replace(_dqn(), episodes=8192, learning_starts=2048),
                   generalisation=replace(_ppo(8192, 2048), flights=2048),
                   flights=300, curve_flights=100, generalisation_flights=200, seed=seed)

    @property
    def quick_mode(self) -> bool:
        return self.ppo.episodes < 100_000

    def to_dict(self) -> dict:
        return {"ppo": self.ppo.to_dict(), "dqn": None if self.dqn is None else self.dqn.to_dict(),
                "generalisation": (None if self.generalisation is None
                                   else self.generalisation.to_dict()),
                "train_range": list(self.train_range), "test_range": list(self.test_range),
                "planners": list(self.planners), "flights": self.flights,
                "curve_flights": self.curve_flights,
                "generalisation_flights": self.generalisation_flights, "seed": self.seed,
                "quick": self.quick_mode}


_OURS = frozenset({"runs", "report.md", "table.csv", "results.json", "scenario.toml",
                   "learning_curves.png",
                   "example_worlds.png"} | {f"metrics_{s}.png" for s in START_ORDER})
"""What a study folder holds."""


def run_study(out, *, settings: StudySettings | None = None, force: bool = False,
              scenario: Scenario = SURVEY, stream: TextIO | None = None,
              show_progress: bool = True, stop: StopRequest | None = None,
              command: str = "fluxpilot reproduce --study survey") -> dict:
    """Train, evaluate, draw and report the survey study; returns results.json's content.

    While it runs, SIGINT and SIGTERM only set ``stop``: a training stops after its current
    iteration with a checkpoint, the evaluation after its current step; then
    :class:`StudyStopped`. ``command`` is the command line each training's run folder
    records, with the training's name.
    """
    settings = settings or StudySettings()
    out = Path(out)
    with stop_on_signals(stop) as stop, folder_lock(out):
        if stop:     # it came while the lock was awaited: --force has removed nothing yet
            raise StudyStopped("start")
        note = prepare_report_folder(out, force, _OURS, "study",
                                     trainings=[t[0] for t in _trainings(settings, scenario)],
                                     expected={"scenario.toml": scenario_to_toml(scenario)})
        return _study(out, settings, force, scenario, stream, show_progress, stop, command,
                      note if show_progress else "")


def _generalisation_name(settings: StudySettings) -> str:
    lo, hi = settings.train_range
    return f"ppo-{lo:g}-{hi:g}"


def _trainings(settings: StudySettings, scenario: Scenario) -> list[tuple]:
    """The study's trainings: ``(folder name, agent, scenario, config)``."""
    out = [("ppo", "ppo", scenario, settings.ppo)]
    if settings.dqn is not None:
        out.append(("dqn", "dqn", scenario, settings.dqn))
    if settings.generalisation is not None:
        lo, hi = settings.train_range
        out.append((_generalisation_name(settings), "ppo", wind_range(scenario, lo, hi),
                    settings.generalisation))
    return out


def _train(out: Path, name: str, agent: str, scenario: Scenario, config, force: bool,
           stream, show_progress: bool, stop: StopRequest, command: str, note: str = ""):
    """One training into runs/<name> (or the finished one kept); returns the loaded run and
    whether it was kept. ``note`` is printed once its folder is taken."""
    folder = RunFolder(out / "runs" / name)
    with folder.lock():
        start = open_neural_training(folder, agent, scenario=scenario, config=config,
                                     force=force, reuse_complete=True)
        if note:
            print(note, file=stream or sys.stderr)
        if start.note and show_progress:
            print(start.note, file=stream or sys.stderr)
        if not start.complete:
            bar = Progress(config.episodes, desc=f"train {name}", unit="ep", stream=stream,
                           enabled=show_progress,
                           start=0 if start.state is None else start.state.episodes_done)
            try:
                run_neural_training(folder, agent, start.scenario, start.config, start.state,
                                    progress=bar, command=f"{command} ({name})",
                                    run_id=start.run_id, stop=stop)
            except Exception as exc:
                if type(exc).__name__ == "TrainingInterrupted":
                    raise StudyStopped(f"the training of {name} (checkpoint saved)") from None
                raise
    return load_run(folder.path), bool(start.complete)


def _study(out: Path, settings: StudySettings, force: bool, scenario: Scenario,
           stream: TextIO | None, show_progress: bool, stop: StopRequest,
           command: str, note: str = "") -> dict:
    t_all = time.perf_counter()
    timings: dict[str, float] = {}
    started = utc_now()

    # -- 1. train (or keep the finished trainings of an earlier attempt) ------------------------
    lo, hi = settings.train_range
    seen = wind_range(scenario, lo, hi)
    gen_name = _generalisation_name(settings)
    runs, reused = {}, {}
    for name, agent, scen, cfg in _trainings(settings, scenario):
        t0 = time.perf_counter()
        # the "continuing" note waits for the first training's folder to be taken: one of
        # other settings (another --seed) is refused there, and had followed the note
        runs[name], reused[name] = _train(out, name, agent, scen, cfg, force, stream,
                                          show_progress, stop, command, note)
        note = ""
        timings[f"train_{name}"] = round(time.perf_counter() - t0, 2)
        if stop:
            raise StudyStopped("the trainings")

    # -- 2. evaluate every policy from every start, paired by start -----------------------------
    policies = {name: run.policy() for name, run in runs.items() if name != gen_name}
    for p in settings.planners:
        policies[p] = get_policy(p, scenario, None)
    jobs = [(p, scenario, "all", settings.flights) for p in policies]
    unseen = wind_range(scenario, *settings.test_range)
    if settings.generalisation is not None:
        gen_policy = runs[gen_name].policy()
        g = settings.generalisation_flights
        jobs += [(gen_name, seen, "seen", g), (gen_name, unseen, "unseen", g),
                 ("ppo", unseen, "unseen", g), ("infotaxis", unseen, "unseen", g)]
        policies[gen_name] = gen_policy
    ranges = dict(zip(RANGES, (_range_of(scenario), [lo, hi], list(settings.test_range))))
    bar = Progress(len(jobs) * len(START_ORDER), desc="evaluate", unit="rows", stream=stream,
                   enabled=show_progress)
    t0 = time.perf_counter()
    rows = []
    for pname, scen, rname, flights in jobs:
        if pname not in policies:
            continue
        dyn = SamplingDynamics(scen, reward=None)
        for sname in START_ORDER:
            rng, scoring = _streams(settings.seed, sname, rname)
            try:
                row = _evaluate_row(policies[pname], dyn, scen.starts[sname], flights,
                                    min(settings.curve_flights, flights), rng, scoring, stop)
            except StudyStopped:
                bar.close()
                raise
            rows.append({"policy": pname, "range": rname, "wind_deg": ranges[rname],
                         "start": sname, **row})
            bar.update(len(rows))
    bar.close()
    timings["evaluate"] = round(time.perf_counter() - t0, 2)

    # -- 3. figures ------------------------------------------------------------------------------
    t0 = time.perf_counter()
    from fluxpilot.viz import figures
    from fluxpilot.viz.location import metric_curves_figure
    from fluxpilot.viz.worlds import example_worlds_figure

    fig_files = {"learning_curves": "learning_curves.png"}
    curves = {_label(n): run.learning_curve() for n, run in runs.items()}
    rewards = {(run.info.get("reward"), (run.info.get("config") or {}).get("reward_form"))
               for run in runs.values()}
    # one reward for every training: its own units, not range-normalised
    ylabel = None
    if rewards == {("crps-flux", "final")}:
        ylabel = "return: -(final flux CRPS) [mg m$^{-2}$ s$^{-1}$]"
    elif rewards == {("location", "final")}:
        ylabel = "return: ln P(true cell) after the last observation"
    elif len(rewards) == 1:
        ylabel = f"return ({next(iter(rewards))[0]})"
    # one iteration's flights (4,096) per point, fewer for short (quick) trainings
    window = int(min(4096, max(64, min(len(c) for c in curves.values()) // 8)))
    main_rows = [r for r in rows if r["range"] == "all"]
    # one colour per policy in every figure of the report
    colours = figures.label_colours([*curves, *(_label(r["policy"]) for r in main_rows)])
    # a teacher's flights (infotaxis, cloned) are the first of a PPO curve, not PPO's own
    taught = {_label(n): (run.info.get("config") or {}).get("teacher_episodes", 0)
              for n, run in runs.items() if (run.info.get("config") or {}).get("teacher")}
    figures.save_figure(figures.learning_curves_figure(curves, window=window, ylabel=ylabel,
                                                       colours=colours, taught=taught),
                        out / "learning_curves.png", force=True)
    for sname in START_ORDER:
        by = {_label(r["policy"]): r["by_step"] for r in main_rows if r["start"] == sname}
        fig = metric_curves_figure(by, metrics=("crps", "p_true_cell", "location_error_m",
                                                "coverage_90"), colours=colours,
                                   title=f"survey scenario from {sname} "
                                   f"{tuple(scenario.starts[sname])}: mean over "
                                   f"{settings.curve_flights:,} flights after each observation")
        fig_files[f"metrics_{sname}"] = f"metrics_{sname}.png"
        figures.save_figure(fig, out / fig_files[f"metrics_{sname}"], force=True)
    shown = {k: v for k, v in policies.items() if k != gen_name}
    worlds = _example_worlds(shown, scenario, settings)
    figures.save_figure(example_worlds_figure(scenario, worlds, title="one flight of every "
                                              "policy in the same worlds (x: the source; "
                                              "arrow: where the wind blows)"),
                        out / "example_worlds.png", force=True)
    fig_files["example_worlds"] = "example_worlds.png"
    timings["figures"] = round(time.perf_counter() - t0, 2)
    timings["total"] = round(time.perf_counter() - t_all, 2)
    if stop:    # a signal while drawing: no report
        raise StudyStopped("the figures")

    # -- 4. report -------------------------------------------------------------------------------
    training = {n: {k: run.info.get(k) for k in ("agent", "reward", "episodes", "wall_time_s",
                                                 "episodes_per_s", "peak_rss_mb")}
                | {"config": run.info.get("config"), "torch": run.info["versions"].get("torch"),
                   "torch_threads": run.info["versions"].get("torch_threads"),
                   "reused": reused[n]}
                for n, run in runs.items()}
    data = {"scenario": scenario.name, "versions": versions(), "timings_s": timings,
            "settings": settings.to_dict(), "training": training, "started": started,
            "finished": utc_now(), "rows": rows, "generalisation_run": gen_name}
    data["targets"] = _targets(rows, settings, gen_name)
    data["summary"] = _summary_lines(data)
    write_text(out / "scenario.toml", scenario_to_toml(scenario), force=True)
    write_json(out / "results.json", data, force=True)
    write_text(out / "table.csv", _table_csv(rows), force=True)
    write_text(out / "report.md", _report(data, fig_files, _world_words(scenario)),
               force=True)
    return data


def _range_of(scenario: Scenario) -> list:
    """The arc ``[lo, hi]`` degrees of the scenario's wind directions (``hi`` past 360 where
    it crosses north), for the table's wind_lo_deg / wind_hi_deg: a uniform's own range, a
    choice's smallest arc holding every value, a normal's whole circle."""
    d = scenario.weather.wind_direction_deg
    if not isinstance(d, Distribution):
        return [d, d]
    if d.kind == "uniform":
        return list(d.params)
    if d.kind == "normal":
        return [0.0, 360.0]
    v = np.sort(np.mod(np.asarray(d.params, dtype=float), 360.0))
    gaps = np.diff(np.append(v, v[0] + 360.0))
    k = int(np.argmax(gaps))          # the arc starts after the widest gap between values
    lo = float(v[(k + 1) % len(v)])
    return [lo, lo + 360.0 - float(gaps[k])]


def _world_words(scenario: Scenario) -> str:
    """The report's words for the scenario's world: the source's prior, the weather drawn."""
    g, w = scenario.grid, scenario.weather
    n = len(scenario.candidate_cells)
    prior = "uniform prior" + ("" if n == g.nx * g.ny else f" over {n} candidate cells")
    d = w.wind_direction_deg
    if not isinstance(d, Distribution):
        wind = f"the wind from {d:g} degrees"
    elif d.kind == "choice":
        wind = "the wind from one of " + ", ".join(f"{v:g}" for v in d.params) + " degrees"
    elif d.kind == "normal":
        wind = f"the wind from normal({d.params[0]:g}, sd {d.params[1]:g}) degrees"
    else:
        wind = "the wind from " + "-".join(f"{v:g}" for v in d.params) + " degrees"
    st = w.stability
    if isinstance(st, Distribution):
        c = sorted({int(v) for v in st.params})
        letters = "".join(STABILITY_LETTERS[v] for v in c)
        stab = (f"stability {letters[0]}-{letters[-1]}" if len(c) > 2 and c == list(
            range(c[0], c[-1] + 1)) else "stability " + ", ".join(letters))
    else:
        stab = f"stability {STABILITY_LETTERS[int(st)]}"
    parts = [(wind, isinstance(d, Distribution)),
             ("the wind speed", isinstance(w.wind_speed_m_s, Distribution)),
             (stab, isinstance(st, Distribution))]
    drawn = [p for p, varies in parts if varies]
    fixed = [p for p, varies in parts[::2] if not varies]    # a fixed speed goes unsaid
    words = list(fixed)
    if drawn:
        listed = ", ".join(drawn[:-1]) + " and " + drawn[-1] if len(drawn) > 1 else drawn[0]
        words.insert(0, listed + " drawn for every flight")
    return (f"the source at an unknown cell of the {g.nx} x {g.ny} grid ({prior}), "
            + ", ".join(words))


def _label(name: str) -> str:
    return {"ppo": "PPO", "dqn": "DQN", "infotaxis": "infotaxis", "tomax": "tomax",
            "grid": "grid", "random": "random"}.get(name, name.replace("ppo-", "PPO trained on ")
                                                    + (" deg" if name.startswith("ppo-") else ""))


def _streams(seed: int, start: str, range_name: str = "all"):
    """The flights' and the scoring's streams of the rows from ``start`` (a name of
    START_ORDER) on ``range_name`` (one of RANGES): the same for every policy, and apart from
    the trainings' ``default_rng(seed)``."""
    i = START_ORDER.index(start)
    return (np.random.default_rng([seed, 2026, i, RANGES.index(range_name)]),
            np.random.default_rng([seed, 2027, i]))


def _evaluate_row(policy, dyn: SamplingDynamics, start, flights: int, curve_flights: int,
                  rng: np.random.Generator, scoring: np.random.Generator,
                  stop: StopRequest | None = None) -> dict:
    """Fly ``flights`` flights closed loop from ``start`` (true fluxes from the prior) and
    score them: every flight after its last observation, the first ``curve_flights`` after
    every observation. Returns the row's final metrics (mean, sem) and curves. ``stop`` is
    checked after every step (a planner's row of 5,000 flights takes tens of seconds):
    :class:`StudyStopped` when it is set."""
    p = dyn.scenario.prior
    truth = np.exp(p.log_mean + p.log_sd * rng.standard_normal(flights))
    first = first_cells(policy, np.tile(np.asarray(start, dtype=np.int64), (flights, 1)))
    state = dyn.reset(flights, rng, start=first, flux=truth)
    sub = np.arange(flights) < curve_flights
    curves = {m: [] for m in METRICS}

    def record(scores):
        for m in METRICS:
            curves[m].append(float(np.nanmean(scores[m])))

    for t in range(1, dyn.horizon):
        record(step_scores(dyn, state.select(sub), scoring))
        dyn.step(state, policy.act(dyn.observation(state), dyn.action_mask(state), rng), rng)
        if stop:
            raise StudyStopped("the evaluation")
    final = step_scores(dyn, state, scoring)
    last = {m: v[sub] for m, v in final.items()}
    record(last)
    # a flight whose posterior the inference could not resolve scores NaN: counted, left out
    ok = np.all([np.isfinite(v) for v in final.values()], axis=0)
    out = {"cell": [int(v) for v in start], "flights": int(flights),
           "curve_flights": int(curve_flights), "nonfinite_flights": int((~ok).sum())}
    for m, v in final.items():
        v = v[ok]
        summary = {"mean": float(v.mean()), "sem": float(v.std(ddof=1) / np.sqrt(v.size))}
        out["final_crps" if m == "crps" else m] = summary
    out["final_crps"]["std"] = float(final["crps"][ok].std(ddof=1))
    out["by_step"] = curves
    return out


def _fly_world(policy, dyn: SamplingDynamics, start, source, flux: float, seed: int):
    """One flight of ``policy`` in a fixed world: its cells and final location posterior."""
    rng = np.random.default_rng(seed)
    first = first_cells(policy, np.array([start]))
    state = dyn.reset(1, rng, start=first, flux=flux, source=source)
    cells = [(int(state.x[0]), int(state.y[0]))]
    for _ in range(1, dyn.horizon):
        dyn.step(state, policy.act(dyn.observation(state), dyn.action_mask(state), rng), rng)
        cells.append((int(state.x[0]), int(state.y[0])))
    p = np.zeros((dyn.nx, dyn.ny))
    p[dyn.candidates[:, 0], dyn.candidates[:, 1]] = state.posterior.p[0]
    truth = p[source[0], source[1]]
    return {"cells": cells, "p": p, "text": f"P(true cell) {truth:.2f}"}


def _example_worlds(policies: dict, scenario: Scenario, settings: StudySettings) -> list:
    """Example worlds with the weather fixed (drawn once from the scenario's): one per start."""
    rng = np.random.default_rng(np.random.SeedSequence([settings.seed, 7]))
    worlds = []
    for k in range(settings.examples):
        sname = START_ORDER[k % len(START_ORDER)]
        w = draw_weather(scenario.weather, 1, rng)   # any distribution the file allows
        d, cls = float(w.wind_direction_deg[0]), int(w.stability[0])
        world = scenario.replace(weather=replace(scenario.weather, wind_direction_deg=d,
                                                 stability=cls,
                                                 wind_speed_m_s=float(w.wind_speed_m_s[0])))
        cand = np.array(scenario.candidate_cells)
        source = tuple(int(v) for v in cand[rng.integers(len(cand))])
        flux = float(np.exp(scenario.prior.log_mean + scenario.prior.log_sd *
                            rng.standard_normal()))
        dyn = SamplingDynamics(world, reward=None)
        flights = {_label(n): _fly_world(p, dyn, scenario.starts[sname], source, flux,
                                         settings.seed + k) for n, p in policies.items()}
        worlds.append({"label": f"{sname}; wind from {d:.0f} deg, class {'ABCDEF'[cls - 1]},"
                                f"\nflux {flux:.0f} mg m$^{{-2}}$ s$^{{-1}}$", "source": source,
                       "wind_direction_deg": d, "flights": flights})
    return worlds


def _find(rows, policy, rname, start):
    for r in rows:
        if r["policy"] == policy and r["range"] == rname and r["start"] == start:
            return r
    return None


def _targets(rows: list, settings: StudySettings, gen_name: str) -> dict:
    """The issue's targets: the best neural policy against infotaxis from every start, and what
    the policy trained on one wind range loses on the unseen one."""
    out = {"starts": {}}
    neural = [p for p in ("ppo", "dqn") if _find(rows, p, "all", START_ORDER[0])]
    if _find(rows, "infotaxis", "all", START_ORDER[0]) and neural:
        # the best neural policy: the lowest mean flux CRPS over the three starts
        best = min(neural, key=lambda p: np.mean([_find(rows, p, "all", s)["final_crps"]["mean"]
                                                  for s in START_ORDER]))
        out["best_neural"] = best
        ok_all = True
        for s in START_ORDER:
            a, b = _find(rows, best, "all", s), _find(rows, "infotaxis", "all", s)
            ratio = a["final_crps"]["mean"] / b["final_crps"]["mean"]
            crps_ok = ratio <= 0.9
            p_ok = a["p_true_cell"]["mean"] >= b["p_true_cell"]["mean"]
            out["starts"][s] = {"crps_ratio": ratio, "crps_target_met": crps_ok,
                                "p_true_cell": a["p_true_cell"]["mean"],
                                "p_true_cell_infotaxis": b["p_true_cell"]["mean"],
                                "p_true_cell_target_met": p_ok}
            look = _find(rows, "infotaxis-path", "all", s)    # beside it: the lookahead
            if look is not None:
                out["starts"][s]["crps_ratio_infotaxis_path"] = (
                    a["final_crps"]["mean"] / look["final_crps"]["mean"])
            ok_all = ok_all and crps_ok and p_ok
        out["all_met"] = ok_all
    if settings.generalisation is not None:
        g = {}
        for s in START_ORDER:
            seen = _find(rows, gen_name, "seen", s)
            unseen = _find(rows, gen_name, "unseen", s)
            full = _find(rows, "ppo", "unseen", s)
            info = _find(rows, "infotaxis", "unseen", s)
            g[s] = {"crps_seen": seen["final_crps"]["mean"], "crps_unseen":
                    unseen["final_crps"]["mean"], "crps_trained_on_all": full["final_crps"]["mean"],
                    "crps_infotaxis": info["final_crps"]["mean"],
                    "loss_vs_trained_on_all": unseen["final_crps"]["mean"] /
                    full["final_crps"]["mean"] - 1.0,
                    "p_true_cell_unseen": unseen["p_true_cell"]["mean"],
                    "p_true_cell_trained_on_all": full["p_true_cell"]["mean"]}
        out["generalisation"] = g
    return out


def _summary_lines(data: dict) -> list[str]:
    rows = data["rows"]
    lines = [f"{'policy':>10} " + " ".join(f"{s:>26}" for s in START_ORDER)]
    names = []
    for r in rows:
        if r["range"] == "all" and r["policy"] not in names:
            names.append(r["policy"])
    for p in names:
        cells = []
        for s in START_ORDER:
            r = _find(rows, p, "all", s)
            cells.append(f"CRPS {r['final_crps']['mean']:6.2f}, P {r['p_true_cell']['mean']:.3f}")
        lines.append(f"{p:>10} " + " ".join(f"{c:>26}" for c in cells))
    t = data["targets"]
    if "best_neural" in t:
        lines.append(f"best neural policy {t['best_neural']}: flux CRPS / infotaxis's " +
                     ", ".join(f"{s} {v['crps_ratio']:.3f}" for s, v in t["starts"].items()) +
                     f" (target <= 0.9 and P(true cell) >= infotaxis's: "
                     f"{'met' if t['all_met'] else 'NOT met'})")
    if "generalisation" in t:
        lines.append("trained on wind " + "-".join(f"{v:g}" for v in data["settings"]
                                                   ["train_range"]) + ", flown on " +
                     "-".join(f"{v:g}" for v in data["settings"]["test_range"]) +
                     ": flux CRPS vs PPO trained on all directions " +
                     ", ".join(f"{s} {v['loss_vs_trained_on_all']:+.1%}"
                               for s, v in t["generalisation"].items()))
    return lines


def _quick_words(s: dict) -> str:
    """What a quick study's budgets are against the full one's (``s``: the settings' dict)."""
    full = StudySettings()
    dqn = s.get("dqn")
    return (f"PPO trained {s['ppo']['episodes']:,} episodes (the full study "
            f"{full.ppo.episodes:,})"
            + (f", DQN {dqn['episodes']:,} ({full.dqn.episodes:,})" if dqn and full.dqn else "")
            + f", {s['flights']:,} flights per row ({full.flights:,}): the neural policies, "
            "and the targets' verdicts, are not representative.")


def _table_csv(rows: list) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["policy", "range", "wind_lo_deg", "wind_hi_deg", "start", "x", "y", "flights",
                "crps_mean", "crps_sem", *[f"{m}_{k}" for m in METRICS[1:]
                                           for k in ("mean", "sem")]])
    for r in rows:
        w.writerow([r["policy"], r["range"], *r["wind_deg"], r["start"], *r["cell"],
                    r["flights"], f"{r['final_crps']['mean']:.4f}",
                    f"{r['final_crps']['sem']:.4f}",
                    *[f"{r[m][k]:.4f}" for m in METRICS[1:] for k in ("mean", "sem")]])
    return buf.getvalue()


def _report(data: dict, fig_files: dict, world: str) -> str:
    """report.md from results.json's ``data``; ``world`` is :func:`_world_words`'s."""
    rows = data["rows"]
    s = data["settings"]
    t = data["timings_s"]
    tg = data["targets"]
    lines = [
        "# fluxpilot survey study: neural policies against infotaxis",
        "",
        timings_line(data["started"], data["finished"], t,
                     [n for n, v in data["training"].items() if v.get("reused")]),
        "",
        f"Scenario `{data['scenario']}`: {world}, true fluxes from the prior. "
        f"{s['flights']:,} flights per row, paired by start (module notes), on held-out "
        f"seeds; trainings seeded {s['seed']}"
        + (" — **quick mode: a small budget for a first look**. " + _quick_words(s)
           if s["quick"] else "."),
        "",
        "## Final scores (after the 16th observation)",
        "",
        "Mean over flights (standard error). CRPS of the flux marginal in mg m⁻² s⁻¹ (lower "
        "is better); P(true cell) the posterior probability of the source's cell (higher is "
        "better); MAP: share of flights whose most probable cell is right; error: distance of "
        "the posterior-mean position to the source (m); 90%: share of flights whose 90% flux "
        "interval holds the truth.",
        "",
        "| policy | start | flux CRPS | P(true cell) | MAP | error m | 90% |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        if r["range"] != "all":
            continue
        lines.append(f"| {_label(r['policy'])} | {r['start']} | {r['final_crps']['mean']:.2f} "
                     f"({r['final_crps']['sem']:.2f}) | {r['p_true_cell']['mean']:.3f} "
                     f"({r['p_true_cell']['sem']:.3f}) | {r['map_correct']['mean']:.3f} | "
                     f"{r['location_error_m']['mean']:.0f} | {r['coverage_90']['mean']:.3f} |")
    if "best_neural" in tg:
        look = all("crps_ratio_infotaxis_path" in v for v in tg["starts"].values())
        lines += ["", "## Targets", "",
                  f"Best neural policy (lowest mean flux CRPS over the starts): "
                  f"**{_label(tg['best_neural'])}**. Target: flux CRPS at least 10% below "
                  "infotaxis's and P(true cell) at least as high, from every start"
                  + ("; beside it, its CRPS over that of infotaxis-path, which looks three "
                     "moves ahead (not a target)." if look else "."), "",
                  "| start | CRPS / infotaxis | P(true cell) | infotaxis | met |"
                  + (" CRPS / infotaxis-path |" if look else ""),
                  "|---|---|---|---|---|" + ("---|" if look else "")]
        for st, v in tg["starts"].items():
            met = v["crps_target_met"] and v["p_true_cell_target_met"]
            lines.append(f"| {st} | {v['crps_ratio']:.3f} | {v['p_true_cell']:.3f} | "
                         f"{v['p_true_cell_infotaxis']:.3f} | {'yes' if met else '**no**'} |"
                         + (f" {v['crps_ratio_infotaxis_path']:.3f} |" if look else ""))
    if "generalisation" in tg:
        lo, hi = s["train_range"]
        a, b = s["test_range"]
        lines += ["", "## Generalisation to unseen wind directions", "",
                  f"PPO trained on wind from {lo:g}-{hi:g} degrees only, flown on {a:g}-{b:g} "
                  f"(unseen), against PPO trained on all directions and infotaxis on the same "
                  f"flights ({s['generalisation_flights']:,} per start). Loss: its flux CRPS "
                  "over that of the PPO trained on all directions, minus 1"
                  + ("." if s["generalisation"]["episodes"] == s["ppo"]["episodes"] else
                     f"; it includes the smaller budget ({s['generalisation']['episodes']:,} "
                     f"training episodes against {s['ppo']['episodes']:,})."), "",
                  f"| start | CRPS on {lo:g}-{hi:g} (seen) | on {a:g}-{b:g} (unseen) | "
                  f"PPO trained on all | infotaxis | loss | P(true cell) unseen / all |",
                  "|---|---|---|---|---|---|---|"]
        for st, v in tg["generalisation"].items():
            lines.append(f"| {st} | {v['crps_seen']:.2f} | {v['crps_unseen']:.2f} | "
                         f"{v['crps_trained_on_all']:.2f} | {v['crps_infotaxis']:.2f} | "
                         f"{v['loss_vs_trained_on_all']:+.1%} | {v['p_true_cell_unseen']:.3f} / "
                         f"{v['p_true_cell_trained_on_all']:.3f} |")
    lines += ["", "## Figures", "", f"![learning curves]({fig_files['learning_curves']})", ""]
    n_curve = min(s["curve_flights"], s["flights"])
    if n_curve < s["flights"]:
        lines += [f"The metrics by observation are means over the first {n_curve:,} of each "
                  f"row's {s['flights']:,} flights (the flux CRPS costs about as much as "
                  "flying, so every observation of every flight is not scored); their last "
                  "points differ from the table's final values, over all the flights, by "
                  "that sampling, and can rank two close policies the other way.", ""]
    for st in START_ORDER:
        lines += [f"![metrics from {st}]({fig_files[f'metrics_{st}']})", ""]
    lines += [f"![example worlds]({fig_files['example_worlds']})", "", "## Trainings", "",
              "| run | agent | reward | episodes | wall s | episodes/s | torch (threads) |",
              "|---|---|---|---|---|---|---|"]
    for n, tr in data["training"].items():
        lines.append(f"| {n} | {tr['agent']} | {tr['reward']} "
                     f"({tr['config'].get('reward_form', 'sum')}) | {tr['episodes']:,} | "
                     f"{tr['wall_time_s']:.0f} | {tr['episodes_per_s']:,.0f} | "
                     f"{tr['torch']} ({tr['torch_threads']}) |")
    lines += ["", "Configurations: `results.json` (settings, training) and each run folder's "
              f"`run.json`. The scenario is the `{data['scenario']}` scenario; its fully "
              "resolved form is in `scenario.toml`.", ""]
    return "\n".join(lines)
