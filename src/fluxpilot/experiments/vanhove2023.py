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
"""

from __future__ import annotations

import csv
import io
import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TextIO

import numpy as np

from fluxpilot.agents import Policy, get_policy
from fluxpilot.agents.qlearning import QLearningConfig
from fluxpilot.config.scenario import PAPER, Scenario
from fluxpilot.config.toml import scenario_to_toml
from fluxpilot.env.dynamics import SamplingDynamics
from fluxpilot.errors import InputFileError
from fluxpilot.experiments.evaluation import EvaluationResult, evaluate
from fluxpilot.experiments.progress import Progress, format_duration
from fluxpilot.experiments.runs import RunFolder, load_run, run_training, utc_now, versions
from fluxpilot.files import OutputExistsError, write_json, write_text
from fluxpilot.model.footprint import build_footprint
from fluxpilot.viz import figures

__all__ = ["PUBLISHED", "ReproduceSettings", "reproduce"]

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
LABELS = {"rl-crps": "r = -CRPS", "rl-kl": "r = D_KL", "rl-entropy": "r = -H",
          "grid": "grid path", "tomax": "tomax (shortest path, hover)",
          "optimal": "optimal (information DP)", "random": "random"}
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


def _prepare(out: Path, force: bool) -> None:
    if out.exists() and not out.is_dir():
        raise InputFileError(f"{out}: exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not force:
        raise OutputExistsError(f"{out}: folder exists and is not empty; pass --force to "
                                "overwrite the reproduction in it")
    out.mkdir(parents=True, exist_ok=True)


def reproduce(out, *, settings: ReproduceSettings | None = None, force: bool = False,
              scenario: Scenario = PAPER, stream: TextIO | None = None,
              show_progress: bool = True) -> dict:
    """Train, evaluate, draw and report; returns the content of results.json."""
    settings = settings or ReproduceSettings()
    out = Path(out)
    _prepare(out, force)
    t_all = time.perf_counter()
    timings: dict[str, float] = {}
    started = utc_now()
    footprint = build_footprint(scenario)              # once, for every consumer below
    dynamics = SamplingDynamics(scenario, reward=None, footprint=footprint)

    # -- 1. train the three rewards -------------------------------------------------------------
    policies: dict[str, Policy] = {}
    curves: dict[str, np.ndarray] = {}
    train_info: dict[str, dict] = {}
    for reward in TRAINED:
        cfg = settings.config(reward)
        folder = RunFolder(out / "runs" / f"rl-{reward}")
        folder.prepare(force=True)
        bar = Progress(cfg.episodes, desc=f"train {reward:>7}", unit="ep", stream=stream,
                       enabled=show_progress)
        t0 = time.perf_counter()
        state, info = run_training(folder, scenario, cfg, progress=bar,
                                   command=f"fluxpilot reproduce (reward {reward})")
        timings[f"train_{reward}"] = round(time.perf_counter() - t0, 2)
        policies[f"rl-{reward}"] = load_run(folder.path).policy(footprint)
        curves[LABELS[f"rl-{reward}"]] = state.returns
        train_info[f"rl-{reward}"] = {k: info[k] for k in ("episodes", "batch", "seed",
                                                          "epsilon", "wall_time_s",
                                                          "episodes_per_s", "peak_rss_mb")}
    for name in ("grid", "tomax", "optimal", "random"):
        policies[name] = get_policy(name, scenario, footprint)

    # -- 2. evaluate every policy from every start -----------------------------------------------
    rng = np.random.default_rng(settings.seed)
    jobs = [(p, s) for p in policies for s in START_ORDER]
    children = rng.spawn(len(jobs))  # one independent stream per row
    bar = Progress(len(jobs), desc="evaluate", unit="rows", stream=stream, enabled=show_progress)
    t0 = time.perf_counter()
    results: dict[tuple[str, str], EvaluationResult] = {}
    flux = scenario.evaluation.flux
    for i, ((pname, sname), child) in enumerate(zip(jobs, children)):
        results[(pname, sname)] = evaluate(policies[pname], dynamics, scenario.starts[sname],
                                           flights=settings.flights, flux=flux, rng=child,
                                           start_name=sname)
        bar.update(i + 1)
    bar.close()
    timings["evaluate"] = round(time.perf_counter() - t0, 2)

    # -- 3. figures ------------------------------------------------------------------------------
    t0 = time.perf_counter()
    fig_files = {"learning_curves": "learning_curves.png", "crps_by_step": "crps_by_step.png"}
    figures.save_figure(figures.learning_curves_figure(curves), out / fig_files["learning_curves"],
                        force=True)
    grid_res = results[("grid", "crosswind")]
    for reward in TRAINED:
        pname = f"rl-{reward}"
        paths = {f"{s} {tuple(scenario.starts[s])}": results[(pname, s)].path for s in START_ORDER}
        post = {f"{s} {tuple(scenario.starts[s])}": (results[(pname, s)].final_log_mean[:10],
                                                    results[(pname, s)].final_log_sd[:10])
                for s in START_ORDER}
        fig = figures.reward_figure(
            scenario, f"{LABELS[pname]}: greedy paths at {flux:g} mg m$^{{-2}}$ s$^{{-1}}$",
            paths, grid_res.path, post, flux=flux,
            grid_posterior=(grid_res.final_log_mean[:10], grid_res.final_log_sd[:10]),
            footprint=footprint)
        fig_files[f"paths_{reward}"] = f"paths_{reward}.png"
        figures.save_figure(fig, out / fig_files[f"paths_{reward}"], force=True)
    hotspot = footprint.hotspot()
    rows = [_row(r, pname, hotspot) for (pname, _), r in results.items()]
    figures.save_figure(figures.crps_by_step_figure(rows, list(START_ORDER)),
                        out / fig_files["crps_by_step"], force=True)
    timings["figures"] = round(time.perf_counter() - t0, 2)
    timings["total"] = round(time.perf_counter() - t_all, 2)

    # -- 4. report -------------------------------------------------------------------------------
    data = {"scenario": _scenario_dict(scenario), "versions": versions(), "timings_s": timings,
            "hotspot_cell": list(hotspot),
            "settings": {"episodes": settings.training.episodes, "flights": settings.flights,
                         "batch": settings.training.batch, "seed": settings.seed,
                         "quick": settings.training.episodes < 1_500_000},
            "training": train_info, "started": started, "finished": utc_now(), "rows": rows}
    write_text(out / "scenario.toml", scenario_to_toml(scenario), force=True)
    write_json(out / "results.json", data, force=True)
    write_text(out / "table.csv", _table_csv(rows), force=True)
    write_text(out / "report.md", _report(data, fig_files), force=True)
    return data


def _row(r: EvaluationResult, pname: str, hotspot: tuple[int, int]) -> dict:
    c = r.crps_summary
    row = {"policy": pname, "start": r.start_name, "cell": list(r.start), "flights": r.flights,
           "flux": r.flux, "final_crps": c, "final_rmse": float(r.final_rmse.mean()),
           "crps_by_step": [float(v) for v in r.crps_by_step],
           "path": None if r.path is None else [list(p) for p in r.path],
           "hotspot_observations": (None if r.path is None else
                                    sum(tuple(p) == hotspot for p in r.path))}
    pub = PUBLISHED.get((pname, r.start_name))
    if pub is not None:
        ok, z = _agreement(c["mean"], c["sem"], pub)
        row["published"] = {"mean": pub[0], "std": pub[1], "agrees": ok, "distance_sem": z}
    return row


def _scenario_dict(s: Scenario) -> dict:
    import tomllib
    return tomllib.loads(scenario_to_toml(s))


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
        f"Run {data['started']} to {data['finished']}; total wall time "
        f"**{format_duration(t['total'])}** ({t['total']:.0f} s: training "
        + ", ".join(f"{k.removeprefix('train_')} {v:.0f} s" for k, v in t.items()
                    if k.startswith("train_"))
        + f", evaluation {t['evaluate']:.0f} s, figures {t['figures']:.0f} s).",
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
                   f"hotspot cell (the optimal path {n_opt}; the paper's description of its "
                   f"policy implies about {n_pub}).")
            if m < pub["mean"] and n > n_pub:
                why += (" Fewer late detours than the published policy give the lower CRPS.")
            elif m > pub["mean"] and n < n_pub:
                why += (" Our policy keeps more late-flight detours; whether a tabular "
                        "policy keeps them hinges on small, noisy Q-value differences and "
                        "varies between trainings (the paper reports one training per reward).")
            else:
                ref = ", ".join(f"{name} {rows[(name, st)]['final_crps']['mean']:.2f}"
                                for name in ("optimal", "tomax"))
                why += (" With as many hotspot observations as the paper describes, the "
                        "difference lies in the route before the hotspot or in the published "
                        "policy's actual path, which the paper does not list; from this start "
                        f"our reference paths score {ref}.")
        elif pname == "grid":
            why = (" The paper does not list its grid path's 16 locations; ours is the 4 x 4 "
                   "lattice at x, y in {1, 3, 6, 8} flown row by row, our reading of its "
                   "Figure 3 (the order of the points changes the result by about 1.5).")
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
