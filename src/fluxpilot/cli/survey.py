"""Field commands of the command line: ``simulate``, ``infer``, ``plan`` and ``next``.

:func:`add_commands` adds their subparsers to ``fluxpilot``'s and registers the handlers with
the ``command`` decorator of :mod:`fluxpilot.cli.main`, which turns every
:class:`~fluxpilot.errors.FluxpilotError` into a one-line message and exit status 2. Every
output is checked for writability before any work and written atomically; an existing one
is kept unless ``--force``. The numerics and formats are in :mod:`fluxpilot.survey`.
"""

from __future__ import annotations

import json
import math
import os
import sys

import numpy as np

from fluxpilot.model.grid import source_cell
from fluxpilot.config.distributions import wrap_degrees
from fluxpilot.cli.argtypes import amsl_m as _amsl_m
from fluxpilot.cli.argtypes import flux as _flux
from fluxpilot.cli.argtypes import origin as _origin
from fluxpilot.cli.argtypes import rotation as _rotation
from fluxpilot.cli.argtypes import seed as _seed
from fluxpilot.cli.argtypes import stability as _stability
from fluxpilot.experiments.progress import working_note

__all__ = ["add_commands"]

INFER_SEED = 0
"""Seed of the ES-MDA ensemble of ``fluxpilot infer``, so that a log always gives one answer."""


def _num(v: float, width: float | None = None) -> str:
    """About four significant digits, thousands separated, no exponent for 1e-3 <= |v| < 1e9;
    with ``width`` (an interval's), decimals enough to give it two significant digits.

    >>> _num(250.00431), _num(250.00431, width=0.0031), _num(78894.2, width=0.83)
    ('250.0', '250.0043', '78,894.20')
    """
    if not math.isfinite(v):
        return str(v)
    if v == 0 or 1e-3 <= abs(v) < 1e9:
        digits = 0 if v == 0 else max(0, 3 - math.floor(math.log10(abs(v))))
        # from the value as rounded: 99.99999 shows as 100.0, not 100.00, a digit more than
        # its neighbours
        r = float(f"{v:.4g}")
        if r != 0:
            digits = max(0, 3 - math.floor(math.log10(abs(r))))
        if width is not None and math.isfinite(width) and width > 0:
            # a precise sensor's interval had read "250.0 to 250.0"
            digits = min(12, max(digits, 1 - math.floor(math.log10(width))))
        return f"{v:,.{digits}f}"
    return f"{v:.3e}"


def _summary_row(label: str, unit: str, summary, factor: float) -> str:
    """One row of ``infer``'s table: median, mean and 90% interval of ``summary`` times
    ``factor``, under the header's ``median`` and ``mean``, to the decimals that the
    interval's width needs; a space always parts the columns (an 11-character median,
    167,710,025, had run into the mean)."""
    w = (summary.upper - summary.lower) * factor
    return (f"{label:8}{unit:<20} {_num(summary.median * factor, w):>10} "
            f"{_num(summary.mean * factor, w):>10}   {_num(summary.lower * factor, w)} to "
            f"{_num(summary.upper * factor, w)}")


def _cell(c) -> str:
    return f"({int(c[0])}, {int(c[1])})"


# -- the site and the log's format, shared by the commands ----------------------------------

LONLAT_FORMATS = ("geojson", "qgc", "kml")
"""``plan`` formats that need longitude and latitude (a site origin)."""


def _with_site(args, s):
    """The scenario with ``--origin`` as its site origin, when given."""
    if args.origin is None:
        return s
    from fluxpilot.config.scenario import Site
    return s.replace(site=Site(origin_lat_deg=args.origin[0], origin_lon_deg=args.origin[1]))


def _warn_class_doubt(args, policy, log, obs, s, step) -> None:
    """Warn where ``next``'s waypoint hangs on a stability class the log cannot tell: the
    most probable under :data:`~fluxpilot.survey.plans.CLASS_DOUBT`, and another class
    (of those at 1% or more) giving another next cell. It steers by the most probable, and
    a near coin flip had set the waypoint without a word."""
    from dataclasses import replace

    from fluxpilot.cli.main import warn
    from fluxpilot.config.stability import STABILITY_LETTERS
    from fluxpilot.survey.logs import group_readings
    from fluxpilot.survey.plans import CLASS_DOUBT, next_step, stability_probabilities

    classes, p = stability_probabilities(obs, s)
    if len(classes) < 2 or p.max() >= CLASS_DOUBT or step.done:
        return
    best = classes[int(np.argmax(p))]
    cells = {best: step.next_cell}          # next_step steered by the most probable class
    for c, pc in zip(classes, p):
        if pc >= 0.01 and c != best:
            one = s.replace(weather=replace(s.weather, stability=c))
            cells[c] = next_step(policy, group_readings(log, one), one,
                                 rng=np.random.default_rng(INFER_SEED),
                                 rotation_deg=args.rotation_deg).next_cell
    if len(set(cells.values())) > 1:
        odds = "; ".join(f"{STABILITY_LETTERS[c]} {pc:.2f}: cell {_cell(cells[c])}"
                         for c, pc in zip(classes, p) if c in cells)
        warn(args, f"the next waypoint hangs on the stability class, which the log cannot "
             f"tell ({odds}): the most probable one's is given; give the class observed on "
             "site with --stability A-F")


def _warn_plane(args, s) -> None:
    """Warn where the local plane about the site origin misplaces the grid's points by more
    than :data:`~fluxpilot.survey.geo.PLANE_TOLERANCE_CELLS`: a log's lat/lon or a plan's
    waypoints are that far off there (a 50 km grid at 60 degrees, 759 m, without a word)."""
    from fluxpilot.cli.main import warn
    from fluxpilot.survey.geo import PLANE_TOLERANCE_CELLS, plane_error_m

    g = s.grid
    err = plane_error_m(s.site, g.extent_m, rotation_deg=args.rotation_deg)
    if err > PLANE_TOLERANCE_CELLS * g.cell_size_m:
        w, h = g.extent_m
        cells = f"{err / g.cell_size_m:.2g}"
        warn(args, f"the grid spans {w / 1000:.3g} x {h / 1000:.3g} km: the local plane about "
             f"the site origin puts its points up to {err:.3g} m "
             f"({cells} cell{'' if cells == '1' else 's'}) from their WGS84 positions, and lat/lon "
             "there are read and written that far off; survey such a site as smaller grids, "
             "each with its own origin")


