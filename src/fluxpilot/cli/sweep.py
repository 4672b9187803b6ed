"""The ``sweep`` command: many scenarios x agents x seeds, on local processes or a Dask cluster.

:func:`add_commands` adds the subparser and registers the handler with the ``command``
decorator of :mod:`fluxpilot.cli.main`, which turns every
:class:`~fluxpilot.errors.FluxpilotError` into a one-line message and exit status 2. The sweep
file and every cell's scenario are validated before anything runs; the machinery is in
:mod:`fluxpilot.experiments.sweep`. Exit status: 0 when every cell is done, 1 when some
failed (rerun the same command to retry them), 2 for bad input, 130 after SIGINT (Ctrl-C)
and 143 after SIGTERM, once the running cells have finished (no new one starts).
"""

from __future__ import annotations

import functools
import shlex
import sys
from pathlib import Path

from fluxpilot.cli.argtypes import positive_int as _positive_int
from fluxpilot.errors import FluxpilotError

__all__ = ["add_commands"]


def _describe_cell(cell) -> str:
    from fluxpilot.experiments.sweep import values_text

    return ", ".join(p for p in (cell.policy, values_text(cell.values), f"seed {cell.seed}") if p)


def _exact_command(folder: Path, cell, start: str) -> str:
    """The command that scores the exact posterior of ``cell`` (its folder ``folder``) from
    ``start``: a trained cell is a run folder, a baseline's holds its scenario.toml."""
    from fluxpilot.experiments.sweep import AGENTS

    where = ([str(folder)] if cell.agent in AGENTS
             else [cell.agent, "--scenario", str(folder / "scenario.toml")])
    return shlex.join(["fluxpilot", "evaluate", *where, "--start", start, "--exact"])


def _engine_text(engine: dict) -> str:
    if engine.get("kind") == "local":
        n = engine["jobs"]
        return f"{n} local process{'es' if n != 1 else ''}"
    if engine.get("kind") == "dask":
        counts = [f"{n} {what}{'s' if n != 1 else ''}"
                  for what in ("worker", "thread") for n in [engine.get(what + "s", "?")]]
        return f"Dask at {engine['address']} ({', '.join(counts)})"
    return "no engine (nothing to run)"


def _plot_title(sweep) -> str:
    """The figure's title: the evaluation's budget and the trainings', as ranges or per agent
    where the cells differ (an axis over evaluation.flights, agents of other budgets)."""
    flights = sorted({c.scenario.evaluation.flights for c in sweep.cells})
    fluxes = {c.scenario.evaluation.flux for c in sweep.cells}
    flux = next(iter(fluxes))
    if len(fluxes) > 1:
        truth = ", true flux as each cell's evaluation.flux"
    elif flux == "prior":
        truth = ", true fluxes from the prior"
    else:
        truth = f" at {flux:g} mg m$^{{-2}}$ s$^{{-1}}$"
    count = f"{flights[0]:,}" + (f" to {flights[-1]:,}" if len(flights) > 1 else "")
    title = (f"sweep {sweep.name}: {count} flights from each of "
             f"{len(sweep.starts)} start{'s' if len(sweep.starts) > 1 else ''}{truth}, "
             f"{len(sweep.seeds)} seed{'s' if len(sweep.seeds) > 1 else ''}")
    episodes: dict[str, set[int]] = {}
    for c in sweep.cells:
        if c.config is not None and hasattr(c.config, "episodes"):
            episodes.setdefault(c.agent, set()).add(c.config.episodes)
    every = set().union(*episodes.values()) if episodes else set()
    if len(every) == 1:
        title += f"; trained {every.pop():,} episodes"
    elif every:
        title += "; trained " + ", ".join(
            f"{agent} {'/'.join(f'{n:,}' for n in sorted(ns))}" for agent, ns in episodes.items()
        ) + " episodes"
    return title


