"""Command line: ``fluxpilot <command> ...``.

Bad input (a file, a flag, a value) ends with a one-line message on stderr and exit status 2,
never a traceback; outputs are written atomically and never overwritten without ``--force``.
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import importlib
import json
import logging
import math
import os
import shlex
import signal
import sys
import warnings
from pathlib import Path
from typing import Callable

import numpy as np

from fluxpilot.cli.argtypes import decay as _decay
from fluxpilot.cli.argtypes import flux as _flux
from fluxpilot.cli.argtypes import flux_or_prior
from fluxpilot.cli.argtypes import positive_int as _positive_int
from fluxpilot.cli.argtypes import seed as _seed
from fluxpilot.errors import FluxpilotError, FluxpilotWarning
from fluxpilot.files import check_input_kept, finite_json
from fluxpilot.experiments.progress import working_note
from fluxpilot.experiments.signals import (StopRequest, Terminated, interrupts_recorded,
                                           stop_on_signals)

__all__ = ["console", "main"]

COMMANDS: dict[str, Callable[[argparse.Namespace], int]] = {}
COMMAND_MODULES = ("fluxpilot.cli.survey", "fluxpilot.cli.sweep")
"""Modules that add commands: each has ``add_commands(subparsers, command)``."""


def command(name: str):
    def deco(fn):
        COMMANDS[name] = fn
        return fn
    return deco


class _Parser(argparse.ArgumentParser):
    """argparse with exit status 2 and a one-line error (no usage block before it)."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {' '.join(str(message).split())} (see "
                     f"`{self.prog} --help`)\n")


def print_json(obj) -> None:
    """Print ``obj`` as one line of strict JSON (RFC 8259): NaN and infinities, which JSON
    cannot hold, become ``null``; numpy values become plain numbers and lists.

    Examples
    --------
    >>> print_json({"a": float("nan"), "b": [1.5, float("inf")], "c": np.float64(2)})
    {"a": null, "b": [1.5, null], "c": 2.0}
    """
    write_stdout(json.dumps(finite_json(obj), allow_nan=False, default=str) + "\n")


EVALUATION_BAR_DELAY_S = 3.0
"""Seconds an ``evaluate`` runs before its progress bar shows."""


def probability_text(p: float) -> str:
    """A probability in three decimals, or in two significant digits below 0.0005, where
    three decimals read 0.000 (a 200 x 200 grid's uniform prior is 2.5e-05 a cell).

    Examples
    --------
    >>> probability_text(0.91234), probability_text(2.5e-05), probability_text(0.0)
    ('0.912', '2.5e-05', '0.000')
    """
    p = float(p)
    return f"{p:.2g}" if 0 < abs(p) < 0.0005 else f"{p:.3f}"


def warn(args, message: str) -> None:
    """Print ``fluxpilot COMMAND: warning: MESSAGE`` on stderr and count it (``--strict``
    turns a command that warned into exit status 3)."""
    text = " ".join(str(message).split())
    args._warnings.append(text)
    print(f"fluxpilot {args.command}: warning: {text}", file=sys.stderr)


@contextlib.contextmanager
def finishing(args, out: str):
    """Print the summary of the output ``out`` written inside: a SIGINT or SIGTERM is only
    recorded, and said to have come after ``out`` was written (exit 0), as a training's is.
    One in the summary after the file was complete had exited 130, and a script's rerun was
    then refused by the file it had written. (One in the write itself still stops it: the
    atomic write leaves no file.)"""
    with stop_on_signals(StopRequest()) as late:
        yield
    if late:
        print(f"fluxpilot {args.command}: {late.name} arrived after {out} was written; it is "
              "complete", file=sys.stderr)


def _address_space_limit() -> int | None:
    """The process's address-space limit (``ulimit -v``) in bytes, or None where none is set
    (or it cannot be read)."""
    try:
        import resource

        soft = resource.getrlimit(resource.RLIMIT_AS)[0]
    except (ImportError, OSError, ValueError, AttributeError):
        return None
    return None if soft == resource.RLIM_INFINITY or soft < 0 else int(soft)


class _LogLine(logging.Handler):
    """A library's log record of WARNING or above as one stderr line with the command's
    prefix, ``fluxpilot CMD: matplotlib: message`` (matplotlib's "created a temporary cache
    directory" under an unwritable MPLCONFIGDIR or HOME had reached stderr bare, through
    logging's last-resort handler). Not one of the command's warnings: it says nothing of
    the results, so ``--strict`` and ``--json`` do not count it."""

    def __init__(self, prefix: str):
        super().__init__(logging.WARNING)
        self.prefix = prefix

    def emit(self, record: logging.LogRecord) -> None:
        text = " ".join(record.getMessage().split())
        print(f"{self.prefix}{record.name.split('.')[0]}: {text[:2000]}", file=sys.stderr)


@contextlib.contextmanager
def _library_log_lines(prefix: str, names: tuple[str, ...] = ("matplotlib",)):
    """Within the block, the WARNING records of the loggers ``names`` are :class:`_LogLine`
    lines (handlers of the caller's own, a notebook's logging, still get them too); the
    loggers are as they were after it."""
    handler = _LogLine(prefix)
    loggers = [logging.getLogger(n) for n in names]
    for logger in loggers:
        logger.addHandler(handler)
    try:
        yield
    finally:
        for logger in loggers:
            logger.removeHandler(handler)


def warnings_said(args) -> list[str]:
    """Every warning the command has printed, for its ``--json``: Python warnings caught so
    far (a library's, a registered reward's) are printed first, not only at the end, where
    the JSON would have missed them."""
    caught = getattr(args, "_caught", None)
    if caught is not None:
        said = args._caught_said
        for w in caught[args._caught_seen:]:
            # fluxpilot's own words need no category; a library's or a reward's show theirs
            text = (str(w.message) if issubclass(w.category, FluxpilotWarning)
                    else f"{w.message} ({w.category.__name__})")
            if text not in said and not _library_deprecation(w):
                said.add(text)
                warn(args, text)
        args._caught_seen = len(caught)
    return list(args._warnings)


def add_scenario(p: argparse.ArgumentParser, *, run: bool) -> None:
    """Add ``--scenario`` to ``p``; ``run``: the command also takes a run folder, whose own
    scenario is then the default (and the only one it accepts)."""
    p.add_argument("--scenario", metavar="FILE.toml|NAME", default=None,
                   help="scenario file overriding the built-in paper scenario, or a built-in "
                   "scenario by name (paper, survey; default: paper"
                   + (", or a run folder's own scenario, the only one a run accepts)" if run
                      else ")"))


def _format_table(field: np.ndarray, decimals: int = 1) -> str:
    """Field as text: rows are y (north at the top), columns x, values in ppm."""
    nx, ny = field.shape
    width = max(7, len(f"{field.max():.{decimals}f}") + 1)
    head = "y\\x " + "".join(f"{i:>{width}d}" for i in range(nx))
    lines = [head]
    for j in range(ny - 1, -1, -1):
        lines.append(f"{j:>3d} " + "".join(f"{field[i, j]:>{width}.{decimals}f}"
                                           for i in range(nx)))
    return "\n".join(lines)


def _shown_flux(scenario, flux) -> tuple[float, str]:
    """The flux (mg m^-2 s^-1) a concentration field is drawn for, and its words: ``"prior"``
    (evaluation fluxes drawn from the prior) shows the prior median."""
    if flux == "prior":
        m = scenario.prior.median
        return m, f"{m:g} mg m^-2 s^-1 (the prior median)"
    return float(flux), f"{float(flux):g} mg m^-2 s^-1"


PURE_GAS_PPM = 1e6
"""A mixing ratio cannot exceed 10^6 ppm: a plume above it is the point source's singularity."""


def flux_text(v: float, decimals: int, prior_median: float) -> str:
    """A flux-sized number (mg m^-2 s^-1, e.g. a CRPS) to the paper's ``decimals`` where the
    prior median is 100 or more, one more for each power of ten below that (a methane site's
    CRPS of 2.3e-4 had printed as 0.000, as if every policy were perfect), and in exponent
    form from 1e6 on (a runaway score had printed 136 digits); a smaller value keeps two
    significant digits (a precise sensor's CRPS of 6.4e-06 had printed as 0.000).

    Examples
    --------
    >>> flux_text(1.7604, 3, 100.0), flux_text(2.27e-4, 3, 0.5), flux_text(2.2e135, 3, 0.5)
    ('1.760', '0.000227', '2.2e+135')
    >>> flux_text(6.436e-06, 3, 100.0), flux_text(0.0, 3, 100.0)
    ('0.0000064', '0.000')
    """
    if not math.isfinite(v) or abs(v) >= 1e6:
        return f"{v:.4g}"
    extra = max(0, 2 - math.floor(math.log10(prior_median))) if prior_median > 0 else 0
    digits = decimals + extra
    if v != 0:
        digits = min(15, max(digits, 1 - math.floor(math.log10(abs(v)))))
    return f"{v:.{digits}f}"


