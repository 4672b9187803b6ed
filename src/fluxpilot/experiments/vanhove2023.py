"""One-command reproduction of the paper's Table 1 and Figures 2-3.

``fluxpilot reproduce`` trains the three rewards at the paper's settings, evaluates every
policy from the three named starts, and writes a report folder::

    report.md            Table 1 layout, our numbers beside the published ones, figures
    table.csv            one row per (policy, start)
    results.json         scenario, versions, timings and every row
    learning_curves.png  Figure 2
    paths_<reward>.png   Figure 3 (a-c): paths over the field, prior and posteriors
    crps_by_step.png     mean CRPS after each observation, every policy, every start
    runs/rl-<reward>/    the three training run folders

An interrupted reproduction (Ctrl-C, SIGTERM, a killed process) is continued by running the
same command again: its finished trainings are kept (same settings and scenario, checked by
the run folders' hashes), an interrupted one goes on from its checkpoint, and the evaluation
is redone (it takes seconds); a training of other settings is refused, not discarded.
``--force`` starts over (the old trainings cleared at once).

Besides the paper's rows the report measures a *hotspot ladder* from every start: the tomax
route flown so that it takes exactly k observations in the hotspot cell (it waits at the
start, then flies the route and hovers), for every k the flight's budget allows. It shows
which number of hotspot observations a published score corresponds to, with the same
flights and noise as our rows.
"""

from __future__ import annotations

import csv
import io
import math
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TextIO

import numpy as np

from fluxpilot.agents import Policy, get_policy
from fluxpilot.agents.baselines import PathPolicy
from fluxpilot.agents.qlearning import QLearningConfig
from fluxpilot.config.scenario import PAPER, Scenario
from fluxpilot.config.toml import scenario_to_dict, scenario_to_toml
from fluxpilot.env.dynamics import SamplingDynamics
from fluxpilot.errors import reduce_exception
from fluxpilot.experiments.evaluation import EvaluationResult, evaluate, rollout
from fluxpilot.experiments.progress import Progress, timings_line
from fluxpilot.experiments.runs import (REWARD_TITLES, RunFolder, load_run, open_training,
                                        prepare_report_folder, run_training, utc_now,
                                        versions)
from fluxpilot.experiments.signals import StopRequest, stop_on_signals
from fluxpilot.files import folder_lock, write_json, write_text
from fluxpilot.model.footprint import build_footprint
from fluxpilot.viz import figures

__all__ = ["PUBLISHED", "ReproduceSettings", "ReproductionStopped", "hotspot_ladder_path",
           "reproduce"]

# Table 1 of van Hove et al. (2023): final CRPS (mg m^-2 s^-1), mean +- std over 5000 flights.
PUBLISHED = {
    ("rl-crps", "upwind"): (2.0, 1.4), ("rl-crps", "downwind"): (5.5, 4.0),
    ("rl-crps", "crosswind"): (2.7, 1.9),
    ("rl-kl", "upwind"): (2.1, 1.5), ("rl-kl", "downwind"): (5.6, 4.0),
    ("rl-kl", "crosswind"): (3.1, 2.2),
    ("rl-entropy", "upwind"): (1.9, 1.4), ("rl-entropy", "downwind"): (5.5, 3.9),
    ("rl-entropy", "crosswind"): (2.5, 1.8),
    ("grid", "upwind"): (20.3, 13.4), ("grid", "downwind"): (20.3, 13.4),
    ("grid", "crosswind"): (20.3, 13.4),
}
PAPER_FLIGHTS = 5000
# Hotspot-cell observations of the published policies, read off the paper's Section 3.2: the
# shortest path to the hotspot (4, 9 and 14 moves), then sampling there, with one (-CRPS) or
# three (KL) observations in adjacent cells from the upwind and crosswind starts.
PAPER_HOTSPOT_OBSERVATIONS = {
    ("rl-crps", "upwind"): 11, ("rl-crps", "crosswind"): 6, ("rl-crps", "downwind"): 2,
    ("rl-kl", "upwind"): 9, ("rl-kl", "crosswind"): 4, ("rl-kl", "downwind"): 2,
    ("rl-entropy", "upwind"): 12, ("rl-entropy", "crosswind"): 7, ("rl-entropy", "downwind"): 2,
}
TRAINED = ("crps", "kl", "entropy")
LABELS = {**{f"rl-{r}": REWARD_TITLES[r] for r in TRAINED},
          "grid": "grid path", "tomax": "tomax (shortest path through the plume, hover)",
          "optimal": "optimal (information DP)", "random": "random"}
