"""`fluxpilot simulate`, `infer`, `plan` and `next`; bad input; the README's field session."""

import contextlib
import io
import json
import math
import os
import re
import subprocess
import sys
import tempfile
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fluxpilot.survey import logs as fieldlog
from fluxpilot.cli.main import main
from fluxpilot.errors import FluxpilotError
from fluxpilot.config import PAPER, Scenario, load_scenario

README = Path(__file__).resolve().parents[1] / "README.md"
SITE_TOML = 'name = "demo"\n[site]\norigin_lat_deg = 59.94\norigin_lon_deg = 10.72\n'
SMALL = ["--episodes", "3000", "--batch", "500", "--epsilon-decay", "0.999", "--quiet"]


def _run(argv) -> tuple[int, str, str]:
    """Run the CLI in-process; an unexpected exception propagates (and fails the test)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main([str(a) for a in argv])
    return code, out.getvalue(), err.getvalue()


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    d = tmp_path_factory.mktemp("site")
    (d / "site.toml").write_text(SITE_TOML)
    return d / "site.toml"


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory, site):
    out = tmp_path_factory.mktemp("runs") / "kl"
    code, _, err = _run(["train", "--reward", "kl", "--scenario", site, "--out", out, *SMALL])
    assert code == 0, err
    return out


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    p = tmp_path_factory.mktemp("logs") / "flight.csv"
    code, out, err = _run(["simulate", "optimal", "--start", "upwind", "--flux", "250",
                           "--seed", "3", "--out", p])
    assert code == 0, err
    return p


# -- simulate -------------------------------------------------------------------------------

def test_simulate_writes_the_raw_readings(flight):
    log = fieldlog.read_log(flight, PAPER)
    assert len(log) == 16 * 12
    assert flight.read_text().splitlines()[0] == "x_m,y_m,z_m,time,co2_ppm"
    np.testing.assert_allclose(np.diff(log.time_s[:12]), 10.0)   # 0.1 Hz


def test_a_last_line_without_its_line_end_is_left_out_and_said(tmp_path, flight):
    # a log read while it is written (next, in flight) ends in a line cut short: 608.8192
    # read as 60 had moved the flux from 249 to 193 with nothing said
    lines = flight.read_text().splitlines(keepends=True)
    whole, cut = tmp_path / "whole.csv", tmp_path / "cut.csv"
    whole.write_text("".join(lines[:61]))
    cut.write_text("".join(lines[:61]) + lines[61][:-5])
    assert lines[61][:-5].count(",") == 4                   # the cut is inside its ppm value
    done = {}
    for p in (whole, cut):
        code, out, err = _run(["infer", p, "--json"])
        assert code == 0, err
        done[p.name] = json.loads(out)
    assert done["cut.csv"]["exact"] == done["whole.csv"]["exact"]
    assert done["cut.csv"]["readings"] == done["whole.csv"]["readings"] == 60
    said = "cut.csv, line 62: has no line end, as a line still being written has"
    assert any(said in w for w in done["cut.csv"]["warnings"]), done["cut.csv"]["warnings"]
    assert not done["whole.csv"]["warnings"]
    code, out, err = _run(["next", "optimal", "--log", cut])
    assert code == 0 and said in err, err
    # a header and one unended reading: no readings, and why
    one = tmp_path / "one.csv"
    one.write_text(lines[0] + lines[1].rstrip("\n"))
    code, _, err = _run(["infer", one])
    assert code == 2 and "its one reading, line 2, has no line end" in err, err
    # the last break inside a quoted field is no line end: the record is whole
    quoted = fieldlog.parse_log('x,y,z,c,note\n250,750,10,612.5,ok\n250,750,10,598,"two\nlines"',
                                PAPER, columns={"x_m": "x", "y_m": "y", "z_m": "z",
                                                "co2_ppm": "c"})
    assert len(quoted) == 2 and quoted.cut_line is None


def test_a_drift_over_a_cell_edge_mid_hover_stays_in_its_visit(tmp_path, flight):
    # two readings of observation 2 drifted 60 m into the next cell: the visit was cut into
    # 5 | 2 | 5 readings, none counted, so next stepped the policy one observation behind
    # (15 of 16, and a 17th waypoint asked for) and infer read 18 observations
    lines = flight.read_text().splitlines(keepends=True)
    for i in (18, 19):
        cells = lines[i].split(",")
        cells[0] = f"{float(cells[0]) + 60:.3f}"
        lines[i] = ",".join(cells)
    drift = tmp_path / "drift.csv"
    drift.write_text("".join(lines))
    code, out, err = _run(["next", "optimal", "--log", drift, "--json"])
    assert code == 0, err
    step = json.loads(out)
    assert step["observations"] == 16 and step["done"] and step["uncounted_observations"] == 0
    code, out, err = _run(["infer", drift, "--json"])
    assert code == 0 and json.loads(out)["observations"] == 16, err
    # asked mid-observation, the waypoint of a policy that reads the belief is said to be
    # the readings-so-far one; a fixed path's (optimal: cell and step only) cannot change
    part = tmp_path / "part.csv"
    part.write_text("".join(lines[:21]))
    for policy, provisional in (("tomax", True), ("optimal", False)):
        code, out, err = _run(["next", policy, "--log", part])
        assert code == 0 and "first finish observation 2 at cell (1, 9): 4 more" in out, out
        said = "may choose otherwise once observation 2 is finished; ask again then" in out
        assert said is provisional, (policy, out)
        code, out, err = _run(["next", policy, "--log", part, "--json"])
        assert json.loads(out)["provisional"] is provisional


def test_heights_away_from_the_altitude_are_said_at_an_unknown_cell_and_by_next(tmp_path):
    # the altitude check was the known source's alone: a survey log 350 m up (heights above
    # sea level) was blamed on the wind or the source, and next steered on it without a word
    log = tmp_path / "sv.csv"
    assert _run(["simulate", "infotaxis", "--scenario", "survey", "--start", "downwind",
                 "--flux", "250", "--seed", "6", "--out", log])[0] == 0
    lines = log.read_text().splitlines(keepends=True)
    z = lines[0].split(",").index("z_m")
    for i in range(1, len(lines)):
        cells = lines[i].split(",")
        cells[z] = f"{float(cells[z]) + 350:.3f}"
        lines[i] = ",".join(cells)
    high = tmp_path / "high.csv"
    high.write_text("".join(lines))
    said = "about 350 m away from the scenario's flight altitude of 10 m"
    code, out, err = _run(["infer", high, "--scenario", "survey", "--json"])
    assert code == 0 and any(said in w and "above sea level" in w
                             for w in json.loads(out)["warnings"]), out
    part = tmp_path / "part.csv"
    part.write_text("".join(lines[:85]))
    code, out, err = _run(["next", "infotaxis", "--scenario", "survey", "--log", part])
    assert code == 0 and said in err, err


def test_every_commands_json_names_its_start(tmp_path):
    # policy, plan and simulate had given start and start_cell, but no start_name
    for start, name in (("upwind", "upwind"), ("upwind ", "upwind"), ("3,4", None)):
        for cmd in (["policy", "tomax"], ["plan", "tomax", "--out", tmp_path / "p.csv"],
                    ["simulate", "tomax", "--flux", "250", "--out", tmp_path / "s.csv"],
                    ["evaluate", "tomax", "--flights", "2"]):
            code, out, err = _run([*cmd, "--start", start, "--json", "--force"][
                :None if cmd[0] in ("plan", "simulate") else -1])
            assert code == 0, err
            assert json.loads(out)["start_name"] == name, cmd


def test_simulate_is_reproducible_and_never_overwrites_without_force(tmp_path, flight):
    p = tmp_path / "again.csv"
    assert _run(["simulate", "optimal", "--start", "upwind", "--flux", "250", "--seed", "3",
                 "--out", p])[0] == 0
    assert p.read_bytes() == flight.read_bytes()
    code, _, err = _run(["simulate", "grid", "--start", "upwind", "--flux", "250", "--out", p])
    assert code == 2 and "already exists" in err and "--force" in err
    assert p.read_bytes() == flight.read_bytes()
    assert _run(["simulate", "grid", "--start", "upwind", "--flux", "250", "--out", p,
                 "--force"])[0] == 0
    assert p.read_bytes() != flight.read_bytes()
    assert sorted(x.name for x in tmp_path.iterdir()) == ["again.csv"]   # no temporary left


def test_simulate_a_run_and_the_random_baseline(tmp_path, run_dir):
    assert _run(["simulate", run_dir, "--start", "0,9", "--flux", "100", "--out",
                 tmp_path / "rl.csv"])[0] == 0
    assert _run(["simulate", "random", "--start", "downwind", "--flux", "100", "--seed", "2",
                 "--out", tmp_path / "rnd.csv"])[0] == 0
    assert len(fieldlog.read_log(tmp_path / "rnd.csv", PAPER)) == 192


def test_simulate_logs_the_observations_a_closed_loop_policy_saw(tmp_path):
    # infotaxis picks each move from the readings so far: the log must hold those readings,
    # so that infer on it gives the belief the drone had (one stability class: the log
    # does not carry the flight's class, which the in-flight belief knows)
    from fluxpilot.agents import get_policy
    from fluxpilot.config import SURVEY
    from fluxpilot.config.scenario import Weather
    from fluxpilot.config.toml import scenario_to_toml
    from fluxpilot.env.dynamics import SamplingDynamics
    from fluxpilot.experiments.evaluation import fly_one

    s = SURVEY.replace(weather=Weather(wind_direction_deg={"uniform": [280.0, 360.0]},
                                       stability=3))
    scen, log = tmp_path / "one-class.toml", tmp_path / "flight.csv"
    scen.write_text(scenario_to_toml(s))
    assert _run(["simulate", "infotaxis", "--scenario", scen, "--start", "downwind",
                 "--flux", "250", "--seed", "0", "--out", log])[0] == 0
    s = load_scenario(scen)
    flight = fly_one(get_policy("infotaxis", s, None), SamplingDynamics(s, reward=None),
                     (9, 0), flux=250.0, rng=np.random.default_rng(0))
    obs = fieldlog.group_readings(fieldlog.read_log(log, s), s)
    assert [tuple(c) for c in obs.cell] == flight.cells
    np.testing.assert_allclose(obs.obs_ppm, flight.observed, atol=1e-3)   # the CSV's digits


@pytest.mark.parametrize("args, fragment", [
    (["nosuch", "--start", "upwind"], "unknown policy 'nosuch'"),
    (["grid", "--start", "north"], "--start = 'north' is not allowed: must be one of upwind"),
    (["grid", "--start", "10,3"], "inside the grid"),
])
def test_simulate_bad_policy_or_start(tmp_path, args, fragment):
    code, out, err = _run(["simulate", *args, "--flux", "250", "--out", tmp_path / "x.csv"])
    assert code == 2 and fragment in err and out == ""
    assert not (tmp_path / "x.csv").exists()


def test_simulate_flux_beyond_the_log_format(tmp_path):
    code, _, err = _run(["simulate", "tomax", "--start", "upwind", "--flux", "1e7", "--out",
                         tmp_path / "x.csv"])
    assert code == 2 and "100000 ppm" in err and not (tmp_path / "x.csv").exists()


def test_readings_clipped_at_0_ppm_are_warned_of_by_simulate_and_infer(tmp_path):
    # a noise sd of 5,000 ppm over a 400 ppm background: 90 of 192 readings written as 0, a
    # posterior (692 to 2,711) far above the true 250 and no word from either command
    noisy = tmp_path / "noisy.toml"
    noisy.write_text("[sensor]\nnoise_sd_ppm = 5000.0\n")
    log = tmp_path / "noisy.csv"
    code, _, err = _run(["simulate", "optimal", "--start", "upwind", "--flux", "250",
                         "--scenario", noisy, "--out", log])
    zeros = int(np.sum(fieldlog.parse_log(log.read_text(), PAPER).co2_ppm == 0.0))
    assert code == 0 and zeros > 0
    assert f"{zeros} of 192 readings fell below 0 ppm and are written as 0" in err
    res = json.loads(_run(["infer", log, "--scenario", noisy, "--json"])[1])
    assert any(w.startswith(f"{zeros} of 192 readings are exactly 0 ppm") for w in
               res["warnings"])
    clean = tmp_path / "clean.csv"
    code, _, err = _run(["simulate", "optimal", "--start", "upwind", "--flux", "250",
                         "--out", clean])
    assert code == 0 and "0 ppm" not in err
    assert not any("exactly 0 ppm" in w for w in
                   json.loads(_run(["infer", clean, "--json"])[1])["warnings"])
    # a background and noise that alone pass the log's limit are named, not the flux
    loud = tmp_path / "loud.toml"
    loud.write_text("[sensor]\nnoise_sd_ppm = 20000.0\n")
    code, _, err = _run(["simulate", "optimal", "--start", "upwind", "--flux", "1e-6",
                         "--scenario", loud, "--out", tmp_path / "x.csv"])
    assert code == 2 and "sensor.noise_sd_ppm = 20000 give readings up to" in err
    assert "flux = " not in err and not (tmp_path / "x.csv").exists()


def test_simulate_bad_flag_values_exit_2():
    for bad in (["--flux", "-1"], ["--flux", "nan"], ["--seed", "-3"]):
        with pytest.raises(SystemExit) as info:
            main(["simulate", "grid", "--start", "upwind", "--flux", "250", "--out", "x.csv",
                  *bad])
        assert info.value.code == 2


# -- infer ----------------------------------------------------------------------------------

def test_infer_text(flight):
    code, out, err = _run(["infer", flight])
    assert code == 0, err
    lines = out.splitlines()
    assert lines[0] == f"{flight}: 192 readings averaged into 16 observations; scenario paper"
    assert "90% credible interval" in lines[2]
    # the exact posterior, the referee, first: ES-MDA's linear updates can fail (warned)
    assert lines[3].startswith("exact   mg m^-2 s^-1") and lines[4].split()[:2] == ["t", "CO2/yr"]
    assert lines[5].startswith("ES-MDA  mg m^-2 s^-1") and lines[7].startswith("prior")
    assert not any(line.startswith("warning") for line in lines)
    # one observation in the singular (it had said "12 readings averaged into 1 observations")
    one = Path(flight).parent / "one.csv"
    one.write_text("".join(Path(flight).read_text().splitlines(True)[:13]))
    code, out, err = _run(["infer", str(one)])
    assert code == 0 and out.startswith(f"{one}: 12 readings averaged into 1 observation; "), err
    assert lines[1].endswith("ES-MDA 100 members x 4 iterations")


def test_infer_text_names_the_scenarios_step_limit(flight, tmp_path):
    held = tmp_path / "held.toml"
    held.write_text('name = "held"\n[assimilation]\nstep_limit = 3\n')
    code, out, err = _run(["infer", flight, "--scenario", held])
    assert code == 0, err
    assert out.splitlines()[1].endswith("4 iterations, steps limited to 3 in ln flux")
    code, out, err = _run(["infer", flight, "--scenario", held, "--json"])
    assert code == 0 and json.loads(out)["step_limit"] == 3.0, err


def test_infer_json_reports_both_posteriors_in_both_units(flight):
    code, out, _ = _run(["infer", flight, "--json"])
    data = json.loads(out)
    assert code == 0 and data["observations"] == 16 and data["readings"] == 192
    assert data["source_cell"] == [1, 8] and data["cell_area_m2"] == 10000.0
    for key in ("enkf", "exact"):
        lo, hi = data[key]["interval90"]
        assert lo < data[key]["median"] < hi and lo < 250.0 < hi
        t = data[key]["t_per_year"]
        assert t["median"] == pytest.approx(data[key]["median"] * 315.576)
    assert data["crossed_plume"] and data["constrained"] and data["warnings"] == []
    assert data["weather"] == {"wind_speed_m_s": [4.0] * 16, "wind_direction_deg": [320.0] * 16,
                               "stability": "B"}


def test_infer_warns_when_the_log_never_crossed_the_plume(tmp_path):
    p = tmp_path / "far.csv"
    p.write_text("x_m,y_m,z_m,co2_ppm\n" + "950,950,10,401.5\n" * 24)
    code, out, err = _run(["infer", p])
    assert code == 0 and "warning" not in out      # warnings go to stderr, results to stdout
    assert "fluxpilot infer: warning: the log never crossed the plume" in err
    assert "fluxpilot infer: warning: the data cannot constrain the flux" in err
    assert _run(["infer", p, "--strict"])[0] == 3  # --strict: a warning fails the command
    data = json.loads(_run(["infer", p, "--json"])[1])
    assert not data["crossed_plume"] and not data["constrained"]


def test_infer_plot_and_force(tmp_path, flight):
    png = tmp_path / "post.png"
    assert _run(["infer", flight, "--plot", png])[0] == 0
    data = png.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20000
    code, _, err = _run(["infer", flight, "--plot", png])
    assert code == 2 and "--force" in err and png.read_bytes() == data
    assert _run(["infer", flight, "--plot", png, "--force"])[0] == 0
    assert [p.name for p in tmp_path.iterdir()] == ["post.png"]


def test_infer_plot_draws_the_field_under_the_wind_the_inference_used(tmp_path):
    # a known source under weather drawn per flight: the figure has no one field to draw
    # unless the log carries its wind; with it, the field is the log's mean wind's
    from fluxpilot.survey.logs import group_readings, read_log
    from fluxpilot.viz.survey import field_scenario

    scen, log = tmp_path / "vary.toml", tmp_path / "f.csv"
    scen.write_text('name = "vary"\n[weather]\nwind_speed_m_s = { uniform = [3.0, 5.0] }\n'
                    'wind_direction_deg = { uniform = [300.0, 340.0] }\n'
                    "direction_drift_deg = 5.0\n[source]\nx_m = 130.0\ny_m = 870.0\n")
    assert _run(["simulate", "tomax", "--scenario", scen, "--start", "downwind", "--flux",
                 "250", "--seed", "2", "--out", log])[0] == 0
    for scenario in (scen, "paper"):
        code, _, err = _run(["infer", log, "--scenario", scenario, "--plot",
                             tmp_path / f"{Path(scenario).stem}.png"])
        assert code == 0, err
    s = load_scenario(scen)
    obs = group_readings(read_log(log, s), s)
    drawn, words = field_scenario(s, obs)
    assert drawn is not None and drawn.paper_world and "the log's mean wind" in words
    assert drawn.weather.wind_direction_deg == pytest.approx(
        np.degrees(np.angle(np.exp(1j * np.radians(obs.wind_direction_deg)).mean())) % 360)
    no_wind = obs.__class__(**{**obs.__dict__, "wind_speed_m_s": None,
                               "wind_direction_deg": None})
    assert field_scenario(s, no_wind) == (None, "the weather varies between flights and the "
                                                "log has no wind")
    # observations built by hand, without the plume's wind: the measured, floored as calm
    # readings are
    calm = obs.__class__(**{**obs.__dict__, "wind_speed_m_s": np.zeros(len(obs)),
                            "plume_speed_m_s": None, "plume_direction_deg": None})
    assert field_scenario(s, calm)[0].weather.wind_speed_m_s == pytest.approx(0.1)
    # winds from 359 and 1 degrees average to a hair west of north: x % 360 gave 360.0, a
    # direction the figure's scenario refused after the result was printed
    north = tmp_path / "north.csv"
    north.write_text("x_m,y_m,z_m,co2_ppm,wind_speed_m_s,wind_direction_deg\n"
                     "250,750,10,600,4,359\n250,750,10,600,4,1\n")
    code, _, err = _run(["infer", north, "--plot", tmp_path / "north.png"])
    assert code == 0 and (tmp_path / "north.png").exists(), err
    # drift alone, no wind in the log: the inference's steady wind; several sources: none
    drift = PAPER.replace(weather=PAPER.weather.__class__(direction_drift_deg=5.0))
    assert field_scenario(drift, no_wind)[0].weather == PAPER.weather
    two = PAPER.replace(source=PAPER.source.__class__(cells=[[5, 5], [7, 2]]))
    assert field_scenario(two, no_wind) == (None, "the scenario has several sources")
    # a turned grid: the wind in the grid frame, as the axes are, and its true bearing (a
    # log's 350 degrees had read "from 320 deg" with nothing to say the grid was turned 30)
    words = field_scenario(PAPER, no_wind, rotation_deg=30.0)[1]
    assert words == "the scenario's wind, 4 m/s from 320 deg in the grid frame (350 deg true)"
    assert field_scenario(PAPER, no_wind)[1] == "the scenario's wind, 4 m/s from 320 deg"


def test_lag_flag_is_the_scenarios_inlet_lag(tmp_path, flight):
    # --lag-s S on infer and next is sensor.inlet_lag_s = S; a log without times refuses it
    lag = tmp_path / "lag.toml"
    lag.write_text("[sensor]\ninlet_lag_s = 20\n")
    by_flag = json.loads(_run(["infer", flight, "--lag-s", "20", "--json"])[1])
    by_file = json.loads(_run(["infer", flight, "--scenario", lag, "--json"])[1])
    plain = json.loads(_run(["infer", flight, "--json"])[1])
    assert by_flag["exact"] == by_file["exact"] and by_flag["exact"] != plain["exact"]
    assert by_flag["readings"] == by_file["readings"] < plain["readings"]   # 2 shifted off
    code, out, _ = _run(["next", "optimal", "--log", flight, "--lag-s", "20"])
    assert code == 0 and f"{by_flag['readings']} readings" in out
    rows = Path(flight).read_text().splitlines()
    cols = rows[0].split(",")
    keep = [i for i, c in enumerate(cols) if c != "time"]
    notime = tmp_path / "notime.csv"
    notime.write_text("\n".join(",".join(r.split(",")[i] for i in keep) for r in rows) + "\n")
    code, out, err = _run(["infer", notime, "--lag-s", "20"])
    assert code == 2 and out == "" and err.count("\n") == 1 and "no time column" in err


def test_next_under_an_inlet_lag_puts_the_drone_at_its_last_fix(tmp_path):
    # the lag places each reading where the drone was S s before it was logged; next had put
    # the drone there too: at a cell it only crossed in transit, told to fly 20 s to the cell
    # it was hovering in; a log shorter than the lag was refused as bad input
    log = tmp_path / "g.csv"
    assert _run(["simulate", "grid", "--start", "upwind", "--flux", "250", "--seed", "1",
                 "--out", log])[0] == 0
    rows = log.read_text().splitlines()
    c = rows[0].split(",").index("co2_ppm")
    cells = [r.split(",") for r in rows[1:]]
    for i in range(len(cells) - 1, 2, -1):     # the air of 30 s (3 readings) before
        cells[i][c] = cells[i - 3][c]
    part = tmp_path / "part.csv"     # 5 observations, then 2 readings at the 6th cell
    part.write_text("\n".join([rows[0]] + [",".join(r) for r in cells[:62]]) + "\n")
    x, y = (float(v) for v in cells[61][:2])
    here = [int(x // 100), int(y // 100)]
    code, out, err = _run(["next", "grid", "--log", part, "--lag-s", "30", "--json"])
    st = json.loads(out)
    assert code == 0 and st["cell"] == here and st["in_the_inlet"] and st["observations"] == 6
    # its last reading, taken 110 s after the arrival, is logged 30 s later: 10 s are gone
    assert (st["readings_missing"], st["wait_s"]) == (12, 110.0 + 30.0 - 10.0), st
    code, text, _ = _run(["next", "grid", "--log", part, "--lag-s", "30"])
    assert f"the drone is at cell ({here[0]}, {here[1]})" in text and "still in the inlet" in text
    two = tmp_path / "two.csv"
    two.write_text("\n".join(rows[:3]) + "\n")
    code, out, err = _run(["next", "grid", "--log", two, "--lag-s", "15", "--json"])
    st = json.loads(out)
    assert code == 0 and st["readings_missing"] == 12 and st["wait_s"] == 110.0 + 15.0 - 10.0
    assert st["next_cell"] is None and st["in_the_inlet"]
    code, out, _ = _run(["next", "grid", "--log", part, "--json"])      # no lag: as before
    assert code == 0 and not json.loads(out)["in_the_inlet"]


def test_next_under_a_lag_longer_than_a_hover_and_a_transit_counts_by_the_drones_fixes(
        tmp_path):
    # grid's path (1, 1), (3, 1), (6, 1), (8, 1), (8, 3), (6, 3): the drone hovers at (8, 3)
    # from 660 s, asked at 710 s. Under a lag of 150 s (8, 1)'s readings are partly logged,
    # and it had counted observation 4 at (8, 3); under 200 s none are, and it had sent the
    # drone back to (8, 1), a waypoint it had flown
    from fluxpilot.model.footprint import build_footprint
    from fluxpilot.survey.logs import FlightLog, format_log
    from fluxpilot.survey.simulate import simulate_log

    f = simulate_log([(1, 1), (3, 1), (6, 1), (8, 1), (8, 3), (6, 3)], PAPER,
                     build_footprint(PAPER), flux=250.0, rng=7)
    part = tmp_path / "part.csv"
    part.write_text(format_log(FlightLog(f.x_m[:50], f.y_m[:50], f.z_m[:50], f.co2_ppm[:50],
                                         f.time_s[:50]), 4))
    for lag, unread in (("30", []), ("150", []), ("200", [[8, 1]]), ("300", [[8, 1]])):
        code, out, err = _run(["next", "grid", "--log", part, "--lag-s", lag, "--json"])
        st = json.loads(out)
        assert code == 0, err
        assert (st["observations"], st["cell"], st["drone_cell"], st["next_cell"],
                st["in_the_inlet"], st["unread_cells"]) == (5, [8, 3], [8, 3], [6, 3], True,
                                                            unread), (lag, st)
        said = [w for w in st["warnings"] if "none of its readings logged yet" in w]
        assert len(said) == len(unread)
    assert said[0].endswith("under an inlet lag of 300 s the drone has hovered at cell (8, 1) "
                            "since the newest reading's air was sampled, none of its readings "
                            "logged yet: the observations are counted by the drone's position "
                            "fixes, and the next waypoint steers by a belief without them")


def _flown(cells, until_s, *, speed=5.0, hover_s=120.0, every_s=1.0):
    """A log of hovers at the cells' centres and transits between them, a reading every
    ``every_s`` through both (a sensor that logs all the way), up to ``until_s``."""
    from fluxpilot.survey.logs import FlightLog

    xs, ys, ts, t = [], [], [], 0.0
    for k, (i, j) in enumerate(cells):
        cx, cy = 100 * i + 50.0, 100 * j + 50.0
        for dt in np.arange(0.0, hover_s, every_s):
            xs.append(cx), ys.append(cy), ts.append(t + dt)
        t += hover_s
        if k + 1 < len(cells):
            nx, ny = 100 * cells[k + 1][0] + 50.0, 100 * cells[k + 1][1] + 50.0
            fly = math.hypot(nx - cx, ny - cy) / speed
            for dt in np.arange(0.0, fly, every_s):
                xs.append(cx + dt / fly * (nx - cx)), ys.append(cy + dt / fly * (ny - cy))
                ts.append(t + dt)
            t += fly
    keep = np.array(ts) <= until_s
    n = int(keep.sum())
    return FlightLog(np.array(xs)[keep], np.array(ys)[keep], np.full(n, 10.0),
                     np.full(n, 420.0), np.array(ts)[keep])


GRID_CELLS = [(1, 1), (3, 1), (6, 1), (8, 1), (8, 3)]   # grid's path from (1, 1)


@pytest.mark.parametrize("cells, until, lag, speed, every, policy, expected", [
    # a visit's tail after its full observation is not an observation partly logged
    (GRID_CELLS, 380, 100, 5.0, 1.0, "grid",
     (3, [6, 1], [8, 1], [])),
    # a cell crossed slowly (67 s at 1.5 m/s) is not a hover: only its hover point holds
    (GRID_CELLS, 300, 160, 1.5, 1.0, "grid", (2, [3, 1], [6, 1], [])),
    (GRID_CELLS, 600, 250, 1.5, 1.0, "grid", (3, [6, 1], [8, 1], [])),
    # in transit from (8, 3) to (6, 3), a reading every 10 s, the last at (7, 3), where the
    # lag places it too: not back in a cell, but on the way (fly on)
    (GRID_CELLS + [(6, 3)], 800, 5, 5.0, 10.0, "grid", (5, [7, 3], [6, 3], [])),
    # back at the readings' last cell after a waypoint flown meanwhile: the observation
    # there is the third (it had said the first, then fly to (2, 1), flown)
    ([(1, 1), (2, 1), (1, 1), (1, 2), (1, 3)], 310, 250, 5.0, 1.0,
     "path:1,1;2,1;1,1;1,2;1,3;1,4;1,5;1,6;1,7;1,8;2,8;3,8;4,8;5,8;6,8;7,8",
     (3, [1, 1], [1, 2], [[2, 1]]))])
def test_next_under_a_long_lag_tells_hovers_from_transits_tails_and_returns(
        tmp_path, cells, until, lag, speed, every, policy, expected):
    from fluxpilot.survey.logs import format_log

    scenario = tmp_path / "s.toml"
    scenario.write_text(f"[flight]\nspeed_m_s = {speed}\n")
    log = tmp_path / "log.csv"
    log.write_text(format_log(_flown(cells, until, speed=speed, every_s=every), 4))
    code, out, err = _run(["next", policy, "--log", log, "--scenario", scenario, "--lag-s",
                           str(lag), "--json"])
    st = json.loads(out)
    assert code == 0, err
    assert (st["observations"], st["drone_cell"], st["next_cell"], st["unread_cells"]) == \
        expected, st


def test_next_under_a_lag_on_the_flights_last_observation_says_return(tmp_path):
    # arrived at the 16th waypoint, its readings in the inlet: finish it, then return and
    # land (it had sent the drone on to "observation 17 of 16"), as without a lag
    cells = [(1, j) for j in range(1, 9)] + [(2, j) for j in range(8, 0, -1)]
    log = tmp_path / "log.csv"
    from fluxpilot.survey.logs import format_log

    log.write_text(format_log(_flown(cells, 15 * 140 + 5, every_s=10.0), 4))
    path = "path:" + ";".join(f"{i},{j}" for i, j in cells)
    for lag in ("10", "150"):
        code, out, err = _run(["next", path, "--log", log, "--lag-s", lag, "--json"])
        st = json.loads(out)
        assert code == 0, err
        assert (st["observations"], st["drone_cell"], st["done"], st["next_cell"],
                st["readings_missing"], st["in_the_inlet"]) == (16, [2, 1], True, None, 12,
                                                                True), (lag, st)
    code, text, _ = _run(["next", path, "--log", log, "--lag-s", "10"])
    assert "first finish observation 16 at cell (2, 1): 12 more of its 12 readings" in text
    assert "the flight's 16 observations are taken: return and land" in text


def test_next_under_an_inlet_lag_in_transit_flies_on_to_the_waypoint(tmp_path):
    # a first version took a fix on the way for a new observation begun there: the pilot
    # was told to hover 140 s over (2, 1), off the grid path, and (3, 1) never flown
    rows, t = ["x_m,y_m,z_m,time,co2_ppm"], 0
    for i in range(12):
        rows.append(f"150,150,10,{t},{400 + i / 100:.2f}")
        t += 10
    rows += [f"175,150,10,{t},401.1", f"225,150,10,{t + 10},401.2"]   # on the way to (3, 1)
    log = tmp_path / "transit.csv"
    log.write_text("\n".join(rows) + "\n")
    for lag in ("0", "20"):
        code, out, err = _run(["next", "grid", "--log", log, "--lag-s", lag, "--json"])
        st = json.loads(out)
        assert code == 0 and st["next_cell"] == [3, 1] and not st["in_the_inlet"], (lag, st)
    assert st["drone_cell"] == [2, 1]


def test_next_under_an_inlet_lag_flies_from_the_drones_cell_and_reads_the_logs_rate(tmp_path):
    # the drone at (2, 2) had been sent "-y -> (2, 0), fly 20 s", a move from the readings'
    # cell (2, 1), 40 s away in fact; and the lag had cut the log's 12 readings of 120 s to 10
    from dataclasses import replace

    from fluxpilot.config.scenario import BUILTIN
    from fluxpilot.survey.logs import group_readings, read_log

    log = tmp_path / "info.csv"
    assert _run(["simulate", "infotaxis", "--scenario", "survey", "--start", "upwind",
                 "--flux", "250", "--seed", "2", "--out", log])[0] == 0
    rows = log.read_text().splitlines()
    c = rows[0].split(",").index("co2_ppm")
    cells = [r.split(",") for r in rows[1:]]
    for i in range(len(cells) - 1, 1, -1):     # the air of 20 s (2 readings) before
        cells[i][c] = cells[i - 2][c]
    lagged = [rows[0]] + [",".join(r) for r in cells]
    s = replace(BUILTIN["survey"], sensor=replace(BUILTIN["survey"].sensor, inlet_lag_s=20.0))
    part = tmp_path / "part.csv"
    part.write_text("\n".join(lagged) + "\n")
    assert group_readings(read_log(part, s), s).per_observation == 12
    speed, size = s.flight.speed_m_s, s.grid.cell_size_m
    elsewhere = 0
    for n in range(124, 137):
        part.write_text("\n".join(lagged[:n]) + "\n")
        code, out, err = _run(["next", "infotaxis", "--scenario", "survey", "--log", part,
                               "--lag-s", "20", "--json"])
        st = json.loads(out)
        assert code == 0, err
        if st["done"]:
            continue
        (dx, dy), (tx, ty) = st["drone_cell"], st["next_cell"]
        assert st["transit_s"] == pytest.approx(math.hypot(tx - dx, ty - dy) * size / speed)
        if st["drone_cell"] != st["cell"] and not st["in_the_inlet"]:
            elsewhere += 1
            assert st["provisional"], st
    assert elsewhere


def test_json_records_how_the_readings_were_placed_and_the_plot_written(tmp_path, flight):
    # infer --json had left out the lag, rotation and origin its numbers depend on; policy
    # --json the plot it wrote
    said = json.loads(_run(["infer", flight, "--lag-s", "5", "--json"])[1])
    assert (said["inlet_lag_s"], said["rotation_deg"], said["origin"]) == (5.0, 0.0, None)
    sv = tmp_path / "sv.csv"
    assert _run(["simulate", "grid", "--scenario", "survey", "--start", "upwind", "--flux",
                 "250", "--out", sv])[0] == 0
    said = json.loads(_run(["infer", sv, "--scenario", "survey", "--json"])[1])
    assert said["inlet_lag_s"] == 0.0 and said["origin"] is None
    plot = tmp_path / "pol.png"
    code, out, _ = _run(["policy", "grid", "--start", "upwind", "--json", "--plot", plot])
    assert code == 0 and json.loads(out)["plot"] == str(plot) and plot.exists()


def test_flag_combinations_are_refused_or_named_as_their_siblings_are(tmp_path, flight):
    # simulate --out - --force had been accepted without a word (plan refuses it); --format
    # ulog on a CSV asked for --gas-field and --origin before saying it is no ULog; a lag set
    # in the scenario was refused for a log without times naming neither its key nor --lag-s
    code, out, err = _run(["simulate", "grid", "--start", "upwind", "--flux", "250", "--out",
                           "-", "--force"])
    assert code == 2 and out == "" and "leave --force out" in err
    code, _, err = _run(["infer", flight, "--format", "ulog"])
    assert code == 2 and "not a PX4 ULog file" in err, err
    rows = Path(flight).read_text().splitlines()
    keep = [i for i, c in enumerate(rows[0].split(",")) if c != "time"]
    notime = tmp_path / "notime.csv"
    notime.write_text("\n".join(",".join(r.split(",")[i] for i in keep) for r in rows) + "\n")
    lag = tmp_path / "lag.toml"
    lag.write_text("[sensor]\ninlet_lag_s = 5\n")
    code, _, err = _run(["infer", notime, "--scenario", lag])
    assert code == 2 and "(the lag is sensor.inlet_lag_s, or --lag-s: 0 for none)" in err


def test_simulate_says_it_does_not_model_the_inlet_lag(tmp_path):
    # a scenario's lag had been left out of the simulated log silently, and infer had then
    # shifted its readings (192 readings into 46 observations instead of 16)
    lag = tmp_path / "lag.toml"
    lag.write_text("[sensor]\ninlet_lag_s = 60\n")
    out_lag, out_plain = tmp_path / "lag.csv", tmp_path / "plain.csv"
    code, _, err = _run(["simulate", "tomax", "--start", "upwind", "--flux", "250", "--seed",
                         "2", "--scenario", lag, "--out", out_lag])
    assert code == 0 and "sensor.inlet_lag_s = 60 s is not simulated" in err
    assert "--lag-s 0" in err
    code, _, err = _run(["simulate", "tomax", "--start", "upwind", "--flux", "250", "--seed",
                         "2", "--scenario", lag, "--out", out_lag, "--force", "--strict"])
    assert code == 3                          # a warning, counted by --strict
    code, _, err = _run(["simulate", "tomax", "--start", "upwind", "--flux", "250", "--seed",
                         "2", "--out", out_plain])
    assert code == 0 and "inlet_lag" not in err
    assert out_lag.read_bytes() == out_plain.read_bytes()
    by_zero = json.loads(_run(["infer", out_lag, "--scenario", lag, "--lag-s", "0",
                               "--json"])[1])
    assert by_zero["observations"] == 16


def test_bad_log_leaves_no_plot_and_names_the_line(tmp_path):
    p = tmp_path / "bad.csv"
    p.write_text("x_m,y_m,z_m,co2_ppm\n250,750,10,600\n250,750,10,NaN\n")
    code, out, err = _run(["infer", p, "--plot", tmp_path / "fig.png"])
    assert code == 2 and out == ""
    assert err.startswith("fluxpilot infer: error: ") and err.count("\n") == 1
    assert f"{p}, line 3: co2_ppm = 'NaN' is not allowed: must be finite" in err
    assert sorted(x.name for x in tmp_path.iterdir()) == ["bad.csv"]


@pytest.mark.parametrize("toml, fragment", [
    ("[wether]\nwind_speed_m_s = 3\n", "did you mean 'weather'"),
    ("[weather]\nwind_speed_m_s = -3\n", "line 2: weather.wind_speed_m_s = -3"),
    ("[prior]\ngeometric_sd = 1e40\n", "prior.geometric_sd"),
    ("[starts]\nupwind = [0, 10]\n", "starts.upwind = [0, 10]"),
    # a valid scenario whose domain the log leaves
    ("[grid]\nnx = 5\n[starts]\ndownwind = [4, 0]\n", "line 3: x_m = '750' is not allowed: "
     "outside the domain; expected 0 <= x_m < 500"),
])
def test_infer_bad_scenario_or_a_log_outside_its_domain(tmp_path, toml, fragment):
    log = tmp_path / "log.csv"
    # off the grid between readings on it (at the end, the flight home: left out)
    log.write_text("x_m,y_m,z_m,co2_ppm\n250,750,10,600\n750,750,10,410\n250,750,10,600\n")
    assert _run(["infer", log])[0] == 0
    s = tmp_path / "s.toml"
    s.write_text(toml)
    code, out, err = _run(["infer", log, "--scenario", s])
    assert code == 2 and fragment in err and out == "", err


def test_a_flux_in_conflict_with_a_narrow_prior_is_not_called_the_prior(tmp_path):
    # a marginal as wide as a geometric sd of 1.01 allows, 11.9 prior sds from its median,
    # had been "essentially the prior" beside the conflict's own warning
    s = tmp_path / "g.toml"
    s.write_text('[weather]\nwind_speed_m_s = 6.0\nwind_direction_deg = 270.0\n'
                 'stability = "D"\n[source]\nlocation = "unknown"\n'
                 'candidates = [[1, 8], [6, 3], [2, 2]]\n[prior]\nmedian = 100.0\n'
                 'geometric_sd = 1.01\n')
    log = tmp_path / "g.csv"
    assert _run(["simulate", "infotaxis", "--scenario", s, "--start", "upwind", "--flux",
                 "250", "--out", log])[0] == 0
    code, _, err = _run(["infer", log, "--scenario", s])
    assert code == 0 and "lies 11.9 prior sds above the prior median" in err, err
    assert "cannot constrain" not in err and "essentially the prior" not in err, err


def test_infer_never_shows_the_priors_geometric_sd_as_1(tmp_path):
    # 1.001 had shown as "geometric sd 1", a value the scenario refuses, and 1000 as 1e+03
    log = tmp_path / "log.csv"
    log.write_text("x_m,y_m,z_m,co2_ppm\n250,750,10,600\n250,750,10,600\n")
    s = tmp_path / "s.toml"
    for gsd in ("1.001", "1000", "1.0000001"):
        s.write_text(f"[prior]\ngeometric_sd = {gsd}\n")
        code, out, err = _run(["infer", log, "--scenario", s])
        assert code == 0 and f"geometric sd {gsd}; ES-MDA" in out, out + err


def test_bad_input_exits_2_without_a_traceback_in_a_real_process(tmp_path):
    p = tmp_path / "binary.csv"
    p.write_bytes(b"x_m,y_m,z_m,co2_ppm\n\x89PNG\r\n\x1a\n\x00\x00")
    r = subprocess.run([sys.executable, "-m", "fluxpilot", "infer", str(p)],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "Traceback" not in r.stderr and r.stdout == ""
    assert str(p) in r.stderr and "not UTF-8" in r.stderr


# -- plan and next --------------------------------------------------------------------------

def test_plan_csv_to_stdout_matches_the_greedy_path(run_dir):
    from fluxpilot.agents.qlearning import greedy_path
    from fluxpilot.experiments.runs import load_run

    code, out, _ = _run(["plan", run_dir, "--start", "upwind"])
    assert code == 0
    rows = [line.split(",") for line in out.splitlines()]
    assert rows[0][:8] == ["waypoint", "cell_x", "cell_y", "x_m", "y_m", "z_m", "lon", "lat"]
    cells, _ = greedy_path(load_run(run_dir).arrays["q"], (0, 9))
    merged = [c for n, c in enumerate(cells) if n == 0 or c != cells[n - 1]]
    assert [(int(r[1]), int(r[2])) for r in rows[1:]] == merged
    assert sum(int(r[-1]) for r in rows[1:]) == 16
    assert sum(float(r[9]) for r in rows[1:]) == pytest.approx(16 * 120.0)   # hover_s


def test_plan_geojson_to_a_file_with_force(tmp_path, run_dir):
    out = tmp_path / "plan.geojson"
    assert _run(["plan", run_dir, "--start", "upwind", "--format", "geojson", "--out", out])[0] == 0
    gj = json.loads(out.read_text())
    line, *points = gj["features"]
    assert line["geometry"]["type"] == "LineString" and line["properties"]["observations"] == 16
    assert line["properties"]["reward"] == "kl" and line["properties"]["start_cell"] == [0, 9]
    assert points[0]["properties"]["arrival_s"] == 0.0 and points[0]["properties"]["index"] == 0
    lon, lat = points[0]["geometry"]["coordinates"]
    # 950 m north of the site origin on the WGS84 ellipsoid (geographiclib's Direct)
    assert lat == pytest.approx(59.9485270, abs=2e-7)
    code, _, err = _run(["plan", run_dir, "--start", "upwind", "--format", "geojson", "--out", out])
    assert code == 2 and "--force" in err
    # without --format, the extension names the format (it had written CSV into plan.geojson)
    assert _run(["plan", run_dir, "--start", "downwind", "--out", out, "--force"])[0] == 0
    assert json.loads(out.read_text())["features"][0]["properties"]["start_cell"] == [9, 0]
    # the layout its positions were computed for, which infer and next need again
    assert _run(["plan", run_dir, "--start", "upwind", "--out", out, "--force",
                 "--rotation-deg", "30"])[0] == 0
    props = json.loads(out.read_text())["features"][0]["properties"]
    assert (props["rotation_deg"], props["origin_lat_deg"]) == (30.0, 59.94)


@pytest.mark.parametrize("command, to", [("plan", "file"), ("simulate", "file"),
                                         ("simulate", "stdout")])
def test_a_signal_after_the_output_is_written_leaves_a_success(tmp_path, monkeypatch,
                                                                 command, to):
    # a SIGINT in the summary after the file was complete had exited 130, and a script's
    # rerun was then refused by the file it had written
    import signal

    import fluxpilot.cli.survey as cli

    name = "_planned" if command == "plan" else "_simulated"
    summary = getattr(cli, name)

    def interrupted(*args, **kwargs):
        os.kill(os.getpid(), signal.SIGINT)        # as the summary begins
        return summary(*args, **kwargs)

    monkeypatch.setattr(cli, name, interrupted)
    out = tmp_path / "out.csv"
    target = "-" if to == "stdout" else out
    argv = (["plan", "tomax", "--start", "upwind", "--out", target] if command == "plan" else
            ["simulate", "tomax", "--start", "upwind", "--flux", "250", "--out", target])
    code, said, err = _run(argv)
    assert code == 0, err
    what = "the log on standard output" if to == "stdout" else str(out)
    assert f"fluxpilot {command}: SIGINT arrived after {what} was written; it is complete" in err
    if to == "file":
        assert f"-> {out}" in said and out.is_file()
    else:
        assert said.startswith("x_m,y_m,z_m,time,co2_ppm\n") and len(said.splitlines()) == 193


@pytest.mark.parametrize("name, fmt, head", [
    ("p.kml", None, "<?xml"), ("p.plan", None, "{"), ("p.json", None, "{"),
    ("p.txt", None, "waypoint,"), ("p.dat", "geojson", "{"), ("P.CSV", None, "waypoint,"),
])
def test_plan_takes_its_format_from_the_out_extension(tmp_path, run_dir, name, fmt, head):
    out = tmp_path / name
    fmt_args = [] if fmt is None else ["--format", fmt]
    code, _, err = _run(["plan", run_dir, "--start", "upwind", "--out", out, *fmt_args])
    assert code == 0, err
    assert out.read_text().startswith(head)


def test_plan_refuses_a_format_its_out_extension_contradicts(tmp_path, run_dir):
    out = tmp_path / "p.kml"
    code, stdout, err = _run(["plan", run_dir, "--start", "upwind", "--format", "csv",
                              "--out", out])
    assert code == 2 and stdout == "" and not out.exists()
    assert "the extension .kml is for kml; give --format kml" in err


def test_plan_and_policy_in_a_survey_name_the_world_their_one_flight_drew(tmp_path):
    # a survey draws each flight's weather and source: the plan was one flight's, unsaid
    out = tmp_path / "p.csv"
    code, stdout, err = _run(["plan", "tomax", "--scenario", "survey", "--start", "upwind",
                              "--out", out])
    assert code == 0, err
    assert "one flight in a world drawn with seed 0 (a wind of" in stdout
    assert "the source in cell (" in stdout and "fluxpilot next" in stdout
    code, stdout, _ = _run(["plan", "tomax", "--scenario", "survey", "--start", "upwind",
                            "--out", out, "--force", "--json"])
    world = json.loads(stdout)["world"]
    assert len(world["source_cell"]) == 2 and world["wind_speed_m_s"] > 0
    # the files that go to the field say which world they were planned in (only stdout had)
    for fmt in ("geojson", "kml"):
        f = tmp_path / f"p.{fmt}"
        assert _run(["plan", "tomax", "--scenario", "survey", "--start", "upwind", "--out", f,
                     "--origin", "59.94,10.72"])[0] == 0
        text = f.read_text()
        if fmt == "geojson":
            assert json.loads(text)["features"][0]["properties"]["world"] == world
        else:
            assert f"the source in cell {tuple(world['source_cell'])} (grid frame)" in text
    g = tmp_path / "g.geojson"             # a fixed path is every world's
    assert _run(["plan", "grid", "--scenario", "survey", "--start", "upwind", "--out", g,
                 "--origin", "59.94,10.72"])[0] == 0
    assert "world" not in json.loads(g.read_text())["features"][0]["properties"]
    code, stdout, _ = _run(["policy", "tomax", "--scenario", "survey", "--start", "upwind"])
    assert stdout.startswith("one sampled path of tomax") and "world drawn" in stdout
    # the world named is simulate's with that seed and the flux drawn: the flux's draw had
    # shifted the stream, and no command flew the world the plan named
    code, stdout, err = _run(["simulate", "tomax", "--scenario", "survey", "--start", "upwind",
                              "--flux", repr(world["flux"]), "--seed", "0", "--out",
                              tmp_path / "s.csv", "--json"])
    assert code == 0, err
    assert json.loads(stdout)["world"] == world
    # a known source under weather drawn per flight: only the weather is drawn
    kw = tmp_path / "kw.toml"
    kw.write_text('name = "kw"\n[weather]\nwind_speed_m_s = { uniform = [2.0, 8.0] }\n')
    code, stdout, _ = _run(["policy", "tomax", "--scenario", kw, "--start", "upwind"])
    assert "draws each flight's weather, and" in stdout and "source in cell" not in stdout
    # a steady wind over a source at an unknown cell: only the source (it had said "weather
    # and source", as if the file's wind were ignored)
    ks = tmp_path / "ks.toml"
    ks.write_text('name = "ks"\n[source]\nlocation = "unknown"\n')
    code, stdout, _ = _run(["policy", "tomax", "--scenario", ks, "--start", "upwind"])
    assert "draws each flight's source, and" in stdout
    # evaluation.source_cells fixes every evaluation flight's source: it had said "weather and
    # source" though every flight's was (6, 3)
    fixed = "\n[evaluation]\nsource_cells = [[6, 3]]\n"
    kf = tmp_path / "kf.toml"
    kf.write_text('name = "kf"\n[weather]\nwind_speed_m_s = { uniform = [2.0, 8.0] }\n'
                  '[source]\nlocation = "unknown"' + fixed)
    code, stdout, _ = _run(["policy", "tomax", "--scenario", kf, "--start", "upwind"])
    assert "draws each flight's weather, and" in stdout and "the source in cell (6, 3)" in stdout
    code, _, err = _run(["simulate", "tomax", "--scenario", kf, "--start", "upwind", "--flux",
                         "250", "--out", tmp_path / "kf.csv"])
    assert "the flight drew a wind of" in err and "(6, 3) (evaluation.source_cells)" in err
    # with a steady wind too, every flight's world is the same, but not every flight's path:
    # the readings steer tomax (nothing had been said, and its path called every flight's)
    ks.write_text(ks.read_text() + fixed)
    code, stdout, err = _run(["policy", "tomax", "--scenario", ks, "--start", "upwind"])
    assert code == 0 and "world drawn" not in stdout + err, err
    assert "its readings drawn with seed 0: the policy acts on its readings" in stdout
    code, stdout, _ = _run(["policy", "tomax", "--scenario", ks, "--start", "upwind", "--json"])
    assert json.loads(stdout)["same_path_every_flight"] is False
    code, _, err = _run(["simulate", "tomax", "--scenario", ks, "--start", "upwind", "--flux",
                         "250", "--out", tmp_path / "ks.csv"])
    assert "every flight's world: a wind of 4 m/s from 320.0 degrees" in err
    # a fixed path is the same in every world; the paper's world is one world
    for argv in (["plan", "grid", "--scenario", "survey", "--start", "upwind"],
                 ["plan", "tomax", "--start", "upwind"], ["policy", "tomax", "--start", "upwind"]):
        code, stdout, err = _run(argv)
        assert code == 0 and "world drawn" not in stdout + err, argv


def test_plan_geojson_needs_a_site_origin(tmp_path):
    run = tmp_path / "paper-run"
    assert _run(["train", "--reward", "entropy", "--out", run, "--episodes", "500", "--batch",
                 "250", "--quiet"])[0] == 0
    code, out, err = _run(["plan", run, "--start", "upwind", "--format", "geojson"])
    assert code == 2 and out == "" and "site origin" in err and "--format csv" in err


@pytest.mark.parametrize("make, fragment", [
    (lambda d: d / "missing", "not a run folder (no such folder)"),
    (lambda d: d, "not a complete fluxpilot run folder (missing run.json"),
    # a run's file for its folder: it said "no such folder" of a path that exists
    (lambda d: [(d / "run.json").write_text("{}"), (d / "q_table.npz").write_bytes(b"x"),
                d / "q_table.npz"][-1],
     "q_table.npz: is a file, not a run folder: give the folder that holds it"),
])
def test_plan_and_next_refuse_what_is_not_a_run_folder(tmp_path, flight, make, fragment):
    folder = make(tmp_path)
    for argv in (["plan", folder, "--start", "upwind"], ["next", folder, "--log", flight]):
        code, out, err = _run(argv)
        assert code == 2 and fragment in err and out == ""


def test_next_from_a_partial_log(tmp_path, run_dir, site):
    from fluxpilot.agents.qlearning import greedy_path
    from fluxpilot.experiments.runs import load_run

    cells, actions = greedy_path(load_run(run_dir).arrays["q"], (0, 9))
    log = tmp_path / "flight.csv"
    assert _run(["simulate", run_dir, "--start", "upwind", "--flux", "250", "--out", log])[0] == 0
    lines = log.read_text().splitlines(keepends=True)
    partial = tmp_path / "partial.csv"
    partial.write_text("".join(lines[:1 + 5 * 12]))            # five complete observations
    code, out, _ = _run(["next", run_dir, "--log", partial])
    assert code == 0
    assert "5 of 16 observations so far" in out and f"cell ({cells[4][0]}, {cells[4][1]})" in out
    assert f"next: {actions[4]} -> cell ({cells[5][0]}, {cells[5][1]})" in out
    assert "lon 10.7" in out and "observation 6 of 16" in out
    partial.write_text("".join(lines[:1 + 5 * 12 - 3]))        # the fifth still being taken
    out = _run(["next", run_dir, "--log", partial])[1]
    assert "first finish observation 5" in out and "3 more of its 12 readings (30 s)" in out
    out = _run(["next", run_dir, "--log", log])[1]
    assert "16 of 16" in out and "return and land" in out


def test_next_json_and_a_baseline_policy(tmp_path, flight):
    lines = flight.read_text().splitlines(keepends=True)
    partial = tmp_path / "partial.csv"
    partial.write_text("".join(lines[:1 + 3 * 12]))            # three observations
    code, out, _ = _run(["next", "optimal", "--log", partial, "--json"])
    assert code == 0
    d = json.loads(out)
    assert (d["observations"], d["budget"], d["done"], d["policy"]) == (3, 16, False, "optimal")
    assert d["action"] in ("+x", "-x", "+y", "-y", "hover") and len(d["next_cell"]) == 2
    assert d["hover_s"] == 120.0 and d["readings_missing"] == 0
    # the grid survey transits to its next lattice point
    d = json.loads(_run(["next", "grid", "--log", partial, "--json"])[1])
    assert d["action"] == "transit" and d["next_cell"] == [8, 1]
    # a log longer than the battery (no times, so rows may repeat): said so, not "20 of 16"
    rows = [",".join(v for i, v in enumerate(line.rstrip("\n").split(",")) if i != 3) + "\n"
            for line in lines]
    assert rows[0] == "x_m,y_m,z_m,co2_ppm\n"
    long = tmp_path / "long.csv"
    long.write_text("".join(rows) + "".join(rows[-48:]))
    code, out, _ = _run(["next", "tomax", "--log", long])
    assert code == 0 and "20 observations, more than the flight's 16" in out
    assert "return and land" in out


def test_next_warns_of_the_wind_as_infer_does(tmp_path, flight):
    # next steers by infer's footprints and had said nothing of a near-calm wind that infer
    # warns of (nor exited 3 under --strict)
    lines = flight.read_text().splitlines()
    calm = tmp_path / "calm.csv"
    calm.write_text("\n".join([lines[0] + ",wind_speed_m_s,wind_direction_deg"]
                              + [row + ",0.5,320" for row in lines[1:1 + 3 * 12]]) + "\n")
    said = "3 of 3 observations had a mean wind below"
    for command in (["infer", calm], ["next", "tomax", "--log", calm]):
        code, out, err = _run(command)
        assert code == 0 and said in err, (command, err)
        assert _run([*command, "--strict"])[0] == 3
    code, out, err = _run(["next", "tomax", "--log", calm, "--json"])
    assert code == 0 and said in err and json.loads(out)["observations"] == 3


def test_a_wind_column_in_km_per_hour_is_warned_of(tmp_path, flight):
    # the paper's 4 m/s written as 14.4 (km/h) gave a flux 3.5 times too high, interval and
    # all, without a word: a faster wind and a larger flux fit the readings alike
    lines = flight.read_text().splitlines()
    said = "a wind column in km/h reads 3.6 times its m/s"
    medians = {}
    for speed in ("4.0", "7.78", "14.4"):
        log = tmp_path / f"wind_{speed}.csv"
        log.write_text("\n".join([lines[0] + ",wind_speed_m_s,wind_direction_deg"]
                                 + [row + f",{speed},320" for row in lines[1:]]) + "\n")
        code, out, err = _run(["infer", log, "--json"])
        assert code == 0, err
        medians[speed] = json.loads(out)["exact"]["median"]
        assert (said in err) == (speed == "14.4"), (speed, err)   # knots (7.78) are not
        if speed == "14.4":
            assert "measured winds (median 14.4 m/s) are 3.6 times the scenario's" in err
            assert _run(["next", "tomax", "--log", log, "--strict"])[0] == 3
    assert 3.5 < medians["14.4"] / medians["4.0"] < 3.7


def test_every_commands_json_names_its_scenario_and_the_seed_it_drew_with(tmp_path, flight):
    # evaluate, simulate and infer gave "scenario"; policy, plan, next and train did not,
    # nor policy and train their seed
    lines = flight.read_text().splitlines()
    part = tmp_path / "part.csv"
    part.write_text("\n".join(lines[:40]) + "\n")
    for argv, seed in ((["field"], None),
                       (["policy", "tomax", "--start", "upwind", "--seed", "5"], 5),
                       (["plan", "tomax", "--start", "upwind", "--out", tmp_path / "p.csv"],
                        None),
                       (["next", "tomax", "--log", part], None),
                       (["train", "--reward", "kl", "--episodes", "500", "--batch", "250",
                         "--seed", "3", "--out", tmp_path / "run", "--quiet"], 3)):
        code, out, err = _run([*argv, "--json"])
        assert code == 0, err
        data = json.loads(out)
        assert data["scenario"] == "paper", (argv[0], data)
        assert data.get("seed") == seed, (argv[0], data)


def test_winds_a_scenario_draws_are_not_taken_for_km_per_hour():
    # a distribution's flights are warned of only above every wind it draws
    from types import SimpleNamespace

    from fluxpilot.config.toml import scenario_from_mapping
    from fluxpilot.survey.infer import _wind_units

    def warned(wind, measured):
        with warnings.catch_warnings():      # N(4, 3) draws 7% of its winds below 1 m/s
            warnings.simplefilter("ignore", UserWarning)
            scenario = scenario_from_mapping({"weather": {"wind_speed_m_s": wind}})
        obs = SimpleNamespace(wind_speed_m_s=np.full(4, measured))
        return bool(_wind_units(obs, scenario))

    assert not warned({"uniform": [2.0, 8.0]}, 8.0) and warned({"uniform": [2.0, 8.0]}, 14.4)
    assert not warned({"normal": [4.0, 3.0]}, 12.9) and warned({"normal": [4.0, 3.0]}, 14.4)
    assert not warned({"choice": [3.0, 4.0, 12.0]}, 12.0) and warned({"choice": [3.0, 4.0,
                                                                                  12.0]}, 12.5)
    assert not warned(4.0, 9.9) and warned(4.0, 10.0)
    assert _wind_units(SimpleNamespace(wind_speed_m_s=None), PAPER) == []


def _scaled_readings(src: Path, dst: Path, factor: float, rows: int) -> Path:
    """The first ``rows`` readings of the log ``src`` with their concentrations times factor."""
    lines = src.read_text().splitlines()
    c = lines[0].split(",").index("co2_ppm")
    out = [lines[0]]
    for row in lines[1:1 + rows]:
        cells = row.split(",")
        cells[c] = f"{float(cells[c]) * factor:.3f}"
        out.append(",".join(cells))
    dst.write_text("\n".join(out) + "\n")
    return dst


@pytest.mark.parametrize("scenario, policy", [("paper", "tomax"), ("survey", "infotaxis")])
def test_next_says_what_infer_says_of_the_readings_unit_and_the_models_fit(tmp_path, scenario,
                                                                           policy):
    # next ran none of infer's fit and unit checks: a log in mg m^-3 (CO2's 1.799 per ppm)
    # steered the belief (the survey's infotaxis turned -x where the ppm log turns +x) silently
    log = tmp_path / "log.csv"
    assert _run(["simulate", policy, "--scenario", scenario, "--start", "upwind",
                 "--flux", "250", "--seed", "1", "--out", log])[0] == 0
    mg = _scaled_readings(log, tmp_path / "mg.csv", 1.799, 6 * 12)
    ok = _scaled_readings(log, tmp_path / "ok.csv", 1.0, 6 * 12)
    command = ["next", policy, "--scenario", scenario, "--json", "--log"]
    code, out, err = _run([*command, mg])
    said = json.loads(out)["warnings"]
    assert code == 0 and any("mass concentration in mg m^-3" in w and "divide the "
                             "concentration column by 1.799" in w for w in said), said
    assert any(w.startswith("the plume model does not fit the readings") for w in said), said
    assert _run([*command, mg, "--strict"])[0] == 3
    code, out, err = _run([*command, ok])
    assert code == 0 and json.loads(out)["warnings"] == [], err


def test_evaluate_a_users_path_from_a_plan_file_or_text(tmp_path, run_dir):
    plan = tmp_path / "plan.csv"
    assert _run(["plan", run_dir, "--start", "upwind", "--out", plan])[0] == 0
    geo = tmp_path / "plan.geojson"
    assert _run(["plan", run_dir, "--start", "upwind", "--format", "geojson", "--out", geo])[0] == 0
    ref = json.loads(_run(["evaluate", run_dir, "--start", "upwind", "--flights", "50",
                           "--json"])[1])
    for spec in (f"path:{plan}", f"path:{geo}",
                 "path:" + ";".join(f"{x},{y}" for x, y in ref["path"])):
        code, out, err = _run(["evaluate", spec, "--scenario", run_dir / "scenario.toml",
                               "--start", "upwind", "--flights", "50", "--json"])
        assert code == 0, err
        d = json.loads(out)
        assert d["path"] == ref["path"] and d["final_crps"] == ref["final_crps"]


@pytest.mark.parametrize("spec, fragment", [
    ("path:0,9;0,10" + ";0,9" * 14, "leaves the grid"),
    ("path:0,9;1,9", "the path has 2 observations; the scenario's flight takes 16"),
    ("path:0,9;x", "is not 'x,y'"),
    ("path:missing/plan.csv", "path file not found"),
    ("path:.", ".: is a directory, not a path file"),      # had been read as cells
    ("path:", "path: is empty: give a path file"),        # had been "is a directory"
])
def test_a_bad_path_is_one_clear_line(spec, fragment):
    code, out, err = _run(["evaluate", spec, "--start", "upwind", "--flights", "5"])
    assert code == 2 and out == "" and fragment in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("text, fragment", [
    ("0,9;0,10" + ";0,9" * 14, "observation 2 of the path, cell (0, 10), leaves the grid"),
    ("0,9;1,9", "the path has 2 observations"),
])
def test_a_path_file_that_does_not_fit_the_scenario_is_named(tmp_path, text, fragment):
    p = tmp_path / "cells.txt"
    p.write_text(text)
    code, out, err = _run(["evaluate", f"path:{p}", "--start", "upwind", "--flights", "5"])
    assert code == 2 and out == "" and f"{p}: {fragment}" in err


@pytest.mark.parametrize("name, content, fragment", [
    ("nocol.csv", "cell_x,foo\n1,2\n", "line 1: no column cell_y"),
    ("huge.geojson", '{"features": [{"geometry": {"type": "Point"}, "properties": '
     '{"index": 0, "cell": [1, 2], "observations": 1e400}}]}', "is not a whole number"),
    ("frac.geojson", '{"features": [{"geometry": {"type": "Point"}, "properties": '
     '{"index": 0, "cell": [1.7, 2], "observations": 1}}]}', "1.7 is not a whole number"),
    ("three.geojson", '{"features": [{"geometry": {"type": "Point"}, "properties": '
     '{"index": 0, "cell": [1, 2, 3], "observations": 1}}]}', "is not [x, y]"),
])
def test_a_bad_plan_file_is_one_clear_error(tmp_path, name, content, fragment):
    from fluxpilot.errors import InputFileError
    from fluxpilot.survey.plans import read_path

    p = tmp_path / name
    p.write_text(content)
    with pytest.raises(InputFileError, match=re.escape(fragment)) as info:
        read_path(str(p))
    assert str(info.value).startswith(str(p))


def test_a_path_file_behind_a_folder_without_permission_is_not_called_missing(tmp_path,
                                                                            monkeypatch):
    # Path.is_dir raises PermissionError for a file in a folder the user cannot enter; read
    # as a name too long for a file, it was said to be "path file not found"
    import errno
    import pathlib

    plan = tmp_path / "locked" / "plan.csv"
    plan.parent.mkdir()
    plan.write_text("cell_x,cell_y,observations\n0,9,1\n")
    real = pathlib.Path.is_dir

    def is_dir(self):
        if self.name == "plan.csv":
            raise PermissionError(errno.EACCES, "Permission denied", str(self))
        return real(self)

    monkeypatch.setattr(pathlib.Path, "is_dir", is_dir)
    code, _, err = _run(["simulate", f"path:{plan}", "--start", "0,9", "--flux", "100",
                         "--out", tmp_path / "sim.csv"])
    assert code == 2 and "plan.csv: cannot be read (Permission denied)" in err, err
    assert not (tmp_path / "sim.csv").exists()


def test_a_long_inline_path_is_read_as_cells_not_as_a_file_name():
    from fluxpilot.survey.plans import read_path

    cells = [(i % 10, i // 10 % 10) for i in range(70)]     # 281 characters: no file name
    assert read_path(";".join(f"{x},{y}" for x, y in cells)) == cells


def test_a_path_is_read_from_a_pipe_or_a_fifo(tmp_path):
    # `path:/dev/stdin`, `path:<(...)` and a FIFO were not regular files: "path file not
    # found", or the FIFO's name read as inline cells
    import threading

    from fluxpilot.survey.plans import read_path

    fifo = tmp_path / "cells"
    os.mkfifo(fifo)
    writer = threading.Thread(target=fifo.write_text, args=("0,9\n1,9\n1,8\n",),
                              daemon=True)       # blocks until the FIFO is read
    writer.start()
    assert read_path(str(fifo)) == [(0, 9), (1, 9), (1, 8)]
    writer.join(10)
    r = subprocess.run([sys.executable, "-m", "fluxpilot", "policy", "path:/dev/stdin",
                        "--start", "upwind", "--json"], input="0,9\n" + "1,9\n" * 15,
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["path"][:2] == [[0, 9], [1, 9]]


def test_infer_sequential_is_as_narrow_as_the_exact_posterior(tmp_path):
    log = tmp_path / "hot.csv"
    assert _run(["simulate", "optimal", "--start", "upwind", "--flux", "250", "--seed", "4",
                 "--out", log])[0] == 0
    whole = json.loads(_run(["infer", log, "--json"])[1])
    seq = json.loads(_run(["infer", log, "--json", "--sequential"])[1])

    def width(d):
        lo, hi = d["interval90"]
        return math.log(hi / lo)

    assert seq["method"] == "sequential" and whole["method"] == "whole-flight"
    assert seq["exact"] == whole["exact"]
    # the paper's per-observation scheme matches the exact width; all-at-once stays wider
    assert abs(width(seq["enkf"]) / width(seq["exact"]) - 1.0) < 0.35
    assert width(whole["enkf"]) > 1.4 * width(seq["enkf"])


def test_next_with_a_log_outside_the_run_domain(tmp_path, run_dir):
    p = tmp_path / "x.csv"
    p.write_text("lat,lon,alt_m,co2_ppm\n60.5,10.72,10,400\n")
    code, _, err = _run(["next", run_dir, "--log", p])
    assert code == 2 and "line 2" in err and "outside the domain" in err


# -- property: random bytes, rows and TOML end in a result or a clean error -------------------

@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.one_of(st.binary(max_size=300),
                 st.binary(max_size=200).map(lambda b: b"x_m,y_m,z_m,co2_ppm\n" + b),
                 st.lists(st.tuples(st.floats(-50, 1100), st.floats(-50, 1100),
                                    st.floats(-5, 50),
                                    st.one_of(st.floats(-10, 2e5), st.just(math.nan))),
                          min_size=1, max_size=30).map(
                     lambda rows: ("x_m,y_m,z_m,co2_ppm\n" + "".join(
                         f"{x},{y},{z},{c}\n" for x, y, z, c in rows)).encode())))
def test_infer_on_random_input_ends_in_a_result_or_exit_2(data):
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "random.csv"
        p.write_bytes(data)
        code, out, err = _run(["infer", p, "--json"])
    assert code in (0, 2)
    if code == 0:
        res = json.loads(out)
        assert all(math.isfinite(v) for v in res["exact"]["interval90"] + res["enkf"]["interval90"])
    else:
        assert err.startswith("fluxpilot infer: error: ") and err.count("\n") == 1


_SECTIONS = {
    "grid": ["nx", "ny", "cell_size_m", "altitude_m"], "source": ["x_m", "y_m", "z_m"],
    "weather": ["wind_speed_m_s", "wind_direction_deg", "stability", "background_ppm",
                "temperature_k", "pressure_pa"],
    "gas": ["name", "molar_mass_g_mol"],
    "sensor": ["noise_sd_ppm", "samples_per_observation", "sample_interval_s"],
    "prior": ["median", "geometric_sd", "mode"],
    "assimilation": ["members", "iterations", "inflation"],
    "flight": ["observations", "speed_m_s"], "training": ["flux_min", "flux_max"],
    "evaluation": ["flux", "flights"], "site": ["origin_lat_deg", "origin_lon_deg"],
    "starts": ["upwind", "north", "Bad Name"],
}


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        return ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return str(v)


_edges = st.sampled_from([10**400, -10**400, 2**63, -1, 0, 1, 2, 9, 10, 1000, 1001, 1e308, 5e-324,
                          math.inf, math.nan, 359.99, 360.0, 89.9, 90.0])
_scalars = st.one_of(_edges, st.integers(-10**30, 10**30), st.floats(), st.booleans(),
                     st.text(max_size=6), st.sampled_from(["A", "F", "neutral", "paper"]),
                     st.floats(0.1, 2000.0))
_values = st.one_of(_edges, _scalars, st.lists(st.one_of(_edges, _scalars), max_size=3),
                    st.lists(st.lists(_scalars, max_size=2), max_size=2))
_names = st.text(min_size=1, max_size=6)


def _section(name):
    keys = st.one_of(st.sampled_from(_SECTIONS[name]), _names)
    return st.tuples(st.just(name), st.dictionaries(keys, _values, max_size=3))


# mostly real tables with their real keys (and some typos), sometimes anything at all
_tables = st.lists(st.one_of(*[_section(n) for n in _SECTIONS],
                             st.tuples(_names, st.dictionaries(_names, _values, max_size=2))),
                   max_size=4, unique_by=lambda t: t[0]).map(dict)


def _toml_text(tables: dict, top: dict) -> str:
    def key(k):
        return json.dumps(k, ensure_ascii=False)

    lines = [f"{key(k)} = {_toml_value(v)}" for k, v in top.items()]
    for name, keys in tables.items():
        lines.append(f"[{key(name)}]")
        lines += [f"{key(k)} = {_toml_value(v)}" for k, v in keys.items()]
    return "\n".join(lines) + "\n"


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_tables, st.dictionaries(st.sampled_from(["name", "grid", "x"]), _values, max_size=2),
       st.one_of(st.none(), st.binary(max_size=40)))
def test_load_scenario_on_random_toml_gives_a_scenario_or_a_clean_error(tables, top, noise):
    text = _toml_text(tables, top).encode("utf-8") + (noise or b"")
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "random.toml"
        p.write_bytes(text)
        try:
            s = load_scenario(p)
        except FluxpilotError as exc:
            assert str(exc).startswith(str(p))
            return
    assert isinstance(s, Scenario)


@settings(max_examples=100, deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(_tables)
def test_infer_with_random_toml_ends_in_a_result_or_exit_2(flight, tables):
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "random.toml"
        p.write_text(_toml_text(tables, {}), encoding="utf-8")
        code, out, err = _run(["infer", flight, "--scenario", p, "--json"])
    assert code in (0, 2)
    if code == 2:
        assert err.startswith("fluxpilot infer: error: ") and "Traceback" not in err
    else:
        assert math.isfinite(json.loads(out)["exact"]["median"])


def test_deeply_nested_toml_is_a_clean_error(tmp_path):
    for text in ("a = " + "[" * 3000 + "]" * 3000 + "\n", "a = " + "{b = " * 800 + "1" + "}" * 800):
        p = tmp_path / "deep.toml"
        p.write_text(text)
        code, _, err = _run(["infer", "x.csv", "--scenario", p])
        assert code == 2 and str(p) in err


def test_huge_integers_in_toml_are_a_clean_error(tmp_path):
    p = tmp_path / "huge.toml"
    p.write_text("[grid]\nnx = 1" + "0" * 400 + "\n")
    code, _, err = _run(["infer", "x.csv", "--scenario", p])
    assert code == 2 and "line 2" in err and "grid.nx" in err


# -- the README's field session, end to end ------------------------------------------------

def _readme_section() -> str:
    text = README.read_text()
    start = text.index("## Field use")
    end = text.find("\n## ", start + 1)
    return text[start:] if end < 0 else text[start:end]


def _blocks(section: str, lang: str) -> list[str]:
    return re.findall(rf"```{lang}\n(.*?)```", section, flags=re.S)


_NUMBER = re.compile(r"\d[\d,]*(?:\.\d+)?(?:e[+-]?\d+)?")


def _shape(line: str) -> str:
    """A line with every number replaced by N and runs of spaces squeezed."""
    return re.sub(r"\s+", " ", _NUMBER.sub("N", line)).strip()


def test_readme_field_session_runs_end_to_end(tmp_path):
    section = _readme_section()
    session = _blocks(section, "bash")[0]
    commands = [c for c in session.splitlines() if c.strip() and not c.startswith("#")]
    assert any(c.startswith(f"fluxpilot {name} ") for name in ("simulate", "infer", "plan", "next")
               for c in commands)
    env = dict(os.environ, PATH=str(Path(sys.executable).parent) + os.pathsep + os.environ["PATH"])
    outputs = {}
    for cmd in commands:
        r = subprocess.run(["bash", "-c", cmd], cwd=tmp_path, env=env, capture_output=True,
                           text=True)
        assert r.returncode == 0, f"{cmd}\n{r.stderr}"
        assert "Traceback" not in r.stderr
        outputs[cmd] = r.stdout
    # the outputs the README shows are what the commands print (numbers aside)
    shown = [b for b in _blocks(section, "text") if b.startswith("$ ")]
    assert len(shown) >= 2
    for block in shown:
        first, *expected = block.rstrip("\n").splitlines()
        cmd = first[2:]
        assert cmd in outputs, f"README shows output of {cmd!r}, which the session does not run"
        got = outputs[cmd].rstrip("\n").splitlines()
        assert [_shape(x) for x in got] == [_shape(x) for x in expected], cmd
    # and the files it promises are there and valid
    gj = json.loads((tmp_path / "plan.geojson").read_text())
    assert gj["features"][0]["geometry"]["type"] == "LineString"
    assert (tmp_path / "posterior.png").read_bytes()[:4] == b"\x89PNG"
    site = load_scenario(tmp_path / "site.toml")
    assert len(fieldlog.read_log(tmp_path / "flight.csv", site)) == 192


def test_infer_with_a_source_at_an_unknown_cell_prints_where_it_is(tmp_path):
    log = tmp_path / "f.csv"
    assert _run(["simulate", "optimal", "--start", "upwind", "--flux", "250", "--out", log])[0] == 0
    s = tmp_path / "unknown.toml"
    s.write_text('[source]\nlocation = "unknown"\n')
    code, out, err = _run(["infer", log, "--scenario", s])
    assert code == 0, err
    assert "most probable source cells:  (1, 8)" in out
    d = json.loads(_run(["infer", log, "--scenario", s, "--json", "--plot", tmp_path / "m.png"])[1])
    top = d["location"]["top"]
    assert top[0]["cell"] == [1, 8] and top[0]["p"] > 0.5
    assert abs(sum(map(sum, d["location"]["p"])) - 1.0) < 1e-9
    lo, hi = d["flux"]["interval90"]
    assert lo < 250.0 < hi and (tmp_path / "m.png").read_bytes()[:4] == b"\x89PNG"
    code, _, err = _run(["infer", log, "--scenario", s, "--sequential"])
    assert code == 2 and "--sequential" in err


class _Terminal(io.StringIO):
    def isatty(self):
        return True


def test_a_long_silent_command_says_it_is_still_working_on_a_terminal_only(tmp_path,
                                                                          monkeypatch):
    # a first infer of a source at an unknown cell after an install sat silent for over a
    # minute while its kernels compiled (held back here by a sleep)
    import time

    from fluxpilot.experiments import progress
    from fluxpilot.survey import infer

    log = tmp_path / "f.csv"
    assert _run(["simulate", "optimal", "--start", "upwind", "--flux", "250", "--out", log])[0] == 0
    s = tmp_path / "unknown.toml"
    s.write_text('[source]\nlocation = "unknown"\n')
    expected = _run(["infer", log, "--scenario", s])
    monkeypatch.setattr(progress, "WAITING_NOTE_S", 0.05)
    monkeypatch.delenv("TERM", raising=False)
    # the readings' grouping compiles kernels on a first run too: held back, it is said
    for module, name in ((infer, "infer_location"), (fieldlog, "group_readings")):
        real = getattr(module, name)

        def slow(*args, real=real, **kwargs):
            time.sleep(0.5)
            return real(*args, **kwargs)

        monkeypatch.setattr(module, name, slow)
        for stream, said in ((_Terminal(), True), (io.StringIO(), False)):
            out = io.StringIO()
            with contextlib.redirect_stdout(out), contextlib.redirect_stderr(stream):
                assert main(["infer", str(log), "--scenario", str(s)]) == 0
            note = ("fluxpilot infer: still working (on a first run after an install, the "
                    "numerical kernels compile first: a minute or two)\n")
            assert stream.getvalue() == (note if said else expected[2]), name
            assert out.getvalue() == expected[1]          # the result itself as without it
        monkeypatch.setattr(module, name, real)
    # a command that ends first says nothing, on a terminal too
    monkeypatch.setattr(progress, "WAITING_NOTE_S", 30.0)
    stream = _Terminal()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(stream):
        assert main(["infer", str(log), "--scenario", str(s)]) == 0
    assert stream.getvalue() == expected[2]


def test_a_survey_flight_is_logged_with_its_wind_and_inferred_with_its_stability_summed_out(
        tmp_path):
    log = tmp_path / "survey.csv"
    code, _, err = _run(["simulate", "tomax", "--scenario", "survey", "--start", "downwind",
                         "--flux", "300", "--seed", "2", "--out", log])
    assert code == 0 and "drew a wind of 4 m/s from" in err
    head = log.read_text().splitlines()[0]
    assert "wind_speed_m_s" in head and "wind_direction_deg" in head
    code, out, err = _run(["infer", log, "--scenario", "survey", "--json"])
    assert code == 0, err
    d = json.loads(out)
    assert len(d["location"]["top"]) == 10 and abs(sum(map(sum, d["location"]["p"])) - 1) < 1e-9
    # the weather the footprints took: the log's wind, and the classes summed out with their
    # probabilities (it had said neither, in text or JSON)
    wind = [r.split(",") for r in log.read_text().splitlines()]
    i = wind[0].index("wind_direction_deg")
    assert d["weather"]["wind_direction_deg"] == pytest.approx([float(wind[1][i])] * 16,
                                                               abs=1e-9)
    assert sorted(d["weather"]["stability"]) == ["B", "C", "D"]
    assert sum(d["weather"]["stability"].values()) == pytest.approx(1.0)
    assert "stability classes (summed out):  B 0." in _run(["infer", log, "--scenario",
                                                           "survey"])[1]
    # a class the choice lists twice is twice as probable a priori, and said once, with both
    # entries' share (the second B had overwritten the first: B 0.498, D 0.005)
    from fluxpilot.config.toml import scenario_to_toml
    from fluxpilot.config import SURVEY

    for name, classes in (("bd", '["B", "D"]'), ("bbd", '["B", "B", "D"]')):
        (tmp_path / f"{name}.toml").write_text(scenario_to_toml(SURVEY).replace(
            'stability = { choice = ["B", "C", "D"] }', f"stability = {classes}"))
    odds = {}
    for name in ("bd", "bbd"):
        code, out, err = _run(["infer", log, "--scenario", tmp_path / f"{name}.toml", "--json"])
        assert code == 0, err
        p = json.loads(out)["weather"]["stability"]
        assert sorted(p) == ["B", "D"] and sum(p.values()) == pytest.approx(1.0)
        odds[name] = p["B"] / p["D"]
    assert odds["bbd"] == pytest.approx(2 * odds["bd"], rel=1e-9)
    # a known source under a varying stability cannot be inferred from a log: it says so
    code, _, err = _run(["infer", log, "--scenario", tmp_path / "k.toml"]) if (
        tmp_path / "k.toml").write_text('[weather]\nstability = ["B", "C"]\n') else (0, "", "")
    assert code == 2 and "stability varies between flights (B, C)" in err   # letters
    assert "--stability" in err


def test_a_known_source_under_a_varying_stability_takes_the_flights_class(tmp_path):
    # simulate had not said which class the flight drew, nor infer and next taken one:
    # a run trained on such a scenario could never give its next waypoint
    s = tmp_path / "wx.toml"
    s.write_text('[weather]\nwind_speed_m_s = { uniform = [3.0, 6.0] }\n'
                 'stability = ["B", "C", "D"]\n')
    log = tmp_path / "wx.csv"
    code, out, err = _run(["simulate", "tomax", "--scenario", s, "--start", "upwind",
                           "--flux", "250", "--seed", "3", "--out", log, "--json"])
    assert code == 0, err
    drew = json.loads(out)["world"]["stability"]
    assert drew in "BCD" and f"in stability class {drew}" in err
    code, out, err = _run(["infer", log, "--scenario", s, "--stability", drew, "--json"])
    assert code == 0, err
    lo, hi = json.loads(out)["exact"]["interval90"]
    assert lo < 250 < hi
    # the same readings read under the class the flight drew, by a fixed scenario
    fixed = tmp_path / "fixed.toml"
    fixed.write_text(s.read_text().replace('["B", "C", "D"]', f'"{drew}"'))
    assert json.loads(_run(["infer", log, "--scenario", fixed, "--json"])[1])["exact"] == \
        json.loads(out)["exact"]
    part = tmp_path / "part.csv"
    part.write_text("\n".join(log.read_text().splitlines()[:40]) + "\n")
    code, out, err = _run(["next", "tomax", "--scenario", s, "--log", part,
                           "--stability", drew, "--json"])
    assert code == 0 and json.loads(out)["next_cell"] is not None, err
    r = subprocess.run([sys.executable, "-m", "fluxpilot", "infer", str(log), "--scenario",
                        str(s), "--stability", "G"], capture_output=True, text=True)
    # refused as the other flags are, "argument --stability: expected ..., got 'G'" (it had
    # repeated the flag: "argument --stability: --stability = 'G' is not allowed")
    assert r.returncode == 2 and "argument --stability: expected a class A-F" in r.stderr
    assert "got 'G'" in r.stderr and "--stability =" not in r.stderr


@pytest.mark.parametrize("source, said", [
    ('location = "known"\ncells = [[1, 8], [6, 3]]',
     "source.cells = [[1, 8], [6, 3]] (2 known sources): field logs are inferred for one"),
    ('location = "unknown"\ncandidates = [[1, 8], [6, 3], [3, 5]]\ncount = 2',
     "source.count = 2: field logs are inferred for one")])
def test_infer_refuses_a_scenario_of_several_sources(tmp_path, source, said):
    # the first source's footprint took all the signal: 3,107 mg m^-2 s^-1 at cell (1, 8)
    # for readings that a flux of 122 at (6, 3) explains
    scen = tmp_path / "two.toml"
    scen.write_text(f'name = "two"\n[source]\n{source}\n')
    log = tmp_path / "two.csv"
    log.write_text("x_m,y_m,z_m,co2_ppm\n" + "750,250,10,500\n" * 12)
    code, out, err = _run(["infer", log, "--scenario", scen])
    assert code == 2 and out == "" and said in err
    # the commands that fly a flight name the key the file wrote too (it had said
    # source.count = 2 of a file that gave cells), and field names why it has no field
    code, out, err = _run(["evaluate", "tomax", "--scenario", scen, "--start", "0,0",
                           "--flights", "2"])
    assert code == 2 and out == "" and said.split(":")[0] in err and "take one source" in err
    # field names several sources for an unknown location too ("its source is not one at a
    # known position; every flight has its own" had been said of count = 2)
    code, out, err = _run(["field", "--scenario", scen])
    assert code == 2 and f"it has 2 sources ({said.split(':')[0].split(' (')[0]}" in err
    assert "every flight has its own" not in err
    # scenario --json gives several cells no position (x_m, y_m had been the default's,
    # where neither source is)
    src = json.loads(_run(["scenario", "--scenario", scen, "--json"])[1])["source"]
    assert src["count"] == 2 and "x_m" not in src and "y_m" not in src
    # a sweep over them is refused before any cell runs (each had failed, "rerun to retry")
    sweep = tmp_path / "sw.toml"
    sweep.write_text(f'[sweep]\nname = "sw"\nbase = "{scen.name}"\n[axes]\nagent = ["grid"]\n'
                     '[evaluation]\nflights = 5\n')
    code, out, err = _run(["sweep", sweep, "--out", tmp_path / "o", "--quiet"])
    assert code == 2 and f"the base scenario {scen}: scenario 'two': " in err and \
        "take one source" in err
    assert not (tmp_path / "o").exists()


def test_next_says_a_long_wait_in_plain_seconds(tmp_path):
    # :.3g printed 1180 s as 1.18e+03 s
    scen, log = tmp_path / "long.toml", tmp_path / "two.csv"
    scen.write_text('name = "long"\n[sensor]\nsamples_per_observation = 120\n')
    log.write_text("x_m,y_m,z_m,co2_ppm\n50,950,10,400\n50,950,10,400\n")
    code, out, err = _run(["next", "tomax", "--scenario", scen, "--log", log])
    assert code == 0, err
    assert "118 more of its 120 readings (1180 s)" in out


def test_infers_table_parts_its_columns_at_any_size():
    # an 11-character median (167,710,025 t/yr of a log in ppb) had run into the mean
    from types import SimpleNamespace

    from fluxpilot.cli.survey import _summary_row
    big = SimpleNamespace(median=167_710_025.0, mean=167_710_025.0, lower=1.6e8, upper=1.7e8)
    row = _summary_row("ES-MDA", "t CH4/yr", big, 1.0)
    assert row.split()[3:5] == ["167,710,025", "167,710,025"], row
    small = SimpleNamespace(median=250.1, mean=250.1, lower=245.7, upper=254.4)
    assert _summary_row("exact", "mg m^-2 s^-1", small, 1.0) == \
        "exact   mg m^-2 s^-1              250.1      250.1   245.7 to 254.4"


def test_field_and_policy_show_a_quiet_gas_to_its_noise(tmp_path):
    # a methane analyser's 0.0014 ppm: 0.1 ppm had shown its background in every cell and
    # the noise sd as "0.00 ppm"
    f = tmp_path / "ch4.toml"
    f.write_text('[gas]\nname = "CH4"\n[weather]\nbackground_ppm = 1.9\n'
                 '[sensor]\nnoise_sd_ppm = 0.005\n')
    code, out, _ = _run(["field", "--scenario", f, "--flux", "0.01"])
    assert code == 0
    assert "peak 1.9224 ppm in cell (2, 7)" in out and "noise sd 0.00144 ppm" in out
    assert " 1.9012 " in out
    code, out, _ = _run(["policy", "tomax", "--start", "2,7", "--scenario", f])
    assert code == 0 and "cell (2, 7)  " in out and ".0000 ppm" not in out.splitlines()[1][-12:]
    # the paper's field reads as before
    code, out, _ = _run(["field"])
    assert "peak 604.1 ppm in cell (2, 7); background 400 ppm; observation noise sd 8.66 ppm" \
        in out


def test_simulate_writes_a_precise_sensors_readings_to_its_noise(tmp_path):
    # the sensor floor is 1 ppt for N2O and CH4 analysers; readings written to 1e-4 ppm had
    # been a misfit of chi-square 24,000 for a 1e-6 ppm sensor
    f = tmp_path / "fine.toml"
    f.write_text("[sensor]\nnoise_sd_ppm = 0.000001\n")
    log = tmp_path / "fine.csv"
    code, _, err = _run(["simulate", "optimal", "--scenario", f, "--start", "upwind", "--flux",
                         "250", "--seed", "1", "--out", log])
    assert code == 0, err
    assert len(log.read_text().splitlines()[1].split(",")[-1].split(".")[1]) == 8
    code, out, err = _run(["infer", log, "--scenario", f, "--json"])
    assert code == 0 and json.loads(out)["model_fits"], err


def test_infer_json_lists_every_warning_printed(tmp_path):
    # the reader's warnings (here, the flight from the launch point left out) were printed
    # on stderr but missing from --json's list, which held only the inference's
    log = tmp_path / "m.csv"
    assert _run(["simulate", "tomax", "--start", "upwind", "--flux", "250", "--out", log])[0] == 0
    head, *rows = log.read_text().splitlines(keepends=True)
    log.write_text(head + "-20.000,950.000,2.000,-10.000,405.0\n" + "".join(rows))
    code, out, err = _run(["infer", log, "--json", "--trim-off-grid"])
    warned = [line.split("warning: ", 1)[1] for line in err.splitlines()]
    assert code == 0 and len(warned) == 1 and "1 reading off the grid is left out" in warned[0]
    assert json.loads(out)["warnings"] == warned


def test_next_says_when_its_waypoint_hangs_on_a_stability_class_the_log_cannot_tell(tmp_path):
    # the survey's classes B-D, none told by five observations far from the plume: next
    # steered by the most probable (D 0.35 against B 0.32) without a word, and the flight's
    # own class gave another cell
    log = tmp_path / "s.csv"
    assert _run(["simulate", "infotaxis", "--scenario", "survey", "--start", "upwind",
                 "--flux", "300", "--seed", "3", "--out", log])[0] == 0
    log.write_text("".join(log.read_text().splitlines(keepends=True)[:61]))
    code, out, err = _run(["next", "infotaxis", "--scenario", "survey", "--log", log])
    assert code == 0 and "hangs on the stability class" in err, err
    found = re.findall(r"([A-F]) ([0-9.]+): cell \((\d+), (\d+)\)", err)
    assert [c for c, *_ in found] == ["B", "C", "D"] and len({f[2:] for f in found}) > 1
    best = max(found, key=lambda f: float(f[1]))
    assert f"-> cell ({best[2]}, {best[3]})" in out          # the most probable class's
    data = json.loads(_run(["next", "infotaxis", "--scenario", "survey", "--log", log,
                            "--json"])[1])
    assert data["next_cell"] == [int(best[2]), int(best[3])]
    assert any("hangs on the stability class" in w for w in data["warnings"])
    for c, _, i, j in found:                                  # each as --stability gives it
        code, out, err = _run(["next", "infotaxis", "--scenario", "survey", "--log", log,
                               "--stability", c])
        assert code == 0 and f"-> cell ({i}, {j})" in out and "hangs on" not in err, err


def test_a_location_posterior_beyond_double_precision_is_refused_in_one_line(tmp_path):
    # a 1e-5 ppm sensor over a 300 ppm plume: infer gave P(3, 6) 0.999 where a 60-digit
    # computation gives 0.649; 99,000 ppm at a far candidate's edge gave NaN everywhere
    tiny = tmp_path / "tiny.toml"
    tiny.write_text('name = "tiny"\n[source]\nlocation = "unknown"\n[weather]\n'
                    'wind_direction_deg = 320.0\nstability = "C"\n[sensor]\nnoise_sd_ppm = 1e-5\n')
    log = tmp_path / "one.csv"
    log.write_text("x_m,y_m,z_m,co2_ppm\n" + "450,550,10,700\n" * 12)
    code, out, err = _run(["infer", log, "--scenario", tiny])
    assert code == 2 and out == "" and err.count("\n") == 1, err
    assert "rounding in double precision moves" in err
    assert "give the sensor's realistic noise" in err
    assert re.search(r"at candidate cell \(\d+, \d+\), which another", err), err   # not indices
    far = tmp_path / "far.toml"
    far.write_text(tiny.read_text().replace("1e-5", "1.0"))
    log.write_text("x_m,y_m,z_m,co2_ppm\n" + "245.4,0.0,10,99000\n" * 12)
    code, out, err = _run(["infer", log, "--scenario", far, "--json"])
    assert code == 2 and out == "" and "overflow double precision" in err, err
    assert re.search(r"candidate cell \(\d+, \d+\) sees the readings", err), err
    code, out, err = _run(["next", "infotaxis", "--scenario", far, "--log", log])
    assert code == 2 and out == "" and err.count("\n") == 1, err
    assert re.search(r"candidate cell \(\d+, \d+\) sees the readings", err), err
    # a clean-air log of that quiet sensor is fine: next had been refused for the rest of
    # the flight it simulated for a warning surveys never give
    log.write_text("x_m,y_m,z_m,co2_ppm\n" + "50,950,10,400.00002\n" * 12)
    assert _run(["infer", log, "--scenario", tiny])[0] == 0
    code, out, err = _run(["next", "infotaxis", "--scenario", tiny, "--log", log])
    assert code == 0 and "next: " in out, err


def test_infer_table_numbers_take_their_digits_from_the_value_as_rounded():
    from fluxpilot.cli.survey import _num

    # 99.99999999999977 had shown as 100.00 beside the prior's 100.0
    assert _num(99.99999999999977) == "100.0"
    assert _num(9.99996) == "10.00"
    assert _num(100.0) == "100.0" and _num(16.41234) == "16.41" and _num(0.0) == "0"
    assert _num(999_999_999.9) == "1,000,000,000" and _num(1234.5) == "1,234"


def test_every_json_output_lists_every_warning_printed(tmp_path):
    # evaluate's "warnings" had held only the evaluation's own: a plume above pure gas,
    # warned on stderr (and exit 3 under --strict), was missing from it
    low = tmp_path / "low.toml"
    low.write_text('name = "low"\n[source]\nx_m = 249.5\ny_m = 750.5\nz_m = 10.0\n')
    code, out, err = _run(["evaluate", "tomax", "--scenario", low, "--start", "upwind",
                           "--flights", "10", "--json", "--quiet"])
    assert code == 0 and "above pure gas" in err
    said = json.loads(out)["warnings"]
    assert said and any("above pure gas" in w for w in said)
    assert len(said) == err.count("warning:")
    hover = "path:" + ";".join(["0,9"] * 16)           # never reaches the plume: a warning
    for argv in (["policy", hover, "--start", "0,9"],
                 ["plan", hover, "--start", "0,9", "--out", tmp_path / "p.csv"],
                 ["simulate", hover, "--start", "0,9", "--flux", "250", "--out",
                  tmp_path / "s.csv"]):
        code, out, err = _run([*argv, "--json"])
        assert code == 0, err
        printed = [" ".join(line.split("warning: ", 1)[1].split())
                   for line in err.splitlines() if "warning: " in line]
        assert json.loads(out)["warnings"] == printed, argv
        assert printed or argv[0] == "simulate"
    # field and train had printed (and counted, for --strict) warnings their JSON lacked
    near = tmp_path / "near.toml"
    near.write_text("[grid]\naltitude_m = 0.0\n[source]\nx_m = 149.999\ny_m = 850.001\n")
    tail = tmp_path / "tail.toml"
    tail.write_text("[training]\nflux_min = 1000.0\nflux_max = 5000.0\n")
    for argv in (["field", "--scenario", near],
                 ["train", "--reward", "crps", "--episodes", "500", "--batch", "250",
                  "--scenario", tail, "--out", tmp_path / "tail", "--quiet"]):
        code, out, err = _run([*argv, "--json"])
        assert code == 0, err
        printed = [" ".join(line.split("warning: ", 1)[1].split())
                   for line in err.splitlines() if "warning: " in line]
        assert printed and json.loads(out)["warnings"] == printed, argv


def test_json_outputs_hold_no_lone_surrogates_for_a_file_name_of_odd_bytes(tmp_path):
    # a byte that is not UTF-8 in a file name had reached the JSON as a lone surrogate
    # ("\udcff"), which RFC 8259 leaves undefined and strict parsers refuse
    code, _, err = _run(["simulate", "grid", "--start", "upwind", "--flux", "250", "--out",
                         tmp_path / "f.csv"])
    assert code == 0, err
    odd = os.path.join(os.fsencode(tmp_path), b"bad\xff.csv")
    os.rename(tmp_path / "f.csv", odd)
    code, out, err = _run(["infer", os.fsdecode(odd), "--json"])
    assert code == 0, err
    out.encode("utf-8")                        # a lone surrogate cannot be encoded
    assert json.loads(out)["log"].endswith("bad\\xff.csv")


def test_a_precise_sensors_simulated_log_fits_when_read_back(tmp_path):
    # the wind columns had been written to 1e-3 degrees whatever the sensor: a 1e-5 ppm
    # sensor resolves that rounding, and infer said the model's own log did not fit
    text = subprocess.run([sys.executable, "-m", "fluxpilot", "scenario", "--scenario",
                           "survey"], capture_output=True, text=True, check=True).stdout
    assert text.count("noise_sd_ppm = 30.0") == 1
    scen = tmp_path / "precise.toml"
    scen.write_text(text.replace("noise_sd_ppm = 30.0", "noise_sd_ppm = 1e-05"))
    log = tmp_path / "pr.csv"
    code, _, err = _run(["simulate", "infotaxis", "--scenario", scen, "--start", "upwind",
                         "--flux", "250", "--seed", "3", "--out", log])
    assert code == 0, err
    code, out, err = _run(["infer", log, "--scenario", scen, "--json"])
    assert code == 0 and json.loads(out)["model_fits"], err
    assert "does not fit" not in err


def test_a_python_warning_during_a_command_is_in_its_json(tmp_path):
    # warnings.warn from a registered reward was printed and counted only after the
    # command had printed its JSON, whose "warnings" then said []
    import warnings as pywarnings

    from fluxpilot.env.rewards import REWARDS, register_reward

    @register_reward("test-warns", "x", needs_truth=False, replace=True)
    def warns(b):
        pywarnings.warn("my reward: sd clipped")
        return np.zeros_like(np.asarray(b.sd))
    try:
        code, out, err = _run(["train", "--reward", "test-warns", "--episodes", "500",
                               "--batch", "250", "--out", tmp_path / "r", "--json", "--quiet"])
    finally:
        REWARDS.pop("test-warns")
    assert code == 0, err
    assert json.loads(out)["warnings"] == ["my reward: sd clipped (UserWarning)"]
    assert err.count("my reward: sd clipped") == 1


def test_a_precise_sensors_log_keeps_the_wind_it_was_simulated_in(tmp_path):
    # the wind columns had one decimal fewer than the readings (3 at 0.01 ppm): 3.5696728 m/s
    # written 3.570 moved the flux by 1e-4 of itself, and the exact 90% interval
    # [250.0183, 250.0200] missed the true 250 (in 9 of 10 such flights); its table had read
    # "250.0 to 250.0"
    f = tmp_path / "kw.toml"
    f.write_text('[weather]\nwind_speed_m_s = { uniform = [2.0, 8.0] }\n'
                 'wind_direction_deg = { normal = [320.0, 15.0] }\nstability = ["B", "C", "D"]\n'
                 '[sensor]\nnoise_sd_ppm = 0.01\n')
    log = tmp_path / "cv.csv"
    assert _run(["simulate", "tomax", "--start", "upwind", "--flux", "250", "--seed", "2",
                 "--scenario", f, "--out", log])[0] == 0
    code, out, _ = _run(["infer", log, "--scenario", f, "--stability", "C", "--json"])
    lo, hi = json.loads(out)["exact"]["interval90"]
    assert code == 0 and lo < 250.0 < hi and hi - lo < 0.01
    code, out, _ = _run(["infer", log, "--scenario", f, "--stability", "C"])
    row = next(line for line in out.splitlines() if line.startswith("exact"))
    assert re.search(r"249\.99\d\d to 250\.00\d\d$", row), row