def warn_unphysical(args, scenario, footprint, flux: float) -> None:
    """Warn where the noise-free plume at ``flux`` (mg m^-2 s^-1) exceeds pure gas somewhere:
    close to a source at the flight altitude the point-source plume diverges, and every
    number computed there (a field, a near-perfect score) is the singularity's."""
    k = footprint.of(0)
    i, j = np.unravel_index(int(np.argmax(k)), k.shape)
    peak = scenario.weather.background_ppm + float(k[i, j]) * float(flux)
    if peak > PURE_GAS_PPM:
        warn(args, f"the plume reaches {peak:.3g} ppm in cell ({i}, {j}) at a flux of "
             f"{float(flux):g} mg m^-2 s^-1, above pure gas (1e6 ppm): the point-source plume "
             "diverges at a source this close to a cell centre at the flight altitude (raise "
             "grid.altitude_m or source.z_m, or move the source); numbers there are not "
             "physical")


@command("field")
def cmd_field(args) -> int:
    from fluxpilot.config.toml import load_scenario
    from fluxpilot.model.footprint import build_footprint
    from fluxpilot.model.grid import source_cell

    scenario = load_scenario(args.scenario)
    check_plot(args)
    flux, at = _shown_flux(scenario, scenario.evaluation.flux if args.flux is None
                           else args.flux)
    footprint = build_footprint(scenario)
    field = footprint.field(flux)
    warn_unphysical(args, scenario, footprint, flux)
    if args.plot:
        from fluxpilot.viz.figures import field_figure, save_figure
        save_figure(field_figure(scenario, flux, footprint=footprint), args.plot,
                    force=args.force)
    if args.json:
        print_json({"flux": flux, "field_ppm": field, "scenario": scenario.name,
                    "warnings": warnings_said(args)})
    else:
        i, j = np.unravel_index(field.argmax(), field.shape)
        g = scenario.grid
        print(f"scenario {scenario.name}: noise-free {scenario.gas.name} concentration [ppm] at "
              f"z = {g.altitude_m:g} m for a source flux of {at}")
        print(f"cells of {g.cell_size_m:g} m; cell (x, y) is centred at ((x+0.5), (y+0.5)) x "
              f"{g.cell_size_m:g} m; source in cell {source_cell(scenario)}")
        d = scenario.sensor.display_decimals
        print(_format_table(field, d))
        print(f"peak {field[i, j]:.{d}f} ppm in cell ({i}, {j}); background "
              f"{scenario.weather.background_ppm:g} ppm; observation noise sd "
              f"{scenario.sensor.observation_sd_ppm:.3g} ppm")
        if args.plot:
            print(f"wrote {args.plot}")
    return 0


@command("scenario")
def cmd_scenario(args) -> int:
    from fluxpilot.config.toml import load_scenario, scenario_to_dict, scenario_to_toml

    if args.list:
        from fluxpilot.config.scenario import BUILTIN

        if args.scenario is not None:   # it would be ignored
            raise FluxpilotError("--list prints the built-in scenarios; --scenario prints one "
                                 "resolved: give one of them")

        if args.json:
            print_json({name: scenario_to_dict(s) for name, s in BUILTIN.items()})
            return 0
        for name, s in BUILTIN.items():
            where = ("known source" if s.source.known else
                     f"source at an unknown cell of {len(s.candidate_cells)}")
            print(f"{name:8} {where}; weather {'varies per flight' if s.weather.varies else 'steady'}; "
                  f"{s.flight.observations} observations of {s.grid.nx} x {s.grid.ny} cells")
        return 0
    scenario = load_scenario(args.scenario)
    if args.json:
        print_json(scenario_to_dict(scenario))
    else:
        write_stdout(scenario_to_toml(scenario))
    return 0


def check_plot(args, *, replace: bool | None = None) -> None:
    """Refuse a ``--plot`` path before any work: its extension must name PNG, PDF or SVG and
    its folder must take the file (an existing one only with ``--force``, or ``replace``)."""
    if getattr(args, "force", False) and not getattr(args, "plot", None):
        # field, policy and infer write nothing else: --force alone would do nothing (a
        # sweep, whose --force recomputes its cells, calls this only with a --plot)
        raise FluxpilotError("--force overwrites the --plot file; give --plot FILE with it")
    if getattr(args, "plot", None):
        from fluxpilot.files import check_writable
        from fluxpilot.viz.figures import figure_format

        figure_format(args.plot)
        check_not_an_input(args, args.plot)
        check_writable(args.plot, force=args.force if replace is None else replace)


_INPUTS = (("scenario", "its --scenario"), ("log", "its log"), ("log_map", "its --log-map"))
"""The attributes of a command's arguments that name a file it reads, with their words."""


def check_not_an_input(args, out) -> None:
    """Refuse an output ``out`` that is a file the command reads: its ``--scenario``, its
    log, its ``--log-map``, the file of a ``path:FILE`` policy, or a file of the run folder
    it flies. ``--force`` would replace the input with the output (a trained run's
    scenario.toml had become a plan, and the run could no longer be loaded)."""
    if not out or out == "-" or not os.path.lexists(out):
        return          # a new name replaces nothing
    inputs = [(getattr(args, key, None), words) for key, words in _INPUTS]
    policy = getattr(args, "policy", None)
    if isinstance(policy, str) and policy.startswith("path:"):
        inputs.append((policy[5:], "its policy's path file"))
    elif isinstance(policy, str) and os.path.isfile(os.path.join(policy, "run.json")):
        # a run folder (a folder of a baseline's name without run.json flies the baseline)
        inside = Path(out).resolve().parent
        if inside == Path(policy).resolve():
            raise FluxpilotError(f"{out}: is in the run folder {policy} this command flies: "
                                 "--force would replace one of its files; choose another name")
    for given, words in inputs:
        if (isinstance(given, (str, os.PathLike)) and os.path.isfile(given)
                and os.path.samefile(given, out)):
            raise FluxpilotError(f"{out}: is this command's input ({words}): --force would "
                                 "replace it; choose another name")


def _format_path(path) -> str:
    return " ".join(f"({x},{y})" for x, y in path)


def resolve_policy_arg(spec: str, scenario_file: str | None):
    """The policy a POLICY argument names, on ``--scenario`` (or the run's own scenario)."""
    from fluxpilot.config.toml import load_scenario
    from fluxpilot.experiments.policies import resolve_policy

    from fluxpilot.experiments.budget import require_policy_memory

    scenario = None if scenario_file is None else load_scenario(scenario_file)
    if scenario is not None:
        require_policy_memory(spec, scenario)
    return resolve_policy(spec, scenario)


def action_names(cells) -> list[str]:
    """Name of the action between consecutive cells: a move, or ``transit`` to a far cell."""
    from fluxpilot.model.grid import ACTIONS, DX, DY

    names = []
    for (x0, y0), (x1, y1) in zip(cells[:-1], cells[1:]):
        d = (x1 - x0, y1 - y0)
        names.append(next((ACTIONS[a] for a in range(5) if (DX[a], DY[a]) == d), "transit"))
    return names


def policy_path(resolved, start, seed: int = 0) -> list[tuple[int, int]]:
    """Cells of one flight of the policy from ``start`` at the scenario's evaluation flux."""
    return policy_flight(resolved, start, seed).cells


def policy_flight(resolved, start, seed: int = 0):
    """One flight of the policy from ``start`` at the scenario's evaluation flux, with the
    world it drew (:class:`~fluxpilot.experiments.evaluation.SimulatedFlight`)."""
    from fluxpilot.env.dynamics import SamplingDynamics
    from fluxpilot.experiments.evaluation import fly_one

    dyn = SamplingDynamics(resolved.scenario, reward=None, footprint=resolved.footprint)
    return fly_one(resolved.policy, dyn, start, flux=resolved.scenario.evaluation.flux,
                   rng=np.random.default_rng(seed))


READINGS_FLIGHTS = 256
"""Flights :func:`readings_note` flies to tell whether a policy's path depends on its
readings. A neural agent's may differ on a few flights in ten, so a handful would often miss
it; 256 flights of one batch cost about as much as a few single ones."""