def cmd_sweep(args) -> int:
    from fluxpilot.cli.main import check_plot
    from fluxpilot.experiments.progress import format_duration
    from fluxpilot.experiments.sweep import EXAMPLE_SWEEP, load_sweep, run_sweep

    if args.example:
        if args.file is not None:
            raise FluxpilotError("--example prints the built-in sweep file; give no FILE "
                                 "with it (fluxpilot sweep --example > sweep.toml)")
        given = [flag for flag, v in (("--jobs", args.jobs), ("--dask", args.dask),
                                      ("--out", args.out), ("--force", args.force),
                                      ("--plot", args.plot), ("--dry-run", args.dry_run))
                 if v not in (None, False)]
        if given:        # it runs nothing, so they would do nothing
            raise FluxpilotError(f"--example prints the built-in sweep file and runs nothing: "
                                 f"{', '.join(given)} would do nothing with it (fluxpilot "
                                 "sweep --example > sweep.toml, then fluxpilot sweep "
                                 "sweep.toml ...)")
        from fluxpilot.cli.main import write_stdout
        write_stdout(EXAMPLE_SWEEP)
        return 0
    if args.file is None:
        raise FluxpilotError("give a sweep file: fluxpilot sweep FILE.toml (fluxpilot sweep "
                             "--example > sweep.toml writes one)")
    if args.dask is not None and args.jobs is not None:
        raise FluxpilotError("--jobs sets the local processes; on a Dask cluster its workers "
                             "run the cells: leave --jobs out")
    if args.out == "-":           # as train and reproduce: a folder, never standard output
        raise FluxpilotError("--out -: a sweep's folder cannot go to standard output; give a "
                             "folder path")
    sweep = load_sweep(args.file)
    out = Path(args.out) if args.out else Path("sweeps") / sweep.name
    if args.force:             # a dry run refuses what the run would
        from fluxpilot.files import check_input_kept
        check_input_kept(args.file, out, ("sweep.toml",), doing="sweep --force")
        check_input_kept(sweep.base_file, out, ("base_scenario.toml",), doing="sweep --force")
    # a figure this sweep drew of this folder, unchanged since, is its own output: a rerun
    # that retries a failed cell redraws it, as it rewrites results.csv
    from fluxpilot.experiments.sweep import own_plot
    redraw = bool(args.plot) and (args.force or own_plot(out, args.plot))
    if args.plot:
        check_plot(args, replace=redraw)   # PNG, PDF or SVG, writable: refused before any work
        if not sweep.axes:
            raise FluxpilotError("--plot draws the final CRPS against the sweep's scenario "
                                 "axes, and this sweep varies no scenario key")
    from fluxpilot.cli.main import warn
    blind = [c for c in sweep.cells if c.agent == "qlearning" and c.scenario.drawn_per_flight]
    if blind:      # as train warns: the table learns one path for every flight's world
        drawn = sorted({c.scenario.drawn_per_flight for c in blind})
        warn(args, f"{len(blind)} qlearning cell{'s train' if len(blind) > 1 else ' trains'} on "
             f"worlds that draw each flight's {' or '.join(drawn)}, which a Q-table over "
             "(cell, time) does not see: it learns one path for every flight (agent ppo "
             "sees them)")
    _warn_as_train_and_evaluate(args, sweep)
    if args.dry_run:
        from fluxpilot.experiments.engines import check_address, check_jobs
        from fluxpilot.experiments.sweep import check_out, done_cells
        check_out(out, sweep, args.force)    # the folder the run would refuse, refused here
        if args.jobs is not None:
            check_jobs(args.jobs)
        if args.dask is not None:       # its form only: a dry run connects to nothing
            check_address(args.dask)
        done = 0 if args.force else len(done_cells(sweep, out))
        trainings = sum(c.trainable for c in sweep.cells)
        print(f"sweep {sweep.name}: {len(sweep)} cells ({trainings} with a training), "
              f"{done} done in {out}{' (--force computes every cell again)' if args.force else ''}"
              f", {len(sweep) - done} to run")
        for a in sweep.axes:
            print(f"  {a.key}: {', '.join(str(v) for v in a.values)}")
        # a planner's cell has no reward (its column is empty): none is said without a training
        rewards = f"reward: {', '.join(sweep.rewards)}; " if trainings else ""
        print(f"  agent: {', '.join(sweep.agents)}; {rewards}"
              f"seed: {', '.join(map(str, sweep.seeds))}; design {sweep.design}")
        return 0
    command = args._command_line
    try:
        report = run_sweep(sweep, out, jobs=args.jobs, dask=args.dask, force=args.force,
                           show_progress=not args.quiet, command=command)
    except KeyboardInterrupt as exc:    # SweepInterrupted: SIGINT or SIGTERM
        from fluxpilot.experiments.signals import Terminated

        # before the cells run (while connecting) a SIGTERM is a Terminated: it had been
        # "interrupted", exit 130
        term = isinstance(exc, Terminated)
        why = (f"stopped by {exc.signal_name}" if hasattr(exc, "signal_name")
               else "stopped by SIGTERM" if term else "interrupted")
        # before the folder's table (while connecting to a scheduler) no cell is done: the
        # message had pointed at a folder that did not exist
        # after --force the same command would compute again the cells this run did: the
        # plain one continues, and keeps the cells of before that it had not reached yet
        again = ("rerun it without --force to continue (that keeps every done cell, those "
                 "of before this run among them), or with --force to compute every cell "
                 "again" if args.force else "rerun the same command to continue")
        print(f"fluxpilot sweep: {why}; " + (
            f"the cells done so far are in {out} (see {out}/results.csv); {again}"
            if (out / "results.csv").is_file() else
            "no cell was done; rerun the same command to start"), file=sys.stderr)
        return getattr(exc, "exit_status", 143 if term else 130)
    print(f"sweep {sweep.name}: {len(sweep)} cells: {len(report.done_before)} done before, "
          f"{len(report.computed)} computed, {len(report.failed)} failed, in "
          f"{format_duration(report.wall_s)} on {_engine_text(report.engine)} -> "
          f"{out / 'results.csv'}")
    by_id = {c.id: c for c in sweep.cells}
    for cid, error in report.failed.items():
        print(f"  failed: cell {cid} ({_describe_cell(by_id[cid])}): {error}", file=sys.stderr)
    if report.failed:
        print(f"  {len(report.failed)} cell{'s' if len(report.failed) > 1 else ''} failed "
              "(details in sweep.json); rerun the same command to retry "
              f"{'them' if len(report.failed) > 1 else 'it'}", file=sys.stderr)
    from fluxpilot.experiments.sweep import cell_warnings

    # an untrusted evaluation (an ensemble that overflowed: nan in results.csv) is said, and
    # fails the sweep under --strict, as evaluate's own warning does
    for cid, record in report.records.items():
        said = cell_warnings(record, functools.partial(_exact_command, out / "cells" / cid,
                                                       by_id[cid]))
        if said:
            warn(args, f"cell {cid} ({_describe_cell(by_id[cid])}): " + "; ".join(said))
    _note_fixed_paths(report.records)
    if report.stale:
        print(f"note: {len(report.stale)} done cells were computed by another fluxpilot "
              "version; --force recomputes every cell", file=sys.stderr)
    if report.plugins_kept:
        print(f"note: cells of {', '.join(report.plugins_kept)} (registered in Python) were "
              "done before and are kept: a cell's id holds a plug-in's name, not its code, so "
              "after changing the code pass --force (or another --out) to compute them again",
              file=sys.stderr)
    if args.plot:
        if not report.records:
            raise FluxpilotError("--plot: no cell is done, nothing to draw")
        from fluxpilot.experiments.sensitivity import sensitivity_panels
        from fluxpilot.experiments.sweep import cell_flights
        from fluxpilot.viz.figures import save_figure
        from fluxpilot.viz.sweep import sensitivity_figure

        flights = cell_flights(report.out, report.records)
        fig = sensitivity_figure(sensitivity_panels(sweep, report.records, flights),
                                 title=_plot_title(sweep))
        save_figure(fig, args.plot, force=redraw)
        from fluxpilot.experiments.sweep import record_plot
        record_plot(out, args.plot)
        print(f"wrote {args.plot}")
    return 1 if report.failed else 0