"""The paper's names in tables and legends (``rl-kl`` is ``r = D_KL``)."""
START_COLOURS = {"upwind": "#d95f02", "crosswind": "#1b9e77", "downwind": "#7570b3"}
"""The paper's Figure 3 colours: upwind orange, crosswind green, downwind purple."""
_OUTPUTS = frozenset({"runs", "report.md", "table.csv", "results.json", "scenario.toml",
                      "learning_curves.png", "crps_by_step.png"}
                     | {f"paths_{r}.png" for r in TRAINED})
"""What a reproduction folder holds, by name (what ``--force`` may remove)."""


class ReproductionStopped(Exception):
    """SIGINT or SIGTERM outside a training (between trainings, during the evaluation or
    the figures)."""

    __reduce__ = reduce_exception      # pickled whole: its __init__ takes no message

    def __init__(self, stage: str):
        super().__init__(f"stopped during {stage}")
        self.stage = stage
START_ORDER = ("upwind", "downwind", "crosswind")  # the paper's column order


@dataclass(frozen=True)
class ReproduceSettings:
    """Budget of a reproduction: the training template and the flights per evaluation."""

    training: QLearningConfig = field(default_factory=QLearningConfig)
    """Hyperparameters of the three trainings; each replaces only the reward."""
    flights: int = 5000
    """Flights per (policy, start) evaluation."""

    @property
    def seed(self) -> int:
        return self.training.seed

    @classmethod
    def quick(cls, seed: int = 0) -> "ReproduceSettings":
        """100k episodes (batch 512, so that the table still gets ~200 updates) and 500
        flights per evaluation: under a minute."""
        return cls(QLearningConfig(episodes=100_000, batch=512, seed=seed), flights=500)

    def config(self, reward: str) -> QLearningConfig:
        return replace(self.training, reward=reward)


def _agreement(mean: float, sem: float, published: tuple[float, float]) -> tuple[bool, float]:
    """Whether our mean agrees with the published one (and the z-like distance).

    The published mean has a standard error std / sqrt(5000) and is rounded to 0.1, so we
    call it agreement when |ours - paper| <= 3 * combined sem + 0.05.
    """
    pm, ps = published
    combined = math.hypot(sem, ps / math.sqrt(PAPER_FLIGHTS))
    diff = abs(mean - pm)
    return diff <= 3.0 * combined + 0.05, diff / combined if combined > 0 else float("inf")


def hotspot_ladder_path(route, hotspot, observations: int, k: int) -> list[tuple[int, int]]:
    """The cells of a flight that takes exactly ``k`` observations in ``hotspot``.

    ``route`` is a flight's cells from its start; it is cut at its first arrival at the
    hotspot (d moves). The flight waits at the start for ``observations - d - k`` extra
    observations, flies the route and hovers at the hotspot for the rest.

    Examples
    --------
    >>> hotspot_ladder_path([(0, 0), (1, 0), (2, 0), (2, 0)], (2, 0), 5, 2)
    [(0, 0), (0, 0), (1, 0), (2, 0), (2, 0)]
    """
    cells = [tuple(int(v) for v in c) for c in route]
    hot = tuple(int(v) for v in hotspot)
    if hot not in cells:
        raise ValueError("the route never reaches the hotspot")
    d = cells.index(hot)
    if not 1 <= k <= observations - d:
        raise ValueError(f"k = {k} hotspot observations need 1 <= k <= {observations - d}")
    return [cells[0]] * (observations - d - k) + cells[:d + 1] + [hot] * (k - 1)