def readings_note(resolved, start, flight, seed: int) -> str | None:
    """Where every flight's world is the same (the paper's; a steady wind over the source
    ``evaluation.source_cells`` fixes): the line that says the
    path shown is one flight's, where the policy draws its moves at random, or where a
    deterministic policy that acts on its readings (a neural agent) flies another path on
    other readings; None where
    :data:`READINGS_FLIGHTS` flights with other readings (seed + 1) all fly the path shown (a
    Q-table, a fixed path), or where each flight draws its world (:func:`drawn_world` says it
    there)."""
    from fluxpilot.env.dynamics import SamplingDynamics
    from fluxpilot.experiments.evaluation import fly_paths

    policy = resolved.policy
    if evaluation_draws(resolved.scenario) is not None:
        return None
    if not policy.deterministic:
        return (f"one flight, its moves drawn with seed {seed}: the policy draws its moves at "
                "random, so another flight flies another path (`fluxpilot evaluate` flies "
                "many)")
    if getattr(policy, "cell_and_time_only", False):
        return None
    dyn = SamplingDynamics(resolved.scenario, reward=None, footprint=resolved.footprint)
    paths = fly_paths(policy, dyn, start, READINGS_FLIGHTS,
                      flux=resolved.scenario.evaluation.flux,
                      rng=np.random.default_rng(seed + 1))
    if (paths == np.asarray(flight.cells)[None]).all():
        return None
    return (f"one flight, its readings drawn with seed {seed}: the policy acts on its readings, "
            "so another flight flies another path (`fluxpilot evaluate` flies many); in the "
            "field, ask `fluxpilot next` after each waypoint")


def world_words(scenario, flight) -> str:
    """The world one flight drew, in words: its wind (the first and the last observation's
    direction where it drifts), its stability class where the scenario's varies, and its
    source's cell where that is unknown."""
    from fluxpilot.config.distributions import Distribution
    from fluxpilot.config.stability import STABILITY_LETTERS

    d = flight.wind_direction_deg
    wind = (f"a wind of {flight.wind_speed_m_s[0]:.3g} m/s from {d[0]:.1f} degrees" if
            np.ptp(d) == 0 else f"a wind of {flight.wind_speed_m_s[0]:.3g} m/s from "
            f"{d[0]:.1f} degrees at the first observation to {d[-1]:.1f} at the last")
    if flight.stability is not None and isinstance(scenario.weather.stability, Distribution):
        wind += f" in stability class {STABILITY_LETTERS[int(flight.stability)]}"
    where = ("" if scenario.source.known else f", the source in cell {tuple(flight.source)}"
             + (" (evaluation.source_cells)" if scenario.evaluation.source_cells else ""))
    return wind + where


def evaluation_draws(scenario) -> str | None:
    """What each evaluation flight of a scenario (``policy``, ``plan``, ``simulate``,
    ``evaluate``) draws anew, in words: "weather", "source" or "weather and source"; None
    where every one flies the same world (the paper's, or a steady wind over a source
    ``evaluation.source_cells`` fixes)."""
    return scenario.drawn_words(evaluation=True)


def drawn_parts(scenario) -> str:
    """What a survey scenario draws for each flight, in words: "weather", "source" or
    "weather and source" (a steady wind over a source at an unknown cell draws the source
    only)."""
    return scenario.drawn_per_flight or "weather"


def drawn_world(scenario, policy, flight, seed: int) -> str | None:
    """Where a scenario draws each flight's world (a survey: weather, source): the line
    that says which world one flight of it drew, and that its path is one sample; None
    where every flight's world is the same (:func:`evaluation_draws`), and for a policy that
    acts on the cell and time only (a fixed path, a Q-table), whose path is every flight's."""
    drawn = evaluation_draws(scenario)
    if drawn is None or getattr(policy, "cell_and_time_only", False):
        return None     # readings_note says whether the readings change the path
    return (f"one flight in a world drawn with seed {seed} ({world_words(scenario, flight)}): "
            "the scenario "
            f"draws each flight's {drawn}, and a policy that acts on its readings flies another "
            "path in another world; in the field, ask `fluxpilot next` after each waypoint")


def _world_json(flight) -> dict:
    """The drawn world of one flight, for ``--json``."""
    from fluxpilot.config.stability import STABILITY_LETTERS

    return {"source_cell": list(flight.source), "flux": flight.flux,
            "wind_speed_m_s": float(flight.wind_speed_m_s[0]),
            "wind_direction_deg": [float(v) for v in flight.wind_direction_deg],
            "stability": (None if flight.stability is None
                          else STABILITY_LETTERS[int(flight.stability)])}


def training_json(run, info: dict, agent: str, *, trained: bool, warnings: list,
                  scenario) -> dict:
    """``train --json``'s object from a run's record (``run.json``'s content): the same keys
    for every agent, and for a folder whose training was already complete (``trained``
    false) as for one trained now; ``scenario`` the run's, whose name it gives."""
    config = info.get("config") if isinstance(info.get("config"), dict) else {}
    out = {"run": str(run), "agent": agent, "status": info.get("status"), "trained": trained,
           "scenario": scenario.name, "seed": config.get("seed"),
           "reward": info.get("reward"), "episodes": info.get("episodes_done"),
           "wall_time_s": info.get("wall_time_s"), "episodes_per_s": info.get("episodes_per_s"),
           "peak_rss_mb": info.get("peak_rss_mb"), "greedy_paths": info.get("greedy_paths")}
    if agent != "qlearning":
        versions = info.get("versions") or {}
        out.update(torch=versions.get("torch"), torch_threads=versions.get("torch_threads"))
    out["warnings"] = warnings
    return out


def start_name(args, scenario) -> str | None:
    """``--start``'s name where it names one of the scenario's starts (``upwind``), else
    None (a cell given as X,Y): the ``start_name`` of every command's JSON."""
    name = str(args.start).strip()      # as resolve_start reads it
    return name if name in scenario.starts else None


def named_start(args, scenario) -> tuple[int, int]:
    """``--start`` as a cell (:func:`~fluxpilot.config.scenario.resolve_start`), with a
    warning where a start named after the wind was placed for a central direction that the
    flights' winds do not have (:func:`~fluxpilot.config.scenario.wind_start_caveat`)."""
    from fluxpilot.config.scenario import resolve_start, wind_start_caveat
    from fluxpilot.errors import ScenarioError

    try:
        start = resolve_start(scenario, args.start)
    except ScenarioError as exc:
        raise ScenarioError("--start", exc.value, exc.allowed) from None
    name = str(args.start).strip()
    caveat = wind_start_caveat(scenario, name, start)
    if caveat:
        warn(args, f"--start {name}: {caveat}; give the start as X,Y")
    return start


def first_cell(policy, start) -> tuple[int, int]:
    """The cell a policy's flights from ``start`` begin in: ``start``, or a fixed path's own
    first cell (``grid``, ``path:FILE``)."""
    from fluxpilot.agents.base import first_cells

    first = first_cells(policy, np.array([start], dtype=np.int64))[0]
    return int(first[0]), int(first[1])


def start_words(name: str, start, first) -> str:
    """The start as an output names it: ``upwind (0, 9)``; or, where the flight began in
    another cell ``first`` (a policy that flies a fixed path from its own first cell:
    ``grid``, ``path:FILE``), that cell, and that ``--start`` did not apply (the label would
    otherwise name a cell the flight never saw). JSON outputs give it as ``start_cell``
    beside the ``start`` asked for.
    """
    first = (int(first[0]), int(first[1]))
    if first == (int(start[0]), int(start[1])):
        return f"{name} {start}"
    return f"its own first cell {first} (a fixed path: --start {name} does not apply)"


def _warn_off_plume(args, resolved, cells, where: str) -> None:
    """Warn when a path's observations together do not see the plume: at the prior median
    flux, their expected signals over the observation noise sd, added in quadrature (what a
    flight's information adds up to), stay below 1; where even the grid's strongest cell,
    observed throughout, stays below 1, no start or policy can, and the warning says so."""
    from fluxpilot.experiments.runs import strongest_signal

    s = resolved.scenario
    c = np.asarray(cells, dtype=np.int64).reshape(-1, 2)
    if c.size == 0 or resolved.footprint is None:  # a survey: one plume per flight
        return
    sd = s.sensor.observation_sd_ppm
    snr = resolved.footprint.at(c[:, 0], c[:, 1]) * s.prior.median / sd
    together = float(np.sqrt(np.sum(snr**2)))
    if together >= 1.0:
        return
    # the policy's own name, as policy, evaluate and next print it: the run's legend title
    # (r = -CRPS) named a Q-learning run and a PPO run on one reward alike
    name = resolved.policy.name
    best = strongest_signal(s, resolved.footprint, len(c))

    def short(v: float) -> str:      # below 1, never printed as 1
        return min(f"{v:.2g}", "0.99", key=float)
    remedy = ("choose another start or policy" if best >= 1.0 else
              f"no path can: {len(c)} observations at the grid's strongest cell would reach "
              f"{short(best)} (a quieter sensor, longer observations or a lighter wind would "
              "see more)")
    warn(args, f"the path of {name} {where} never reaches the plume: at the prior median "
         f"flux ({s.prior.median:g} mg m^-2 s^-1) its observations' expected signals, added "
         f"in quadrature, reach {short(together)} of the noise sd ({sd:.3g} ppm), so its "
         f"flights constrain the flux little, if at all; {remedy}")