def _nonneg_seconds(text: str) -> float:
    import argparse

    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seconds >= 0, got {text[:40]!r}") from None
    if not (math.isfinite(v) and 0 <= v <= 600):
        raise argparse.ArgumentTypeError(f"expected seconds from 0 to 600, got {text[:40]!r}")
    return v


def _with_stability(args, s):
    """The scenario with ``--stability`` as the flight's one stability class, when given (a
    log carries none; where the scenario's varies between flights, this flight's)."""
    if getattr(args, "stability", None) is None:
        return s
    from dataclasses import replace
    return s.replace(weather=replace(s.weather, stability=args.stability))


def _with_lag(args, s):
    """The scenario with ``--lag-s`` as its sensor's inlet lag, when given."""
    lag = getattr(args, "lag_s", None)
    if lag is None:
        return s
    from dataclasses import replace
    return s.replace(sensor=replace(s.sensor, inlet_lag_s=lag))


def _averaged(readings: int, observations: int) -> str:
    """``12 readings averaged into 1 observation``, in the singular where one."""
    return (f"{readings} reading{'' if readings == 1 else 's'} averaged into {observations} "
            f"observation{'' if observations == 1 else 's'}")


def _read_log(args, s):
    """The flight log of ``args.log`` in any format
    (:func:`fluxpilot.survey.formats.read_flight_log`), refused when the footprints of its
    readings at every candidate would not fit in memory."""
    from fluxpilot.experiments.budget import location_log_bytes, require_memory
    from fluxpilot.survey.formats import load_log_options, read_flight_log
    from fluxpilot.survey.logs import stability_classes
    options = load_log_options(args.log_map, format=args.format, gas_column=args.gas_column,
                               gas_field=args.gas_field)
    log = read_flight_log(args.log, s, options, rotation_deg=args.rotation_deg,
                          trim_off_grid=args.trim_off_grid)
    told = log
    if log.dead_reckoned and s.sensor.inlet_lag_s:
        # the readings the lag places at a dead-reckoned position, as the estimate takes them
        from dataclasses import replace

        from fluxpilot.survey.logs import shift_for_lag
        told = replace(log, dead_reckoned=shift_for_lag(log, s.sensor.inlet_lag_s).dead_reckoned)
    if told.describe_left_out():
        from fluxpilot.cli.main import warn
        warn(args, told.describe_left_out())
    classes, cells = len(stability_classes(s)), len(s.candidate_cells)
    require_memory(location_log_bytes(s, len(log), classes),
                   f"{log.name}: the footprints of its {len(log):,} readings at {cells:,} "
                   f"candidate cell(s) x {classes} stability class(es)")
    return log


# -- simulate ------------------------------------------------------------------------------

def cmd_simulate(args) -> int:
    from fluxpilot.cli.main import (check_not_an_input, evaluation_draws, finishing,
                                    named_start, resolve_policy_arg, warn, world_words,
                                    write_stdout)
    from fluxpilot.env.dynamics import SamplingDynamics
    from fluxpilot.errors import FluxpilotError
    from fluxpilot.experiments.budget import log_bytes, require_memory
    from fluxpilot.experiments.evaluation import fly_one
    from fluxpilot.files import check_writable
    from fluxpilot.survey.logs import format_log, ppm_decimals, write_log
    from fluxpilot.survey.simulate import simulate_log

    resolved = resolve_policy_arg(args.policy, args.scenario)
    s, policy = resolved.scenario, resolved.policy
    start = named_start(args, s)
    to_stdout = args.out == "-"
    if to_stdout and args.json:
        raise FluxpilotError("--json and --out - both want standard output: write the log to a "
                             "file, or leave --json out")
    if to_stdout and args.force:     # as plan refuses it
        raise FluxpilotError("--force overwrites the --out file; --out - writes the log to "
                             "standard output, which has nothing to overwrite: leave --force "
                             "out")
    if not to_stdout:
        check_not_an_input(args, args.out)
        check_writable(args.out, force=args.force)
    require_memory(log_bytes(s, s.flight.observations), f"a log of {s.flight.observations:,} "
                   f"locations x {s.sensor.samples_per_observation:,} readings")
    # fly it closed loop, then log the readings of the observations the policy saw (in a
    # survey with the flight's own weather, source and wind)
    rng = np.random.default_rng(args.seed)
    with working_note(f"fluxpilot {args.command}"):
        flight = fly_one(policy, SamplingDynamics(s, reward=None, footprint=resolved.footprint),
                         start, flux=args.flux, rng=rng)
    cells = flight.cells
    log = simulate_log(cells, s, None, flux=args.flux, rng=rng, k=flight.footprint,
                       observed=flight.observed,
                       wind=None if s.paper_world else (flight.wind_speed_m_s,
                                                        flight.wind_direction_deg))
    zeros = int(np.count_nonzero(log.co2_ppm == 0.0))
    if zeros:
        warn(args, f"{zeros} of {len(log)} readings fell below 0 ppm and are written as 0 "
             f"(the sensor's noise sd of {s.sensor.noise_sd_ppm:g} ppm is not small against "
             f"the background of {s.weather.background_ppm:g} ppm): the log's observations "
             "are biased up, and infer's flux with them")
    if s.sensor.inlet_lag_s > 0:
        # the readings are the observations the policy saw, each where it was sampled: a
        # lagged log would need the plume along the transits, and infer would drop the
        # first lag's worth
        warn(args, f"the scenario's sensor.inlet_lag_s = {s.sensor.inlet_lag_s:g} s is not "
             "simulated: each reading is written where it was sampled, so infer this log "
             "with --lag-s 0")
    if not s.paper_world:
        # what infer and next cannot read from the log: the stability class above all
        print(("the flight drew " if evaluation_draws(s) else "every flight's world: ")
              + world_words(s, flight), file=sys.stderr)
    decimals = ppm_decimals(s.sensor.noise_sd_ppm)
    # a signal in the write stops it (no file); one after it is said, and the log stands
    if to_stdout:
        write_stdout(format_log(log, decimals))
    else:
        write_log(args.out, log, force=args.force, decimals=decimals)
    with finishing(args, "the log on standard output" if to_stdout else args.out):
        return _simulated(args, s, policy, start, cells, log, flight, to_stdout)


