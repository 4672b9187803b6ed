"""Scenario: paper defaults, TOML overrides, validation messages."""

import json
import math
import re
import tomllib

import numpy as np
import pytest

from fluxpilot.errors import ScenarioError
from fluxpilot.config import (PAPER, load_scenario, resolve_start, scenario_from_mapping,
                              scenario_to_toml)
from fluxpilot.config.scenario import Prior
from fluxpilot.config.stability import parse_stability


def test_paper_values():
    s = PAPER
    assert (s.grid.nx, s.grid.ny, s.grid.cell_size_m, s.grid.altitude_m) == (10, 10, 100.0, 10.0)
    assert (s.source.x_m, s.source.y_m, s.source.z_m) == (150.0, 850.0, 0.0)
    w = s.weather
    assert (w.wind_speed_m_s, w.wind_direction_deg, w.stability, w.background_ppm) == (4.0, 320.0, 2, 400.0)
    assert (w.temperature_k, w.pressure_pa, s.gas.molar_mass_g_mol) == (298.15, 101325.0, 44.01)
    assert s.sensor.observation_sd_ppm == pytest.approx(30 / math.sqrt(12))
    assert s.sensor.observation_sd_ppm**2 == pytest.approx(75.0)
    assert s.sensor.sampling_time_s == 120.0
    assert (s.prior.median, s.prior.geometric_sd) == (100.0, 3.0)
    assert s.prior.mode == pytest.approx(29.9, abs=0.05)
    assert (s.assimilation.members, s.assimilation.iterations, s.assimilation.alpha) == (100, 4, 4.0)
    assert s.flight.observations == 16 and s.flight.moves == 15
    assert (s.training.flux_min, s.training.flux_max) == (200.0, 300.0)
    assert s.starts == {"upwind": (0, 9), "crosswind": (0, 0), "downwind": (9, 0)}


def test_toml_round_trip(tmp_path):
    text = scenario_to_toml(PAPER)
    assert scenario_from_mapping(tomllib.loads(text)) == PAPER
    p = tmp_path / "s.toml"
    p.write_text(text)
    assert load_scenario(p) == PAPER


def test_partial_override(tmp_path):
    p = tmp_path / "site.toml"
    p.write_text('name = "site"\n[weather]\nwind_speed_m_s = 6\nstability = "D"\n'
                 '[starts]\nnorth = [5, 9]\n')
    s = load_scenario(p)
    assert s.name == "site" and s.weather.wind_speed_m_s == 6.0 and s.weather.stability == 4
    assert s.weather.wind_direction_deg == 320.0  # untouched keys keep the paper's values
    assert s.starts["north"] == (5, 9) and s.starts["upwind"] == (0, 9)


@pytest.mark.parametrize("text, fragment", [
    ('stability = "D"\n', "unknown key; stability is a key of the table [weather]: write it "
                           "below [weather]"),
    ("noise_sd_ppm = 2.0\n[weather]\n", "a key of the table [sensor]"),
    ('base = "survey"\n', "unknown key; base belongs to sweep files, under [sweep]"),
    ("mode = 50.0\n", "mode is a key of the table [prior]"),
])
def test_a_key_above_every_table_names_its_table(tmp_path, text, fragment):
    # it had been only "unknown key" with the list of tables
    p = tmp_path / "top.toml"
    p.write_text(text)
    with pytest.raises(ScenarioError, match=re.escape(fragment)):
        load_scenario(p)


def test_an_inflation_that_does_not_spend_the_update_is_warned_of():
    # ES-MDA is the Bayesian update only where sum 1/alpha is 1: inflation 100 with 4
    # iterations had given an interval 7 times the exact one's width without a word
    from fluxpilot.config.scenario import Assimilation

    with pytest.warns(UserWarning, match=r"inflation = 100 with assimilation.iterations = 4: "
                      r"the iterations' 1/inflation sum to 0.04, not 1, .* wider than the "
                      "posterior") as said:
        Assimilation(inflation=100.0)
    assert said[0].filename == __file__              # the line that gave it, not scenario.py
    with pytest.warns(UserWarning, match=r"sum to 4, not 1, .* narrower than the posterior"):
        scenario_from_mapping({"assimilation": {"inflation": 1.0}})
    import warnings

    # a file refused for another key gives its error alone (a warning had come before it)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(ScenarioError, match="grid.nx"):
            scenario_from_mapping({"assimilation": {"inflation": 1}, "grid": {"nx": 10 ** 30}})
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for kwargs in ({}, {"inflation": 4.0}, {"iterations": 2, "inflation": 2.0},
                       {"iterations": 3, "inflation": 3}):
            # the default itself: one scenario (a sweep's axis at 4.0 had been a second cell)
            assert Assimilation(**kwargs) == Assimilation(iterations=kwargs.get("iterations", 4))


def test_prior_by_mode():
    s = scenario_from_mapping({"prior": {"median": 100.0, "mode": 100 * math.exp(-math.log(3) ** 2)}})
    assert s.prior.geometric_sd == pytest.approx(3.0, rel=1e-12)


@pytest.mark.parametrize("value, expected", [(1, 1), (6, 6), ("A", 1), ("f", 6), ("neutral", 4),
                                             (3.0, 3), ("Very  Stable", 6),
                                             (" slightly\tunstable ", 3)])
def test_stability_names(value, expected):
    assert parse_stability(value) == expected