def _train_config(args, base=None):
    from dataclasses import replace

    from fluxpilot.agents.qlearning import QLearningConfig

    given = {k: v for k, v in dict(reward=args.reward, episodes=args.episodes, batch=args.batch,
                                   seed=args.seed, epsilon_decay=args.epsilon_decay).items()
             if v is not None}
    if base is None:
        return QLearningConfig(**given)
    for key, value in given.items():
        if key != "episodes" and getattr(base, key) != value:
            raise FluxpilotError(f"--{key.replace('_', '-')} {value} differs from the run being "
                                 f"resumed ({getattr(base, key)}); leave it out to resume")
    return replace(base, **given)


def check_train_args(args, default_out: str) -> None:
    """The checks every ``train`` shares, whatever the agent: --resume against --force and
    --scenario, a reward by name (required unless resuming), and the run folder, which
    defaults to ``default_out`` formatted with the reward and seed."""
    from fluxpilot.env.rewards import REWARDS, get_reward

    if args.resume and args.force:
        raise FluxpilotError("--resume and --force exclude each other")
    if args.reward is not None:
        get_reward(args.reward)
    elif not args.resume:
        raise FluxpilotError("--reward is required (" + ", ".join(REWARDS) + ")")
    if args.out is None:
        if args.resume:
            raise FluxpilotError("--resume needs --out RUN_FOLDER")
        args.out = default_out.format(reward=args.reward,
                                      seed=0 if args.seed is None else args.seed)
    if args.out == "-":
        raise FluxpilotError("--out -: a run folder cannot go to standard output; give a "
                             "folder path")
    if args.resume and args.scenario is not None:
        raise FluxpilotError("--scenario cannot change on --resume; the run's own "
                             "scenario.toml is used")
    if args.force:
        check_input_kept(args.scenario, args.out, ("scenario.toml",), doing="train --force")


@command("train")
def cmd_train(args) -> int:
    from pathlib import Path

    from fluxpilot.agents.qlearning import TrainingInterrupted
    from fluxpilot.config.toml import load_scenario
    from fluxpilot.experiments.budget import require_memory, training_bytes
    from fluxpilot.experiments.progress import (FIRST_BATCH_NOTE, Progress, format_duration,
                                                format_rate)
    from fluxpilot.experiments.runs import RunFolder, open_training, run_training

    if args.agent in ("ppo", "dqn"):
        from fluxpilot.cli.neural import cmd_train_neural
        return cmd_train_neural(args)
    from fluxpilot.cli.neural import NEURAL_FLAGS, PPO_FLAGS
    for flag in NEURAL_FLAGS:
        if getattr(args, flag, None) is not None:
            which = "--agent ppo" if flag in PPO_FLAGS else "--agent ppo or dqn"
            raise FluxpilotError(f"--{flag.replace('_', '-')} is a flag of the neural agents; "
                                 f"give {which}")
    check_train_args(args, "runs/{reward}-seed{seed}")
    scenario = config = None
    if not args.resume:
        scenario = load_scenario(args.scenario)
        config = _train_config(args)
        require_memory(training_bytes(scenario, config.episodes, config.batch),
                       f"training {config.episodes:,} episodes, {config.batch:,} flights"
                       f"{_of_members(scenario)} a batch, on a "
                       f"{scenario.grid.nx} x {scenario.grid.ny} grid with "
                       f"{scenario.flight.observations} observations per flight")
        from fluxpilot.env.dynamics import SamplingDynamics

        dyn = SamplingDynamics(scenario, config.reward)   # refuse a reward or world now, not
        # after the folder has been prepared (or, with --force, a finished run there removed)
        from fluxpilot.experiments.runs import training_warnings
        for w in training_warnings(scenario, dyn.footprint):
            warn(args, w)
        if not scenario.paper_world:
            warn(args, f"the scenario draws each flight's {drawn_parts(scenario)}, which a "
                 "Q-table over "
                 "(cell, time) does not see: it learns one path for every flight (`fluxpilot "
                 "train --agent ppo` sees them)")
    folder = RunFolder(args.out)
    command_line = args._command_line
    # SIGINT/SIGTERM from here on only ask the training to stop after its current batch
    with stop_on_signals(StopRequest()) as stop, folder.lock():
        stop.cancel_if_set()     # a stop while the lock was awaited: --force removes nothing
        start = open_training(folder, scenario=scenario, config=config, resume=args.resume,
                              force=args.force, merge=lambda base: _train_config(args, base))
        if start.note:
            print(start.note, file=sys.stderr if args.json or not start.complete else sys.stdout)
        if start.complete:
            if args.json:
                from fluxpilot.files import read_json

                print_json(training_json(folder.path, read_json(folder.file("run.json")),
                                         "qlearning", trained=False,
                                         warnings=warnings_said(args), scenario=start.scenario))
            return 0
        scenario, config, state = start.scenario, start.config, start.state
        if args.resume:
            require_memory(training_bytes(scenario, config.episodes, config.batch),
                           f"training {config.episodes:,} episodes")
        done0 = 0 if state is None else state.episodes_done
        bar = Progress(config.episodes, desc=f"train {config.reward}", unit="ep", start=done0,
                       enabled=not args.quiet, waiting=FIRST_BATCH_NOTE)
        try:
            state, info = run_training(folder, scenario, config, state, progress=bar,
                                       checkpoint_every=args.checkpoint_every,
                                       command=command_line, run_id=start.run_id, stop=stop)
        except TrainingInterrupted as exc:
            why = f"stopped by {stop.name}" if stop else "interrupted"
            n = exc.state.episodes_done
            print(f"fluxpilot train: {why} after {n:,} episode{'' if n == 1 else 's'}; "
                  f"checkpoint saved. Continue with: fluxpilot train --resume --out "
                  f"{folder.path}", file=sys.stderr)
            return stop.exit_status or 130
        finally:
            bar.close()     # where the training failed before taking it: no note after
        # the summary too is printed with the signals deferred: an interrupt now must not
        # report a complete training as interrupted
        paths = info["greedy_paths"]
        eps_s = info["episodes_per_s"] or 0.0
        if getattr(args, "json", False):
            print_json(training_json(folder.path, info, "qlearning", trained=True,
                                     warnings=warnings_said(args), scenario=scenario))
        else:
            n = state.episodes_done
            print(f"trained {config.reward!r}: {n:,} episode{'' if n == 1 else 's'} in "
                  f"{format_duration(state.wall_time_s)} ({format_rate(eps_s)} episodes/s, "
                  "measured); "
                  f"peak memory {info['peak_rss_mb']:.0f} MiB -> {Path(folder.path)}")
            for name, cells in paths.items():
                print(f"  greedy path from {name:>9} {tuple(cells[0])}: "
                      + _format_path(cells[1:]))
        if stop:
            print(f"fluxpilot train: {stop.name} arrived after the training had finished; "
                  f"{folder.path} is complete", file=sys.stderr)
    return 0


@command("policy")
def cmd_policy(args) -> int:
    resolved = resolve_policy_arg(args.policy, args.scenario)
    s, policy = resolved.scenario, resolved.policy
    start = named_start(args, s)
    with working_note(f"fluxpilot {args.command}"):
        flight = policy_flight(resolved, start, args.seed)
    cells = flight.cells
    world = drawn_world(s, policy, flight, args.seed)
    varies = readings_note(resolved, start, flight, args.seed)
    actions = action_names(cells)
    what = ("path" if policy.deterministic and world is None and varies is None
            else "one sampled path")
    check_plot(args)
    where = start_words(args.start, start, cells[0])
    _warn_off_plume(args, resolved, cells, f"from {where}")
    if args.plot:
        from fluxpilot.viz.figures import path_figure, plain, save_figure
        title = resolved.run.title if resolved.run is not None else policy.name
        label = f"{args.start} {start}" if where.startswith(args.start) else "fixed path"
        if resolved.footprint is None:
            # no one field for every flight: the field of the world this flight drew
            fig = path_figure(flight.world(s), {label: cells}, flux=flight.flux,
                              title=f"{what} of {plain(title)} in one drawn world")
        else:
            fig = path_figure(s, {label: cells}, title=f"{what} of {plain(title)}",
                              footprint=resolved.footprint)
        save_figure(fig, args.plot, force=args.force)
    if args.json:
        out = {"policy": policy.name, "scenario": s.name, "seed": args.seed,
               "start": list(start), "start_name": start_name(args, s),
               "start_cell": list(cells[0]),
               "deterministic": policy.deterministic,
               "same_path_every_flight": what == "path", "path": [list(c) for c in cells],
               "actions": actions}
        if resolved.run is not None:
            out.update(run=str(resolved.run.path), agent=resolved.run.agent,
                       reward=getattr(resolved.run.config, "reward", None))
        if world is not None:
            out["world"] = _world_json(flight)
        out["plot"] = args.plot
        out["warnings"] = warnings_said(args)
        print_json(out)
        return 0
    print(f"{what} of {policy.name} from {where}:")
    for line in (world, varies):
        if line is not None:
            print(f"  {line}")
    if resolved.footprint is None:
        # no one concentration field: the weather or the source differ between flights
        print(f"  obs  0: cell {cells[0]}")
        for t, (a, c) in enumerate(zip(actions, cells[1:]), start=1):
            print(f"  obs {t:2d}: {a:>7} -> cell {c}")
    else:
        flux, at = _shown_flux(s, s.evaluation.flux)
        field = resolved.footprint.field(flux)
        d = s.sensor.display_decimals
        w = max(7, len(f"{field.max():.{d}f}"))
        print(f"  obs  0: cell {cells[0]}  {field[cells[0]]:{w}.{d}f} ppm at {at}")
        for t, (a, c) in enumerate(zip(actions, cells[1:]), start=1):
            print(f"  obs {t:2d}: {a:>7} -> cell {c}  {field[c]:{w}.{d}f} ppm")
    if args.plot:
        print(f"wrote {args.plot}")
    return 0