def _simulated(args, s, policy, start, cells, log, flight, to_stdout: bool) -> int:
    """``simulate``'s summary of the log it wrote."""
    from fluxpilot.cli.main import (_world_json, print_json, start_name, start_words,
                                    warnings_said)

    sensor = s.sensor
    where = start_words(args.start, start, cells[0])
    summary = (f"simulated {policy.name} from {where} over scenario {s.name} at a "
               f"true flux of {args.flux:g} mg m^-2 s^-1 (seed {args.seed}): {len(cells)} "
               f"locations x {sensor.samples_per_observation} readings at "
               f"{1 / sensor.sample_interval_s:g} Hz = {len(log)} readings -> {args.out}")
    if args.json and not to_stdout:
        print_json({"out": args.out, "policy": policy.name, "start": list(start),
                    "start_name": start_name(args, s), "start_cell": list(cells[0]),
                    "scenario": s.name, "flux": args.flux,
                    "seed": args.seed,
                    "locations": len(cells), "readings": len(log),
                    "path": [list(c) for c in cells],
                    **({} if s.paper_world else {"world": _world_json(flight)}),
                    "warnings": warnings_said(args)})
    else:  # with --out -, stdout holds the log itself
        print(summary, file=sys.stderr if to_stdout else sys.stdout)
    return 0


# -- infer ---------------------------------------------------------------------------------

def _infer_json(args, s, obs, res) -> dict:
    from fluxpilot.cli.main import warnings_said
    t = res.tonnes_per_year_per_flux
    return {"log": args.log, "scenario": s.name, "readings": res.readings,
            "observations": res.observations, "method": res.method,
            "step_limit": s.assimilation.step_limit, **_placed_json(args, s),
            "background_ppm": (None if res.background is None else
                               {"mean": res.background[0], "sd": res.background[1]}),
            "source_cell": list(source_cell(s)), "weather": _weather_json(s, obs),
            "cell_area_m2": s.grid.cell_size_m ** 2, "unit": "mg m^-2 s^-1",
            "mass_unit": f"t {s.gas.name} per year", "t_per_year_per_unit_flux": t,
            "enkf": res.enkf.as_dict(t), "exact": res.exact.as_dict(t),
            "prior": res.prior.as_dict(t), "crossed_plume": res.crossed_plume,
            "constrained": res.constrained, "model_fits": res.model_fits,
            # every warning printed: the reader's (readings left out, the plane) too
            "chi_square": res.chi_square, "warnings": warnings_said(args),
            "plot": getattr(args, "plot", None)}


def _origin_json(s) -> dict | None:
    """The site origin the lon/lat were read or written with, for ``--json``."""
    return ({"lat_deg": s.site.origin_lat_deg, "lon_deg": s.site.origin_lon_deg}
            if s.site.has_origin else None)


def _placed_json(args, s) -> dict:
    """How ``infer`` placed the readings, for ``--json``: the inlet lag (s), the grid's
    rotation (degrees) and the site origin."""
    return {"inlet_lag_s": s.sensor.inlet_lag_s, "rotation_deg": args.rotation_deg,
            "origin": _origin_json(s)}


def _weather_json(s, obs) -> dict:
    """The weather ``infer``'s footprints were computed under, for ``--json``: each
    observation's wind (m/s; from-direction in degrees, grid frame) and the stability class
    (its letter; at an unknown cell where the scenario allows several, each one's posterior
    probability, the location and flux summed out)."""
    from fluxpilot.config.stability import STABILITY_LETTERS
    from fluxpilot.survey.logs import stability_classes
    from fluxpilot.survey.plans import stability_probabilities

    n, wind = len(obs), obs.plume_wind()
    if wind is None:        # the log measured none: the scenario's steady wind
        wind = (np.full(n, float(s.weather.wind_speed_m_s)),
                np.full(n, float(s.weather.wind_direction_deg)))
    classes = stability_classes(s)
    if len(classes) == 1:
        stability = STABILITY_LETTERS[classes[0]]
    else:
        classes, p = stability_probabilities(obs, s)
        stability = {STABILITY_LETTERS[c]: float(q) for c, q in zip(classes, p)}
    return {"wind_speed_m_s": [float(v) for v in wind[0]],
            "wind_direction_deg": [float(v) for v in wind[1]], "stability": stability}


def _infer_text(args, s, obs, res) -> str:
    from fluxpilot.survey.infer import geometric_sd_text

    t = res.tonnes_per_year_per_flux
    g, a = s.grid, s.assimilation
    lines = [f"{args.log}: {_averaged(res.readings, res.observations)}; scenario {s.name}",
             f"source cell {source_cell(s)} of {g.cell_size_m:g} m x {g.cell_size_m:g} m; prior "
             f"median {s.prior.median:g} mg m^-2 s^-1, geometric sd "
             f"{geometric_sd_text(s.prior.geometric_sd)}; "
             f"ES-MDA {a.members} members x {a.iterations} iterations"
             + (f", steps limited to {a.step_limit:g} in ln flux" if a.step_limit > 0 else "")
             + (", one observation at a time" if res.method == "sequential" else ""),
             f"{'':29}{'median':>10}{'mean':>11}   90% credible interval"]
    for label, summary in (("exact", res.exact), ("ES-MDA", res.enkf), ("prior", res.prior)):
        for unit, f in (("mg m^-2 s^-1", 1.0), (f"t {s.gas.name}/yr", t)):
            lines.append(_summary_row(label, unit, summary, f))
            label = ""
    if res.background is not None:
        lines.append(_background_line(res.background, s, obs))
    return "\n".join(lines)  # the warnings go to stderr (cmd_infer)


def _background_line(background, s, obs) -> str:
    """The inferred background (mean, sd ppm) in words, to a tenth of the quietest
    observation's noise sd (the log's ``sigma_ppm`` where it has one, else the sensor's) and
    at least 2 decimals: a methane analyser's 1.93012 +- 0.00018 ppm had printed as
    1.93 +- 0.00."""
    from fluxpilot.config.scenario import tenth_decimals

    d = tenth_decimals(float(np.min(obs.sd_ppm)), at_least=2)
    return (f"background, inferred: {background[0]:.{d}f} +- {background[1]:.{d}f} ppm (prior "
            f"{s.weather.background_ppm:g} +- {s.weather.background_sd_ppm:g} ppm)")