@pytest.mark.parametrize("text, key, fragment", [
    ("[weather]\nstability = 7\n", "weather.stability", "1-6 or A-F"),
    ("[weather]\nstability = \"G\"\n", "weather.stability", "1-6 or A-F"),
    ("[weather]\nwind_speed_m_s = 0\n", "weather.wind_speed_m_s", ">= 0.1"),
    ("[weather]\nwind_direction_deg = 360\n", "weather.wind_direction_deg",
     "< 360 (degrees clockwise from north; a north wind, which weather reports write as 360, "
     "is 0)"),
    ("[weather]\nwind_direction_deg = -1\n", "weather.wind_direction_deg", ">= 0"),
    ("[source]\nx_m = 5000\n", "source.x_m", "inside the domain"),
    ("[starts]\nupwind = [10, 9]\n", "starts.upwind", "inside the grid"),
    ("[assimilation]\nmembers = 1\n", "assimilation.members", ">= 2"),
    ("[assimilation]\niterations = 0\n", "assimilation.iterations", ">= 1"),
    ("[sensor]\nnoise_sd_ppm = 0\n", "sensor.noise_sd_ppm", ">= 1e-06"),
    ("[prior]\nmedian = -5\n", "prior.median", ">= 1e-06"),
    ("[prior]\nmode = 200\n", "prior.mode", "< prior.median"),
    ("[weather]\nwind_speed_m_s = \"fast\"\n", "weather.wind_speed_m_s", "number"),
    ("[grid]\nnx = 2.5\n", "grid.nx", "integer"),
    ("[grid]\nnx = 2\nny = 2\n[source]\nlocation = \"unknown\"\n"
     "candidate_mask = [[0, 0], [0, 0]]\n", "source.candidate_mask", "selects no cell"),
    ("[grid]\nnx = 3\nny = 3\n[source]\nlocation = \"unknown\"\n"
     "candidate_mask = [[0, 0], [0, 0]]\n", "source.candidate_mask", "shaped like the grid"),
    ("[training]\nflux_min = 300\nflux_max = 200\n", "training.flux_max", ">= training.flux_min"),
    ("[training]\nflux_min = 500\n", "training.flux_min", "<= training.flux_max (300, its"),
])
def test_bad_values_name_key_value_and_line(tmp_path, text, key, fragment):
    p = tmp_path / "bad.toml"
    p.write_text("# a comment\n" + text)
    with pytest.raises(ScenarioError) as info:
        load_scenario(p)
    err = info.value
    assert err.key == key
    msg = str(err)
    assert str(p) in msg and key in msg and fragment in msg
    assert err.line is not None and err.line >= 2


def test_unknown_key_did_you_mean(tmp_path):
    p = tmp_path / "typo.toml"
    p.write_text("[weather]\nwind_sped_m_s = 3\n")
    with pytest.raises(ScenarioError, match=r"did you mean 'weather.wind_speed_m_s'") as info:
        load_scenario(p)
    assert info.value.line == 2
    with pytest.raises(ScenarioError, match="did you mean 'weather'"):
        scenario_from_mapping({"wheather": {}})


@pytest.mark.parametrize("text, line", [
    ('name = "t"\nweather.wind_speed_m_s = -3\n', 2),                     # a dotted key
    ('name = "t"\nweather = { background_ppm = 400, wind_speed_m_s = -3 }\n', 2),  # inline
    ('name = "t"\n\n[weather]\nstability = ["B",\n  "Q"]\n', 4),            # in a list
    ('name = "t"\n[weather]\nwind_direction_deg = { uniform = [280.0, 1000.0] }\n', 3),
    ('name = "t"\n[ "weather" ]\n"wind_speed_m_s" = -3\n', 3),                # quoted
    # quoted keys of any characters (they had been put on their table's line)
    ('[weather]\nstability = "C"\n[starts]\n"Bad!" = [1, 1]\n', 4),
    ('name = "t"\n"Bad Name!" = 3\n[grid]\nnx = 3\n', 2),
    ("[starts]\n'x y!' = [1, 1]\n", 2),
    ('[grid]\nnx = 10\n"a\\"b" = 1\n', 3), ('[grid]\nnx = 10\n"\\u0041x" = 1\n', 3),  # escapes
])
def test_errors_in_dotted_keys_inline_tables_and_lists_name_their_line(tmp_path, text, line):
    # they named no line, or their table's
    p = tmp_path / "s.toml"
    p.write_text(text)
    with pytest.raises(ScenarioError) as info:
        load_scenario(p)
    assert info.value.line == line, str(info.value)