def _library_deprecation(w: warnings.WarningMessage) -> bool:
    """Whether a caught warning is one library's deprecation of another's use of it (e.g.
    pyparsing's of matplotlib 3.8's calls): nothing the user can act on, and under
    ``--strict`` no reason to fail a command whose numbers it does not touch."""
    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    return (issubclass(w.category, (DeprecationWarning, PendingDeprecationWarning))
            and not os.path.abspath(str(w.filename)).startswith(here + os.sep))


def _of_members(scenario) -> str:
    """The words ``of M members`` for flights that carry an ensemble (none over a source
    at an unknown cell)."""
    from fluxpilot.experiments.budget import ensemble_members

    m = ensemble_members(scenario)
    return f" of {m:,} members" if m else ""


def _table_values(name: str, resolved, scenario) -> int:
    """The float64 entries of the (cell, time) table a policy holds: optimal's values
    (nx ny T), a Q-learning run's table or another registered table policy's (taken as large
    as a Q-table, nx ny T 5); 0 for a policy without one."""
    from fluxpilot.agents import POLICIES

    g, T = scenario.grid, scenario.flight.observations
    if name == "optimal":
        return g.nx * g.ny * T
    if name in POLICIES:
        holds = POLICIES[name].holds_table
    else:
        holds = resolved.run is not None and resolved.run.agent == "qlearning"
    return g.nx * g.ny * T * 5 if holds else 0