def cmd_infer(args) -> int:
    from fluxpilot.cli.main import check_plot, print_json, warn
    from fluxpilot.config.toml import load_scenario
    from fluxpilot.errors import FluxpilotError
    from fluxpilot.model.footprint import scenario_footprint
    from fluxpilot.survey.infer import infer_flux, infer_location
    from fluxpilot.survey.logs import group_readings

    s = _with_stability(args, _with_lag(args, _with_site(args, load_scenario(args.scenario))))
    check_plot(args)
    log = _read_log(args, s)
    unused = [f for f, given in (("--origin", args.origin is not None),
                                 ("--rotation-deg", args.rotation_deg != 0.0)) if given]
    if unused and not log.geographic:    # they would be taken and do nothing
        raise FluxpilotError(f"{log.name}: {' and '.join(unused)} place readings given in "
                             "lat/lon on the grid, and this log's positions are already grid "
                             "metres (x_m, y_m): leave " + " and ".join(unused) + " out")
    if log.geographic:
        _warn_plane(args, s)
    if args.sequential and not s.source.known:
        raise FluxpilotError("--sequential is an ES-MDA scheme; a source at an unknown cell "
                             "is inferred by its exact posterior: leave --sequential out")
    # the readings' grouping compiles kernels on a first run too (13 s had gone before the
    # note's clock started)
    with working_note(f"fluxpilot {args.command}"):
        footprint = scenario_footprint(s)
        obs = group_readings(log, s)
        if not s.source.known:
            located = infer_location(obs, s)
        else:
            res = infer_flux(obs, s, rng=np.random.default_rng(INFER_SEED),
                             sequential=args.sequential)
    if not s.source.known:
        return _infer_location(args, s, obs, located)
    plot_error = None
    if args.plot:  # a figure that cannot be written must not cost the result
        from fluxpilot.viz.figures import save_figure
        from fluxpilot.viz.survey import inference_figure
        try:
            save_figure(inference_figure(s, obs, res, footprint=footprint,
                                         rotation_deg=args.rotation_deg), args.plot,
                        force=args.force)
        except FluxpilotError as exc:
            plot_error = exc
    for w in res.warnings:
        warn(args, w)
    if args.json:
        out = _infer_json(args, s, obs, res)
        out["plot"] = None if plot_error or not args.plot else args.plot
        print_json(out)
    else:
        print(_infer_text(args, s, obs, res))
        if args.plot and plot_error is None:
            print(f"wrote {args.plot}")
    sys.stdout.flush()
    if plot_error is not None:
        raise plot_error  # the result is printed; the command still fails (exit status 2)
    return 0


def _infer_location(args, s, obs, res) -> int:
    """``infer``'s output for a source at an unknown cell (``res``, the
    :func:`~fluxpilot.survey.infer.infer_location` result): the location posterior beside
    the flux."""
    from fluxpilot.cli.main import print_json, warn, warnings_said
    from fluxpilot.errors import FluxpilotError

    t = res.tonnes_per_year_per_flux
    plot_error = None
    if args.plot:
        from fluxpilot.viz.figures import save_figure
        from fluxpilot.viz.location import location_maps_figure
        try:
            cells = np.asarray(obs.cell)
            top = res.top(1)[0][0]
            fig = location_maps_figure(s, cells, {len(obs): res.map_of(s.grid.nx, s.grid.ny)},
                                       true_cell=top, mark="most probable cell",
                                       title="posterior of the source's cell")
            save_figure(fig, args.plot, force=args.force)
        except FluxpilotError as exc:
            plot_error = exc
    for w in res.warnings:
        warn(args, w)
    weather = _weather_json(s, obs)
    if args.json:
        print_json({"log": args.log, "scenario": s.name, "readings": res.readings,
                    "observations": res.observations, "method": "exact (location, flux)",
                    **_placed_json(args, s), "unit": "mg m^-2 s^-1",
                    "mass_unit": f"t {s.gas.name} per year",
                    "t_per_year_per_unit_flux": t, "flux": res.flux.as_dict(t),
                    "prior": res.prior.as_dict(t),
                    "location": {"top": [{"cell": list(c), "p": q} for c, q in res.top(10)],
                                 "entropy_nats": res.location_entropy,
                                 "p": res.map_of(s.grid.nx, s.grid.ny).tolist()},
                    "background_ppm": (None if res.background is None else
                                       {"mean": res.background[0], "sd": res.background[1]}),
                    "weather": weather,
                    "model_fits": res.model_fits, "chi_square": res.chi_square,
                    "warnings": warnings_said(args),
                    "plot": None if plot_error or not args.plot else args.plot})
    else:
        print(f"{args.log}: {_averaged(res.readings, res.observations)}; scenario {s.name}; "
              "the source at one of "
              f"{len(res.cells)} candidate cells")
        from fluxpilot.cli.main import probability_text
        print("most probable source cells:  " + "  ".join(
            f"{_cell(c)} {probability_text(q)}" for c, q in res.top(5)))
        if isinstance(weather["stability"], dict):     # summed out: say how they weigh
            print("stability classes (summed out):  " + "  ".join(
                f"{k} {q:.3f}" for k, q in weather["stability"].items()))
        print(f"{'':29}{'median':>10}{'mean':>11}   90% credible interval")
        for label, summary in (("flux", res.flux), ("prior", res.prior)):
            for unit, f in (("mg m^-2 s^-1", 1.0), (f"t {s.gas.name}/yr", t)):
                print(_summary_row(label, unit, summary, f))
                label = ""
        if res.background is not None:
            print(_background_line(res.background, s, obs))
        if args.plot and plot_error is None:
            print(f"wrote {args.plot}")
    sys.stdout.flush()
    if plot_error is not None:
        raise plot_error
    return 0


# -- plan ----------------------------------------------------------------------------------

