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
    ticks = [t for t in cbar.get_yticks() if 1e-6 <= t <= 1e3]
    assert len(ticks) >= 4 and max(ticks) / min(ticks) >= 1e6
    assert log_ticks(400.0, 1004.0) == [450.0, 600.0, 750.0, 900.0]   # under a decade: linear
    assert len(log_ticks(2.0, 2.0 + 1e-9)) >= 2              # a flat field keeps two ticks