@command("evaluate")
def cmd_evaluate(args) -> int:
    from fluxpilot.env.dynamics import SamplingDynamics
    from fluxpilot.experiments.budget import evaluation_batch, evaluation_bytes, require_memory
    from fluxpilot.experiments.evaluation import evaluate
    from fluxpilot.experiments.progress import FIRST_BATCH_NOTE, Progress, ReportingPolicy
    from fluxpilot.experiments.runs import unseen_plume_warning

    resolved = resolve_policy_arg(args.policy, args.scenario)
    s = resolved.scenario
    start = named_start(args, s)
    name = start_name(args, s)
    flights = s.evaluation.flights if args.flights is None else args.flights
    from fluxpilot.config.scenario import Evaluation
    from fluxpilot.config.validation import field_range

    most = field_range(Evaluation, "flights").hi
    if flights > most:    # one ceiling, given here or as the scenario's evaluation.flights
        raise FluxpilotError(f"--flights {flights:,} is more than the {int(most):,} flights "
                             "an evaluation flies (evaluation.flights allows as many): "
                             "split it into evaluations of other --seed values")
    flux = s.evaluation.flux if args.flux is None else args.flux
    g, T = s.grid, s.flight.observations
    table = _table_values(args.policy, resolved, s)
    survey = "" if s.paper_world else " (each with its plume kernel and belief)"
    require_memory(evaluation_bytes(s, flights, table_values=table),
                   f"evaluating {flights:,} flights{_of_members(s)}{survey} on a {g.nx} x "
                   f"{g.ny} grid of {T:,} observations"
                   + (" with the policy's table of cells and steps" if table else ""))
    dyn = SamplingDynamics(s, reward=None, footprint=resolved.footprint)
    if dyn.footprint is not None:        # the paper's world: one footprint, known before
        warn_unphysical(args, s, dyn.footprint, s.prior.median if flux == "prior" else flux)
    unseen = unseen_plume_warning(s, dyn.footprint, () if flux == "prior" else (flux,))
    if unseen:
        warn(args, unseen)
    batch = evaluation_batch(s)
    policy, steps = resolved.policy, -(-flights // batch) * (dyn.horizon - 1)
    first = first_cell(policy, start)
    where = start_words(args.start, start, first)
    # a bar on stderr once the work has run EVALUATION_BAR_DELAY_S: how long it takes
    # depends on the policy (a planner), the belief and --exact, not on the counts alone
    bar = Progress(steps, desc="evaluate", unit="steps", enabled=not args.quiet,
                   delay=EVALUATION_BAR_DELAY_S, waiting=FIRST_BATCH_NOTE)
    try:
        res = evaluate(ReportingPolicy(policy, bar), dyn, start, flights=flights, flux=flux,
                       rng=np.random.default_rng(args.seed), start_name=name,
                       exact=args.exact, batch=batch)   # evaluation.source_cells: the truth
    finally:
        bar.close()        # an interrupt's message then begins its own line
    for w in res.warnings():
        warn(args, w)
    if args.exact and dyn.exact_belief:
        print(f"fluxpilot evaluate: note: --exact compares an ensemble with the exact "
              f"posterior; scenario {s.name!r} (a source at an unknown cell) has no ensemble: "
              "its belief is the exact posterior", file=sys.stderr)
    if args.json:
        # every warning printed, the command's own (a plume above pure gas) as the evaluation's
        print_json({**res.to_dict(), "start_cell": list(first), "seed": args.seed,
                    "warnings": warnings_said(args)})
        return 0
    c = res.crps_summary
    truth = ("drawn from the prior" if flux == "prior" else f"{flux:g} mg m^-2 s^-1")
    print(f"policy {res.policy} from {where}: {flights} flight{'' if flights == 1 else 's'}, "
          "true flux "
          f"{truth}, scenario {s.name}")

    def fx(v: float, decimals: int = 3) -> str:
        return flux_text(v, decimals, s.prior.median)
    print(f"  final CRPS  {fx(c['mean'])} +- {fx(c['sem'])} (sem)  std {fx(c['std'])} "
          "mg m^-2 s^-1")
    print(f"  final RMSE  {fx(float(res.final_rmse.mean()))} mg m^-2 s^-1 "
          f"({'posterior' if dyn.exact_belief else 'ensemble members'} vs truth)")
    if res.exact_crps is not None:
        e = res.summary("exact_crps")
        print(f"  exact posterior CRPS  {fx(e['mean'])} +- {fx(e['sem'])} "
              f"(sem) mg m^-2 s^-1; ES-MDA / exact = {c['mean'] / e['mean']:.3f}")
    if not s.source.known:
        for m, label in (("p_true_cell", "P(true cell)"), ("map_correct", "MAP cell right"),
                         ("location_error_m", "location error m"),
                         ("coverage_90", "90% interval covers")):
            v = res.summary(m)
            shown = probability_text if m == "p_true_cell" else "{:.3f}".format
            print(f"  {label:20} {shown(v['mean'])} +- {shown(v['sem'])} (sem)")
    print("  mean CRPS after each observation:")
    print("    " + " ".join(fx(float(v), 2) for v in res.crps_by_step))
    if res.path is not None:
        print(f"  path: {_format_path(res.path)}")
    elif not policy.deterministic:
        print("  path: drawn at random for every flight (the policy draws its moves)")
    elif res.commonest_flights > 1:
        # 1,999 of 2,000 flights on one path had been "different for every flight"
        print(f"  path: not the same for every flight; the commonest, flown by "
              f"{res.commonest_flights:,} of {res.flights:,}: "
              f"{_format_path(res.commonest_path)}")
    else:
        print("  path: different for every flight")
    return 0


def report_stopped(stop, what: str, out, force: bool = False) -> int:
    """A study stopped before its report: say so and how to continue; the exit status."""
    if what == "during start":      # before the folder was touched
        print(f"fluxpilot reproduce: {'stopped by ' + stop.name if stop else 'interrupted'} "
              f"before it changed anything: {out} is as it was", file=sys.stderr)
        return stop.exit_status or 130
    again = "it again without --force" if force else "the same command again"
    print(f"fluxpilot reproduce: {'stopped by ' + stop.name if stop else 'interrupted'} "
          f"{what}; no report was written. Run {again} to continue: the "
          f"finished trainings in {out}/runs are kept", file=sys.stderr)
    return stop.exit_status or 130


def report_written(args, data: dict, out, what: str) -> bool:
    """With --json print a study's results and return True; else say where its report went
    and how long it took (the caller prints its summary)."""
    from fluxpilot.experiments.progress import format_duration

    if args.json:
        print_json({"report": str(out / "report.md"), "timings_s": data["timings_s"],
                    "settings": data["settings"], "rows": data["rows"],
                    "warnings": warnings_said(args)})
        return True
    total = data["timings_s"]["total"]
    print(f"{what} written to {out}/report.md in {format_duration(total)} ({total:.0f} s)")
    if data["settings"].get("quick"):     # as the report says: these are not its figures
        print("quick mode: small budgets for a first look; the numbers below are not the "
              "full study's (run it without --quick)")
    return False


@command("reproduce")
def cmd_reproduce(args) -> int:
    from pathlib import Path

    from fluxpilot.agents.qlearning import QLearningConfig, TrainingInterrupted
    from fluxpilot.experiments.signals import StopRequest
    from fluxpilot.experiments.vanhove2023 import (ReproduceSettings, ReproductionStopped,
                                                   reproduce)

    if args.study == "survey":
        from fluxpilot.cli.neural import cmd_reproduce_survey
        return cmd_reproduce_survey(args)
    if args.out == "-":
        raise FluxpilotError("--out -: a report folder cannot go to standard output; give a "
                             "folder path")
    settings = (ReproduceSettings.quick(args.seed) if args.quick
                else ReproduceSettings(QLearningConfig(seed=args.seed)))
    out = Path("reproduction" if args.out is None else args.out)
    stop = StopRequest()
    try:
        data = reproduce(out, settings=settings, force=args.force, show_progress=not args.quiet,
                         stop=stop, command=args._command_line)
    except (TrainingInterrupted, ReproductionStopped) as exc:
        what = (f"during training after {exc.state.episodes_done:,} episodes (checkpoint saved)"
                if isinstance(exc, TrainingInterrupted) else f"during {exc.stage}")
        return report_stopped(stop, what, out, args.force)
    if report_written(args, data, out, "reproduction"):
        return 0
    print("final CRPS, mg m^-2 s^-1: mean +- sem (report.md has the std, as the paper gives)")
    print(f"{'policy':>11} " + " ".join(f"{s:>16}" for s in ("upwind", "downwind", "crosswind")))
    rows = {(r["policy"], r["start"]): r for r in data["rows"]}
    for p in ("rl-crps", "rl-kl", "rl-entropy", "grid", "tomax", "optimal", "random"):
        cells = []
        for s in ("upwind", "downwind", "crosswind"):
            c = rows[(p, s)]["final_crps"]
            cells.append(f"{c['mean']:7.2f} +- {c['sem']:5.2f}")
        print(f"{p:>11} " + " ".join(f"{c:>16}" for c in cells))
    return 0


def build_parser() -> argparse.ArgumentParser:
    from fluxpilot import __version__

    parser = _Parser(prog="fluxpilot", description="Drone-based greenhouse-gas flux inference "
                     "and flight planning (van Hove et al. 2023).")
    parser.add_argument("--version", action="version", version=f"fluxpilot {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    p = sub.add_parser("field", help="print or plot a scenario's noise-free concentration field")
    add_scenario(p, run=False)
    p.add_argument("--flux", type=_flux, default=None,
                   help="source flux in mg m^-2 s^-1 (default: the scenario's evaluation flux, 250)")
    p.add_argument("--json", action="store_true",
                   help='print {"flux": F, "field_ppm": [[...]], "warnings": [...]}, field_ppm '
                   'indexed [x][y]')
    p.add_argument("--plot", metavar="FILE.png",
                   help="draw a heatmap to this file (.png, .pdf or .svg)")
    p.add_argument("--force", action="store_true", help="overwrite an existing output file")

    p = sub.add_parser("scenario", help="print the fully resolved scenario as TOML")
    add_scenario(p, run=False)
    p.add_argument("--list", action="store_true", help="list the built-in scenarios by name")
    p.add_argument("--json", action="store_true", help="print it as one JSON object instead")

    from fluxpilot.agents import POLICIES
    from fluxpilot.agents.qlearning import DEFAULT_FINAL_EPSILON
    from fluxpilot.env.rewards import REWARDS
    p = sub.add_parser("train", help="learn a flight policy (tabular Q-learning; PPO or DQN)",
                       description="Train a Q-table (or, with --agent ppo|dqn, a neural "
                       "policy) on synthetic flights; writes a run folder (scenario.toml, "
                       "run.json, q_table.npz or weights.npz, learning_curve.npz).")
    p.add_argument("--reward", choices=list(REWARDS), default=None,
                   help="reward by name (required unless --resume, which takes the run's own)")
    add_scenario(p, run=True)
    p.add_argument("--episodes", type=_positive_int, default=None,
                   help="training episodes (default 1,500,000 for qlearning; ppo and dqn "
                   "300,000 in the paper's world, ppo 400,000 and dqn 200,000 in a survey)")
    p.add_argument("--batch", type=_positive_int, default=None,
                   help="flights stepping together (default 4096; 1 = sequential Q-learning)")
    p.add_argument("--seed", type=_seed, default=None, help="random seed (default 0)")
    p.add_argument("--epsilon-decay", type=_decay, default=None,
                   help="per-episode exploration decay: epsilon = max(0.01, decay**episode) "
                   f"(default: reach {DEFAULT_FINAL_EPSILON} at the last episode, 0.9999984649 "
                   "for 1.5 million; 0.99999693 reaches 0.01 there). --resume keeps the run's; "
                   "the default one refuses another --episodes once a checkpoint exists")
    p.add_argument("--out", metavar="DIR", default=None,
                   help="run folder (default runs/REWARD-seedS; runs/AGENT-REWARD-seedS for ppo "
                   "and dqn)")
    p.add_argument("--force", action="store_true", help="overwrite an existing run folder")
    p.add_argument("--resume", action="store_true", help="continue from the folder's checkpoint")
    p.add_argument("--checkpoint-every", type=_positive_int, default=100_000, metavar="N",
                   help="episodes between checkpoints (default 100,000)")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.add_argument("--json", action="store_true",
                   help="print the result (run folder, episodes, timings, greedy paths) as JSON")
    from fluxpilot.cli.neural import add_train_flags
    add_train_flags(p)

    policy_help = ("a run folder written by `fluxpilot train`, path:FILE (a plan or cells "
                   "x,y;x,y;...), or a baseline: " + ", ".join(POLICIES))
    p = sub.add_parser("policy", help="print or plot the path a policy flies from a start",
                       description="The observation cells of one flight of POLICY from START "
                       "(for a policy that acts on the cell and time only, its path whatever "
                       "the noise), at the scenario's evaluation flux.")
    p.add_argument("policy", metavar="POLICY", help=policy_help)
    p.add_argument("--start", required=True,
                   help="named start (upwind, crosswind, downwind) or cell indices X,Y")
    add_scenario(p, run=True)
    p.add_argument("--seed", type=_seed, default=0,
                   help="random seed of the simulated flight (default 0)")
    p.add_argument("--json", action="store_true", help="print the path as JSON")
    p.add_argument("--plot", metavar="FILE.png", help="draw the path over the field")
    p.add_argument("--force", action="store_true", help="overwrite an existing output file")

    p = sub.add_parser("evaluate", help="score a policy by the CRPS of many simulated flights",
                       description="Fly many flights of POLICY closed loop and score their "
                       "flux posteriors by CRPS.")
    p.add_argument("policy", metavar="POLICY", help=policy_help)
    p.add_argument("--start", required=True,
                   help="named start (upwind, crosswind, downwind) or cell indices X,Y")
    add_scenario(p, run=True)
    p.add_argument("--flights", type=_positive_int, default=None,
                   help="simulated flights (default: the scenario's evaluation.flights, "
                        "5000 in the paper's)")
    p.add_argument("--flux", type=flux_or_prior, default=None,
                   help="true flux in mg m^-2 s^-1, or prior: drawn from the prior per flight "
                   "(default: the scenario's evaluation.flux, 250 in the paper)")
    p.add_argument("--seed", type=_seed, default=0, help="random seed (default 0)")
    p.add_argument("--exact", action="store_true",
                   help="also score each flight's exact posterior (quadrature), the referee of "
                   "the ensemble")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--quiet", action="store_true",
                   help="no progress output (shown for long evaluations)")

    p = sub.add_parser("reproduce", help="reproduce the paper's table and figures",
                       description="Train the three rewards at the paper's settings, evaluate "
                       "every policy from the three starts and write DIR/report.md, table.csv, "
                       "results.json and the figures.")
    p.add_argument("--out", metavar="DIR", default=None,
                   help="report folder (default ./reproduction; ./survey-study with --study "
                   "survey)")
    p.add_argument("--quick", action="store_true",
                   help="small budgets, a first look: the paper study 100k episodes per "
                   "reward and 500 flights (under a minute); the survey study 16k PPO "
                   "episodes and 300 flights (about a minute)")
    p.add_argument("--seed", type=_seed, default=0, help="random seed (default 0)")
    p.add_argument("--force", action="store_true",
                   help="start over in an existing report folder, clearing its trainings "
                   "(by default a folder of an unfinished reproduction is continued: its "
                   "finished trainings are kept, and one of other settings is refused)")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.add_argument("--json", action="store_true",
                   help="print the table (every policy and start) as JSON")
    p.add_argument("--study", choices=("paper", "survey"), default="paper",
                   help="paper: van Hove et al. (2023), the default; survey: the neural agents "
                   "(PPO, DQN; need PyTorch) against infotaxis and the baselines on the survey "
                   "scenario (report in ./survey-study unless --out)")
    for name in COMMAND_MODULES:
        importlib.import_module(name).add_commands(sub, command)
    for p in sub.choices.values():  # every command: warnings can fail it
        p.add_argument("--strict", action="store_true",
                       help="exit with status 3 when the command printed a warning")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run one command line (``argv``, or ``sys.argv[1:]``) and return its exit status; the
    ``fluxpilot`` script runs it through :func:`console`.

    0 success, 2 a refusal (one line on stderr: bad input, a file that cannot be used, work
    that would not fit in memory), 3 warnings under ``--strict``, 130/143 stopped by
    SIGINT/SIGTERM. Warnings, also numpy's and matplotlib's, go to stderr.
    """
    interrupted = StopRequest()
    stderr = sys.stderr
    if stderr is not None and not isinstance(stderr, _Forgiving):
        sys.stderr = _Forgiving(stderr)
    try:
        with interrupts_recorded(interrupted):
            try:
                return _flushed(_main(argv, interrupted))
            except Exception:  # an interrupt that surfaced as another error (raised inside
                if not interrupted:  # a library, it can come out as the library's own)
                    raise
                print(f"fluxpilot: stopped by {interrupted.name}", file=sys.stderr)
                return interrupted.exit_status
    except KeyboardInterrupt as exc:  # one that landed while the handlers were changing
        term = isinstance(exc, Terminated) or interrupted.signum == signal.SIGTERM
        print(f"fluxpilot: {'terminated' if term else 'interrupted'}", file=sys.stderr)
        return 143 if term else 130
    finally:
        sys.stderr = stderr


class _Forgiving:
    """Standard error that a command cannot be stopped by: once a write or a flush fails (a
    pipe whose reader left, ``2>/dev/full``), later ones are dropped, and file descriptor 2
    points at /dev/null so that the interpreter's flush at exit cannot fail either. Progress
    lines, notes and warnings are never worth the work they report on (a broken pipe had
    stopped trainings, sweeps and reproductions midway, or turned a finished one into exit
    status 120)."""

    def __init__(self, stream):
        self._stream = stream
        self._broken = False

    def _fail(self) -> None:
        self._broken = True
        if self._stream is sys.__stderr__:    # never a descriptor that a caller passed in
            _to_devnull(self._stream)

    def write(self, text: str) -> int:
        if not self._broken:
            try:
                return self._stream.write(text)
            except UnicodeError:              # the text, not the stream: as print would
                raise
            except (OSError, ValueError):     # ValueError: a closed file
                self._fail()
        return len(text)

    def flush(self) -> None:
        if not self._broken:
            try:
                self._stream.flush()
            except (OSError, ValueError):
                self._fail()

    def __getattr__(self, name):        # isatty, fileno, encoding, ... of the stream
        return getattr(self._stream, name)


def _to_devnull(stream) -> None:
    """Point ``stream``'s file descriptor at /dev/null, so that the interpreter's own flush
    at exit cannot fail a second time ("Exception ignored ... BrokenPipeError", status 120)."""
    with contextlib.suppress(OSError, ValueError, AttributeError):
        null = os.open(os.devnull, os.O_WRONLY)
        try:
            os.dup2(null, stream.fileno())
        finally:
            os.close(null)


def _unwritable(exc: OSError) -> str:
    """The message of an output that standard output refused (a full disk, a size limit)."""
    return f"standard output: cannot be written ({exc.strerror or exc})"


def _numba_cache_folder(exc: BaseException) -> str | None:
    """The folder of numba's kernel cache where ``exc`` arose writing a kernel there (its
    error names no file), else None."""
    tb = exc.__traceback__
    folder = None
    while tb is not None:
        code = tb.tb_frame.f_code
        if code.co_filename.endswith(os.path.join("numba", "core", "caching.py")):
            # the index's writer holds filepath (or tmpname), the data's _save_data path
            local = tb.tb_frame.f_locals
            path = local.get("filepath") or local.get("tmpname") or local.get("path")
            if isinstance(path, str):
                folder = os.path.dirname(path)
        tb = tb.tb_next
    return folder


def _unwritten(exc: OSError) -> str:
    """The message of a write that failed without naming its file (a full disk, a size
    limit): numba's kernel cache, or standard output. A full cache disk had been called
    "standard output: cannot be written", whatever the output."""
    folder = _numba_cache_folder(exc)
    if folder is None:
        return _unwritable(exc)
    return (f"{folder}: the kernel cache cannot be written ({exc.strerror or exc}), which "
            "numba needs as it compiles: free space there, or set NUMBA_CACHE_DIR to a "
            "folder with room")


def _flushed(status: int) -> int:
    """``status``, once what the command printed has reached standard output: a full disk or
    a file-size limit there is one line and status 2 (it had been an "Exception ignored" at
    exit, status 120, the output cut short); a reader gone (``| head``) stays quiet."""
    if sys.stderr is not None:
        sys.stderr.flush()                      # _Forgiving: never raises
    if sys.stdout is None:
        return status
    try:
        sys.stdout.flush()
    except BrokenPipeError:
        _to_devnull(sys.stdout)
    except OSError as exc:
        _to_devnull(sys.stdout)
        print(f"fluxpilot: error: {_unwritable(exc)}", file=sys.stderr)
        return 2 if status in (0, 3) else status
    return status


def write_stdout(text: str) -> None:
    """Write a command's output (a log, a plan) to standard output whole: every byte, or a
    :class:`FluxpilotError` (a closed stdout, a full disk, a file-size limit). Unbuffered
    (``python -u``, ``PYTHONUNBUFFERED``), a text stream drops the rest of a short write
    without a word; here the rest is written again until it is all out."""
    out = sys.stdout
    if out is None:
        raise FluxpilotError("standard output is closed: give the output a file (--out FILE, "
                             "or > FILE)")
    try:
        fd = out.fileno()
    except (OSError, ValueError, AttributeError):   # captured (tests) or not a file
        out.write(text)
        return
    try:
        out.flush()
        view = memoryview(text.encode(getattr(out, "encoding", None) or "utf-8",
                                      getattr(out, "errors", None) or "strict"))
        while view:
            view = view[os.write(fd, view):]
    except BrokenPipeError:
        raise
    except OSError as exc:
        raise FluxpilotError(_unwritable(exc)) from None


def console() -> int:
    """Entry point of the ``fluxpilot`` script and of ``python -m fluxpilot`` (and
    ``fluxpilot.cli``): :func:`main`, in a process that then exits with main's status.

    Two details of the interpreter would otherwise turn a finished or cleanly stopped command
    into a death by a signal (status -2 or -15 to the parent process, whatever main returned):

    * an interrupt that lands in code run by ``exec`` (dataclasses and numba build functions
      that way while they import) sets CPython's flag of an unhandled KeyboardInterrupt even
      though main handled it, and under ``python -m`` the interpreter kills itself with SIGINT
      as it exits (3.11 to 3.13). Running any code through ``exec`` clears the flag.
    * a SIGINT or SIGTERM that comes after main returned, while the interpreter shuts down,
      meets the default action. The command's work is over by then, so both are ignored
      from there on (SIGKILL still ends the process).

    Two more of the process's environment are set here: a standard output that cannot encode
    every character (``PYTHONIOENCODING=ascii``, a C locale outside UTF-8 mode) writes a
    non-ASCII file or scenario name as a backslash escape, as standard error does, instead of
    failing with a traceback after the outputs are written; and ``MPLBACKEND`` is set to
    ``agg``, since the figures are drawn without pyplot and a backend named wrongly there had
    failed every ``--plot``.

    Programs that call fluxpilot in-process use :func:`main`, which changes no handler.
    """
    with contextlib.suppress(AttributeError, ValueError, OSError):
        if (sys.stdout.encoding or "").lower().replace("-", "").replace("_", "") != "utf8":
            sys.stdout.reconfigure(errors="backslashreplace")
    os.environ["MPLBACKEND"] = "agg"
    status = None
    try:
        status = main()
        _ignore_stop_signals()
    except KeyboardInterrupt:  # in the instant between main's return and the line above
        _ignore_stop_signals()
        if status is None:
            print("fluxpilot: interrupted", file=sys.stderr)
            status = 130
    exec("pass")  # clears the flag (CPython resets it before running exec'd code)
    return status


def _ignore_stop_signals() -> None:
    """Ignore SIGINT and SIGTERM where their handlers are Python's defaults."""
    with contextlib.suppress(ValueError):  # ValueError: not the main thread
        for s, default in ((signal.SIGINT, signal.default_int_handler),
                           (signal.SIGTERM, signal.SIG_DFL)):
            if signal.getsignal(s) is default:
                signal.signal(s, signal.SIG_IGN)