def cmd_plan(args) -> int:
    from fluxpilot.cli.main import (_warn_off_plume, _world_json, check_not_an_input,
                                    drawn_world, finishing, named_start, policy_flight,
                                    readings_note, resolve_policy_arg, start_name,
                                    start_words, warn, world_words, write_stdout)
    from fluxpilot.errors import FluxpilotError, ScenarioError
    from fluxpilot.files import check_writable, write_text
    from fluxpilot.survey.missions import plan_kml, plan_qgc
    from fluxpilot.survey.plans import flight_plan, format_plan_csv, plan_geojson

    named_by_out = args.format is None
    args.format = plan_format(args.format, None if args.out == "-" else args.out)
    resolved = resolve_policy_arg(args.policy, args.scenario)
    s, policy = _with_site(args, resolved.scenario), resolved.policy
    start = named_start(args, s)
    if args.format in LONLAT_FORMATS and not s.site.has_origin:
        where = (f"the run's scenario ({args.policy}/scenario.toml)" if resolved.run is not None
                 else f"the scenario {s.name!r}")
        what, other = ((f"--out {args.out} names the {args.format} format, which",
                        "an --out ending in .csv (metres)") if named_by_out else
                       (f"--format {args.format}", "--format csv (metres)"))
        raise ScenarioError("site.origin_lat_deg", None, f"{what} needs longitude and "
                            f"latitude, and {where} has no site origin: give --origin LAT,LON "
                            "(the grid's (0, 0) corner), use a scenario that has [site] "
                            f"origin_lat_deg and origin_lon_deg, or {other}")
    if args.out == "-":
        args.out = None  # standard output, as without --out
    if args.json and not args.out:
        raise FluxpilotError("--json prints a summary of the plan written with --out FILE; "
                             "without --out the plan itself goes to standard output")
    if args.home_amsl_m is not None and args.format != "qgc":
        # the other formats have no home position: the option would change nothing
        raise FluxpilotError(f"--home-amsl-m sets a QGroundControl plan's home altitude; a "
                             f"{args.format} plan has none: leave it out, or write --format "
                             "qgc (an --out ending in .plan)")
    if args.force and not args.out:
        raise FluxpilotError("--force overwrites the --out file; the plan goes to standard "
                             "output here (no --out, or --out -), which has nothing to "
                             "overwrite: leave --force out")
    if args.out:
        check_not_an_input(args, args.out)
        check_writable(args.out, force=args.force)
    with working_note(f"fluxpilot {args.command}"):
        flight = policy_flight(resolved, start)
    cells = flight.cells
    world = drawn_world(s, policy, flight, 0)
    note = world or readings_note(resolved, start, flight, 0)
    where = start_words(args.start, start, cells[0])
    _warn_off_plume(args, resolved, cells, f"from {where}")
    plan = flight_plan(cells, s, rotation_deg=args.rotation_deg)
    if s.site.has_origin:
        _warn_plane(args, s)
    if args.format == "qgc":
        doc = plan_qgc(plan, s, rotation_deg=args.rotation_deg,
                       home_amsl_m=args.home_amsl_m or 0.0)
        if not doc["geoFence"]["polygons"]:
            warn(args, "the grid crosses the 180th meridian: the plan has no geofence, since "
                 "PX4 tests a fence polygon in plain longitude and would read the grid's "
                 "outline as the rest of the world; draw one in QGroundControl if you need it")
        text = json.dumps(doc, indent=1) + "\n"
    elif args.format == "kml":
        text = plan_kml(plan, s, rotation_deg=args.rotation_deg,
                        name=f"fluxpilot: {policy.name} from {where}",
                        description=f"scenario {s.name}, start cell {tuple(cells[0])}, "
                        f"grid turned "
                        f"{args.rotation_deg:g} degrees from north"
                        # the file that goes to the field says which world it was planned in
                        + ("" if world is None else f"; {world_words(s, flight)} (grid frame)"))
    elif args.format == "geojson":
        props = {"policy": policy.name, "start": list(start),
                 "start_name": start_name(args, s),
                 "start_cell": list(cells[0]),
                 "scenario": s.name, "speed_m_s": s.flight.speed_m_s,
                 "hover_s_per_observation": s.sensor.sampling_time_s,
                 # the layout the positions need: infer and next want them again
                 "origin_lat_deg": s.site.origin_lat_deg,
                 "origin_lon_deg": s.site.origin_lon_deg, "rotation_deg": args.rotation_deg}
        if resolved.run is not None:
            props.update(run=str(args.policy), reward=getattr(resolved.run.config, "reward", None))
        if world is not None:           # one drawn flight's plan: which world (grid frame)
            props["world"] = _world_json(flight)
        text = json.dumps(plan_geojson(plan, props), indent=1) + "\n"
    else:
        text = format_plan_csv(plan)
    turned = None
    if args.rotation_deg:
        from fluxpilot.config.distributions import Distribution

        wind = s.weather.wind_direction_deg
        turned = f"the grid is turned {args.rotation_deg:g} degrees from north: the scenario's "
        if isinstance(wind, Distribution):     # a range of directions turns as a whole
            sign = "+" if args.rotation_deg > 0 else "-"
            turned += (f"wind from d degrees in the grid frame ({wind.kind} "
                       f"{list(wind.params)}) is a wind from d {sign} "
                       f"{abs(args.rotation_deg):g} degrees true")
        else:
            turned += (f"wind from {wind:g} degrees (grid frame) is a wind from "
                       f"{wrap_degrees(wind + args.rotation_deg):g} degrees true")
    if not args.out:
        write_stdout(text)
        # a fixed path's own first cell, as the summary with --out names it: a start that
        # does not apply had gone without a word where the plan went to standard output
        moved = (None if tuple(int(v) for v in cells[0]) == tuple(int(v) for v in start)
                 else f"flight plan of {args.policy} from {where}")
        with finishing(args, "the plan on standard output"):
            for line in (moved, note, turned):
                if line:
                    print(line, file=sys.stderr)     # stdout holds the plan itself
        return 0
    write_text(args.out, text, force=args.force)
    with finishing(args, args.out):
        return _planned(args, s, policy, start, cells, plan, world, flight, where, note,
                        turned)


def _planned(args, s, policy, start, cells, plan, world, flight, where, note, turned) -> int:
    """``plan``'s summary of the plan it wrote to ``--out``."""
    from fluxpilot.cli.main import _world_json, print_json, start_name, warnings_said

    total = plan.duration_s
    if args.json:
        print_json({"out": args.out, "format": args.format, "policy": policy.name,
                    "scenario": s.name, "start": list(start), "start_name": start_name(args, s),
                    "start_cell": list(cells[0]), "waypoints": len(plan),
                    "observations": int(plan.observations.sum()), "duration_s": float(total),
                    "return_m": plan.return_m,
                    "path": [list(c) for c in cells], "rotation_deg": args.rotation_deg,
                    "origin": _origin_json(s),
                    # the home altitude a QGroundControl plan holds (0 unless given)
                    "home_amsl_m": (args.home_amsl_m or 0.0) if args.format == "qgc" else None,
                    **({} if world is None else {"world": _world_json(flight)}),
                    "warnings": warnings_said(args)})
        for line in (note, turned):     # the world's wind is in the grid frame: say so
            if line:
                print(line, file=sys.stderr)
        return 0
    from fluxpilot.survey.missions import plan_words
    print(f"flight plan of {args.policy} from {where}: {plan_words(plan, s)} -> {args.out}")
    for line in (note, turned):
        if line:
            print(line)
    return 0