def reproduce(out, *, settings: ReproduceSettings | None = None, force: bool = False,
              scenario: Scenario = PAPER, stream: TextIO | None = None,
              show_progress: bool = True, stop: StopRequest | None = None,
              command: str = "fluxpilot reproduce") -> dict:
    """Train, evaluate, draw and report; returns the content of results.json.

    Continues an unfinished reproduction in ``out`` (module notes) unless ``force``. While
    it runs, SIGINT and SIGTERM only set ``stop``: a training stops after its batch with a
    checkpoint (:class:`~fluxpilot.agents.qlearning.TrainingInterrupted`), and elsewhere the
    work stops at the next row (:class:`ReproductionStopped`). ``command`` is the command
    line each training's run folder records (``fluxpilot reproduce --quick ...`` from the
    command line), with the reward it trained.
    """
    settings = settings or ReproduceSettings()
    out = Path(out)
    with stop_on_signals(stop) as stop, folder_lock(out):
        if stop:     # it came while the lock was awaited: --force has removed nothing yet
            raise ReproductionStopped("start")
        note = prepare_report_folder(out, force, _OUTPUTS, "reproduction",
                                     trainings=[f"rl-{reward}" for reward in TRAINED],
                                     expected={"scenario.toml": scenario_to_toml(scenario)})
        return _reproduce(out, settings, force, scenario, stream, show_progress, stop, command,
                          note if show_progress else "")