_SIGNED_PAIRS = ("--origin", "--start")
"""Options whose value is a pair that may start with a minus (``--origin -33.45,-70.66``;
``--start -1,2``, refused then by what it says, a cell outside the grid)."""


def _signed_pairs(argv: list) -> list:
    """``argv`` with ``OPTION VALUE`` written ``OPTION=VALUE`` for :data:`_SIGNED_PAIRS` when
    the value starts with a minus: argparse takes ``-33.45,-70.66`` for an option (it is no
    plain negative number), so a southern or western site's origin was refused."""
    out = list(argv)
    for i in range(len(out) - 1):
        a, b = str(out[i]), str(out[i + 1])
        # argparse also takes an unambiguous abbreviation (--orig); "--or" is the shortest
        named = any(a.startswith(o[:4]) and o.startswith(a) for o in _SIGNED_PAIRS)
        if named and len(b) > 1 and b[0] == "-" and (b[1].isdigit() or b[1] == "."):
            out[i:i + 2] = [f"{a}={b}", None]
    return [a for a in out if a is not None]


def _blank_argument(argv: list, takes_value) -> str | None:
    """What is wrong with the first empty (or blank) value in ``argv``, if any: argparse takes
    ``--plot ''`` as given, and ``''`` as a path is the current folder, as a name nothing.
    ``takes_value(token)``: whether an option token takes the value after it."""
    for i, a in enumerate(str(v) for v in argv):
        opt, eq, value = a.partition("=") if a.startswith("--") else ("", "", a)
        if (eq or not opt) and not value.strip():
            prev = str(argv[i - 1]) if i else ""
            if not eq and prev.startswith("-") and takes_value(prev):
                opt = prev
            return (f"{opt} is given an empty value ({value!r}): give one, or leave the option out"
                    if opt else f"an argument is empty ({value!r}): give a name or a path")
    return None