def _warn_as_train_and_evaluate(args, sweep) -> None:
    """The warnings ``train`` and ``evaluate`` give of a cell's world, given once for all the
    cells that share one: training fluxes far in the prior's tail, a plume no flight can
    see, and a start named after a wind without a central direction (the sweep had flown
    them without a word)."""
    from fluxpilot.cli.main import warn
    from fluxpilot.config.scenario import wind_start_caveat
    from fluxpilot.experiments.runs import (scenario_truths, training_tail_warning,
                                            unseen_plume_warning)
    from fluxpilot.model.footprint import build_footprint

    said: dict[str, list] = {}
    unseen: dict[int, str | None] = {}          # by scenario point: the cells share them
    for c in sweep.cells:
        tail = training_tail_warning(c.scenario) if c.trainable else None
        if tail:
            said.setdefault(tail, []).append(c)
        s = c.scenario
        if id(s) not in unseen:
            unseen[id(s)] = (unseen_plume_warning(s, build_footprint(s), scenario_truths(s))
                             if s.paper_world else None)
        if unseen[id(s)]:
            said.setdefault(unseen[id(s)], []).append(c)
        for name, cell in c.starts:
            caveat = wind_start_caveat(c.scenario, name, cell)
            if caveat:
                said.setdefault(f"evaluation.starts {name!r}: {caveat}; give the start as "
                                '"X,Y"', []).append(c)
    for words, cells in said.items():
        n = len(cells)
        which = (f"cell ({_describe_cell(cells[0])})" if n == 1 else
                 f"{n} cells (the first: {_describe_cell(cells[0])})")
        warn(args, f"{which}: {words}")