def _reproduce(out: Path, settings: ReproduceSettings, force: bool, scenario: Scenario,
               stream: TextIO | None, show_progress: bool, stop: StopRequest,
               command: str, note: str = "") -> dict:
    t_all = time.perf_counter()
    timings: dict[str, float] = {}
    started = utc_now()
    footprint = build_footprint(scenario)              # once, for every consumer below
    dynamics = SamplingDynamics(scenario, reward=None, footprint=footprint)
    err = stream or sys.stderr

    # -- 1. train the three rewards (or keep the finished trainings of an earlier attempt) -----
    policies: dict[str, Policy] = {}
    curves: dict[str, np.ndarray] = {}
    train_info: dict[str, dict] = {}
    for reward in TRAINED:
        cfg = settings.config(reward)
        folder = RunFolder(out / "runs" / f"rl-{reward}")
        t0 = time.perf_counter()
        with folder.lock():
            start = open_training(folder, scenario=scenario, config=cfg, force=force,
                                  reuse_complete=True)
            # the "continuing" note once the first training's folder is taken: one of other
            # settings (another --seed) is refused there, and had followed the note
            if note:
                print(note, file=err)
                note = ""
            if start.note and show_progress:
                print(start.note, file=err)
            if start.complete:
                run = load_run(folder.path)
                returns, info = run.learning_curve(), run.info
            else:
                bar = Progress(cfg.episodes, desc=f"train {reward:>7}", unit="ep",
                               stream=stream, enabled=show_progress,
                               start=0 if start.state is None else start.state.episodes_done)
                state, info = run_training(folder, scenario, cfg, start.state, progress=bar,
                                           command=f"{command} (reward {reward})",
                                           run_id=start.run_id, stop=stop)
                returns = state.returns
                run = load_run(folder.path)
        timings[f"train_{reward}"] = round(time.perf_counter() - t0, 2)
        policies[f"rl-{reward}"] = run.policy(footprint)
        curves[LABELS[f"rl-{reward}"]] = returns
        train_info[f"rl-{reward}"] = {k: info.get(k) for k in (
            "episodes", "batch", "seed", "epsilon", "wall_time_s", "episodes_per_s",
            "peak_rss_mb")}
        train_info[f"rl-{reward}"]["reused"] = bool(start.complete)
        if stop:
            raise ReproductionStopped("the trainings")
    for name in ("grid", "tomax", "optimal", "random"):
        policies[name] = get_policy(name, scenario, footprint)

    # -- 2. evaluate every policy from every start -----------------------------------------------
    # common random numbers: every row from one start (the ladder's too) flies the same
    # flights and noise, one stream per start begun afresh for each policy, so two policies
    # that fly one path score the same and a gap between two is not their streams' noise
    streams = dict(zip(START_ORDER, np.random.SeedSequence(settings.seed).spawn(
        len(START_ORDER))))
    jobs = [(p, s) for p in policies for s in START_ORDER]
    hotspot = footprint.hotspot()
    ladders = _ladder_jobs(policies["tomax"], dynamics, scenario, hotspot)
    bar = Progress(len(jobs) + len(ladders), desc="evaluate", unit="rows", stream=stream,
                   enabled=show_progress)
    t0 = time.perf_counter()
    results: dict[tuple[str, str], EvaluationResult] = {}
    flux = scenario.evaluation.flux
    for i, (pname, sname) in enumerate(jobs):
        results[(pname, sname)] = evaluate(policies[pname], dynamics, scenario.starts[sname],
                                           flights=settings.flights, flux=flux,
                                           rng=np.random.default_rng(streams[sname]),
                                           start_name=sname)
        bar.update(i + 1)
        if stop:
            bar.close()
            raise ReproductionStopped("the evaluation")
    ladder_rows = []
    for i, (sname, k, cells) in enumerate(ladders):
        r = evaluate(PathPolicy(cells, scenario, name=f"ladder-{k}"), dynamics,
                     scenario.starts[sname], flights=settings.flights, flux=flux,
                     rng=np.random.default_rng(streams[sname]), start_name=sname)
        ladder_rows.append({"start": sname, "hotspot_observations": k, "final_crps":
                            r.crps_summary, "path": [list(c) for c in cells]})
        bar.update(len(jobs) + i + 1)
        if stop:
            bar.close()
            raise ReproductionStopped("the evaluation")
    bar.close()
    timings["evaluate"] = round(time.perf_counter() - t0, 2)

    # -- 3. figures ------------------------------------------------------------------------------
    t0 = time.perf_counter()
    fig_files = {"learning_curves": "learning_curves.png", "crps_by_step": "crps_by_step.png"}
    # one colour per policy in every figure of the report
    colours = figures.label_colours([*curves, *(LABELS.get(p, p) for p, _ in results)])
    figures.save_figure(figures.learning_curves_figure(curves, colours=colours),
                        out / fig_files["learning_curves"], force=True)
    grid_res = results[("grid", "crosswind")]
    for reward in TRAINED:
        pname = f"rl-{reward}"
        label = {s: f"{s} {tuple(scenario.starts[s])}" for s in START_ORDER}
        paths = {label[s]: results[(pname, s)].path for s in START_ORDER}
        post = {label[s]: (results[(pname, s)].final_log_mean[:10],
                           results[(pname, s)].final_log_sd[:10]) for s in START_ORDER}
        fig = figures.reward_figure(
            scenario, f"{LABELS[pname]}: greedy paths at {flux:g} mg m$^{{-2}}$ s$^{{-1}}$",
            paths, grid_res.path, post, flux=flux,
            grid_posterior=(grid_res.final_log_mean[:10], grid_res.final_log_sd[:10]),
            footprint=footprint, colours={label[s]: START_COLOURS[s] for s in START_ORDER})
        fig_files[f"paths_{reward}"] = f"paths_{reward}.png"
        figures.save_figure(fig, out / fig_files[f"paths_{reward}"], force=True)
    rows = [_row(r, pname, hotspot) for (pname, _), r in results.items()]
    figures.save_figure(figures.crps_by_step_figure(rows, list(START_ORDER), labels=LABELS,
                                                    colours=colours),
                        out / fig_files["crps_by_step"], force=True)
    timings["figures"] = round(time.perf_counter() - t0, 2)
    timings["total"] = round(time.perf_counter() - t_all, 2)
    if stop:    # a signal while drawing: no report (it had been written, exit 0)
        raise ReproductionStopped("the figures")

    # -- 4. report -------------------------------------------------------------------------------
    data = {"scenario": _scenario_dict(scenario), "versions": versions(), "timings_s": timings,
            "hotspot_cell": list(hotspot),
            "settings": {"episodes": settings.training.episodes, "flights": settings.flights,
                         "batch": settings.training.batch, "seed": settings.seed,
                         "quick": settings.training.episodes < 1_500_000},
            "training": train_info, "started": started, "finished": utc_now(), "rows": rows,
            "hotspot_ladder": ladder_rows}
    write_text(out / "scenario.toml", scenario_to_toml(scenario), force=True)
    write_json(out / "results.json", data, force=True)
    write_text(out / "table.csv", _table_csv(rows), force=True)
    write_text(out / "report.md", _report(data, fig_files), force=True)
    return data


