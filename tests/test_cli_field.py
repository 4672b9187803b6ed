"""`fluxpilot field` and scenario errors on the command line."""

import json
import subprocess
import sys

import numpy as np
import pytest

from fluxpilot.cli.main import main


def test_field_table(capsys):
    assert main(["field"]) == 0
    out = capsys.readouterr().out
    assert "peak 604.1 ppm in cell (2, 7)" in out
    assert "604.1" in out.splitlines()[5]  # row y = 7 (north at the top: 9, 8, 7)


def test_field_json_indexed_x_y(capsys):
    assert main(["field", "--json", "--flux", "100"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["flux"] == 100.0
    f = np.array(data["field_ppm"])
    assert f.shape == (10, 10)
    assert np.unravel_index(f.argmax(), f.shape) == (2, 7)
    assert f[2, 7] == pytest.approx(400 + (604.05 - 400) * 100 / 250, abs=0.05)


def test_field_plot_and_force(tmp_path, capsys):
    out = tmp_path / "field.png"
    assert main(["field", "--plot", str(out)]) == 0
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10000
    assert main(["field", "--plot", str(out)]) == 2
    assert "--force" in capsys.readouterr().err
    assert main(["field", "--plot", str(out), "--force"]) == 0
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temp file left


def test_plot_to_a_folder_says_so_not_force(tmp_path, capsys):
    (tmp_path / "f.png").mkdir()
    assert main(["field", "--plot", str(tmp_path / "f.png")]) == 2
    err = capsys.readouterr().err
    assert "is a directory" in err and "--force" not in err


def test_scenario_file_changes_the_field(tmp_path, capsys):
    s = tmp_path / "west.toml"
    s.write_text("[weather]\nwind_direction_deg = 270\n")
    assert main(["field", "--json", "--scenario", str(s)]) == 0
    f = np.array(json.loads(capsys.readouterr().out)["field_ppm"])
    i, j = np.unravel_index(f.argmax(), f.shape)
    assert j == 8


def test_bad_scenario_exits_2_without_traceback(tmp_path):
    s = tmp_path / "bad.toml"
    s.write_text("[weather]\nwind_speed_m_s = -3\n")
    r = subprocess.run([sys.executable, "-m", "fluxpilot", "field", "--scenario", str(s)],
                       capture_output=True, text=True)
    assert r.returncode == 2
    assert "Traceback" not in r.stderr
    assert "line 2" in r.stderr and "weather.wind_speed_m_s" in r.stderr and ">= 0.1" in r.stderr
    assert r.stdout == ""


def test_bad_flag_exits_2(capsys):
    with pytest.raises(SystemExit) as info:
        main(["field", "--flux", "-5"])
    assert info.value.code == 2


def test_scenario_command_prints_resolved_toml(capsys):
    assert main(["scenario"]) == 0
    assert "wind_direction_deg = 320.0" in capsys.readouterr().out


def test_scenario_list_names_the_built_in_scenarios(capsys):
    import json

    assert main(["scenario", "--list"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert [x.split()[0] for x in lines] == ["paper", "survey"]
    assert "known source; weather steady; 16 observations of 10 x 10 cells" in lines[0]
    assert main(["scenario", "--list", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["paper"]["weather"]["wind_direction_deg"] == 320.0
    # --scenario with --list was ignored without a word
    assert main(["scenario", "--list", "--scenario", "survey"]) == 2
    assert "--list prints the built-in scenarios" in capsys.readouterr().err


def test_map_legends_sit_below_the_map_and_log_colour_bars_span_their_decades():
    # a legend inside the map hid the cell in its corner (a path's end, the most probable
    # cell); a log colour bar with linear ticks labelled only its top decade
    from dataclasses import replace

    from fluxpilot.config.scenario import PAPER
    from fluxpilot.viz.figures import log_ticks, path_figure

    bg0 = PAPER.replace(weather=replace(PAPER.weather, background_ppm=0.0))
    fig = path_figure(bg0, {"upwind": [(0, 9)] * 16})
    fig.canvas.draw()
    ax, cbar = fig.axes[0], fig.axes[1]
    legend = ax.get_legend().get_window_extent()
    assert legend.y1 <= ax.get_window_extent().y0          # wholly below the map
    # without a background the scale spans the four decades below the peak: a tick each
    ticks = [t for t in cbar.get_yticks() if 1e-6 <= t <= 1e3]
    assert len(ticks) >= 4 and max(ticks) / min(ticks) >= 1e3
    assert log_ticks(400.0, 1004.0) == [450.0, 600.0, 750.0, 900.0]   # under a decade: linear
    assert len(log_ticks(2.0, 2.0 + 1e-9)) >= 2              # a flat field keeps two ticks


def test_map_legends_clear_the_x_label_on_a_grid_wider_than_long():
    # the legend sat a share of the axes' height below them: over "x [m]" on a 20 x 10 grid
    from dataclasses import replace

    from fluxpilot.config.scenario import PAPER
    from fluxpilot.viz.figures import field_figure

    from matplotlib.backends.backend_agg import FigureCanvasAgg

    for nx, ny in ((20, 10), (10, 10), (12, 16)):
        s = PAPER.replace(grid=replace(PAPER.grid, nx=nx, ny=ny))
        fig = field_figure(s, 250.0)
        FigureCanvasAgg(fig).draw()      # lays the figure out, as saving it does
        ax = fig.axes[0]
        assert ax.get_legend().get_window_extent().y1 <= \
            ax.xaxis.label.get_window_extent().y0, (nx, ny)
        labels = [t.get_text() for t in ax.get_legend().get_texts()]
        assert "background + observation sd (408.7 ppm)" in labels     # the isoline, said


def test_the_isolines_label_stays_inside_a_narrow_map():
    # matplotlib's placement put "408.7 ppm" where the line meets the edge of a 14 x 5 map,
    # and the axes cut it to "408.7 p"
    from dataclasses import replace

    from matplotlib.backends.backend_agg import FigureCanvasAgg

    from fluxpilot.config.scenario import PAPER
    from fluxpilot.viz.figures import field_figure

    for nx, ny, where, wind in ((14, 5, (125.0, 175.0), 250.0), (5, 14, (125.0, 625.0), 20.0),
                                (10, 10, None, None)):
        s = PAPER
        if where is not None:
            s = s.replace(grid=replace(s.grid, nx=nx, ny=ny, cell_size_m=50.0),
                          source=replace(s.source, x_m=where[0], y_m=where[1]),
                          weather=replace(s.weather, wind_direction_deg=wind))
        fig = field_figure(s, 250.0)
        FigureCanvasAgg(fig).draw()
        ax = fig.axes[0]
        labels = [t for t in ax.texts if t.get_text().endswith(" ppm")]
        assert len(labels) == 1 and labels[0].get_text() == "408.7 ppm"
        box, inside = labels[0].get_window_extent(), ax.get_window_extent()
        assert inside.x0 <= box.x0 and box.x1 <= inside.x1 and inside.y0 <= box.y0 and \
            box.y1 <= inside.y1, (nx, ny, box, inside)
    # a map two cells high has no room for it (it ran past the top): the legend says it
    s = PAPER.replace(grid=replace(PAPER.grid, nx=12, ny=2),
                      source=replace(PAPER.source, x_m=50.0, y_m=50.0),
                      weather=replace(PAPER.weather, wind_direction_deg=225.0))
    fig = field_figure(s, 250.0)
    FigureCanvasAgg(fig).draw()
    assert not [t for t in fig.axes[0].texts if t.get_text().endswith(" ppm")]
    assert "background + observation sd (408.7 ppm)" in \
        [t.get_text() for t in fig.axes[0].get_legend().get_texts()]


def test_a_probability_maps_floor_is_read_as_at_most_its_value():
    # cells of p < 1e-30, many exactly 0, were drawn in the colour the bar labelled 10^-4
    import numpy as np

    from fluxpilot.config.scenario import SURVEY
    from fluxpilot.viz.location import location_maps_figure

    p = np.zeros((SURVEY.grid.nx, SURVEY.grid.ny))
    p[0, 0] = p[1, 0] = 0.5
    fig = location_maps_figure(SURVEY, [(0, 0), (1, 0)], {2: p}, true_cell=(0, 0))
    fig.canvas.draw()
    cbar = fig.axes[-1]
    labels = [t.get_text() for t in cbar.get_yticklabels()]
    assert labels[0] == r"$\leq 10^{-4}$" and labels[-1] == "1", labels
    assert cbar._colorbar.extend == "min"                    # the open end's triangle


def test_location_maps_count_the_observations_of_a_hovered_cell():
    # a hover drew one dot over another: the maps did not show that the drone stayed
    import numpy as np

    from fluxpilot.config.scenario import SURVEY
    from fluxpilot.viz.location import location_maps_figure

    p = np.zeros((SURVEY.grid.nx, SURVEY.grid.ny))
    p[1, 0] = 1.0
    cells = [(0, 0), (1, 0), (1, 0), (1, 0), (2, 0)]
    fig = location_maps_figure(SURVEY, cells, {1: p, 3: p, 5: p}, true_cell=(1, 0))
    texts = [[t.get_text() for t in ax.texts] for ax in fig.axes[:3]]
    assert texts == [[], ["\u00d72"], ["\u00d73"]]           # the counts of the path so far


def test_a_dollar_in_a_scenario_name_is_drawn_as_it_is(tmp_path, capsys):
    # matplotlib read $...$ in a name as math: a traceback for "$\foo$", "a 5*and*6" for
    # "a $5 and $6"
    from fluxpilot.config import load_scenario
    from fluxpilot.viz.figures import field_figure

    f = tmp_path / "dollar.toml"
    f.write_text('name = "site $\\\\foo$ 2"\n')
    assert main(["field", "--scenario", str(f), "--plot", str(tmp_path / "d.png")]) == 0
    fig = field_figure(load_scenario(str(f)), 250.0)
    fig.canvas.draw()
    assert fig.axes[0].get_title().startswith("site \\$\\foo\\$ 2:")


def test_field_of_a_varying_weather_names_the_keys_that_vary(tmp_path, capsys):
    # it had said only that "its weather varies between flights"
    f = tmp_path / "gusty.toml"
    f.write_text('[weather]\nwind_speed_m_s = { uniform = [2.0, 8.0] }\n'
                 'direction_drift_deg = 3\n')
    assert main(["field", "--scenario", str(f)]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1, err
    assert ("weather.wind_speed_m_s and weather.direction_drift_deg vary" in err
            and "needs one value of weather.wind_speed_m_s; weather.direction_drift_deg = 0)"
            in err), err
    # all it needs, the source's position too: it had named the weather only
    assert main(["field", "--scenario", "survey"]) == 2
    assert 'and weather.stability; source.location = "known")' in capsys.readouterr().err


def test_policy_plot_in_a_drawn_world_draws_that_worlds_field(tmp_path, capsys):
    # the survey's weather and source are drawn per flight: --plot was refused after the
    # flight ("no single concentration field") though the text output worked
    out = tmp_path / "p.png"
    assert main(["policy", "tomax", "--scenario", "survey", "--start", "upwind", "--plot",
                 str(out), "--json"]) == 0
    world = json.loads(capsys.readouterr().out)["world"]
    assert out.stat().st_size > 0
    from fluxpilot.config.scenario import SURVEY
    from fluxpilot.cli.main import policy_flight
    from fluxpilot.experiments.policies import resolve_policy

    flight = policy_flight(resolve_policy("tomax", SURVEY), SURVEY.starts["upwind"])
    drawn = flight.world(SURVEY)
    assert drawn.paper_world and drawn.source.known
    assert (drawn.source.x_m, drawn.source.y_m) == tuple(
        (np.array(world["source_cell"]) + 0.5) * SURVEY.grid.cell_size_m)
    assert drawn.weather.wind_direction_deg == world["wind_direction_deg"][0]
    assert drawn.weather.stability in (2, 3, 4)


def test_the_inference_figure_draws_over_the_inferred_background(tmp_path):
    # with background_sd_ppm the background is inferred (here 25 ppm above the prior's); the
    # figure subtracted the prior's 400 ppm and drew the field over it
    from fluxpilot.config.scenario import PAPER
    from fluxpilot.model.footprint import build_footprint
    from fluxpilot.survey.infer import infer_flux
    from fluxpilot.survey.logs import format_log, group_readings, parse_log
    from fluxpilot.survey.simulate import simulate_log
    from fluxpilot.viz.survey import inference_figure
    from dataclasses import replace

    s = PAPER.replace(weather=replace(PAPER.weather, background_sd_ppm=30.0))
    log = simulate_log([(9, 0)] + [(2, 7)] * 15, PAPER, build_footprint(PAPER), flux=250.0,
                       rng=1)
    log = replace(log, co2_ppm=log.co2_ppm + 25.0)
    obs = group_readings(parse_log(format_log(log), s), s)
    res = infer_flux(obs, s, rng=0)
    bg = res.background[0]
    assert 415 < bg < 435
    fig = inference_figure(s, obs, res)
    scatter = next(c for c in fig.axes[0].collections if c.get_array() is not None
                   and len(c.get_array()) == len(obs))
    np.testing.assert_allclose(scatter.get_array(), obs.obs_ppm - bg)
    assert any(f"inferred: {bg:.4g} ppm" in a.get_ylabel() for a in fig.axes)


def test_the_example_worlds_wind_arrow_points_where_the_wind_blows_on_any_grid():
    # its east part was scaled by nx and its north part by ny: on a 20 x 5 grid a wind from
    # 315 degrees (blowing toward 135) was drawn toward about 104
    from dataclasses import replace

    from fluxpilot.config.scenario import PAPER
    from fluxpilot.viz.worlds import example_worlds_figure

    s = PAPER.replace(grid=replace(PAPER.grid, nx=20, ny=5), starts={"upwind": (0, 4)},
                      source=replace(PAPER.source, x_m=150.0, y_m=250.0))
    for d in (315.0, 90.0, 200.0):
        flight = {"cells": [(0, 4), (1, 4)], "p": np.full((20, 5), 0.01)}
        world = {"label": "w", "source": (1, 2), "wind_direction_deg": d,
                 "flights": {"a": flight, "b": flight}}
        fig = example_worlds_figure(s, [world, world])      # two rows of two panels
        for ax in fig.axes[:4]:
            arrow = next(t for t in ax.texts if getattr(t, "arrow_patch", None))
            (x1, y1), (x0, y0) = arrow.xy, arrow.xyann
            bearing = np.degrees(np.arctan2(x1 - x0, y1 - y0)) % 360
            assert bearing == pytest.approx((d + 180.0) % 360, abs=1e-6), d


def test_warnings_name_the_scenarios_own_es_mda_settings(tmp_path, capsys):
    # a tight step limit, or one iteration, had been blamed on "the prior's tail" and
    # "readings this far from what the prior expects" for a truth of 250 (0.8 prior sds)
    sl = tmp_path / "sl.toml"
    sl.write_text("[assimilation]\nstep_limit = 0.5\n")
    assert main(["evaluate", "grid", "--start", "upwind", "--flights", "50",
                 "--scenario", str(sl)]) == 0
    err = capsys.readouterr().err
    assert "restricted its steps" in err and "assimilation.step_limit = 0.5" in err, err
    assert "(the truth lies far in the prior's tail)" not in err
    one = tmp_path / "one.toml"
    one.write_text("[assimilation]\niterations = 1\n")
    log = tmp_path / "f.csv"
    assert main(["simulate", "tomax", "--start", "upwind", "--flux", "250", "--seed", "1",
                 "--out", str(log), "--scenario", str(one)]) == 0
    capsys.readouterr()
    assert main(["infer", str(log), "--scenario", str(one)]) == 0
    err = capsys.readouterr().err
    assert "disagree" in err and "assimilation.iterations = 1" in err, err


def test_the_figures_refuse_what_they_cannot_draw_from_python():
    # from Python the figures had drawn an off-grid path off the axes, dropped a third
    # column, titled a map "after observation 0", or failed with numpy's IndexError
    from fluxpilot.config import SURVEY
    from fluxpilot.config.scenario import PAPER
    from fluxpilot.viz.figures import (crps_by_step_figure, learning_curves_figure,
                                       path_figure)
    from fluxpilot.viz.location import location_maps_figure, metric_curves_figure
    from fluxpilot.viz.worlds import example_worlds_figure

    for cells, message in (([], "has no cells"), ([(15, 15)], "off the 10 x 10 grid"),
                           ([(-3, 2)], "off the"), ([(1, 2, 3), (4, 5, 6)], r"shaped \(n, 2\)"),
                           ([(1.5, 2)], "integer cell indices")):
        with pytest.raises(ValueError, match=f"path 'a'.*{message}|path 'a' {message}"):
            path_figure(PAPER, {"a": cells})
    p = np.full((10, 10), 0.01)
    with pytest.raises(ValueError, match=r"shaped \(nx, ny\) = \(10, 10\), got \(5, 5\)"):
        location_maps_figure(PAPER, [(0, 0)] * 3, {1: np.full((5, 5), 0.04)}, true_cell=(1, 1))
    with pytest.raises(ValueError, match=r"probabilities in \[0, 1\]"):
        location_maps_figure(PAPER, [(0, 0)] * 3, {1: p * 500}, true_cell=(1, 1))
    for step in (0, 4):
        with pytest.raises(ValueError, match="observation numbers 1 to 3"):
            location_maps_figure(PAPER, [(0, 0)] * 3, {step: p}, true_cell=(1, 1))
    with pytest.raises(ValueError, match="`maps` is empty"):
        location_maps_figure(PAPER, [(0, 0)] * 3, {}, true_cell=(1, 1))
    with pytest.raises(ValueError, match="`true_cell`.*off"):
        location_maps_figure(PAPER, [(0, 0)] * 3, {1: p}, true_cell=(10, 1))
    with pytest.raises(ValueError, match="metrics among crps"):
        metric_curves_figure({"a": {"crps": [1.0, 2.0]}}, metrics=("rmse",))
    with pytest.raises(ValueError, match="the curves of 'a' have no p_true_cell"):
        metric_curves_figure({"a": {"crps": [1.0, 2.0]}}, metrics=("crps", "p_true_cell"))
    with pytest.raises(ValueError, match="`worlds` is empty"):
        example_worlds_figure(SURVEY, [])
    world = {"label": "w", "source": (4, 5), "wind_direction_deg": 300.0,
             "flights": {"x": {"cells": [(0, 0)], "p": p}}}
    other = {**world, "label": "v", "flights": {"y": {"cells": [(0, 0)], "p": p}}}
    with pytest.raises(ValueError, match=r"same policies' flights \(\['x'\]\); 'v' holds"):
        example_worlds_figure(SURVEY, [world, other])
    with pytest.raises(ValueError, match="the posterior `p` of 'x' in 'w'"):
        example_worlds_figure(SURVEY, [{**world, "flights": {"x": {"cells": [(0, 0)],
                                                                   "p": p[:5]}}}])
    for curves in ({}, {"a": []}, {"a": np.zeros((3, 4))}):
        with pytest.raises(ValueError, match="curves|returns of 'a'"):
            learning_curves_figure(curves, window=2)
    with pytest.raises(ValueError, match="at least one start"):
        crps_by_step_figure([{"policy": "grid", "start": "upwind", "crps_by_step": [1.0]}], [])
    # a constant curve is drawn at mid-height and says so (at 0 it read as the worst)
    fig = learning_curves_figure({"A": np.full(100, -3.0), "B": np.linspace(-10, 0, 100)},
                                 window=10)
    line = fig.axes[0].get_lines()[0]
    assert line.get_label() == "A (constant -3)" and np.allclose(line.get_ydata(), 0.5)
    example_worlds_figure(SURVEY, [world])             # a fitting world still draws


def test_maps_say_their_wind_and_a_curves_legend_covers_no_curve():
    # the field and path maps gave no wind (the survey's "one drawn world" neither), and the
    # learning curves' legend, inside the axes, had covered the whole of a DQN curve
    import dataclasses

    from fluxpilot.config.scenario import PAPER, SURVEY
    from fluxpilot.viz.figures import (field_figure, learning_curves_figure, path_figure,
                                       wind_words)

    assert field_figure(PAPER, 250.0).axes[0].get_title().endswith(
        "\nwind 4 m/s from 320 deg, class B")
    world = dataclasses.replace(PAPER, weather=dataclasses.replace(
        PAPER.weather, wind_direction_deg=330.957, stability=3))
    assert path_figure(world, {"a": [(0, 0), (0, 1)]}, flux=300.0).axes[0].get_title() \
        .endswith(", wind 4 m/s from 331 deg, class C")
    assert wind_words(SURVEY) == ""                   # drawn per flight: no one wind
    fig = learning_curves_figure({"ppo (faint: its first 4,096 episodes, flown by the "
                                  "teacher)": np.linspace(-4, -3, 400),
                                  "dqn": np.linspace(-4.2, -3.8, 400)}, window=10,
                                 ylabel="return")
    fig.canvas.draw()
    ax = fig.axes[0]
    legend = ax.get_legend().get_window_extent()
    assert legend.y1 <= ax.get_window_extent().y0         # below the axes, over no curve


def test_the_inference_figure_zooms_on_a_narrow_posterior_and_ends_its_axis_at_its_tails():
    # an informative flight's posterior (246.8-259.1) had been a spike a few pixels wide on
    # the prior's decades; a flight that saw nothing had an axis from 1e-3 to 1e6
    from fluxpilot.config.scenario import PAPER
    from fluxpilot.model.footprint import build_footprint
    from fluxpilot.survey.infer import infer_flux
    from fluxpilot.survey.logs import format_log, group_readings, parse_log
    from fluxpilot.survey.simulate import simulate_log
    from fluxpilot.viz.survey import inference_figure

    fp = build_footprint(PAPER)
    for cells, zoomed in (([(9, 0)] + [(2, 7)] * 15, True), ([(9, 0)] * 16, False)):
        log = simulate_log(cells, PAPER, fp, flux=250.0, rng=1)
        obs = group_readings(parse_log(format_log(log), PAPER), PAPER)
        res = infer_flux(obs, PAPER, rng=0)
        fig = inference_figure(PAPER, obs, res)
        flux_ax = fig.axes[1]
        insets = [a for a in fig.axes[1].child_axes if a.get_title().startswith("zoom")]
        assert bool(insets) == zoomed
        if zoomed:
            lo, hi = insets[0].get_xlim()
            assert lo < res.exact.lower < res.exact.upper < hi < 2 * res.exact.upper
            assert len(insets[0].get_yticks()) == 0      # no labels over the panel's axis
        left, right = flux_ax.get_xlim()
        p = PAPER.prior        # within a decade of the prior's 4 sds
        assert left > np.exp(p.log_mean - 4 * p.log_sd) / 10
        assert right < np.exp(p.log_mean + 4 * p.log_sd) * 10
    # a small leak over small cells: 0.3156 t/yr had been titled "0 t CO2/yr"
    from dataclasses import replace

    m = res.exact.median
    for per_flux, said in ((0.01 / m, "= 0.01 t CO2/yr"), (1234.5 / m, "= 1,234 t CO2/yr"),
                           (0.31559 / m, "= 0.3156 t CO2/yr")):
        fig = inference_figure(PAPER, obs, replace(res, tonnes_per_year_per_flux=per_flux))
        assert said in fig.axes[1].get_title(), fig.axes[1].get_title()


def test_hover_counts_leave_the_cell_centre_and_the_legend_names_every_mark():
    # three counts down the middle of the hotspot's cell had hidden where the paths arrive;
    # the start square and the observation dots had no legend entry; the field figure's
    # linear colours had shown only the hotspot of a 400-20,000 ppm field
    from fluxpilot.config.scenario import PAPER
    from fluxpilot.viz.figures import field_figure, path_figure

    paths = {"a": [(0, 9), (1, 9), (1, 8), (2, 8)] + [(2, 7)] * 12,
             "b": [(0, 0)] + [(2, 7)] * 15, "c": [(9, 0)] + [(2, 7)] * 15}
    ax = path_figure(PAPER, paths).axes[0]
    counts = [t for t in ax.texts if t.get_text().startswith("\u00d7")]
    assert len(counts) == 3
    c = PAPER.grid.cell_size_m
    for t in counts:          # each in a corner band of the cell (2, 7), away from its centre
        x, y = t.get_position()
        fx, fy = x / c - 2, y / c - 7
        assert min(fx, 1 - fx) < 0.1 and min(fy, 1 - fy) < 0.1, (fx, fy)
    assert len({t.get_position() for t in counts}) == 3
    labels = ax.get_legend().get_texts()
    assert {"start", "observations"} <= {t.get_text() for t in labels}
    fig = field_figure(PAPER, 25000.0)
    assert any("log scale" in a.get_ylabel() for a in fig.axes)


def test_log_colours_without_a_background_start_four_decades_below_the_peak():
    # background_ppm = 0 had put the log scale's floor at 1e-6 ppm: cells of no signal red
    from dataclasses import replace

    from fluxpilot.config.scenario import PAPER
    from fluxpilot.model.footprint import build_footprint
    from fluxpilot.viz.figures import field_figure

    s = PAPER.replace(weather=replace(PAPER.weather, background_ppm=0.0))
    peak = float(build_footprint(s).field(250.0).max())
    mesh = field_figure(s, 250.0).axes[0].collections[0]
    assert mesh.norm.vmin == pytest.approx(peak * 1e-4) and mesh.norm.vmax == pytest.approx(peak)