def _command_parser(parser: argparse.ArgumentParser, command: str) -> argparse.ArgumentParser:
    """The subparser of ``command``."""
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return sub.choices[command]


def _takes_value(parser: argparse.ArgumentParser, command: str):
    """``takes_value`` of :func:`_blank_argument` for ``command``'s options (a flag such as
    ``--strict`` takes none, and ``--`` ends the options)."""
    options = _command_parser(parser, command)._option_string_actions

    def takes(token: str) -> bool:
        hits = [act for opt, act in options.items()
                if opt == token or (token.startswith("--") and len(token) > 2
                                    and opt.startswith(token))]
        return len({id(h) for h in hits}) == 1 and hits[0].nargs != 0
    return takes


def _main(argv: list[str] | None, interrupted: StopRequest) -> int:
    command = "?"
    given = list(sys.argv[1:] if argv is None else argv)
    argv = _signed_pairs(given)
    try:
        # building the parser imports most of fluxpilot and numba (interrupts_recorded would
        # hold a signal back until each import is over anyway): until the command runs a
        # signal is only recorded, and the stop is then reported as a stop at start-up
        with stop_on_signals(interrupted):
            parser = build_parser()
            # named before parsing (the parser registers every command): an option's type
            # can fail with a FluxpilotError as it is parsed (--hidden without torch)
            command = argv[0] if argv and argv[0] in COMMANDS else "?"
            args, extra = parser.parse_known_args(argv)
            if extra:      # blamed on the command, whose --help lists its options
                before = argv[:argv.index(args.command)] if args.command in argv else []
                (parser if any(a in before for a in extra)
                 else _command_parser(parser, args.command)).error(
                    f"unrecognized arguments: {' '.join(extra)}")
        if interrupted:
            print(f"fluxpilot: stopped by {interrupted.name} while starting", file=sys.stderr)
            return interrupted.exit_status
        command = args.command
        # `>&-`: print() would drop the results without a word; a command that writes them
        # to a folder or to --out FILE only loses its summary line, and runs
        if (sys.stdout is None and command not in ("train", "reproduce", "sweep")
                and getattr(args, "out", None) in (None, "-")):
            raise FluxpilotError("standard output is closed and this command prints its "
                                 "results there: give it a file (> FILE"
                                 + (", or --out FILE)" if hasattr(args, "out") else ")"))
        if sys.stdout is None and getattr(args, "json", False):
            # a training's --json had been refused after the whole training, naming --out
            raise FluxpilotError("standard output is closed and --json prints there: give it "
                                 "a file (> FILE), or leave --json out")
        blank = _blank_argument(argv, _takes_value(parser, command))
        if blank is not None:
            raise FluxpilotError(blank)
        args._warnings = []
        # what a run folder records as its command: this command line, also when main() is
        # called from Python (sys.argv is then the caller's)
        args._command_line = shlex.join(["fluxpilot", *map(str, given)])
        with (warnings.catch_warnings(record=True) as caught,
              _library_log_lines(f"fluxpilot {command}: ")):
            warnings.simplefilter("default")
            args._caught, args._caught_seen, args._caught_said = caught, 0, set()
            import fluxpilot

            if fluxpilot._cache_note:        # said at import, before the command's words
                warn(args, fluxpilot._cache_note)
            try:
                status = COMMANDS[command](args)
            finally:
                warnings_said(args)
        if status == 0 and args._warnings and getattr(args, "strict", False):
            print(f"fluxpilot {command}: {len(args._warnings)} warning(s) under --strict: exit "
                  "status 3", file=sys.stderr)
            return 3
        return status
    except FluxpilotError as exc:
        text = " ".join(str(exc).split())
        print(f"fluxpilot {command}: error: {text[:2000]}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:
        term = isinstance(exc, Terminated)
        when = f" {exc.args[0]}" if exc.args and isinstance(exc.args[0], str) else ""
        print(f"fluxpilot {command}: {'terminated' if term else 'interrupted'}{when}",
              file=sys.stderr)
        return 143 if term else 130
    except BrokenPipeError:  # e.g. piped into `head`: stop quietly, also at exit's flush
        _to_devnull(sys.stdout)
        return 0
    except (MemoryError, SystemError) as exc:
        # what the up-front estimates miss (a process memory limit, ulimit -v, which they do
        # not read; other work taking memory meanwhile): a line, not numpy's traceback. A
        # compiled kernel's failed allocation comes out as numba's SystemError around it
        from fluxpilot.errors import out_of_memory
        memory = out_of_memory(exc)
        if memory is None:
            raise
        exc = memory
        from fluxpilot.experiments.budget import available_bytes, format_bytes

        what = " ".join(str(exc).split())[:300] or "an allocation failed"
        limit = _address_space_limit()
        # under a process limit the machine's free memory is not what the process may take
        # (it had said "22.4 GiB is available" under a 1.2 GB ulimit -v), and a first run's
        # compiling of the kernels can alone need about 1 GB of it
        room = (f"this process may use at most {format_bytes(limit)} (a limit such as "
                "ulimit -v; a first run after an install compiles the kernels, which takes "
                "about 1 GB of it, 2 GB for a survey)" if limit is not None
                else f"{format_bytes(available_bytes())} is available")
        print(f"fluxpilot {command}: error: out of memory ({what}); {room}: ask for less "
              "(fewer flights, episodes, readings or candidate cells, a smaller grid) or free "
              "memory" + (", or raise the limit" if limit is not None else ""),
              file=sys.stderr)
        return 2
    except OSError as exc:  # a path the user gave that the system refuses (name too long...)
        from fluxpilot.files import os_error

        text = (str(os_error(exc.filename, exc, "the system refused it"))
                if exc.filename is not None
                # no path: a write to the standard streams or numba's cache (a full disk)
                else _unwritten(exc)
                if exc.errno in (errno.ENOSPC, errno.EFBIG, errno.EIO, errno.EDQUOT)
                else str(exc.strerror or exc))
        print(f"fluxpilot {command}: error: {text}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