PLAN_FORMATS = {"csv": (".csv",), "geojson": (".geojson", ".json"), "qgc": (".plan",),
                "kml": (".kml",)}
"""The formats ``plan`` writes and the file extensions that name them."""


def plan_format(given: str | None, out: str | None) -> str:
    """The format a plan is written in: ``--format``, else the one ``--out``'s extension
    names, else csv. A ``--format`` that another format's extension contradicts (``--format
    csv --out x.kml``) is a :class:`~fluxpilot.errors.FluxpilotError`.

    Examples
    --------
    >>> plan_format(None, "survey.plan"), plan_format(None, "plan.txt"), plan_format("kml", None)
    ('qgc', 'csv', 'kml')
    """
    from fluxpilot.errors import FluxpilotError

    ext = os.path.splitext(out or "")[1].lower()
    named = next((f for f, exts in PLAN_FORMATS.items() if ext in exts), None)
    if given is None:
        return named or "csv"
    if named is not None and named != given:
        raise FluxpilotError(f"--format {given} and --out {out}: the extension {ext} is "
                             f"for {named}; give --format {named}, or an --out ending in "
                             f"{' or '.join(PLAN_FORMATS[given])}")
    return given


# -- next ----------------------------------------------------------------------------------

def cmd_next(args) -> int:
    from fluxpilot.cli.main import (_warn_off_plume, policy_path, print_json, resolve_policy_arg,
                                    warn, warnings_said)
    from fluxpilot.errors import FluxpilotError
    from fluxpilot.survey.infer import fit_warnings, log_warnings
    from fluxpilot.survey.logs import group_readings
    from fluxpilot.survey.plans import next_step

    resolved = resolve_policy_arg(args.policy, args.scenario)
    s = _with_stability(args, _with_lag(args, _with_site(args, resolved.scenario)))
    log = _read_log(args, s)
    if args.rotation_deg and not (log.geographic or s.site.has_origin):
        # infer refuses it on such a log; here it would only turn a lon/lat never printed
        raise FluxpilotError(f"{log.name}: --rotation-deg places readings given in lat/lon "
                             "on the grid and turns the next waypoint's lon/lat, and this "
                             "log's positions are grid metres (x_m, y_m) with no site origin: "
                             "give --origin LAT,LON for the waypoint in lon/lat, or leave "
                             "--rotation-deg out")
    if log.geographic or s.site.has_origin:     # lat/lon read, or the waypoint's printed
        _warn_plane(args, s)
    drone = _drone_under_lag(log, s)
    if drone is not None and log.dead_reckoned and log.line is not None \
            and int(log.line[-1]) in log.dead_reckoned:
        # the lag places the readings elsewhere, and the warning names those; the drone is
        # placed by the last reading's own fix, which no reading may be placed by yet
        warn(args, f"{log.name}: the drone's position, the fix of its last reading "
             f"({log.line_name} {int(log.line[-1])}), is one the flight controller "
             "dead-reckoned (dead_reckoning: no GPS or other aid), which drifts: check that "
             f"the drone is at cell {_cell(drone[0])}, where the next waypoint is flown from")
    if drone is not None and drone[2]:
        return _all_in_the_inlet(args, s, log, resolved.policy.name, drone)
    with working_note(f"fluxpilot {args.command}"):    # grouping compiles kernels too
        obs = group_readings(log, s)
        if len(obs):
            # the plume the belief steers by is infer's: the same doubts about the readings'
            # unit, the model's fit and how the log was flown (a log in mg m^-3 had steered
            # silently); readings that infer refuses, next refuses in infer's words
            for w in fit_warnings(obs, s) + log_warnings(obs, s):
                warn(args, w)
        if len(obs) and resolved.footprint is not None:
            # one flight's observations: those flown (the counted ones), then the plan's
            # rest of the budget (the whole plan beside them had counted up to twice the
            # budget); a survey has no one plume to warn of, and its simulated rest of the
            # flight had been flown for nothing (and refused where its posterior was past
            # double precision)
            first = (int(obs.cell[0][0]), int(obs.cell[0][1]))
            flown = np.asarray(obs.cell)[obs.flight_observations()][:s.flight.observations]
            rest = np.asarray(policy_path(resolved, first)).reshape(-1, 2)[len(flown):]
            _warn_off_plume(args, resolved, np.concatenate([flown, rest]),
                            f"from the flight's first cell {first}")
        st = next_step(resolved.policy, obs, s, rng=np.random.default_rng(INFER_SEED),
                       rotation_deg=args.rotation_deg,
                       drone=None if drone is None else drone[:2],
                       trace=None if drone is None else drone[3])
    if st.unread:
        cells = " and ".join(_cell(c) for c in st.unread)
        warn(args, f"{log.name}: under an inlet lag of {s.sensor.inlet_lag_s:g} s the drone "
             f"has hovered at cell{'s' if len(st.unread) > 1 else ''} {cells} since the "
             "newest reading's air was sampled, none of "
             f"{'their' if len(st.unread) > 1 else 'its'} readings logged yet: the "
             "observations are counted by the drone's position fixes, and the next waypoint "
             "steers by a belief without them")
    if len(obs) and not s.source.known:
        _warn_class_doubt(args, resolved.policy, log, obs, s, st)
    per = st.per_observation
    # the waypoint of an unfinished observation's readings so far may change once it is
    # whole, unless the policy reads only the cell and the step (a table, a fixed path)
    # (under a lag also where the drone is elsewhere than the readings: S s of them are
    # still in the inlet)
    provisional = ((bool(st.readings_missing)
                    or (drone is not None and tuple(drone[0]) != tuple(st.cell)))
                   and not st.done
                   and not getattr(resolved.policy, "cell_and_time_only", False))
    if args.json:
        print_json({
            "log": args.log, "scenario": s.name, "policy": resolved.policy.name,
            "readings": int(obs.readings.sum()),
            "observations": st.observations, "budget": st.budget, "cell": list(st.cell),
            "uncounted_observations": st.passes, "readings_per_observation": per,
            "readings_missing": st.readings_missing, "wait_s": st.wait_s, "done": st.done,
            "provisional": provisional,
            "action": st.action, "next_cell": None if st.next_cell is None else list(st.next_cell),
            "x_m": st.x_m, "y_m": st.y_m, "z_m": st.z_m, "lon": st.lon, "lat": st.lat,
            "transit_s": st.transit_s, "hover_s": st.hover_s,
            "inlet_lag_s": s.sensor.inlet_lag_s, "in_the_inlet": st.in_the_inlet,
            # under a lag, where the last position fix is (the readings' cells lag behind)
            "drone_cell": None if drone is None else list(drone[0]),
            "unread_cells": [list(c) for c in st.unread],
            "warnings": warnings_said(args)})
        return 0
    count = (f"{st.observations} of {st.budget} observations so far" if st.observations <=
             st.budget else f"{st.observations} observations, more than the flight's "
             f"{st.budget}")
    print(f"{args.log}: {int(obs.readings.sum())} readings, {count}; the drone is at cell "
          f"{_cell(st.cell if drone is None else drone[0])}")
    if st.passes:
        one = st.passes == 1
        print(f"  {st.passes} stretch{'' if one else 'es'} of readings (in transit between "
              f"waypoints, under half an observation's {per}; after an observation before "
              "leaving; or after the flight's last observation) "
              f"{'is' if one else 'are'} assimilated, not counted as observations")
    if st.in_the_inlet:
        print(f"  the readings logged are the air of {s.sensor.inlet_lag_s:g} s before (the "
              f"inlet lag): those of cell {_cell(st.cell)}, where the last position fix is, "
              "are still in the inlet")
    if st.readings_missing:
        print(f"first finish observation {st.observations} at cell {_cell(st.cell)}: "
              f"{st.readings_missing} more of its {per} readings ({st.wait_s:.4g} s)")
    if st.done:
        print(f"the flight's {st.budget} observations are taken: return and land")
        return 0
    where = f"x {st.x_m:g} m, y {st.y_m:g} m, z {st.z_m:g} m"
    if st.lon is not None:
        where += f" (lon {st.lon:.7f}, lat {st.lat:.7f})"
    print(f"next: {st.action} -> cell {_cell(st.next_cell)} at {where}")
    print(f"  fly {st.transit_s:g} s, then hover {st.hover_s:g} s ({per} readings) for "
          f"observation {st.observations + 1} of {st.budget}")
    if provisional:
        # a policy that reads the belief steers by readings still to come (infotaxis changed
        # its answer in 4 of 48 such asks once the observation was whole)
        print(f"  (from the readings so far: a policy that reads the belief may choose "
              f"otherwise once observation {st.observations} is finished; ask again then)")
    return 0