def _ladder_jobs(tomax: Policy, dynamics: SamplingDynamics, scenario: Scenario,
                 hotspot) -> list[tuple[str, int, list]]:
    """(start, k, cells) of the hotspot ladder of every start (module notes)."""
    T = scenario.flight.observations
    jobs = []
    for sname in START_ORDER:
        route = rollout(tomax, dynamics, scenario.starts[sname], flux=scenario.evaluation.flux,
                        rng=np.random.default_rng(0))
        if tuple(hotspot) not in [tuple(c) for c in route]:
            continue
        d = [tuple(c) for c in route].index(tuple(hotspot))
        for k in range(1, T - d + 1):
            jobs.append((sname, k, hotspot_ladder_path(route, hotspot, T, k)))
    return jobs


def _row(r: EvaluationResult, pname: str, hotspot: tuple[int, int]) -> dict:
    c = r.crps_summary
    row = {"policy": pname, "start": r.start_name, "cell": list(r.start), "flights": r.flights,
           "flux": r.flux, "final_crps": c, "final_rmse": float(r.final_rmse.mean()),
           "crps_by_step": [float(v) for v in r.crps_by_step],
           "path": None if r.path is None else [list(p) for p in r.path],
           "hotspot_observations": (None if r.path is None else
                                    sum(tuple(p) == hotspot for p in r.path))}
    pub = PUBLISHED.get((pname, r.start_name))
    row["published"] = None     # every row has the key: null where the paper gives no figure
    if pub is not None:
        ok, z = _agreement(c["mean"], c["sem"], pub)
        row["published"] = {"mean": pub[0], "std": pub[1], "agrees": ok, "distance_sem": z}
    return row


def _scenario_dict(s: Scenario) -> dict:
    return scenario_to_dict(s)


def _table_csv(rows: list[dict]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["policy", "start", "x", "y", "flights", "flux", "crps_mean", "crps_std",
                "crps_sem", "rmse_mean", "published_mean", "published_std", "agrees",
                "hotspot_observations"])
    for r in rows:
        pub = r.get("published") or {}
        hot = "" if r["hotspot_observations"] is None else r["hotspot_observations"]
        w.writerow([r["policy"], r["start"], r["cell"][0], r["cell"][1], r["flights"], r["flux"],
                    f"{r['final_crps']['mean']:.4f}", f"{r['final_crps']['std']:.4f}",
                    f"{r['final_crps']['sem']:.4f}", f"{r['final_rmse']:.4f}",
                    pub.get("mean", ""), pub.get("std", ""),
                    "" if not pub else ("yes" if pub["agrees"] else "no"), hot])
    return buf.getvalue()