def test_unreadable_files(tmp_path):
    with pytest.raises(ScenarioError, match="not found"):
        load_scenario(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[weather\n")
    with pytest.raises(ScenarioError, match="invalid TOML") as info:
        load_scenario(bad)
    assert info.value.line == 1
    binary = tmp_path / "bin.toml"
    binary.write_bytes(b"\xff\xfe\x00")
    with pytest.raises(ScenarioError, match="UTF-8"):
        load_scenario(binary)
    with pytest.raises(ScenarioError, match="directory"):
        load_scenario(tmp_path)


def test_prior_validation_direct():
    with pytest.raises(ScenarioError, match="geometric_sd"):
        Prior(geometric_sd=1.0)


def test_resolve_start():
    assert resolve_start(PAPER, "upwind") == (0, 9)
    assert resolve_start(PAPER, "3,4") == (3, 4)
    # keyed by the argument, not the command line's flag (the CLI names --start itself)
    with pytest.raises(ScenarioError, match="^start = 'sideways' .*upwind, crosswind, downwind"):
        resolve_start(PAPER, "sideways")
    with pytest.raises(ScenarioError, match="inside the grid"):
        resolve_start(PAPER, "10,0")


def test_a_domain_beyond_where_the_dispersion_curves_widen_is_refused(tmp_path):
    # 1000 cells of 10 km: class A's plume had risen with distance from 5,000 km and read
    # background from 13,900 km (theta < 0)
    import numpy as np

    from fluxpilot.config.scenario import MAX_DOMAIN_M, Grid
    from fluxpilot.model.dispersion import STABILITY_CLASSES, sigmas

    x = np.linspace(1.0, MAX_DOMAIN_M * math.sqrt(2.0), 100_001)
    for cls in STABILITY_CLASSES.values():
        assert np.all(np.diff(sigmas(x, cls)[0]) > 0), cls.letter    # within every diagonal
    assert Grid(nx=1000, ny=1, cell_size_m=1000.0).extent_m == (1e6, 1000.0)
    p = tmp_path / "far.toml"
    p.write_text("[grid]\nnx = 1000\nny = 1\ncell_size_m = 10000\n")
    with pytest.raises(ScenarioError, match=r"far.toml, line 4: grid.cell_size_m = 10000.0 .*"
                       r"at most 1,000 km a side \(it is 1000 cells x 10000 m = 10,000 km\)"):
        load_scenario(p)


def test_a_distribution_built_in_python_is_checked_as_its_toml_form():
    # Distribution objects had been taken as given: speeds uniform on [-5, 3] flown (negative
    # footprints), directions past 360 not wrapped, a class 9 read past the ISC3 tables, a
    # normal far below 0.1 m/s drawn for ever
    from fluxpilot.config.distributions import Distribution
    from fluxpilot.config.scenario import SURVEY, Weather

    for kw, said in [
            (dict(wind_speed_m_s=Distribution("uniform", (-5.0, 3.0))),
             "weather.wind_speed_m_s.uniform = -5.0 is not allowed"),
            (dict(wind_speed_m_s=Distribution("normal", (-100.0, 1.0))),
             "weather.wind_speed_m_s.normal = -100.0 is not allowed"),
            (dict(stability=Distribution("choice", (2, 9))),
             "weather.stability.choice = 9 is not allowed"),
            (dict(stability=Distribution("uniform", (1.0, 6.0))),
             "weather.stability = {'uniform': [1.0, 6.0]} is not allowed: a stability varies "
             "as a list")]:
        with pytest.raises(ScenarioError, match=re.escape(said)):
            Weather(**kw)
    w = Weather(wind_direction_deg=Distribution("uniform", (300.0, 400.0)))
    assert w.wind_direction_deg.circular                    # drawn wrapped into [0, 360)
    kept = SURVEY.weather
    assert Weather(**{k: getattr(kept, k) for k in kept.__dataclass_fields__}) == kept
    # a range across north written as it reads says how to write it
    with pytest.raises(ScenarioError, match=re.escape("written past 360: [350, 370] (or "
                                                      "[-10, 10])")):
        Weather(wind_direction_deg={"uniform": [350.0, 10.0]})
    for bad in ([350.0, -20.0], [370.0, 10.0]):       # no hint that is refused in turn
        with pytest.raises(ScenarioError) as exc:
            Weather(wind_direction_deg={"uniform": bad})
        assert "past 360" not in str(exc.value)


def test_a_key_with_a_newline_is_a_one_line_error(tmp_path):
    p = tmp_path / "nl.toml"
    p.write_text('[weather]\n"wind\\nspeed" = 3\n')
    with pytest.raises(ScenarioError) as info:
        load_scenario(p)
    msg = str(info.value)
    assert "\n" not in msg and "wind\\nspeed" in msg and "unknown key" in msg


# -- weather that varies between flights, sources at unknown cells (issue 9) ------------------

def test_a_written_scenario_names_stability_classes_by_letter():
    # names, not numbers: `fluxpilot scenario` printed stability = 2 for class B
    from fluxpilot.config.scenario import SURVEY

    assert 'stability = "B"' in scenario_to_toml(PAPER)
    assert 'stability = { choice = ["B", "C", "D"] }' in scenario_to_toml(SURVEY)
    for s in (PAPER, SURVEY):
        assert scenario_from_mapping(tomllib.loads(scenario_to_toml(s))) == s


def test_the_survey_scenario_round_trips_and_is_a_name():
    from fluxpilot.config import SURVEY
    from fluxpilot.config.distributions import Distribution

    assert load_scenario("survey") == SURVEY and not SURVEY.paper_world and PAPER.paper_world
    assert scenario_from_mapping(tomllib.loads(scenario_to_toml(SURVEY))) == SURVEY
    w = SURVEY.weather
    assert w.wind_direction_deg == Distribution("uniform", (280.0, 360.0), True)
    assert w.stability == Distribution("choice", (2, 3, 4)) and w.varies
    assert len(SURVEY.candidate_cells) == 100 and SURVEY.evaluation.flux == "prior"


@pytest.mark.parametrize("text, key, fragment", [
    ("[weather]\nwind_speed_m_s = { uniform = [5.0, 2.0] }\n", "weather.wind_speed_m_s",
     "empty or reversed range"),
    ("[weather]\nwind_speed_m_s = { uniform = [3.0, 3.0] }\n", "weather.wind_speed_m_s",
     "empty or reversed range"),
    ("[weather]\nwind_speed_m_s = { uniform = [0.0, 3.0] }\n", "weather.wind_speed_m_s.uniform",
     ">= 0.1"),
    ("[weather]\nwind_speed_m_s = { gamma = [1, 2] }\n", "weather.wind_speed_m_s",
     "unknown distribution 'gamma'"),
    ("[weather]\nwind_direction_deg = { normal = [320.0, 0.0] }\n",
     "weather.wind_direction_deg", "standard deviation > 0"),
    ("[weather]\nwind_direction_deg = { uniform = [0.0, 400.0] }\n",
     "weather.wind_direction_deg", "at most 360 degrees"),
    ("[weather]\nstability = []\n", "weather.stability", "empty choice"),
    ("[weather]\nstability = [\"B\", \"B\"]\n", "weather.stability",
     'a choice of one value only: write the fixed value, stability = "B"'),
    ("[weather]\nwind_speed_m_s = { choice = [4.0] }\n", "weather.wind_speed_m_s",
     "write the fixed value, wind_speed_m_s = 4.0"),
    ("[weather]\nstability = [\"B\", \"Q\"]\n", "weather.stability.choice", "1-6 or A-F"),
    ("[weather]\ndirection_drift_deg = -1\n", "weather.direction_drift_deg", ">= 0"),
    ("[source]\nlocation = \"somewhere\"\n", "source.location", "known"),
    ("[source]\nlocation = \"unknown\"\ncandidates = [[0, 0], [10, 3]]\n", "source.candidates",
     "inside the grid"),
    ("[source]\nlocation = \"unknown\"\ncandidates = [[0, 0]]\ncount = 2\n", "source.count",
     "only 1 candidate cells for 2 sources"),
    ("[source]\nlocation = \"unknown\"\ncandidate_mask = [[1, 0], [0, 1]]\n",
     "source.candidate_mask", "shaped like the grid"),
    ("[source]\ncount = 2\n", "source.count", "known sources are given by position"),
    ("[source]\ncandidates = [[1, 1]]\n", "source.candidates", 'location = "unknown"'),
    ("[evaluation]\nflux = \"posterior\"\n", "evaluation.flux", "must be a number"),
    # a misspelt "prior" is told that "prior" is allowed; values shown, not '...'
    ("[evaluation]\nflux = \"prio\"\n", "evaluation.flux", 'or "prior"'),
    ("[source]\nlocation = \"unknown\"\ncandidate_mask = [[1, 2]]\n", "source.candidate_mask",
     "source.candidate_mask = [[1, 2]] is not allowed"),
    ("[evaluation]\nsource_cells = [[1, 1]]\n", "evaluation.source_cells",
     "evaluation.source_cells = [[1, 1]] is not allowed"),
    ("[[grid]]\nnx = 3\n", "grid", "must be a table"),      # no line for [[...]] before
    ("[training]\nsource_flux = \"gaussian\"\n", "training.source_flux", '"prior"'),
    # a position has no meaning for an unknown location: refused, not dropped unseen
    ("[source]\nlocation = \"unknown\"\nx_m = 500.0\n", "source.x_m",
     "leave x_m and y_m out"),
    # draws outside the key's range are drawn again: a normal mostly outside never ends
    ("[weather]\nwind_speed_m_s = { normal = [4.0, 1e12] }\n", "weather.wind_speed_m_s",
     "of this normal lies in the key's range"),
    ("[weather]\nstability = 1" + "0" * 400 + "\n", "weather.stability", "1-6 or A-F"),
    ("[weather]\nstability = [2, 1" + "0" * 400 + "]\n", "weather.stability.choice",
     "1-6 or A-F"),
    ("[prior]\nmode = 1e-300\nmedian = 1e10\n", "prior.mode", "above its 1000"),
])
def test_bad_varying_keys_name_key_value_and_line(tmp_path, text, key, fragment):
    p = tmp_path / "bad.toml"
    p.write_text("# a comment\n" + text)
    with pytest.raises(ScenarioError) as info:
        load_scenario(p)
    err = info.value
    assert err.key == key, str(err)
    assert fragment in str(err) and err.line is not None and err.line >= 2


@pytest.mark.parametrize("text, said", [
    # a file's value is quoted as the file wrote it, not as Python holds it: "= True",
    # "= datetime.date(1979, 5, 27)", "= (1.5, 0)" and a list as the {'choice': [4.0]} the
    # checks made of it had been quoted
    ("[weather]\nwind_speed_m_s = true\n", "weather.wind_speed_m_s = true is not allowed"),
    ("[weather]\nwind_speed_m_s = 1979-05-27\n",
     "weather.wind_speed_m_s = 1979-05-27 is not allowed"),
    ("[weather]\nwind_speed_m_s = '4.0'\n", 'weather.wind_speed_m_s = "4.0" is not allowed'),
    ("[weather]\nwind_speed_m_s = [4.0]\n", "weather.wind_speed_m_s = [4.0] is not allowed"),
    ("[weather]\nstability = { uniform = [1.0, 6.0] }\n",
     "weather.stability = { uniform = [1.0, 6.0] } is not allowed"),
    ("[starts]\nfar = [1.5, 0]\n", "starts.far = [1.5, 0] is not allowed"),
    ("[wether]\nwind_speed_m_s = 4.0\n", "wether = { wind_speed_m_s = 4.0 } is not allowed"),
    # the mask itself, not its shape in words ('1 x 1') as if it were the value
    ("[source]\nlocation = 'unknown'\ncandidate_mask = [[1]]\n",
     "source.candidate_mask = [[1]] is not allowed: must be shaped like the grid, 10 x 10, "
     "indexed [i][j] (this one is 1 x 1)"),
])
def test_a_files_bad_value_is_quoted_as_the_file_wrote_it(tmp_path, text, said):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(ScenarioError) as info:
        load_scenario(p)
    assert said in str(info.value), str(info.value)


def test_varying_weather_and_candidates_from_a_file(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text('[weather]\nwind_speed_m_s = { normal = [4.0, 1.0] }\n'
                 'wind_direction_deg = { uniform = [300.0, 400.0] }\n'
                 'stability = { choice = ["C", 4] }\ndirection_drift_deg = 5.0\n'
                 '[source]\nlocation = "unknown"\ncandidates = [[1, 8], [2, 8], [5, 5]]\n'
                 '[evaluation]\nsource_cells = [[5, 5]]\n')
    s = load_scenario(p)
    assert s.candidate_cells == ((1, 8), (2, 8), (5, 5)) and s.weather.varies
    assert s.weather.stability.params == (3, 4)
    assert scenario_from_mapping(tomllib.loads(scenario_to_toml(s))) == s
    mask = [[0] * 10 for _ in range(10)]
    mask[3][4] = mask[7][1] = 1
    s2 = scenario_from_mapping({"source": {"location": "unknown", "candidate_mask": mask}})
    assert s2.candidate_cells == ((3, 4), (7, 1))


def test_starts_are_named_from_the_wind_where_a_file_names_none(tmp_path):
    from fluxpilot.config.scenario import wind_starts

    # the paper keeps its cells; a westerly wind puts upwind on the west edge at the source
    assert scenario_from_mapping({"prior": {"median": 50.0}}).starts == PAPER.starts
    s = scenario_from_mapping({"weather": {"wind_direction_deg": 270.0}})
    assert s.starts == {"upwind": (0, 8), "downwind": (9, 8), "crosswind": (1, 0)}
    east = scenario_from_mapping({"weather": {"wind_direction_deg": 90.0}})
    assert east.starts["upwind"] == (9, 8) and east.starts["downwind"] == (0, 8)
    # named starts in the file win
    p = tmp_path / "s.toml"
    p.write_text("[weather]\nwind_direction_deg = 90.0\n[starts]\nhome = [4, 0]\n")
    assert load_scenario(p).starts == {"upwind": (9, 8), "downwind": (0, 8), "crosswind": (1, 0),
                                       "home": (4, 0)}
    # for the paper's wind the computed upwind and downwind are the paper's corners
    w = wind_starts(PAPER.grid, PAPER.source, PAPER.weather)
    assert (w["upwind"], w["downwind"]) == (PAPER.starts["upwind"], PAPER.starts["downwind"])
    # a base file that named none: a change of wind moves them again (a sweep over the wind
    # on such a base flew "upwind" from the downwind cell)
    west = tmp_path / "west.toml"
    west.write_text("[weather]\nwind_direction_deg = 270.0\n")
    moved = scenario_from_mapping({"weather": {"wind_direction_deg": 90.0}}, load_scenario(west))
    assert moved.starts == east.starts
    assert scenario_from_mapping({"weather": {"wind_direction_deg": 320.0}},
                                 load_scenario(west)).starts == PAPER.starts
    # ... and starts a base named stay where it put them
    named = tmp_path / "named.toml"
    named.write_text("[weather]\nwind_direction_deg = 270.0\n[starts]\nupwind = [0, 5]\n")
    kept = scenario_from_mapping({"weather": {"wind_direction_deg": 90.0}}, load_scenario(named))
    assert kept.starts == {**east.starts, "upwind": (0, 5)}     # the others follow the wind


def test_the_starts_move_with_the_site_and_wind_only():
    # another flight altitude or release height had moved the paper's crosswind start from
    # (0, 0) to (3, 9): a sweep over the altitude compared two different start cells
    for change in ({"grid": {"altitude_m": 20.0}}, {"source": {"z_m": 2.0}},
                   {"sensor": {"noise_sd_ppm": 60.0}}):
        assert scenario_from_mapping(change).starts == PAPER.starts
    # a known source written as its one cell is placed like the same source by position
    # (the grid's centre had been the reference: crosswind (4, 0) against (1, 0))
    west = {"wind_direction_deg": 270.0}
    by_cell = scenario_from_mapping({"weather": west, "source": {"cells": [[1, 8]]}})
    by_position = scenario_from_mapping({"weather": west})
    assert by_cell.starts == by_position.starts == {"upwind": (0, 8), "downwind": (9, 8),
                                                    "crosswind": (1, 0)}
    assert scenario_from_mapping({"source": {"cells": [[1, 8]]}}).starts == PAPER.starts


def test_a_count_beside_known_cells_must_be_theirs_and_a_normals_mean_is_named(tmp_path):
    # count = 3 beside two cells had been replaced by 2 unseen
    p = tmp_path / "c.toml"
    p.write_text("[source]\ncells = [[1, 1], [2, 2]]\ncount = 3\n")
    with pytest.raises(ScenarioError, match=r"source.count = 3 is not allowed: source.cells "
                       r"gives 2 known sources"):
        load_scenario(p)
    p.write_text("[source]\ncells = [[1, 1], [2, 2]]\ncount = 1\n")       # 1 written too
    with pytest.raises(ScenarioError, match=r"source.count = 1 is not allowed"):
        load_scenario(p)
    p.write_text("[source]\ncells = [[1, 1], [2, 2]]\ncount = 2\n")
    two = load_scenario(p)
    assert two.source.count == 2
    # a count left from a base's or a copy's cells is no count written: derived again
    from dataclasses import replace as copy

    assert copy(two.source, cells=((1, 8), (6, 3), (4, 4))).count == 3
    assert scenario_from_mapping({"source": {"cells": [[2, 2]]}}, two).source.count == 1
    # the mean of a normal outside the key's range: the message says it is the mean
    p.write_text("[weather]\nwind_speed_m_s = { normal = [0.0, 5.0] }\n")
    with pytest.raises(ScenarioError, match=r"weather.wind_speed_m_s.normal = 0.0 is not "
                       r"allowed: a normal's mean \(its first number\) must be a number >= 0.1"):
        load_scenario(p)


def test_a_byte_order_mark_is_skipped(tmp_path):
    p = tmp_path / "bom.toml"
    p.write_bytes(b"\xef\xbb\xbf[weather]\nwind_speed_m_s = 5.0\n")
    assert load_scenario(p).weather.wind_speed_m_s == 5.0


def test_a_normal_that_keeps_enough_of_its_range_is_accepted(tmp_path):
    from fluxpilot.config.distributions import Distribution

    p = tmp_path / "n.toml"
    p.write_text("[weather]\nwind_speed_m_s = { normal = [4.0, 3.0] }\n")
    assert load_scenario(p).weather.wind_speed_m_s == Distribution("normal", (4.0, 3.0))


def test_one_known_cell_is_a_source_at_its_centre(tmp_path):
    # cells = [[5, 5]] with one cell was ignored: the plume, the field and the simulated logs
    # kept the default x_m, y_m (cell (1, 8)) while infer used (5, 5)
    from fluxpilot.config import scenario_to_toml
    from fluxpilot.model.footprint import build_footprint
    from fluxpilot.model.grid import source_cell

    p = tmp_path / "c55.toml"
    p.write_text("[source]\ncells = [[5, 5]]\n")
    s = load_scenario(p)
    assert (s.source.x_m, s.source.y_m) == (550.0, 550.0) and source_cell(s) == (5, 5)
    assert s.paper_world
    k, k0 = build_footprint(s).values[0], build_footprint(PAPER).values[0]
    assert k[5, 5] == 0.0 and k0[1, 8] == 0.0 and k0[5, 5] > 0.0 and k.max() > 0.0
    assert k.argmax() != k0.argmax()
    again = tmp_path / "again.toml"
    again.write_text(scenario_to_toml(s))
    assert load_scenario(again) == s
    p.write_text("[source]\ncells = [[5, 5]]\nx_m = 300.0\n")
    with pytest.raises(ScenarioError, match="line 3: source.x_m = 300.0.*not both"):
        load_scenario(p)
    # derived, so an override of the cells or the grid moves the source with them
    moved = scenario_from_mapping({"source": {"cells": [[2, 2]]}}, base=s)
    assert (moved.source.x_m, moved.source.y_m) == (250.0, 250.0)
    finer = scenario_from_mapping({"grid": {"cell_size_m": 50.0}}, base=s)
    assert (finer.source.x_m, finer.source.y_m) == (275.0, 275.0)
    two = scenario_from_mapping({"source": {"cells": [[2, 2], [4, 4]]}}, base=s)
    assert two.source.count == 2 and load_scenario(_written(tmp_path, two)) == two
    p.write_text("[source]\ncells = [[5, 5], [2, 2]]\ny_m = 550.0\n")
    with pytest.raises(ScenarioError, match="source.y_m = 550.0.*not both"):
        load_scenario(p)


def test_a_name_that_is_no_file_suggests_the_built_in_scenarios(tmp_path):
    with pytest.raises(ScenarioError, match=r"survy: is neither a scenario file nor a built-in "
                                            r"scenario \(paper, survey\); did you mean 'survey'"):
        load_scenario("survy")
    with pytest.raises(ScenarioError, match="no scenario named"):
        load_scenario("")
    with pytest.raises(ScenarioError, match="scenario file not found"):
        load_scenario(tmp_path / "missing.toml")


def _written(tmp_path, scenario):
    p = tmp_path / "written.toml"
    p.write_text(scenario_to_toml(scenario))
    return p


def test_a_copy_of_the_resolved_file_with_another_wind_moves_its_starts(tmp_path):
    # the resolved file had named the paper's starts as keys: a copy with the wind from
    # 140 degrees kept upwind = [0, 9], inside the plume, where a short file moved it
    from fluxpilot.config.scenario import Grid, Scenario, Weather

    text = scenario_to_toml(PAPER)
    assert "\nupwind = " not in text and "upwind = [0, 9]" in text          # a comment
    copy = tmp_path / "copy.toml"
    copy.write_text(text.replace("wind_direction_deg = 320.0", "wind_direction_deg = 140.0"))
    short = tmp_path / "short.toml"
    short.write_text("[weather]\nwind_direction_deg = 140.0\n")
    moved = Scenario(weather=Weather(wind_direction_deg=140.0))
    assert load_scenario(copy) == load_scenario(short) == moved
    assert PAPER.replace(weather=Weather(wind_direction_deg=140.0)) == moved
    assert moved.starts == {"upwind": (9, 0), "crosswind": (3, 9), "downwind": (0, 9)}
    assert Scenario(grid=Grid(nx=5)).starts["downwind"][0] < 5   # had been refused: (9, 0)
    # a start named on another cell stays put, in the file and through replace()
    pinned = scenario_from_mapping({"starts": {"upwind": [1, 9]}})
    text = scenario_to_toml(pinned)
    assert "\nupwind = [1, 9]" in text
    assert scenario_from_mapping(tomllib.loads(text)) == pinned
    assert pinned.replace(weather=Weather(wind_direction_deg=140.0)).starts["upwind"] == (1, 9)


def test_a_resolved_file_with_known_cells_can_be_edited_in_one_value():
    # the resolved file had written x_m, y_m and count beside cells: a copy with another
    # cell size or other cells was refused for keys the tool itself had written
    one = scenario_from_mapping({"source": {"cells": [[3, 4]]}})
    text = scenario_to_toml(one)
    assert scenario_from_mapping(tomllib.loads(text)) == one
    finer = scenario_from_mapping(tomllib.loads(text.replace("cell_size_m = 100.0",
                                                             "cell_size_m = 50.0")))
    assert (finer.source.x_m, finer.source.y_m) == (175.0, 225.0)
    two = scenario_from_mapping(tomllib.loads(text.replace("cells = [[3, 4]]",
                                                           "cells = [[3, 4], [5, 5]]")))
    assert two.source.count == 2


def test_a_key_given_twice_is_named(tmp_path):
    # tomllib says "Cannot overwrite a value (at line 4, column 21)", naming no key
    f = tmp_path / "dup.toml"
    f.write_text('[weather]\nwind_speed_m_s = 3.0\nstability = "B"\nwind_speed_m_s = 4.0\n')
    with pytest.raises(ScenarioError, match="the key wind_speed_m_s is given twice") as info:
        load_scenario(f)
    assert info.value.line == 4


@pytest.mark.parametrize("text, line, said", [
    # an unquoted class letter, a unit after a number: tomllib's "Invalid value" and
    # "Expected newline or end of document after a statement" named no key
    ('[weather]\nstability = D\n', 2, 'stability = D: not a TOML value: a number is written in '
     'digits, text in quotes (stability = "D")'),
    ('[weather]\nwind_speed_m_s = 4 m/s\n', 2,
     "wind_speed_m_s = 4 m/s: a key takes one value: a number alone"),
    # a value, then a table of the same name: "given twice" (it was not), or a Python tuple
    ('[weather]\nstability = "D"\nstability.choice = ["B", "C"]\n', 3,
     "stability.choice sets stability again, which an earlier line set"),
    ('weather.wind_speed_m_s = 6.0\n[weather]\nstability = "B"\n', 2,
     "the table [weather] was already set above"),
    # a dotted distribution's bad range: its error had been put on the [weather] line
    ('# site\n\n[weather]\nstability = "B"\nwind_speed_m_s.uniform = [8.0, 2.0]\n', 5,
     "an empty or reversed range"),
    # a name that is no plain word is quoted: it had read as the key it resembles
    ('[weather]\n"wind_speed_m_s " = 6.0\n', 2, "'weather.wind_speed_m_s ' = 6.0 is not allowed"),
    ('"weather.wind_speed_m_s" = 6.0\n', 1, "a quoted key with a dot is one name"),
    # 0.995% had read "only 1% ... at least 1%", 0.99998% "only 1.%"
    ('[weather]\nwind_speed_m_s = { normal = [25.0, 2000.0] }\n', 2,
     "only 0.995% of this normal"),
    ('[weather]\nwind_speed_m_s = { normal = [25.0, 1990.709676] }\n', 2,
     "only 0.99998% of this normal"),
    # a dotted key given twice is given twice (it had been said to set its table again)
    ('weather.wind_speed_m_s = 3.0\nweather.wind_speed_m_s = 4.0\n', 2,
     "the key weather.wind_speed_m_s is given twice"),
    # a list's continuation line is no key = value: tomllib's own words
    ('[weather]\nstability = ["B",\n  D]\n', 3, "invalid TOML: Invalid value"),
    # tomllib counts lines by "\n" alone; a comment may hold U+2028
    ('# note \u2028 here\n[weather]\nstability = D\n', 3, 'text in quotes (stability = "D")'),
    ('[weather]\n"a=b" = D\n', 2, '"a=b" = D: not a TOML value'),
])
def test_a_scenario_authors_slips_are_named_in_words(tmp_path, text, line, said):
    f = tmp_path / "slip.toml"
    f.write_text(text)
    with pytest.raises(ScenarioError) as info:
        load_scenario(f)
    assert said in str(info.value) and info.value.line == line, str(info.value)


def test_starts_named_on_the_papers_cells_under_another_wind_stay_put(capsys):
    # any starts equal to the paper's cells had been taken for placed ones: a change of the
    # wind speed alone swapped a user's upwind and downwind
    from dataclasses import replace

    from fluxpilot.cli.main import main
    from fluxpilot.config.scenario import PAPER_STARTS, Scenario, Weather
    from fluxpilot.config.toml import scenario_to_dict

    named = Scenario(weather=Weather(wind_direction_deg=140.0), starts=dict(PAPER_STARTS))
    assert named.replace(weather=replace(named.weather, wind_speed_m_s=5.0)).starts == \
        PAPER_STARTS
    # the resolved scenario as data names every start (the TOML leaves the placed ones to
    # a comment), and a known cell's position and count
    cells = scenario_from_mapping({"source": {"cells": [[3, 4]]}})
    data = scenario_to_dict(cells)
    assert data["starts"] == {k: list(v) for k, v in cells.starts.items()}
    assert set(data["starts"]) == {"upwind", "crosswind", "downwind"}
    assert (data["source"]["x_m"], data["source"]["count"]) == (350.0, 1)
    assert scenario_from_mapping(data) == cells
    assert main(["scenario", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["starts"]["upwind"] == [0, 9]


def test_a_key_not_given_is_said_to_be_not_set_not_none(tmp_path):
    # "site.origin_lon_deg = None is not allowed": the user had given no value to quote
    f = tmp_path / "s1.toml"
    f.write_text("[site]\norigin_lat_deg = 59.94\n")
    with pytest.raises(ScenarioError, match=r"site.origin_lon_deg is not set: give both "
                                            r"site.origin_lat_deg and site.origin_lon_deg"):
        load_scenario(f)
    # a value given is still quoted
    f.write_text("[site]\norigin_lat_deg = 95.0\norigin_lon_deg = 10.0\n")
    with pytest.raises(ScenarioError, match=r"site.origin_lat_deg = 95.0 is not allowed"):
        load_scenario(f)


def test_a_gas_named_sets_its_molar_mass_and_another_gas_needs_one(tmp_path):
    # `name = "CH4"` had been a label only: CO2's 44.01 stayed, and every CH4 flux came out
    # 44.01 / 16.04 = 2.74 times too high, without a word
    ch4 = scenario_from_mapping({"gas": {"name": "CH4"}})
    assert ch4.gas.molar_mass_g_mol == 16.04
    assert scenario_from_mapping({"gas": {"name": "ch4"}}).gas.molar_mass_g_mol == 16.04
    assert scenario_from_mapping({"gas": {"name": "Methane"}}).gas.molar_mass_g_mol == 16.04
    assert scenario_from_mapping({"gas": {"name": "nitrous  oxide"}}).gas.molar_mass_g_mol \
        == 44.01
    assert PAPER.gas.molar_mass_g_mol == 44.01
    f = tmp_path / "ch4.toml"
    f.write_text(scenario_to_toml(ch4))
    assert load_scenario(f) == ch4
    propane = scenario_from_mapping({"gas": {"name": "C3H8", "molar_mass_g_mol": 44.1}})
    assert propane.gas.molar_mass_g_mol == 44.1
    with pytest.raises(ScenarioError, match=r"gas.molar_mass_g_mol is not set: give the molar "
                       r"mass of 'C3H8' \(g/mol\); it is known by name for CO2, CH4"):
        scenario_from_mapping({"gas": {"name": "C3H8"}})
    # the base's own gas named again keeps the base's mass (a sweep's gas.name axis over a
    # custom base gas had been refused); another name takes its own
    assert scenario_from_mapping({"gas": {"name": "c3h8"}}, propane).gas.molar_mass_g_mol == 44.1
    assert scenario_from_mapping({"gas": {"name": "CH4"}}, propane).gas.molar_mass_g_mol == 16.04
    f.write_text('[gas]\nname = "CH4"\nmolar_mass_g_mol = 44.01\n')
    with pytest.raises(ScenarioError, match=r"ch4.toml, line 3: gas.molar_mass_g_mol = 44.01 "
                       r"is not allowed: CH4's molar mass is 16.04 g/mol"):
        load_scenario(f)


def test_a_scenarios_starts_cannot_change_the_shared_built_in():
    # `starts` was a plain dict of the frozen scenario: a start added to
    # load_scenario("paper") reached every later caller in the process
    import pickle

    s = load_scenario("paper")
    with pytest.raises(TypeError, match="use scenario.replace"):
        s.starts["corner"] = (9, 9)
    with pytest.raises(TypeError):
        s.starts.update(corner=(9, 9))
    assert "corner" not in load_scenario("paper").starts
    assert pickle.loads(pickle.dumps(s)) == s
    assert s.replace(starts={**s.starts, "corner": (9, 9)}).starts["corner"] == (9, 9)


def test_numpy_numbers_in_a_mapping_are_taken_as_pythons():
    # np.arange(8, 17, 8) as a sweep axis passed the checks, then the run failed writing
    # sweep.toml with a traceback and left a half-written folder
    from fluxpilot.experiments.sweep import sweep_from_mapping, sweep_to_toml

    sweep = sweep_from_mapping({
        "sweep": {"name": "np"},
        "axes": {"agent": ["tomax"], "flight.observations": list(np.arange(8, 17, 8)),
                 "seed": [np.int64(0)]},
        "scenario": {"weather": {"wind_speed_m_s": np.float32(5.0)}},
        "evaluation": {"flights": np.int64(10), "starts": ["upwind"]}})
    text = sweep_to_toml(sweep)
    assert "flight.observations = [8, 16]" in text and "seed = [0]" in text
    assert len(sweep.cells) == 2
    s = scenario_from_mapping({"flight": {"observations": np.int64(8)}})
    assert s.flight.observations == 8 and type(s.flight.observations) is int


def test_a_position_written_beside_an_unknown_location_is_refused_even_at_the_default():
    # x_m = 150.0 is the dataclass default: it had been dropped without a word
    for key, value in (("x_m", 150.0), ("y_m", 850.0), ("x_m", 250.0)):
        with pytest.raises(ScenarioError, match=rf"source.{key} = {value} is not allowed: a "
                           r"position belongs to location = \"known\""):
            scenario_from_mapping({"source": {"location": "unknown", key: value}})
    survey = load_scenario("survey")
    assert scenario_from_mapping(tomllib.loads(scenario_to_toml(survey)), base=PAPER) == survey


def test_a_builtin_name_that_is_also_a_file_here_is_refused_as_ambiguous(tmp_path,
                                                                        monkeypatch):
    # --scenario paper had loaded the built-in scenario over a file ./paper without a word
    from fluxpilot.config.toml import load_scenario

    monkeypatch.chdir(tmp_path)
    (tmp_path / "survey").mkdir()               # a folder of that name is no scenario file
    assert load_scenario("survey").name == "survey"
    (tmp_path / "paper").write_text('name = "mine"\n[prior]\nmedian = 300.0\n')
    with pytest.raises(ScenarioError, match=r"names both the built-in scenario paper and the "
                       r"file paper here: write \./paper"):
        load_scenario("paper")
    assert load_scenario("./paper").name == "mine"


def test_winds_below_one_metre_per_second_are_warned_of(tmp_path, capsys):
    # evaluate scored a 0.1 m/s wind 40 times better than the paper's without a word, where
    # infer said the Gaussian plume does not hold below 1 m/s
    import warnings

    from fluxpilot.cli.main import main

    for wind, said in ((0.5, "= 0.5 m/s is below 1 m/s"),
                       ({"uniform": [0.5, 3.0]}, "= {uniform = [0.5, 3.0]} draws 20% of the "
                                                 "flights' winds below 1 m/s"),
                       ({"choice": [0.5, 0.8]},
                        "= {choice = [0.5, 0.8]} draws every flight's wind"),
                       ({"normal": [1.0, 0.2]},
                        "= {normal = [1.0, 0.2]} draws 50% of the flights'")):
        with pytest.warns(UserWarning, match=re.escape(f"weather.wind_speed_m_s {said}")):
            scenario_from_mapping({"weather": {"wind_speed_m_s": wind}})
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for wind in (1.0, {"uniform": [0.99, 10.0]}, {"normal": [4.0, 1.0]}, {"choice": [1, 2]}):
            scenario_from_mapping({"weather": {"wind_speed_m_s": wind}})
    f = tmp_path / "calm.toml"
    f.write_text('name = "calm"\n[weather]\nwind_speed_m_s = 0.1\n')
    assert main(["evaluate", "tomax", "--start", "upwind", "--flights", "4", "--scenario",
                 str(f), "--strict"]) == 3
    assert "a Gaussian plume does not describe the air" in capsys.readouterr().err


def test_fluxpilots_own_python_warnings_print_as_the_commands_own(tmp_path, capsys):
    # the scenario's warnings reached the command line as "... air (UserWarning)", in words
    # for simulated flights also where infer had read a field log
    import fluxpilot
    from fluxpilot.cli.main import main

    f = tmp_path / "calm.toml"
    f.write_text('name = "calm"\n[weather]\nwind_speed_m_s = 0.3\n')
    with pytest.warns(fluxpilot.FluxpilotWarning, match="fluxes inferred with it"):
        load_scenario(f)
    assert main(["scenario", "--scenario", str(f)]) == 0
    err = capsys.readouterr().err
    assert err.endswith("hold for the model, not for such near-calm air\n"), err
    assert err.count("warning:") == 1


def test_known_cells_are_as_many_as_a_count_allows(tmp_path):
    # 17 known cells had loaded, and their `scenario --json` (count = 17) had not read back
    from fluxpilot.config.toml import scenario_to_dict

    cells = [[i, j] for i in range(5) for j in range(4)]
    s = scenario_from_mapping({"source": {"cells": cells[:16]}})
    assert scenario_from_mapping(json.loads(json.dumps(scenario_to_dict(s)))) == s
    f = tmp_path / "k17.toml"
    f.write_text(f"[source]\ncells = {cells[:17]}\n")
    with pytest.raises(ScenarioError, match=r"k17.toml, line 2: source.cells = \[\[0, 0\], .*"
                                            r"lists 17 known sources: at most 16, as source.c"):
        load_scenario(f)