def _drone_under_lag(log, s) -> tuple[tuple[int, int], float, bool, tuple] | None:
    """Under an inlet lag (``sensor.inlet_lag_s``, ``--lag-s``) in a log with times: the
    cell of the last position fix, the seconds since the drone arrived in it, whether the
    log is shorter than the lag (no reading's air sampled at a fix yet), and the drone's
    visits by its fixes (:func:`~fluxpilot.survey.logs.drone_visits`, ``next_step``'s
    ``trace``); None without a lag (the readings' own positions say where the drone is)."""
    from fluxpilot.model.grid import cell_of
    from fluxpilot.survey.logs import drone_visits

    if not s.sensor.inlet_lag_s or log.time_s is None or not len(log):
        return None
    g = s.grid
    ci, cj = cell_of(log.x_m, log.y_m, cell_size_m=g.cell_size_m, nx=g.nx, ny=g.ny)
    t = np.asarray(log.time_s, dtype=float)
    here = (ci == ci[-1]) & (cj == cj[-1])
    first = int(np.flatnonzero(~here)[-1]) + 1 if not here.all() else 0
    return ((int(ci[-1]), int(cj[-1])), float(t[-1] - t[first]),
            bool(t[-1] - t[0] < s.sensor.inlet_lag_s), drone_visits(log, s))


def _all_in_the_inlet(args, s, log, policy: str, drone) -> int:
    """``next`` on a log shorter than the inlet lag: the drone's first observation, none of
    its readings in (an error before: "the inlet lag is longer than the whole log")."""
    from fluxpilot.cli.main import print_json, warnings_said
    from fluxpilot.survey.logs import readings_per_observation
    from fluxpilot.survey.plans import inlet_wait

    (x, y), since = drone[:2]
    per = readings_per_observation(log, s)         # at the log's own rate, as next counts
    wait = inlet_wait(s, per, since)
    if args.json:
        print_json({
            "log": args.log, "scenario": s.name, "policy": policy, "readings": 0,
            "observations": 1,
            "budget": s.flight.observations, "cell": [x, y], "uncounted_observations": 0,
            "readings_per_observation": per, "readings_missing": per, "wait_s": wait,
            "done": False, "provisional": False, "action": None, "next_cell": None,
            "x_m": None, "y_m": None, "z_m": None, "lon": None, "lat": None,
            "transit_s": None, "hover_s": None, "inlet_lag_s": s.sensor.inlet_lag_s,
            "in_the_inlet": True, "drone_cell": [x, y], "warnings": warnings_said(args)})
        return 0
    print(f"{args.log}: the drone is at cell {_cell((x, y))}; every reading logged is still "
          f"air of before its first position fix (an inlet lag of {s.sensor.inlet_lag_s:g} "
          "s)")
    print(f"first finish observation 1 at cell {_cell((x, y))}: all {per} of its readings "
          f"({wait:.4g} s); then ask again for the next waypoint")
    return 0


# -- parsers -------------------------------------------------------------------------------