def _note_fixed_paths(records: dict) -> None:
    """Say of a policy that flew from its own first cell whatever the start (a fixed path:
    ``grid``, ``path:FILE``) that its columns per start are one path's flights, not starts
    (its records had named starts its flights never saw)."""
    fixed: dict[str, tuple] = {}
    for record in records.values():
        for name, ev in record.get("evaluation", {}).get("starts", {}).items():
            cell = ev.get("start_cell")
            if cell is not None and list(cell) != list(ev.get("start", cell)):
                fixed.setdefault(record.get("policy"), (tuple(cell), []))[1].append(name)
    for policy, (cell, names) in fixed.items():
        names = sorted(set(names))
        print(f"note: {policy} flies a fixed path from its own first cell {cell} whatever the "
              f"start: its columns for {', '.join(names)} are flights of that one path under "
              "other draws (start_cell in results.json)", file=sys.stderr)


def add_commands(sub, command) -> None:
    """Add the ``sweep`` subparser and its handler.

    Parameters
    ----------
    sub : argparse._SubParsersAction
        The subparsers of the ``fluxpilot`` parser.
    command : callable(name) -> decorator
        Registers a handler ``f(args) -> exit status`` under a command name.
    """
    p = sub.add_parser(
        "sweep", help="run many scenarios x agents x seeds (locally or on Dask), resumable",
        description="Every cell of the sweep file (a scenario point x an agent x a reward x a "
        "seed) is a training where the agent needs one and an evaluation from every start, "
        "written as a run folder under OUT/cells/ and one row of OUT/results.csv "
        "(results.json: the full evaluations). A rerun skips the cells already done. "
        "Exit status 1 when some cells failed.")
    p.add_argument("file", metavar="FILE.toml", nargs="?", default=None,
                   help="the sweep file (fluxpilot sweep --example prints one)")
    p.add_argument("--jobs", type=_positive_int, default=None, metavar="N",
                   help="local worker processes (default: one per CPU)")
    p.add_argument("--dask", metavar="ADDRESS", default=None,
                   help="run on an existing Dask cluster: the scheduler's address "
                   "(tcp://host:8786) or its scheduler file (needs pip install "
                   "'fluxpilot[dask]'; OUT must be on a filesystem the workers share)")
    p.add_argument("--out", metavar="DIR", default=None,
                   help="the sweep's folder (default sweeps/NAME); reused to resume")
    p.add_argument("--force", action="store_true",
                   help="recompute every cell and overwrite an existing --plot file")
    p.add_argument("--plot", metavar="FILE.png", default=None,
                   help="draw the final CRPS against each scenario axis, one line per policy "
                   "(.png, .pdf or .svg)")
    p.add_argument("--example", action="store_true",
                   help="print the built-in example sweep (wind, stability, noise, budget)")
    p.add_argument("--dry-run", action="store_true",
                   help="validate the file, --jobs and the form of --dask, and count the "
                   "cells to run; run nothing (and connect to no scheduler)")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    command("sweep")(cmd_sweep)