def _cell(r: dict) -> str:
    c = r["final_crps"]
    return f"{c['mean']:.2f} ± {c['std']:.2f} (sem {c['sem']:.2f})"


def _report(data: dict, fig_files: dict) -> str:
    rows = {(r["policy"], r["start"]): r for r in data["rows"]}
    s = data["settings"]
    t = data["timings_s"]
    hot_cell = tuple(data["hotspot_cell"])
    opt = {st: rows[("optimal", st)] for st in START_ORDER}

    def hot(row):
        n = row["hotspot_observations"]
        return "-" if n is None else str(n)

    lines = [
        "# fluxpilot reproduction of van Hove, Aalstad & Pirk (2023)",
        "",
        timings_line(data["started"], data["finished"], t,
                     [n.removeprefix("rl-") for n, v in data["training"].items()
                      if v.get("reused")]),
        "",
        f"Settings: {s['episodes']:,} training episodes per reward (batch {s['batch']}), "
        f"{s['flights']:,} flights per evaluation, true flux "
        f"{data['rows'][0]['flux']:g} mg m⁻² s⁻¹, seed {s['seed']}"
        + (" — **quick mode: a small budget for a first look, not the paper's settings**."
           if s["quick"] else "."),
        "",
        "## Table 1: final-posterior CRPS (mg m⁻² s⁻¹)",
        "",
        "Ours: mean ± standard deviation over flights (standard error of the mean); published: "
        "mean ± standard deviation over 5,000 flights. *Agrees* means |ours − published| ≤ 3 "
        "combined standard errors + 0.05 (the published values are rounded to 0.1).",
        "",
        "| policy | " + " | ".join(START_ORDER) + " |",
        "|---|" + "---|" * len(START_ORDER),
    ]
    for pname in ("rl-crps", "rl-kl", "rl-entropy", "grid", "tomax", "optimal", "random"):
        cells = []
        for st in START_ORDER:
            r = rows[(pname, st)]
            txt = _cell(r)
            pub = r.get("published")
            if pub:
                txt += (f"<br>paper {pub['mean']:.1f} ± {pub['std']:.1f}: "
                        + ("agrees" if pub["agrees"] else f"**differs** ({pub['distance_sem']:.0f} sem)"))
            cells.append(txt)
        lines.append(f"| {LABELS[pname]} | " + " | ".join(cells) + " |")
    lines += ["", "## Distance to the information-optimal planner", "",
              "Final CRPS relative to the `optimal` dynamic-programming path from the same start "
              f"(hotspot cell {hot_cell}: observations taken there).", "",
              "| policy | " + " | ".join(START_ORDER) + " |", "|---|" + "---|" * len(START_ORDER)]
    for pname in ("rl-crps", "rl-kl", "rl-entropy", "tomax", "optimal"):
        cells = []
        for st in START_ORDER:
            r, o = rows[(pname, st)], opt[st]
            gap = r["final_crps"]["mean"] / o["final_crps"]["mean"] - 1.0
            cells.append(f"{gap:+.1%} ({hot(r)} at hotspot)")
        lines.append(f"| {LABELS[pname]} | " + " | ".join(cells) + " |")
    lines += ["", "## Paths", ""]
    for pname in ("rl-crps", "rl-kl", "rl-entropy", "tomax", "optimal", "grid"):
        for st in START_ORDER:
            path = rows[(pname, st)]["path"]
            lines.append(f"- {LABELS[pname]}, {st}: " + " ".join(f"({x},{y})" for x, y in path))
    ladder = {}
    for lr in data.get("hotspot_ladder", []):
        ladder.setdefault(lr["start"], {})[lr["hotspot_observations"]] = lr["final_crps"]
    lines += ["", "## Hotspot ladder: the score of k observations in the hotspot cell", "",
              f"The tomax route from each start, flown so that exactly k of the "
              f"{len(rows[('tomax', START_ORDER[0])]['path'])} observations fall in the hotspot "
              f"cell {hot_cell} (it waits at the start, flies the route, then hovers): final "
              f"CRPS, mean ± standard deviation over the same number of flights as the table.",
              ""]
    for st in START_ORDER:
        if st in ladder:
            lines.append(f"- {st}: " + "; ".join(
                f"k = {k}: {c['mean']:.2f} ± {c['std']:.2f}"
                for k, c in sorted(ladder[st].items())))
    lines += ["", "## Agreement with the paper", ""]
    notes = []
    for (pname, st), r in rows.items():
        pub = r.get("published")
        if not pub or pub["agrees"]:
            continue
        m = r["final_crps"]["mean"]
        direction = "lower" if m < pub["mean"] else "higher"
        why = ""
        if pname.startswith("rl-"):
            n, n_opt = r["hotspot_observations"], opt[st]["hotspot_observations"]
            n_pub = PAPER_HOTSPOT_OBSERVATIONS[(pname, st)]
            why = (f" Our greedy path takes {n} of its {len(r['path'])} observations in the "
                   f"hotspot cell (the optimal path {n_opt}, scoring "
                   f"{opt[st]['final_crps']['mean']:.2f}; the paper's description of its policy "
                   f"implies about {n_pub}).")
            steps = ladder.get(st, {})
            if steps:
                k_best = min(steps, key=lambda k: abs(steps[k]["mean"] - pub["mean"]))
                c = steps[k_best]
                why += (f" On the hotspot ladder from this start, {k_best} hotspot "
                        f"observation{'s' if k_best != 1 else ''} score{'s' if k_best == 1 else ''} "
                        f"{c['mean']:.2f} ± {c['std']:.2f}, the nearest to the published "
                        f"{pub['mean']:.1f} ± {pub['std']:.1f}")
                if k_best == n_pub:
                    why += ", as many as the paper describes."
                else:
                    shortest = max(steps)
                    why += (f"; with as many as the paper describes ({n_pub}) the ladder "
                            f"scores {steps[n_pub]['mean']:.2f}."
                            if n_pub in steps else
                            f"; the most this start allows is {shortest}, scoring "
                            f"{steps[shortest]['mean']:.2f}.")
        elif pname == "grid":
            why = (" The paper does not list its grid path's 16 locations; ours is the 4 x 4 "
                   "lattice at x, y in {1, 3, 6, 8} flown row by row, our reading of its "
                   "Figure 3.")
        notes.append(f"- {LABELS[pname]}, {st}: ours {m:.2f} is {direction} than the published "
                     f"{pub['mean']:.1f}.{why}")
    lines += notes or ["All rows agree with the published values within the criterion above."]
    if s["quick"]:
        lines += ["", "Quick mode trains far fewer episodes than the paper, so the learned "
                  "policies, and their agreement, are not representative."]
    lines += ["", "## Figures", "",
              f"![learning curves]({fig_files['learning_curves']})", ""]
    for reward in TRAINED:
        lines += [f"![{reward}]({fig_files[f'paths_{reward}']})", ""]
    lines += [f"![CRPS by observation]({fig_files['crps_by_step']})", "",
              "## Training", "", "| reward | episodes | wall time | episodes/s | peak memory |",
              "|---|---|---|---|---|"]
    for pname, info in data["training"].items():
        lines.append(f"| {pname} | {info['episodes']:,} | {info['wall_time_s']:.1f} s | "
                     f"{info['episodes_per_s']:,.0f} | {info['peak_rss_mb']:.0f} MiB |")
    lines += ["", "## Scenario and versions", "",
              "The scenario is the built-in `paper` scenario; its fully resolved form is in "
              "`scenario.toml`.", "", "| package | version |", "|---|---|"]
    for k, v in data["versions"].items():
        lines.append(f"| {k} | {v} |")
    lines.append("")
    return "\n".join(lines)