def add_commands(sub, command) -> None:
    """Add the ``simulate``, ``infer``, ``plan`` and ``next`` subparsers and their handlers.

    Parameters
    ----------
    sub : argparse._SubParsersAction
        The subparsers of the ``fluxpilot`` parser.
    command : callable(name) -> decorator
        Registers a handler ``f(args) -> exit status`` under a command name.
    """
    from fluxpilot.agents import POLICIES

    start_help = "named start of the scenario (upwind, crosswind, downwind) or cell indices X,Y"
    from fluxpilot.cli.main import add_scenario
    policy_help = ("a run folder written by `fluxpilot train`, path:FILE (a plan or cells "
                   "x,y;x,y;...), or a baseline: " + ", ".join(POLICIES))

    p = sub.add_parser("simulate", help="fly a policy over the plume and write its raw readings",
                       description="Simulate a flight of POLICY over the scenario's plume and "
                       "write its raw sensor readings (samples_per_observation per location "
                       "at 1 / sample_interval_s Hz, 12 at 0.1 Hz in the paper) as a flight log "
                       "CSV.")
    p.add_argument("policy", metavar="POLICY", help=policy_help)
    p.add_argument("--start", required=True, metavar="NAME|X,Y", help=start_help)
    p.add_argument("--flux", type=_flux, required=True, metavar="F",
                   help="true source flux in mg m^-2 s^-1")
    p.add_argument("--seed", type=_seed, default=0, metavar="S", help="random seed (default 0)")
    p.add_argument("--out", required=True, metavar="LOG.csv",
                   help="flight log to write (- for standard output)")
    p.add_argument("--force", action="store_true", help="overwrite an existing output file")
    add_scenario(p, run=True)
    p.add_argument("--json", action="store_true",
                   help="print what was simulated (path, readings) as JSON")
    command("simulate")(cmd_simulate)

    p = sub.add_parser("infer", help="estimate the source flux from a flight log",
                       description="Assimilate a flight log (whole-flight ES-MDA, and the exact "
                       "posterior beside it) and print the posterior median, mean and 90% "
                       "credible interval of the source cell's flux in mg m^-2 s^-1 and in t "
                       "per year.")
    p.add_argument("log", metavar="LOG.csv",
                   help="flight log (see the README's Field use); - reads standard input")
    add_scenario(p, run=False)
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--sequential", action="store_true",
                   help="ES-MDA one observation at a time in flight order (the paper's scheme: "
                   "about the exact posterior's width on hotspot flights, but its median moves "
                   "with the ensemble's sampling, and its 90%% interval held 84 of 100 "
                   "simulated methane flights' truths) instead of all at once")
    p.add_argument("--plot", metavar="FILE.png",
                   help="draw prior vs posterior and the flight over the field (a source at an "
                   "unknown cell: the posterior map of its cell) to this file (.png, .pdf or "
                   ".svg); the result is printed even when the figure cannot be written")
    p.add_argument("--force", action="store_true", help="overwrite an existing output file")
    _add_log_options(p)
    _add_site_options(p)
    command("infer")(cmd_infer)

    p = sub.add_parser("plan", help="write the waypoints of a policy's flight",
                       description="Waypoints of the path POLICY flies from START, with arrival "
                       "and hover times: CSV in metres (and lon/lat with a site origin: the "
                       "scenario's [site] or --origin), GeoJSON, a QGroundControl .plan "
                       "mission or a KML for Google Earth.")
    p.add_argument("policy", metavar="POLICY", help=policy_help)
    add_scenario(p, run=True)
    p.add_argument("--start", required=True, metavar="NAME|X,Y", help=start_help)
    p.add_argument("--format", choices=tuple(PLAN_FORMATS), default=None,
                   help="csv, geojson, qgc (a QGroundControl .plan mission) or kml (Google "
                   "Earth); all but csv need a site origin. Default: the one --out's "
                   "extension names (.csv, .geojson or .json, .plan, .kml), else csv")
    p.add_argument("--out", metavar="FILE", default=None,
                   help="write here (default, or -: standard output)")
    p.add_argument("--json", action="store_true",
                   help="with --out, print a summary of the plan (waypoints, duration) as JSON")
    p.add_argument("--force", action="store_true", help="overwrite an existing output file")
    _add_site_options(p)
    p.add_argument("--home-amsl-m", type=_amsl_m, default=None, metavar="M",
                   help="qgc: altitude of the take-off point above sea level, for the "
                   "planned home position (default 0; waypoint altitudes are relative to home)")
    command("plan")(cmd_plan)

    p = sub.add_parser("next", help="the next waypoint of an ongoing flight",
                       description="From a partial flight log (the drone's position, the "
                       "observations so far and the belief they give), print the next waypoint "
                       "of POLICY.")
    p.add_argument("policy", metavar="POLICY", help=policy_help)
    p.add_argument("--log", required=True, metavar="LOG.csv",
                   help="the flight's log so far (- reads standard input)")
    add_scenario(p, run=True)
    p.add_argument("--json", action="store_true", help="print the next waypoint as JSON")
    _add_log_options(p)
    _add_site_options(p)
    command("next")(cmd_next)


def _add_log_options(p) -> None:
    from fluxpilot.survey.formats import FORMATS
    p.add_argument("--format", choices=FORMATS, default=None,
                   help="the log's format (default: .ulg or the ULog header means ulog, a CSV "
                   "header with latitude and longitude gasflux, else fluxpilot)")
    p.add_argument("--log-map", metavar="FILE.toml", default=None,
                   help="a TOML file whose [log] table names the log's columns or topics "
                   "(see the README's Field use)")
    p.add_argument("--gas-column", metavar="NAME", default=None,
                   help="gasflux: the column of the gas reading in ppm (default: the "
                   "scenario's gas, e.g. co2)")
    p.add_argument("--gas-field", metavar="TOPIC.FIELD", default=None,
                   help="ulog: the topic and field of the gas reading in ppm")
    p.add_argument("--lag-s", type=_nonneg_seconds, default=None, metavar="S",
                   help="inlet lag: a reading logged at t was sampled where the drone was at "
                   "t - S (default: the scenario's sensor.inlet_lag_s, 0)")
    p.add_argument("--trim-off-grid", action="store_true",
                   help="leave out the readings off the grid before the log's first reading "
                   "on it and after its last (the flight to and from a launch point off the "
                   "grid), with a warning; without it they are refused, since a wrong "
                   "--origin, --rotation-deg or grid puts readings off it too")
    p.add_argument("--stability", type=_stability, default=None, metavar="CLASS",
                   help="the flight's stability class, A-F, 1-6 or a name such as neutral (a "
                   "log carries none): needed where the "
                   "scenario's varies between flights and the source is known, e.g. the class "
                   "`simulate` reports; at an unknown cell infer sums the classes out and "
                   "next steers by the most probable, warning where another would move the "
                   "waypoint (default: the scenario's)")


def _add_site_options(p) -> None:
    p.add_argument("--origin", type=_origin, default=None, metavar="LAT,LON",
                   help="WGS84 degrees of the grid's (0, 0) corner (default: the scenario's "
                   "[site])")
    p.add_argument("--rotation-deg", type=_rotation, default=0.0, metavar="DEG",
                   help="bearing of the grid's +y axis, degrees clockwise from north "
                   "(default 0: x east, y north); the scenario's wind turns with the grid")

