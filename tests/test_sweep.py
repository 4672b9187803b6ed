"""`fluxpilot sweep`: cells, identity and seeds, engines (local processes and a real Dask
cluster), resume, a killed worker, failed cells, bad files, the example and the figure."""

import contextlib
import csv
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from fluxpilot.cli.main import main
from fluxpilot.experiments.runs import load_run
from fluxpilot.experiments.sensitivity import combine_seeds, combine_strata, sensitivity_panels
from fluxpilot.errors import ScenarioError
from fluxpilot.experiments.sweep import (EXAMPLE_SWEEP, _record_sha256, cell_flights, cell_id,
                                         done_cells, load_sweep, sweep_from_mapping,
                                         sweep_to_toml)
from fluxpilot.config import PAPER, scenario_to_toml

# 8 cells: 2 wind speeds x (qlearning, tomax) x 2 seeds, each a second or less
TINY = """\
[sweep]
name = "tiny"

[axes]
weather.wind_speed_m_s = [2.0, 4.0]
agent = ["qlearning", "tomax"]
seed = [0, 1]

[evaluation]
starts = ["upwind", "downwind"]
flights = 50

[agents.qlearning]
episodes = 2000
batch = 250
"""


def _csv(path: Path) -> list[dict]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _sweep(*args) -> int:
    return main(["sweep", *map(str, args), "--quiet"])


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("sweep")
    (d / "tiny.toml").write_text(TINY)
    return d / "tiny.toml"


@pytest.fixture(scope="module")
def local_run(tiny) -> Path:
    out = tiny.parent / "local"
    assert _sweep(tiny, "--out", out, "--jobs", 2) == 0
    return out


# -- what a sweep writes --------------------------------------------------------------------

def test_every_cell_is_a_folder_and_one_row(tiny, local_run):
    sweep = load_sweep(tiny)
    assert len(sweep) == 8
    rows = _csv(local_run / "results.csv")
    assert [r["cell"] for r in rows] == [c.id for c in sweep.cells]
    assert {r["status"] for r in rows} == {"done"}
    assert {(r["policy"], r["weather.wind_speed_m_s"], r["seed"]) for r in rows} == {
        (p, w, s) for p in ("rl-crps", "tomax") for w in ("2.0", "4.0") for s in ("0", "1")}
    for r in rows:
        c = float(r["final_crps_mean"])
        per_start = [float(r[f"final_crps_mean[{s}]"]) for s in ("upwind", "downwind")]
        assert c > 0 and c == pytest.approx(np.mean(per_start))   # 50 flights per start
        assert float(r["final_crps_sem"]) > 0 and r["flights"] == "50"
    for cell in sweep.cells:
        folder = local_run / "cells" / cell.id
        record = json.loads((folder / "cell.json").read_text())
        assert record["id"] == cell.id and record["seed"] == cell.seed
        assert set(record["evaluation"]["starts"]) == {"upwind", "downwind"}
        assert len(record["evaluation"]["starts"]["upwind"]["crps_by_step"]) == 16
        assert {"evaluate", "cell"} <= set(record["timings_s"])
        assert {"numpy", "numba", "fluxpilot"} <= set(record["versions"])
        if cell.agent == "qlearning":          # an ordinary run folder
            run = load_run(folder)
            assert run.scenario == cell.scenario and run.config.seed == cell.seed
            assert run.scenario.weather.wind_speed_m_s == dict(cell.values)[
                "weather.wind_speed_m_s"]
            assert run.config.episodes == 2000 and run.config.batch == 250
        else:
            assert (folder / "scenario.toml").exists() and not (folder / "run.json").exists()
    data = json.loads((local_run / "results.json").read_text())
    assert len(data["cells"]) == 8 and data["cells"][0]["evaluation"]["flights"] == 50
    info = json.loads((local_run / "sweep.json").read_text())
    assert info["status"] == "complete" and info["engine"]["jobs"] == 2
    assert len(info["computed"]) == 8 and set(info["timings_s"]) == set(info["computed"])
    assert not any(p.name.startswith(".") for p in (local_run / "cells").iterdir())


def test_the_training_is_exactly_fluxpilot_train(tiny, local_run, tmp_path):
    cell = next(c for c in load_sweep(tiny).cells if c.agent == "qlearning" and c.seed == 1)
    scen = local_run / "cells" / cell.id / "scenario.toml"
    out = tmp_path / "train"
    import numba
    threads = numba.get_num_threads()
    numba.set_num_threads(1)          # as in a sweep worker (results do not depend on it)
    try:
        assert main(["train", "--reward", "crps", "--scenario", str(scen), "--episodes",
                     "2000", "--batch", "250", "--seed", "1", "--out", str(out),
                     "--quiet"]) == 0
    finally:
        numba.set_num_threads(threads)
    np.testing.assert_array_equal(load_run(out).arrays["q"],
                                  load_run(local_run / "cells" / cell.id).arrays["q"])


def test_the_number_of_workers_does_not_change_the_table(tiny, local_run, tmp_path):
    out = tmp_path / "three"
    assert _sweep(tiny, "--out", out, "--jobs", 3) == 0     # other cells share a worker
    assert (out / "results.csv").read_bytes() == (local_run / "results.csv").read_bytes()
    assert (out / "results.json").read_bytes() == (local_run / "results.json").read_bytes()


def test_a_rerun_skips_done_cells_and_runs_only_new_ones(tiny, local_run, tmp_path, capsys):
    out = tmp_path / "copy"
    shutil.copytree(local_run, out)
    stamps = {p.name: p.stat().st_mtime_ns for p in (out / "cells").glob("*/cell.json")
              for p in [p.parent]}
    assert _sweep(tiny, "--out", out) == 0
    assert "8 done before, 0 computed" in capsys.readouterr().out
    assert json.loads((out / "sweep.json").read_text())["computed"] == []
    # a third seed: only its 4 cells run; the table grows in the sweep's order
    more = tmp_path / "more.toml"
    more.write_text(TINY.replace("seed = [0, 1]", "seed = [0, 1, 2]"))
    assert _sweep(more, "--out", out, "--jobs", 2) == 0
    computed = json.loads((out / "sweep.json").read_text())["computed"]
    new = {c.id for c in load_sweep(more).cells if c.seed == 2}
    assert set(computed) == new and len(new) == 4
    assert {p.name: p.stat().st_mtime_ns for p in (out / "cells").glob("*")
            if p.name in stamps} == stamps
    rows = _csv(out / "results.csv")
    old = {r["cell"]: r for r in _csv(local_run / "results.csv")}
    assert len(rows) == 12 and all(old[r["cell"]] == r for r in rows if r["cell"] in old)


def test_cells_of_another_version_are_kept_and_named(tiny, local_run, tmp_path, capsys):
    out = tmp_path / "old"
    shutil.copytree(local_run, out)
    record = next((out / "cells").glob("*/cell.json"))
    data = json.loads(record.read_text())
    data["versions"]["fluxpilot"] = "0.0.1"
    data["record_sha256"] = _record_sha256(data)     # as that version would have written it
    record.write_text(json.dumps(data))
    assert _sweep(tiny, "--out", out) == 0
    captured = capsys.readouterr()
    assert "8 done before, 0 computed" in captured.out
    assert "note: 1 done cells were computed by another fluxpilot version" in captured.err


def test_a_rerun_redoes_damaged_cells_and_gives_the_same_table(tiny, local_run, tmp_path,
                                                                capsys):
    # a cell.json cut short failed its cell on every rerun; one without its scores crashed
    # the tables (KeyError); a missing evaluation.npz or an overwritten Q-table counted as done
    out = tmp_path / "damaged"
    shutil.copytree(local_run, out)
    cells = sorted((out / "cells").iterdir())
    trained = [c for c in cells if (c / "q_table.npz").exists()]
    baseline = [c for c in cells if not (c / "q_table.npz").exists()]
    (cells[0] / "cell.json").write_text("{")
    (cells[1] / "cell.json").write_text('{"kind": "fluxpilot sweep cell"}')
    (baseline[-1] / "evaluation.npz").unlink()
    q = trained[-1] / "q_table.npz"
    q.write_bytes(q.read_bytes()[:-8] + b"\0" * 8)
    damaged = {cells[0].name, cells[1].name, baseline[-1].name, trained[-1].name}
    assert _sweep(tiny, "--out", out) == 0
    assert "4 done before, 4 computed" in capsys.readouterr().out
    assert set(json.loads((out / "sweep.json").read_text())["computed"]) == damaged
    assert (out / "results.csv").read_text() == (local_run / "results.csv").read_text()
    for c in damaged:                               # whole again, listed file by file
        rec = json.loads((out / "cells" / c / "cell.json").read_text())
        assert "evaluation.npz" in rec["files"]
    assert not any(p.name.startswith(".") for p in (out / "cells").iterdir())


def test_a_cell_record_edited_in_place_is_computed_again(tiny, local_run, tmp_path, capsys):
    # the tables read a cell's scores from its cell.json, which no checksum covered: a score
    # changed there went into results.csv as done
    out = tmp_path / "edited"
    shutil.copytree(local_run, out)
    cell = sorted((out / "cells").iterdir())[0]
    rec = json.loads((cell / "cell.json").read_text())
    rec["summary"]["final_crps"]["mean"] = 0.0
    (cell / "cell.json").write_text(json.dumps(rec))
    assert _sweep(tiny, "--out", out) == 0
    assert "7 done before, 1 computed" in capsys.readouterr().out
    assert (out / "results.csv").read_text() == (local_run / "results.csv").read_text()


def test_the_resolved_sweep_file_reads_back_with_any_characters(tmp_path):
    # json.dumps wrote an emoji as a surrogate pair, which TOML refuses
    text = TINY.replace('seed = [0, 1]', 'seed = [0]\nname = ["caf\u00e9 \U0001f600", '
                        '"q\\"uote \\\\ back"]').replace('"qlearning", ', "")
    text = text[:text.index("[agents.qlearning]")]
    f = tmp_path / "names.toml"
    f.write_text(text, encoding="utf-8")
    sweep = load_sweep(f)
    resolved = tmp_path / "sweep.toml"
    resolved.write_text(sweep_to_toml(sweep), encoding="utf-8")
    (tmp_path / "base_scenario.toml").write_text(scenario_to_toml(PAPER))
    again = load_sweep(resolved)
    assert [c.id for c in again.cells] == [c.id for c in sweep.cells]
    assert {c.scenario.name for c in again.cells} == {"caf\u00e9 \U0001f600", 'q"uote \\ back'}


def test_the_tables_name_stability_classes_by_letter_and_ids_keep_their_numbers(tmp_path):
    f = tmp_path / "stab.toml"
    f.write_text('[sweep]\nname = "stab"\n[axes]\nweather.stability = ["A", "F"]\n'
                 'agent = ["tomax"]\n[evaluation]\nflights = 3\nstarts = ["upwind"]\n')
    out = tmp_path / "out"
    # a categorical axis has tick labels: its figure had raised NameError after the cells
    assert _sweep(f, "--out", out, "--plot", tmp_path / "stab.png") == 0
    assert (tmp_path / "stab.png").stat().st_size > 0
    assert [r["weather.stability"] for r in _csv(out / "results.csv")] == ["A", "F"]
    cells = json.loads((out / "results.json").read_text())["cells"]
    assert [c["values"]["weather.stability"] for c in cells] == ["A", "F"]
    assert {'stability = "A"', 'stability = "F"'} == {
        line for c in cells for line in (out / c["folder"] / "scenario.toml").read_text()
        .splitlines() if line.startswith("stability")}
    # the ids hash the class's number, as before the letters: cells computed then are found
    assert [c["cell"] for c in cells] == ["518e59c6f7c5258f", "72bc41b853d0730d"]
    # a failed cell's line names the class as the file does (it had said "stability = 1")
    from fluxpilot.cli.sweep import _describe_cell
    assert [_describe_cell(c) for c in load_sweep(f).cells] == [
        "tomax, weather.stability = A, seed 0", "tomax, weather.stability = F, seed 0"]


def test_the_resolved_sweep_file_gives_the_same_cells(tiny, local_run):
    again = load_sweep(local_run / "sweep.toml")
    assert [c.id for c in again.cells] == [c.id for c in load_sweep(tiny).cells]
    assert len(done_cells(again, local_run)) == 8


def test_cell_ids_name_what_the_cell_computes(tiny):
    cells = load_sweep(tiny).cells
    assert len({c.id for c in cells}) == len(cells)
    data = {"axes": {"agent": ["tomax"], "seed": [0]}, "evaluation": {"starts": ["upwind"]}}
    a = sweep_from_mapping(data).cells[0]
    assert a.id == cell_id(PAPER, "tomax", None, 0, [("upwind", (0, 9))])
    more = sweep_from_mapping({**data, "evaluation": {"starts": ["upwind"], "flights": 10}})
    assert more.cells[0].id != a.id                 # the flights are part of the scenario
    # a value written another way is the same cell
    b = sweep_from_mapping({**data, "axes": {**data["axes"], "weather": {"stability": ["B"]}}})
    c = sweep_from_mapping({**data, "axes": {**data["axes"], "weather.stability": [2]}})
    assert b.cells[0].id == c.cells[0].id == a.id   # B = 2 is the paper's class


def test_rewards_multiply_the_trainable_agents_only():
    sweep = sweep_from_mapping({"axes": {"agent": ["qlearning", "tomax"],
                                         "reward": ["crps", "kl"], "seed": [0, 1]},
                                "agents": {"qlearning": {"episodes": 100}}})
    assert [(c.policy, c.seed) for c in sweep.cells] == [
        ("rl-crps", 0), ("rl-crps", 1), ("rl-kl", 0), ("rl-kl", 1), ("tomax", 0), ("tomax", 1)]
    kl = [c for c in sweep.cells if c.reward == "kl"]
    assert all(c.config.reward == "kl" and c.config.episodes == 100 for c in kl)
    assert {c.config.seed for c in kl} == {0, 1}
    assert all(c.config is None and c.reward is None for c in sweep.cells if c.agent == "tomax")


def test_the_neural_agents_are_sweep_agents_too(tmp_path):
    pytest.importorskip("torch")
    f = tmp_path / "nn.toml"
    f.write_text('[axes]\nagent = ["ppo", "dqn"]\nreward = ["kl"]\n[evaluation]\n'
                 'starts = ["upwind"]\n[agents.ppo]\nepisodes = 4096\nhidden = [16, 16]\n'
                 'reward_form = "final"\n[agents.dqn]\nbatch_size = 64\n')
    sweep = load_sweep(f)
    ppo, dqn = sweep.cells
    assert (ppo.policy, ppo.config.hidden, ppo.config.reward_form) == ("ppo-kl", (16, 16),
                                                                        "final")
    assert dqn.policy == "dqn-kl" and dqn.config.batch_size == 64
    # the resolved sweep (every field written out) gives the same cells
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "base_scenario.toml").write_text(scenario_to_toml(sweep.base))
    (tmp_path / "out" / "sweep.toml").write_text(sweep_to_toml(sweep))
    assert [c.id for c in load_sweep(tmp_path / "out" / "sweep.toml").cells] == [
        ppo.id, dqn.id]
    f.write_text(f.read_text().replace('"final"', '"last"'))
    with pytest.raises(ScenarioError, match="agents.ppo.reward_form = \"last\".*'sum', 'final'"):
        load_sweep(f)


def test_a_base_scenario_file_is_read_relative_to_the_sweep_file(tmp_path):
    (tmp_path / "site").mkdir()
    (tmp_path / "site" / "base.toml").write_text('name = "site"\n[weather]\nstability = "D"\n')
    f = tmp_path / "site" / "sweep.toml"
    f.write_text('[sweep]\nbase = "base.toml"\n[scenario]\nweather.wind_speed_m_s = 6.0\n'
                 '[axes]\nagent = ["tomax"]\nsensor.noise_sd_ppm = [10.0, 20.0]\n')
    sweep = load_sweep(f)
    assert sweep.name == "sweep" and sweep.base.name == "site"
    for cell, noise in zip(sweep.cells, (10.0, 20.0)):
        s = cell.scenario
        assert (s.weather.stability, s.weather.wind_speed_m_s, s.sensor.noise_sd_ppm) == (
            4, 6.0, noise)
        assert s.weather.background_ppm == PAPER.weather.background_ppm


def test_a_renamed_base_file_without_a_name_keeps_its_cells(tmp_path, capsys):
    # the cells' ids hash the scenario's name: a renamed file keeps the paper's and its
    # cells; a base of another name computes them all again, which the folder's check of
    # other settings had let through without a word (it passed the name over)
    (tmp_path / "site.toml").write_text("[weather]\nwind_speed_m_s = 6.0\n")
    (tmp_path / "site2.toml").write_text("[weather]\nwind_speed_m_s = 6.0\n")
    body = ('\n[axes]\nsensor.noise_sd_ppm = [10.0, 30.0]\nagent = ["tomax"]\n'
            '[evaluation]\nstarts = ["upwind"]\nflights = 4\n')
    for n in ("", "2"):
        (tmp_path / f"sw{n}.toml").write_text(f'[sweep]\nname = "nm"\nbase = "site{n}.toml"'
                                              + body)
    a, b = load_sweep(tmp_path / "sw.toml"), load_sweep(tmp_path / "sw2.toml")
    assert a.base.name == "paper" and [c.id for c in a.cells] == [c.id for c in b.cells]
    out = tmp_path / "out"
    assert _sweep(tmp_path / "sw.toml", "--out", out, "--jobs", 1) == 0
    assert _sweep(tmp_path / "sw2.toml", "--out", out, "--jobs", 1) == 0
    assert "2 done before, 0 computed" in capsys.readouterr().out
    # a base of another name shares no cell: refused, naming the name
    (tmp_path / "site3.toml").write_text('name = "west"\n[weather]\nwind_speed_m_s = 6.0\n')
    (tmp_path / "sw3.toml").write_text('[sweep]\nname = "nm"\nbase = "site3.toml"' + body)
    assert _sweep(tmp_path / "sw3.toml", "--out", out, "--jobs", 1) == 2
    assert "(name: 'paper' in the folder's sweep, 'west' given)" in capsys.readouterr().err


def test_an_inflation_axis_labels_its_base_point_with_the_iterations(tmp_path):
    # the base point's inflation, left at its default, had been labelled None (a plot's
    # axis drawn categorical: 4, 100, None)
    from fluxpilot.experiments.sweep import scenario_value

    value = scenario_value(PAPER, "assimilation.inflation")
    assert value == 4.0 and isinstance(value, float)     # "4.0" beside 2.0, not "4"
    f = tmp_path / "sw.toml"
    f.write_text('[sweep]\ndesign = "one-at-a-time"\n[axes]\nagent = ["tomax"]\n'
                 'assimilation.inflation = [2.0, 4.0]\n')
    with pytest.warns(UserWarning, match="sum to 2, not 1"):
        sweep = load_sweep(f)
    # and its 4.0, the default itself, is the base point's cell, computed once
    assert [dict(c.values)["assimilation.inflation"] for c in sweep.cells] == [4.0, 2.0]


def test_an_interrupted_connection_to_a_scheduler_names_no_folder(tiny, tmp_path, capsys,
                                                                  monkeypatch):
    # Ctrl-C while the client connected: 20 s in its __del__, a traceback, and a message
    # that pointed at a folder the sweep had not made
    import distributed

    from fluxpilot.experiments.engines import DaskEngine

    class Interrupted(distributed.Client):
        def __init__(self, *args, **kwargs):
            self.status = "connecting"
            raise KeyboardInterrupt

        def __del__(self):
            assert self.status == "closed"        # abandoned, not left to wait

    from fluxpilot.experiments import engines

    monkeypatch.setattr(distributed, "Client", Interrupted)
    # as where a scheduler answers the probe: the interrupt comes in the Client
    monkeypatch.setattr(engines, "_probe_scheduler", lambda address, timeout_s: None)
    with pytest.raises(KeyboardInterrupt):
        DaskEngine("tcp://127.0.0.1:1").connect()
    out = tmp_path / "never"
    assert _sweep(tiny, "--out", out, "--dask", "tcp://127.0.0.1:1") == 130
    assert capsys.readouterr().err == ("fluxpilot sweep: interrupted; no cell was done; rerun "
                                       "the same command to start\n")
    assert not (out / "results.csv").exists()
    # a SIGTERM there (a Terminated) is one too, exit 143: it had been "interrupted", 130
    from fluxpilot.experiments.signals import Terminated

    class Terminating(Interrupted):
        def __init__(self, *args, **kwargs):
            self.status = "connecting"
            raise Terminated

    monkeypatch.setattr(distributed, "Client", Terminating)
    assert _sweep(tiny, "--out", out, "--dask", "tcp://127.0.0.1:1") == 143
    assert capsys.readouterr().err == ("fluxpilot sweep: stopped by SIGTERM; no cell was done; "
                                       "rerun the same command to start\n")


def test_force_keeps_a_base_scenario_written_where_the_resolved_copy_goes(tmp_path, capsys):
    # a hand-written base_scenario.toml inside --out had been replaced by the resolved one
    proj = tmp_path / "proj"
    proj.mkdir()
    mine = '# my site: windy\n[weather]\nwind_speed_m_s = 6.0\n'
    (proj / "base_scenario.toml").write_text(mine)
    (proj / "s.toml").write_text('[sweep]\nbase = "base_scenario.toml"\n[axes]\n'
                                 'agent = ["tomax"]\n[evaluation]\nflights = 2\n')
    assert load_sweep(proj / "s.toml").base_file == str(proj / "base_scenario.toml")
    for extra in ("--quiet", "--dry-run"):         # the dry run says what the run would
        assert _sweep(proj / "s.toml", "--out", proj, "--force", extra) == 2
        assert "base_scenario.toml is this command's input" in capsys.readouterr().err
    assert (proj / "base_scenario.toml").read_text() == mine


def test_a_users_sweep_file_in_out_is_not_rewritten_without_force(tmp_path, capsys):
    # `sweep OUT/sweep.toml --out OUT` with a hand-written file there had replaced its text
    # (comments and all) by the resolved copy, exit 0
    out = tmp_path / "out"
    (tmp_path / "s.toml").write_text('[sweep]\nname = "t"\n[axes]\nagent = ["tomax"]\n'
                                     '[evaluation]\nflights = 2\nstarts = ["upwind"]\n')
    assert _sweep(tmp_path / "s.toml", "--out", out, "--quiet", "--jobs", "1") == 0
    resolved = (out / "sweep.toml").read_text()
    # the resolved copy resumes itself
    assert _sweep(out / "sweep.toml", "--out", out, "--quiet", "--jobs", "1") == 0
    assert (out / "sweep.toml").read_text() == resolved
    mine = (tmp_path / "s.toml").read_text() + "# my note\n"
    for name in ("sweep.toml", "base_scenario.toml"):
        kept = (out / name).read_text()
        theirs = mine if name == "sweep.toml" else "# my base\n"
        (out / name).write_text(theirs)
        for extra in ("--quiet", "--dry-run"):
            assert _sweep(tmp_path / "s.toml", "--out", out, "--jobs", "1", extra) == 2
            err = capsys.readouterr().err
            assert f"{name}: is not the sweep's resolved copy" in err and "--force" in err
        assert (out / name).read_text() == theirs
        (out / name).write_text(kept)
    # a resolved copy saved by an editor that writes a byte-order mark is still the copy
    (out / "sweep.toml").write_bytes(b"\xef\xbb\xbf" + resolved.encode())
    assert _sweep(out / "sweep.toml", "--out", out, "--quiet", "--jobs", "1") == 0


def test_a_survey_base_sweeps_worlds_drawn_per_flight(tmp_path):
    """The built-in survey scenario (weather per flight, a source at an unknown cell) has no
    single footprint: its cells evaluate with per-flight kernels instead of failing."""
    f = tmp_path / "survey.toml"
    f.write_text('[sweep]\nbase = "survey"\n[axes]\nagent = ["infotaxis", "grid"]\n'
                 'weather.wind_speed_m_s = [3.0, 6.0]\n[evaluation]\nstarts = ["upwind"]\n'
                 'flights = 20\n')
    assert load_sweep(f).base.name == "survey"
    png = tmp_path / "survey.png"
    assert _sweep(f, "--out", tmp_path / "out", "--jobs", 1, "--plot", png) == 0
    assert png.read_bytes()[:4] == b"\x89PNG"        # titled "true fluxes from the prior"
    rows = _csv(tmp_path / "out" / "results.csv")
    assert [r["status"] for r in rows] == ["done"] * 4
    assert {r["flux"] for r in rows} == {"prior"}
    assert all(np.isfinite(float(r["final_crps_mean"])) for r in rows)


# -- engines ----------------------------------------------------------------------------------

def _wait_for(path: Path, timeout: float = 30.0) -> None:
    deadline = time.time() + timeout
    while not path.exists():
        if time.time() > deadline:
            raise TimeoutError(f"{path} did not appear")
        time.sleep(0.05)


@pytest.fixture()
def dask_cluster(tmp_path):
    """A real scheduler and two one-thread workers on 127.0.0.1, stopped by pid."""
    with _cluster(tmp_path) as (sched_file, _procs):
        yield sched_file


@contextlib.contextmanager
def _cluster(tmp_path, workers: int = 2, worker_env: dict | None = None):
    """The scheduler file of a scheduler and ``workers`` one-thread workers on 127.0.0.1
    (with ``worker_env`` as their environment), and their processes (the scheduler first);
    stopped by pid."""
    pytest.importorskip("distributed")
    dask = Path(sys.executable).with_name("dask")
    cmd = [str(dask)] if dask.exists() else [sys.executable, "-m", "distributed.cli.dask_spec"]
    sched_file = tmp_path / "scheduler.json"
    procs = []
    try:
        procs.append(subprocess.Popen(
            [*cmd, "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
             "--scheduler-file", str(sched_file)], cwd=tmp_path,
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        _wait_for(sched_file)
        for _ in range(workers):
            procs.append(subprocess.Popen(
                [*cmd, "worker", "--scheduler-file", str(sched_file), "--nthreads", "1",
                 "--no-nanny", "--no-dashboard", "--host", "127.0.0.1"], cwd=tmp_path,
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=worker_env))
        from distributed import Client
        with Client(scheduler_file=str(sched_file), timeout=30) as client:
            client.wait_for_workers(workers, timeout=60)
        yield sched_file, procs
    finally:
        # the workers first, while their scheduler can still see them go; then the scheduler
        for group in (procs[1:], procs[:1]):
            for p in group:
                if p.poll() is None:
                    os.kill(p.pid, signal.SIGTERM)
            for p in group:
                try:
                    p.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    os.kill(p.pid, signal.SIGKILL)
                    p.wait()


def test_a_dask_cluster_gives_the_same_table(tiny, local_run, dask_cluster, tmp_path, capsys):
    out = tmp_path / "dask"
    assert _sweep(tiny, "--out", out, "--dask", dask_cluster) == 0
    assert "(2 workers, 2 threads)" in capsys.readouterr().out
    assert (out / "results.csv").read_bytes() == (local_run / "results.csv").read_bytes()
    assert (out / "results.json").read_bytes() == (local_run / "results.json").read_bytes()
    info = json.loads((out / "sweep.json").read_text())
    assert info["engine"]["kind"] == "dask" and info["engine"]["workers"] == 2
    assert len({t["worker"] for t in info["timings_s"].values()}) == 2   # both worked


def test_a_worker_without_fluxpilot_is_one_line_and_changes_nothing(tiny, local_run,
                                                                   tmp_path, capsys):
    # the worker cannot even load the check (a traceback, exit 1), and the refused run had
    # already rewritten a finished sweep's tables and resolved copy, or left a folder of
    # pending rows where there had been none
    blocker = tmp_path / "blocker"
    blocker.mkdir()
    (blocker / "sitecustomize.py").write_text(
        "import sys\n"
        "class _NoFluxpilot:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name == 'fluxpilot' or name.startswith('fluxpilot.'):\n"
        "            raise ModuleNotFoundError(f'No module named {name!r}')\n"
        "sys.meta_path.insert(0, _NoFluxpilot())\n")
    env = {**os.environ, "PYTHONPATH": str(blocker)}
    done = tmp_path / "done"
    shutil.copytree(local_run, done)
    before = {p.relative_to(done): p.read_bytes() for p in done.rglob("*") if p.is_file()}
    wider = tmp_path / "wider.toml"
    wider.write_text(tiny.read_text().replace("[2.0, 4.0]", "[2.0, 4.0, 8.0]"))
    with _cluster(tmp_path, workers=1, worker_env=env) as (sched_file, _procs):
        capsys.readouterr()
        assert _sweep(wider, "--out", done, "--dask", sched_file) == 2
        err = capsys.readouterr().err
        assert _sweep(tiny, "--out", tmp_path / "new" / "a" / "b", "--dask", sched_file) == 2
    assert len(err.strip().splitlines()) == 1, err
    assert "worker tcp://127.0.0.1:" in err and "ModuleNotFoundError" in err, err
    after = {p.relative_to(done): p.read_bytes() for p in done.rglob("*") if p.is_file()}
    assert after == before
    assert not (tmp_path / "new").exists()


def test_two_sweeps_on_one_cluster_each_write_their_own_cells(tiny, local_run, dask_cluster,
                                                            tmp_path):
    # the same cells, one scheduler: a task key shared by the two would hand the second
    # sweep the first one's task, which writes into the first one's folder only
    a, b = tmp_path / "a", tmp_path / "b"
    cmd = [sys.executable, "-m", "fluxpilot", "sweep", str(tiny), "--dask", dask_cluster,
           "--quiet", "--out"]
    first = subprocess.Popen([*cmd, str(a)])
    assert subprocess.run([*cmd, str(b)]).returncode == 0
    assert first.wait() == 0
    for out in (a, b):
        assert (out / "results.csv").read_bytes() == (local_run / "results.csv").read_bytes()
        assert sorted(p.name for p in (out / "cells").iterdir()) == sorted(
            p.name for p in (local_run / "cells").iterdir())


@pytest.mark.parametrize("text", ["", "{}", '{"address": "tcp://127.0.0.1:1"', "[]",
                                  '{"address": 5}'])
def test_a_scheduler_file_without_an_address_is_one_line_at_once(tiny, tmp_path, capsys, text):
    # a scheduler still starting leaves an empty or half-written file: distributed waited
    # 20 s on it and failed with an AssertionError
    f = tmp_path / "scheduler.json"
    f.write_text(text)
    t = time.perf_counter()
    assert _sweep(tiny, "--out", tmp_path / "o", "--dask", f) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "scheduler file" in err, err
    assert time.perf_counter() - t < 5 and not (tmp_path / "o").exists()


@pytest.mark.parametrize("given, why", [
    (".", "a folder"), ("tcp://127.0.0.1:1/", "not an address of that form"),
    ("tcp://127.0.0.1:port", "not an address of that form"), ("sched.json", "no such file"),
    ("127.0.0.1", "no port: tcp://127.0.0.1:8786 if the scheduler has the default one"),
    ("tcp://node01", "no port: tcp://node01:8786 if the scheduler has the default one"),
    ("localhost", "no port: tcp://localhost:8786 if the scheduler has the default one"),
    ("[::1]", "no port: tcp://[::1]:8786 if the scheduler has the default one"),
    ("tls://localhost", "no port: tls://localhost:8786 if the scheduler has the default one")])
def test_a_dask_value_that_is_neither_address_nor_file_says_which(tiny, tmp_path, capsys,
                                                                  given, why):
    pytest.importorskip("distributed")
    assert _sweep(tiny, "--out", tmp_path / "o", "--dask", given) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and err.rstrip().endswith(f"({why})"), err
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("address", ["http://127.0.0.1:39701", "tls://127.0.0.1:1"])
def test_an_address_distributed_cannot_use_is_one_line_at_once(tiny, tmp_path, address):
    # an unknown scheme, or TLS without its configuration, fails in distributed's Client
    # before it connects: the half-built client's __del__ then waited 20 s and printed a
    # traceback after the sweep's own line
    pytest.importorskip("distributed")
    t = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "fluxpilot", "sweep", str(tiny), "--out",
                        str(tmp_path / "o"), "--dask", address, "--quiet"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "cannot connect" in r.stderr and not (tmp_path / "o").exists()
    assert time.perf_counter() - t < 10


def test_a_local_worker_sees_a_killed_unreaped_parent_as_gone():
    # a SIGKILLed sweep that its own parent has not reaped is a zombie: it still answers
    # signal 0, so the workers' watch also reads its state
    from fluxpilot.experiments.engines import _alive

    p = subprocess.Popen(["sleep", "30"])
    assert _alive(p.pid)
    p.kill()
    deadline = time.time() + 5
    while _alive(p.pid) and time.time() < deadline:
        time.sleep(0.05)
    assert not _alive(p.pid)                    # a zombie until the wait below
    p.wait()
    assert not _alive(p.pid) and _alive(os.getpid())


def test_dask_missing_says_how_to_install_it(tiny, tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "distributed", None)     # import distributed fails
    out = tmp_path / "nodask"
    assert _sweep(tiny, "--out", out, "--dask", "tcp://127.0.0.1:1") == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "pip install 'fluxpilot[dask]'" in err
    assert not out.exists()


# 3 trainings of a second or two: long enough to be caught mid-cell
KILL_SWEEP = (TINY.replace("episodes = 2000", "episodes = 6000")
              .replace('agent = ["qlearning", "tomax"]', 'agent = ["qlearning"]')
              .replace("weather.wind_speed_m_s = [2.0, 4.0]", "weather.wind_speed_m_s = [4.0]")
              .replace("seed = [0, 1]", "seed = [0, 1, 2]"))


def _started(out: Path, proc, timeout: float = 60.0) -> list[Path]:
    """The temporary folders of the cells being computed, once there is one."""
    deadline = time.time() + timeout
    while time.time() < deadline and proc.poll() is None:
        busy = sorted((out / "cells").glob(".tmp-*")) if (out / "cells").is_dir() else []
        if busy:
            return busy
        time.sleep(0.02)
    return []


def test_a_killed_worker_loses_only_its_cell(tmp_path):
    sweep = tmp_path / "kill.toml"
    sweep.write_text(KILL_SWEEP)
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "fluxpilot", "sweep", str(sweep), "--out",
                             str(out), "--jobs", "2", "--quiet"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        busy = _started(out, proc)
        assert busy, "no cell started"
        victim = busy[0].name[len(".tmp-"):].split(".")
        lost, pid = victim[0], int(victim[1])
        os.kill(pid, signal.SIGKILL)                         # the worker, mid-cell
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 1, stderr
    assert "worker process died" in stderr and lost in stderr
    rows = {r["cell"]: r for r in _csv(out / "results.csv")}
    assert rows[lost]["status"] == "failed" and "died" in rows[lost]["error"]
    assert [r["status"] for c, r in rows.items() if c != lost] == ["done", "done"]
    assert not (out / "cells" / lost).exists()
    assert not list((out / "cells").glob(".tmp-*"))      # the dead worker's half cell
    kept = {c: (out / "cells" / c / "cell.json").stat().st_mtime_ns for c in rows if c != lost}
    # the rerun computes the lost cell only
    assert _sweep(sweep, "--out", out, "--jobs", 2) == 0
    assert json.loads((out / "sweep.json").read_text())["computed"] == [lost]
    assert {c: (out / "cells" / c / "cell.json").stat().st_mtime_ns for c in kept} == kept
    assert not list((out / "cells").glob(".tmp-*"))
    assert {r["status"] for r in _csv(out / "results.csv")} == {"done"}


@pytest.mark.parametrize("engine", ["local", "dask"])
def test_sigterm_stops_after_the_running_cells(tmp_path, engine, request):
    # on Dask too: a cancelled task that went on running wrote its cell after the sweep had
    # exited and let go of the folder
    sweep = tmp_path / "term.toml"
    sweep.write_text(KILL_SWEEP)
    out = tmp_path / "out"
    where = (["--jobs", "2"] if engine == "local"
             else ["--dask", request.getfixturevalue("dask_cluster")])
    proc = subprocess.Popen([sys.executable, "-m", "fluxpilot", "sweep", str(sweep), "--out",
                             str(out), *where, "--quiet"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert _started(out, proc), "no cell started"
        proc.send_signal(signal.SIGTERM)                     # the sweep process only
        _, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 143 and "stopped by SIGTERM" in stderr, stderr
    assert "Traceback" not in stderr
    status = [r["status"] for r in _csv(out / "results.csv")]
    info = json.loads((out / "sweep.json").read_text())
    assert info["status"] == "interrupted"
    if engine == "local":
        assert status == ["done", "done", "pending"]         # the 2 running cells finished
        assert len(info["pending"]) == 1
    else:   # the running cells finish; one queued on a worker (the scheduler hands a
        # worker more tasks than it has threads) had started after the signal and run too
        assert 1 <= status.count("done") <= 2 and status.count("pending") >= 1, status
    assert len(done_cells(load_sweep(sweep), out)) == status.count("done")  # a rerun skips
    time.sleep(3)                                   # nothing goes on writing after the exit
    assert sorted(p.name for p in (out / "cells").iterdir()) == sorted(info["computed"])


def test_sigterm_to_the_process_group_leaves_the_running_cells_to_do(tmp_path):
    # timeout, `kill -- -PGID` and batch schedulers signal every process of the job: the
    # forkserver dies of it, and its pool had reported the running cells as workers that
    # died ("killed, out of memory or crashed")
    sweep = tmp_path / "term.toml"
    sweep.write_text(KILL_SWEEP.replace("episodes = 6000", "episodes = 400000"))
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "fluxpilot", "sweep", str(sweep), "--out",
                             str(out), "--jobs", "2"], start_new_session=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert _started(out, proc), "no cell started"
        time.sleep(1.0)                                      # into the cells' training
        os.killpg(proc.pid, signal.SIGTERM)
        _, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 143 and "stopped by SIGTERM" in stderr, stderr
    assert "0 failed" in stderr and "died" not in stderr and "Traceback" not in stderr, stderr
    status = [r["status"] for r in _csv(out / "results.csv")]
    assert set(status) <= {"pending", "done"} and "pending" in status, status
    assert not list((out / "cells").glob(".tmp-*"))


def test_a_lost_dask_scheduler_is_one_line_not_a_traceback(tmp_path):
    # the scheduler stopped mid-sweep: distributed's FuturesCancelledError had escaped as an
    # 85-line traceback with exit 1 ("some cells failed"), though none had
    sweep = tmp_path / "lost.toml"
    sweep.write_text(KILL_SWEEP.replace("episodes = 6000", "episodes = 400000"))
    out = tmp_path / "out"
    with _cluster(tmp_path) as (sched_file, procs):
        proc = subprocess.Popen([sys.executable, "-m", "fluxpilot", "sweep", str(sweep),
                                 "--out", str(out), "--dask", str(sched_file), "--quiet"],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            assert _started(out, proc), "no cell started"
            os.kill(procs[0].pid, signal.SIGKILL)                  # the scheduler
            _, stderr = proc.communicate(timeout=120)
        finally:
            if proc.poll() is None:
                proc.kill()
            for worker in procs[1:]:      # busy in their cells, they would take 10 s each
                worker.kill()
    assert proc.returncode == 2, stderr
    assert "lost the connection to the Dask scheduler" in stderr, stderr
    assert "Traceback" not in stderr and len(stderr.strip().splitlines()) == 1, stderr
    assert {r["status"] for r in _csv(out / "results.csv")} == {"pending"}
    assert json.loads((out / "sweep.json").read_text())["status"].startswith("stopped")


def test_a_sweep_leaves_the_host_processs_forkserver_as_it_was(tmp_path):
    # a forkserver started with SIGTERM ignored had outlived the sweep: a program's own
    # Process.terminate() afterwards did nothing, and Pool.terminate() hung
    code = ("import multiprocessing as mp, sys, time\n"
            "from fluxpilot.experiments.sweep import load_sweep, run_sweep\n"
            "if __name__ == '__main__':\n"
            f"    run_sweep(load_sweep({str(tmp_path / 's.toml')!r}), {str(tmp_path / 'o')!r}, "
            "jobs=1, show_progress=False)\n"
            "    p = mp.get_context('forkserver').Process(target=time.sleep, args=(30,))\n"
            "    p.start(); p.terminate(); p.join(10)\n"
            "    sys.exit(0 if p.exitcode == -15 else 1)\n")
    (tmp_path / "s.toml").write_text('[sweep]\nname = "h"\n[axes]\nagent = ["grid"]\n'
                                     '[evaluation]\nflights = 2\nstarts = ["upwind"]\n')
    (tmp_path / "host.py").write_text(code)
    r = subprocess.run([sys.executable, str(tmp_path / "host.py")], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr


def test_a_worker_signalled_while_idle_exits_quietly_and_while_busy_is_interrupted():
    # a SIGINT/SIGTERM to the sweep's process group reaches every local worker: an idle one
    # must exit without a traceback, a busy one stop its task as Ctrl-C stops it
    code = ("import os, signal, sys, time\n"
            "from fluxpilot.experiments.engines import _call, _on_signal\n"
            "signal.signal(signal.SIGTERM, _on_signal)\n"
            "def task(_):\n"
            "    os.kill(os.getpid(), signal.SIGTERM); time.sleep(5)\n"
            "try:\n"
            "    _call(task, 0)\n"
            "except KeyboardInterrupt:\n"
            "    print('interrupted', flush=True)\n"
            "os.kill(os.getpid(), signal.SIGTERM); time.sleep(5)\n"
            "print('not reached')\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       timeout=60)
    assert (r.returncode, r.stdout, r.stderr) == (143, "interrupted\n", "")


def test_a_starting_worker_unpickles_nothing_heavy_before_its_signal_handlers():
    # the sweep's initializer came as a function: unpickling it imported the sweep module
    # (numba, the kernels: seconds) before the handlers were in place, and a Ctrl-C in that
    # window printed a worker's 45-line traceback. It now comes by name
    import pickle

    from fluxpilot.experiments.engines import LocalEngine
    from fluxpilot.experiments.sweep import warm_up

    args = LocalEngine(1, initializer=warm_up, initargs=(1, ())).worker_initargs()
    assert args[1:] == ("fluxpilot.experiments.sweep:warm_up", (1, ()))
    # any other callable (a partial, an object) still comes pickled, as it did
    import functools

    part = functools.partial(warm_up, 1)
    assert LocalEngine(1, initializer=part).worker_initargs()[1] is part
    code = ("import pickle, sys\n"
            "from fluxpilot.experiments.engines import _watch_parent\n"
            f"pickle.loads({pickle.dumps(args)!r})\n"
            "print(sorted(m for m in sys.modules if m.startswith(('numba', 'numpy', "
            "'fluxpilot.experiments.sweep'))))\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       timeout=60)
    assert (r.returncode, r.stdout.strip(), r.stderr) == (0, "[]", "")


def _pid(_task) -> int:
    return os.getpid()


def test_the_local_engine_replaces_a_worker_that_died_between_tasks():
    from fluxpilot.experiments.engines import LocalEngine

    engine = LocalEngine(1)
    try:
        first, = [ev.result for ev in engine.run(_pid, [0]) if ev is not None]
        os.kill(first, signal.SIGKILL)
        time.sleep(0.3)
        again, = [ev for ev in engine.run(_pid, [1]) if ev is not None]
    finally:
        engine.close()
    assert again.error is None and again.result != first


def test_a_failed_cell_is_reported_and_the_others_go_on(tiny, local_run, tmp_path, capsys):
    sweep = load_sweep(tiny)
    out = tmp_path / "fail"
    shutil.copytree(local_run, out)
    bad, other = sweep.cells[3].id, sweep.cells[5].id
    for cid in (bad, other):
        shutil.rmtree(out / "cells" / cid)
    (out / "cells" / bad).write_text("not a cell")          # its folder cannot be made
    assert _sweep(tiny, "--out", out, "--jobs", 2) == 1
    err = capsys.readouterr().err
    assert f"failed: cell {bad}" in err
    assert "is not a cell folder (a file or a link); remove it" in err
    assert "--force" not in err          # which replaces cell folders only
    rows = _csv(out / "results.csv")
    assert [r["status"] for r in rows].count("done") == 7
    info = json.loads((out / "sweep.json").read_text())
    assert info["status"] == "failed cells" and info["failed"][0]["id"] == bad
    assert info["computed"] == [other]                      # the rest went on
    assert "Traceback" in info["failed"][0]["traceback"]
    (out / "cells" / bad).unlink()
    assert _sweep(tiny, "--out", out) == 0
    assert json.loads((out / "sweep.json").read_text())["computed"] == [bad]
    assert (out / "results.csv").read_bytes() == (local_run / "results.csv").read_bytes()


def test_one_sweep_process_per_folder(tiny, local_run, tmp_path, capsys):
    from fluxpilot.files import folder_lock

    out = tmp_path / "locked"
    shutil.copytree(local_run, out)
    with folder_lock(out):                   # as another sweep process writing it would
        assert _sweep(tiny, "--out", out) == 2
    assert "another fluxpilot process" in capsys.readouterr().err
    assert _sweep(tiny, "--out", out) == 0   # the lock dies with its holder


def test_a_changed_sweep_file_that_shares_no_cell_is_refused(tiny, local_run, tmp_path,
                                                             capsys):
    # the same name with evaluation.flights 50 -> 20 had replaced the folder's results.csv,
    # results.json and sweep.toml with another sweep's, without a word or --force
    out = tmp_path / "changed"
    shutil.copytree(local_run, out)
    before = {n: (out / n).read_bytes() for n in ("results.csv", "results.json", "sweep.toml")}
    fewer = tmp_path / "fewer.toml"
    fewer.write_text(Path(tiny).read_text().replace("flights = 50", "flights = 20"))
    for extra in (["--dry-run"], []):
        assert _sweep(fewer, "--out", out, *extra) == 2
        err = capsys.readouterr().err
        assert ("holds 8 done cells of the sweep 'tiny' with other settings (evaluation.flights:"
                " 50 in the folder's sweep, 20 given)") in err and "--force" in err
    assert {n: (out / n).read_bytes() for n in before} == before
    # seeds or values replaced share no cell but change no setting: they run as before
    other = tmp_path / "other_seeds.toml"
    other.write_text(Path(tiny).read_text().replace("seed = [0, 1]", "seed = [5]"))
    assert _sweep(other, "--out", out, "--dry-run") == 0
    assert "0 done in" in capsys.readouterr().out
    # a sweep extended (a seed more) or narrowed (a value fewer) shares cells: it runs
    more = tmp_path / "more.toml"
    more.write_text(Path(tiny).read_text().replace("seed = [0, 1]", "seed = [0, 1, 2]"))
    assert _sweep(more, "--out", out, "--dry-run") == 0
    assert "8 done in" in capsys.readouterr().out
    narrow = tmp_path / "narrow.toml"
    narrow.write_text(Path(tiny).read_text().replace("[2.0, 4.0]", "[2.0]"))
    assert _sweep(narrow, "--out", out) == 0
    assert len(_csv(out / "results.csv")) == 4
    # ... after which the folder's sweep is the narrow one, which the first still extends
    assert _sweep(tiny, "--out", out) == 0 and len(_csv(out / "results.csv")) == 8
    # --force computes the changed sweep there
    assert _sweep(fewer, "--out", out, "--force", "--jobs", 2) == 0
    assert {r["flights"] for r in _csv(out / "results.csv")} == {"20"}


def test_an_existing_foreign_folder_is_kept(tiny, tmp_path, capsys):
    out = tmp_path / "foreign"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    assert _sweep(tiny, "--out", out) == 2
    assert "--force" in capsys.readouterr().err
    # --dry-run says what the run would: it had reported "0 done, 8 to run"
    assert _sweep(tiny, "--out", out, "--dry-run") == 2
    assert "holds no sweep" in capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]


def test_a_dry_run_refuses_the_jobs_and_scheduler_the_run_would(tiny, tmp_path, capsys):
    out = tmp_path / "dry"
    for extra, said in ((["--jobs", 100000], "--jobs must be from 1 to 1024"),
                        (["--dask", tmp_path / "none.json"], "(no such file)"),
                        (["--dask", "tcp://node01"], "no port")):
        assert _sweep(tiny, "--out", out, "--dry-run", *extra) == 2   # it had said 0
        assert said in capsys.readouterr().err
    assert not out.exists()
    # an address of the right form is not connected to
    assert _sweep(tiny, "--out", out, "--dry-run", "--dask", "tcp://127.0.0.1:1") == 0


def test_a_base_point_of_two_sources_names_its_line_and_planners_no_reward(tmp_path, capsys):
    f = tmp_path / "two.toml"
    f.write_text('[sweep]\nname = "two"\nbase = "survey"\n\n[scenario]\nsource.count = 2\n'
                 '\n[axes]\nagent = ["tomax", "infotaxis"]\n')
    assert _sweep(f, "--out", tmp_path / "o", "--dry-run") == 2
    assert "two.toml, line 6: scenario.source.count = 2 is not allowed: the sampling" in \
        capsys.readouterr().err                                  # it had named no line
    f.write_text(f.read_text().replace("count = 2", "count = 1"))
    assert _sweep(f, "--out", tmp_path / "o", "--dry-run") == 0
    # the planners' cells have no reward (crps, said before, is refused in a survey)
    assert "  agent: tomax, infotaxis; seed: 0; design grid" in capsys.readouterr().out


def test_a_dry_run_on_another_sweeps_folder_is_refused_as_the_run_is(tiny, local_run, tmp_path,
                                                                     capsys):
    other = tmp_path / "other.toml"
    other.write_text(Path(tiny).read_text().replace('name = "tiny"', 'name = "other"'))
    for extra in (["--dry-run"], []):
        assert _sweep(other, "--out", local_run, *extra) == 2
        assert "holds the sweep 'tiny', not 'other'" in capsys.readouterr().err
    assert _sweep(tiny, "--out", local_run, "--dry-run", "--force") == 0
    assert "0 done in" in capsys.readouterr().out


def test_the_progress_line_counts_done_running_failed_the_rate_and_the_eta(monkeypatch):
    import io

    from fluxpilot.experiments import sweep as sweep_module

    clock = iter([100.0, 100.0, 110.0, 120.0])
    monkeypatch.setattr(sweep_module.time, "perf_counter", lambda: next(clock))
    buf = io.StringIO()
    bar = sweep_module._Progress("x", 10, 2, stream=buf, enabled=True, interval=0)
    bar.update(2, 2, 0)                 # nothing finished yet in this session
    bar.update(4, 2, 1)                 # 3 finished in 10 s, 5 left: 16.7 s
    bar.update(9, 0, 1)
    assert buf.getvalue().splitlines() == [
        "sweep x: 2/10 cells done, 2 running, 0 failed; ? cells/min, ETA ?",
        "sweep x: 4/10 cells done, 2 running, 1 failed; 18 cells/min, ETA 0:17",
        "sweep x: 9/10 cells done, 0 running, 1 failed; 24 cells/min, ETA 0:00"]
    # a Dask cluster that lost every worker: it had said "1 running" for ever
    clock = iter([100.0, 100.0])
    buf = io.StringIO()
    bar = sweep_module._Progress("x", 10, 2, stream=buf, enabled=True, interval=0)
    bar.update(2, 0, 0, workers=False)
    assert buf.getvalue() == ("sweep x: 2/10 cells done, 0 running, 0 failed; ? cells/min, "
                              "ETA ?; no workers: waiting for the cluster to start some\n")


# -- bad sweep files --------------------------------------------------------------------------

BAD = {
    "unknown scenario key": ("weather.wind_speed_m_s = [2.0, 4.0]",
                             "weather.wind_sped_m_s = [2.0, 4.0]",
                             ["axes.weather.wind_sped_m_s", "did you mean", "line 5"]),
    "empty axis": ("seed = [0, 1]", "seed = [0, 1]\nsensor.noise_sd_ppm = []",
                   ["axes.sensor.noise_sd_ppm = []", "at least one value"]),
    "a value the scenario rejects": ("[2.0, 4.0]", "[2.0, -3.0]",
                                     ["axes.weather.wind_speed_m_s = -3.0", "line 5",
                                      ">= 0.1 and <= 50 (m/s)"]),
    # the inline table's own line, not the [axes] header's
    "a value in an inline table": ("weather.wind_speed_m_s = [2.0, 4.0]",
                                   "weather = { wind_speed_m_s = [2.0, -3.0] }",
                                   ["axes.weather.wind_speed_m_s = -3.0", "line 5"]),
    "a repeated value": ("[2.0, 4.0]", "[2.0, 2]", ["axes.weather.wind_speed_m_s = 2",
                                                    "same value"]),
    "unknown table": ("[axes]", "[axis]", ["axis", "did you mean 'axes'"]),
    "unknown agent": ('"tomax"]', '"sarsa"]',
                      ['axes.agent = "sarsa"', "qlearning, ppo, dqn, grid"]),
    "unknown reward": ("seed = [0, 1]", 'seed = [0, 1]\nreward = ["mse"]',
                       ['axes.reward = "mse"', "crps"]),
    "bad seed": ("seed = [0, 1]", "seed = [0, -1]",
                 ["axes.seed = -1", "an integer, 0 to 2**63 - 1"]),
    "not a list": ("seed = [0, 1]", "seed = 3", ["axes.seed = 3", "a list of values"]),
    "bad agent setting": ("episodes = 2000", 'episodes = "many"',
                          ['agents.qlearning.episodes = "many"', "must be int", "line 14"]),
    "unknown agent setting": ("episodes = 2000", "episodez = 2000",
                              ["agents.qlearning.episodez", "did you mean"]),
    "reward given to an agent": ("episodes = 2000", 'reward = "kl"',
                                 ["agents.qlearning.reward", "axes.reward"]),
    "unknown start": ('"downwind"]', '"sideways"]', ['evaluation.starts = "sideways"',
                                                    "upwind, crosswind, downwind"]),
    "bad flights": ("flights = 50", "flights = 0", ["evaluation.flights = 0", ">= 1"]),
    "a key in two places": ("[evaluation]", "[scenario]\nweather.wind_speed_m_s = 3.0\n"
                            "[evaluation]", ["axes.weather.wind_speed_m_s",
                                             "fixed override"]),
    "an invalid combination": ("seed = [0, 1]", "seed = [0, 1]\ntraining.flux_min = [100.0, "
                               "250.0]\ntraining.flux_max = [200.0, 300.0]",
                               ["training.flux_min = 250.0, training.flux_max = 200.0",
                                "training.flux_max = 200.0 is not allowed"]),
    "missing base file": ('name = "tiny"', 'name = "tiny"\nbase = "nope.toml"',
                          ['line 3: sweep.base = "nope.toml"', "nor a scenario file",
                           "relative to the sweep file"]),
    # the folder's own error had named no sweep file, line or key
    "a folder as the base": ('name = "tiny"', 'name = "tiny"\nbase = "."',
                             ['line 3: sweep.base = "."', "is a folder", "not a scenario file"]),
    # a misspelt built-in name had been read as a file beside the sweep: no did-you-mean
    "misspelt built-in base": ('name = "tiny"', 'name = "tiny"\nbase = "papr"',
                               ['line 3: sweep.base = "papr"', "did you mean 'paper'?"]),
    "bad design": ('name = "tiny"', 'name = "tiny"\ndesign = "random"',
                   ['sweep.design = "random"', "grid, one-at-a-time"]),
    "bad TOML": ("seed = [0, 1]", "seed = [0, 1", ["invalid TOML"]),
    "a distribution as an axis value": ("[2.0, 4.0]", "[{ uniform = [1.0, 2.0] }, 4.0]",
                                        ["axes.weather.wind_speed_m_s", "not a distribution"]),
    "an episode count past any training": ("episodes = 2000", "episodes = 1" + "0" * 30,
                                           ["agents.qlearning", "1 to 1,000,000,000,000"]),
    "gamma past 1": ("episodes = 2000", "episodes = 2000\ngamma = inf",
                     ["agents.qlearning.gamma = inf", "[0, 1]", "line 15"]),
    "a config value on its own line": ("batch = 250", "batch = 0",
                                       ["agents.qlearning.batch = 0", "line 15"]),
    "an unknown network": ('agent = ["qlearning", "tomax"]\nseed = [0, 1]',
                           'agent = ["ppo", "tomax"]\nseed = [0, 1]\n[agents.ppo]\n'
                           'episodes = 64\nnetwork = "bogus"',
                           ['agents.ppo.network = "bogus"', "mlp, cnn", "line 10"]),
    # read, checked and never used: a sweep of baselines and ppo's table (issue note)
    "a table for an agent not swept": ('agent = ["qlearning", "tomax"]', 'agent = ["tomax"]',
                                       ["agents.qlearning", "sets an agent the sweep does not "
                                        "train (axes.agent: tomax)"]),
    "a message about two fields stays on the table": (
        'agent = ["qlearning", "tomax"]\nseed = [0, 1]',
        'agent = ["ppo", "tomax"]\nseed = [0, 1]\n[agents.ppo]\nepisodes = 64\n'
        'gamma = 0.99\nteacher_episodes = 32', ["agents.ppo = {",
                                                 "`teacher` and `teacher_episodes` go together"]),
    "a key quoted and dotted": ("weather.wind_speed_m_s = [2.0, 4.0]",
                                'weather.wind_speed_m_s = [2.0, 4.0]\n'
                                '"weather.wind_speed_m_s" = [3.0]',
                                ["axes.weather.wind_speed_m_s", "given twice"]),
    # a list of tables passed the reading and crashed the loading (TypeError, IndexError)
    "a whole table as an axis": ("seed = [0, 1]", "seed = [0, 1]\nsensor = "
                                 "[{noise_sd_ppm = 10.0}, {noise_sd_ppm = 20.0}]",
                                 ["axes.sensor = ", "whole [sensor] table",
                                  "axes.sensor.noise_sd_ppm = [...]"]),
    # numbers under a table's name are not a table: said so, not "a whole [sensor] table"
    "numbers under a table's name": ("seed = [0, 1]", "seed = [0, 1]\nsensor = [10.0, 20.0]",
                                     ["axes.sensor = 10.0", "must be a table"]),
    "the starts as an axis": ("seed = [0, 1]", "seed = [0, 1]\nstarts = "
                              "[{upwind = [0, 9]}, {upwind = [1, 9]}]",
                              ["axes.starts = ", "axes.starts.upwind = [...]"]),
    # planners the cell's world cannot fly had passed and failed in every run (exit 1)
    "a planner of the survey in the paper's world": (
        '"tomax"]', '"infotaxis"]', ['axes.agent = "infotaxis"', "line 6",
                                     "in the cell with weather.wind_speed_m_s = 2.0",
                                     'source.location = "unknown"']),
    "a planner of the paper in weather drawn per flight": (
        '"tomax"]\nseed = [0, 1]\n\n[evaluation]',
        '"optimal"]\nseed = [0, 1]\n\n[scenario]\n'
        'weather.wind_direction_deg = { uniform = [300.0, 340.0] }\n\n[evaluation]',
        ['axes.agent = "optimal"', "line 6", "in the cell with weather.wind_speed_m_s = 2.0",
         "it needs the paper's world"]),
    "a reward the world's belief cannot give": (
        'name = "tiny"', 'name = "tiny"\nbase = "survey"',
        ['axes.reward = "crps"', "exact (location, flux) posterior", "crps-flux"]),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_a_bad_sweep_file_exits_2_with_one_line_before_anything_runs(case, tmp_path, capsys):
    old, new, expected = BAD[case]
    assert old in TINY, case
    f = tmp_path / "bad.toml"
    f.write_text(TINY.replace(old, new, 1))
    out = tmp_path / "out"
    assert _sweep(f, "--out", out) == 2
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("fluxpilot sweep: error: "), err
    assert str(f) in lines[0], err
    for text in expected:
        assert text in lines[0], (case, lines[0])
    assert not out.exists()


def test_command_line_misuse_exits_2(tiny, tmp_path, capsys):
    assert main(["sweep"]) == 2
    assert "--example" in capsys.readouterr().err
    assert main(["sweep", str(tiny), "--jobs", "2", "--dask", "tcp://127.0.0.1:1"]) == 2
    assert "leave --jobs out" in capsys.readouterr().err
    png = tmp_path / "exists.png"
    png.write_bytes(b"x")
    assert main(["sweep", str(tiny), "--out", str(tmp_path / "o"), "--plot", str(png)]) == 2
    assert "--force" in capsys.readouterr().err and not (tmp_path / "o").exists()
    assert main(["sweep", str(tiny), "--out", str(tmp_path / "o"), "--plot",
                 str(tmp_path / "s.jpg")]) == 2
    assert "PNG, PDF or SVG" in capsys.readouterr().err and not (tmp_path / "o").exists()


# -- the example and the figure ---------------------------------------------------------------

def test_the_example_sweep(tmp_path, capsys):
    assert main(["sweep", "--example"]) == 0
    text = capsys.readouterr().out
    assert text == EXAMPLE_SWEEP
    f = tmp_path / "sweep.toml"
    f.write_text(text)
    sweep = load_sweep(f)
    assert [a.key for a in sweep.axes] == ["weather.wind_speed_m_s", "weather.stability",
                                           "sensor.noise_sd_ppm", "flight.observations"]
    assert sweep.design == "one-at-a-time" and sweep.base == PAPER
    # one-at-a-time: the base point and each other value alone: 1 + 2 + 3 + 2 + 2 points
    points = {c.values for c in sweep.cells}
    assert len(points) == 10 and len(sweep) == 10 * 4 * 2
    base = dict(sweep.cells[0].values)
    assert base == {"weather.wind_speed_m_s": 4.0, "weather.stability": 2,
                    "sensor.noise_sd_ppm": 30.0, "flight.observations": 16}
    for values in points:
        assert sum(v != base[k] for k, v in values) <= 1
    assert main(["sweep", str(f), "--dry-run", "--out", str(tmp_path / "x")]) == 0
    assert "80 cells (20 with a training)" in capsys.readouterr().out


def test_plot_of_a_done_sweep(tiny, local_run, tmp_path, capsys):
    png = tmp_path / "sens.png"
    out = tmp_path / "plotted"
    shutil.copytree(local_run, out)
    assert _sweep(tiny, "--out", out, "--plot", png) == 0
    assert f"wrote {png}" in capsys.readouterr().out
    data = png.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20000
    # the points are the means over seeds of the table's rows
    sweep = load_sweep(tiny)
    panel, = sensitivity_panels(sweep, done_cells(sweep, out))
    assert panel.xlabel == "weather.wind_speed_m_s [m/s]"
    rows = _csv(out / "results.csv")
    tomax = next(ln for ln in panel.lines if ln.label == "tomax")
    np.testing.assert_array_equal(tomax.x, [2.0, 4.0])
    for x, m in zip(tomax.x, tomax.mean):
        vals = [float(r["final_crps_mean"]) for r in rows
                if r["policy"] == "tomax" and float(r["weather.wind_speed_m_s"]) == x]
        assert m == pytest.approx(np.mean(vals)) and len(vals) == 2


def test_a_rerun_that_retries_a_failed_cell_redraws_its_own_plot(tiny, local_run, tmp_path,
                                                                 capsys):
    # "rerun the same command to retry it" was refused: the plot the failed run had drawn
    # existed, and only --force (every cell computed again) replaced it
    out, png = tmp_path / "retry", tmp_path / "retry.png"
    shutil.copytree(local_run, out)
    victim = load_sweep(tiny).cells[0].id
    shutil.rmtree(out / "cells" / victim)
    (out / "cells" / victim).write_text("x")           # the cell fails: not a folder
    assert _sweep(tiny, "--out", out, "--plot", png) == 1
    assert "rerun the same command to retry it" in capsys.readouterr().err
    first = png.read_bytes()
    (out / "cells" / victim).unlink()
    assert _sweep(tiny, "--out", out, "--plot", png) == 0
    assert f"wrote {png}" in capsys.readouterr().out and png.read_bytes() != first
    # a figure changed since, or one the sweep never drew, is not replaced
    png.write_bytes(first + b"edited")
    assert _sweep(tiny, "--out", out, "--plot", png) == 2
    assert "already exists" in capsys.readouterr().err
    assert png.read_bytes() == first + b"edited"
    other = tmp_path / "mine.png"
    other.write_bytes(b"a user's picture")
    assert _sweep(tiny, "--out", out, "--plot", other) == 2
    assert other.read_bytes() == b"a user's picture"


def test_the_plot_title_says_which_budgets_vary(tmp_path):
    # it had described the first cell only: 10 flights at 100 though half flew 40 at 400,
    # and the first trained agent's episodes for every agent
    from fluxpilot.cli.sweep import _plot_title

    f = tmp_path / "t.toml"
    f.write_text('[sweep]\nname = "t"\n[axes]\nevaluation.flights = [10, 40]\n'
                 'evaluation.flux = [100.0, 400.0]\nagent = ["tomax", "qlearning", "ppo"]\n'
                 '[agents.qlearning]\nepisodes = 2000\n[agents.ppo]\nepisodes = 1024\n')
    assert _plot_title(load_sweep(f)) == (
        "sweep t: 10 to 40 flights from each of 3 starts, true flux as each cell's "
        "evaluation.flux, 1 seed; trained qlearning 2,000, ppo 1,024 episodes")
    f.write_text(TINY)
    assert _plot_title(load_sweep(f)) == (
        "sweep tiny: 50 flights from each of 2 starts at 250 mg m$^{-2}$ s$^{-1}$, 2 seeds; "
        "trained 2,000 episodes")


def test_error_bars_combine_seeds_and_flights():
    rng = np.random.default_rng(5)
    for _ in range(50):
        n = int(rng.integers(1, 6))
        means, sems = rng.uniform(1, 10, n), rng.uniform(0.01, 2, n)
        m, se = combine_seeds(means, sems)
        assert m == pytest.approx(means.mean())
        assert se >= np.sqrt(np.mean(sems**2) / n) - 1e-12    # never below the flights' error
        if n > 1:
            assert se >= means.std(ddof=1) / np.sqrt(n) - 1e-12
    # identical seeds: only the flights' error remains
    assert combine_seeds([3.0, 3.0, 3.0, 3.0], [0.4] * 4) == (3.0, pytest.approx(0.2))
    # strata without their flights: the bound that holds however they correlate
    assert combine_strata([(1.0, 0.3), (2.0, 0.4), (3.0, 0.0)])[1] == pytest.approx(0.7 / 3)


def test_grid_error_bars_pair_the_other_axes_flight_by_flight(tmp_path):
    # the other axes' combinations fly the same flights, but their means were combined as if
    # independent, sqrt(sum se^2) / K: 1.3 to 1.5 times too small in paper-scenario grids
    f = tmp_path / "g.toml"
    f.write_text('[sweep]\nname = "g"\n[axes]\nweather.wind_speed_m_s = [2.0, 4.0]\n'
                 'sensor.noise_sd_ppm = [10.0, 30.0, 60.0]\nagent = ["tomax"]\n'
                 'seed = [0, 1]\n[evaluation]\nstarts = ["upwind", "downwind"]\n'
                 'flights = 20\n')
    out = tmp_path / "o"
    assert _sweep(f, "--out", out, "--jobs", 1) == 0
    sweep = load_sweep(f)
    records = done_cells(sweep, out)
    flights = cell_flights(out, records)
    paired = sensitivity_panels(sweep, records, flights)
    bound = sensitivity_panels(sweep, records)
    for panel, loose in zip(paired, bound):
        line, = panel.lines
        for i, x in enumerate(line.x):
            means, sems, strata = [], [], []
            for seed in (0, 1):
                cells = [c for c in sweep.cells
                         if c.seed == seed and dict(c.values)[panel.key] == x]
                assert len(cells) == (3 if panel.key.startswith("weather") else 2)
                by_start = [np.mean([flights[c.id][n] for c in cells], axis=0)
                            for n in ("upwind", "downwind")]
                means.append(np.concatenate(by_start).mean())
                sems.append(np.sqrt(sum(v.var(ddof=1) / v.size for v in by_start)) / 2)
                strata.append([records[c.id]["summary"]["final_crps"] for c in cells])
            assert line.mean[i] == pytest.approx(np.mean(means))
            assert line.err[i] == pytest.approx(max(np.std(means, ddof=1) / np.sqrt(2),
                                                    np.sqrt(np.mean(np.square(sems)) / 2)))
            # the old error, the strata as if independent, is the smaller
            per = [combine_seeds([s[k]["mean"] for s in strata], [s[k]["sem"] for s in strata])
                   for k in range(len(strata[0]))]
            assert line.err[i] > np.sqrt(sum(e**2 for _, e in per)) / len(per)
            # without the flights, the bound: never below the paired error
            assert loose.lines[0].mean[i] == pytest.approx(line.mean[i])
            assert loose.lines[0].err[i] >= line.err[i] - 1e-12


def test_one_at_a_time_panels_hold_the_other_axes_at_the_base():
    data = {"sweep": {"design": "one-at-a-time"},
            "axes": {"weather": {"wind_speed_m_s": [2.0, 8.0]}, "sensor": {
                "noise_sd_ppm": [3.0, 60.0]}, "agent": ["tomax"]},
            "evaluation": {"starts": ["upwind"], "flights": 10}}
    sweep = sweep_from_mapping(data)
    assert len(sweep) == 5                                    # base + 2 + 2
    records = {c.id: {"summary": {"final_crps": {"mean": float(i), "sem": 0.1}}}
               for i, c in enumerate(sweep.cells)}
    wind, noise = sensitivity_panels(sweep, records)
    # the base point (4 m/s, 30 ppm) is on both panels; the other axis's cells are not
    np.testing.assert_array_equal(wind.lines[0].x, [2.0, 4.0, 8.0])
    np.testing.assert_array_equal(noise.lines[0].x, [3.0, 30.0, 60.0])
    by = {dict(c.values)["weather.wind_speed_m_s"]: i for i, c in enumerate(sweep.cells)
          if dict(c.values)["sensor.noise_sd_ppm"] == 30.0}
    np.testing.assert_array_equal(wind.lines[0].mean, [by[2.0], by[4.0], by[8.0]])
    assert noise.log_x and noise.xlabel == "sensor.noise_sd_ppm [ppm]"
    # an angle is never on a log axis: 10 -> 30 deg had been as wide as 30 -> 100
    turn = sweep_from_mapping({"sweep": {"design": "one-at-a-time"},
                               "axes": {"weather": {"wind_direction_deg": [10.0, 30.0, 100.0,
                                                                           320.0]},
                                        "agent": ["tomax"]},
                               "evaluation": {"starts": ["upwind"], "flights": 10}})
    records = {c.id: {"summary": {"final_crps": {"mean": 1.0, "sem": 0.1}}} for c in turn.cells}
    (direction,) = sensitivity_panels(turn, records)
    assert not direction.log_x


def test_a_grid_point_missing_some_of_its_other_axes_cells_is_left_out():
    # with the (4 m/s, 60 ppm) cell failed, the 4 m/s point had been the 10 ppm cell alone
    # and the 60 ppm point the 2 m/s cell alone: a rising trend drawn falling
    data = {"axes": {"weather": {"wind_speed_m_s": [2.0, 4.0]}, "sensor": {
                "noise_sd_ppm": [10.0, 60.0]}, "agent": ["tomax"]},
            "evaluation": {"starts": ["upwind"], "flights": 10}}
    sweep = sweep_from_mapping(data)
    crps = {(2.0, 10.0): 0.3, (2.0, 60.0): 1.5, (4.0, 10.0): 0.5, (4.0, 60.0): 3.0}

    def key(c):
        v = dict(c.values)
        return v["weather.wind_speed_m_s"], v["sensor.noise_sd_ppm"]
    records = {c.id: {"summary": {"final_crps": {"mean": crps[key(c)], "sem": 0.1}}}
               for c in sweep.cells}
    wind, noise = sensitivity_panels(sweep, records)
    np.testing.assert_allclose(wind.lines[0].mean, [0.9, 1.75])
    assert wind.note == "mean over the other axes"
    del records[next(c.id for c in sweep.cells if key(c) == (4.0, 60.0))]
    wind, noise = sensitivity_panels(sweep, records)
    np.testing.assert_array_equal(wind.lines[0].x, [2.0])
    np.testing.assert_allclose(wind.lines[0].mean, [0.9])
    np.testing.assert_array_equal(noise.lines[0].x, [10.0])
    assert wind.note == ("mean over the other axes; 1 point left out: not all of its cells "
                         "(seeds, other axes) are done")
    # a seed missing: seed 1 scores 2 higher everywhere, and a 4 m/s point of seed 0 alone
    # had drawn the rising trend (2.0, 2.2) falling (2.0, 1.2); one-at-a-time alike
    for design in ("grid", "one-at-a-time"):
        seeded = sweep_from_mapping({**data, "axes": {**data["axes"], "seed": [0, 1]},
                                     "sweep": {"design": design}})
        records = {c.id: {"summary": {"final_crps": {
            "mean": 1.0 + 2.0 * c.seed + 0.2 * (key(c)[0] == 4.0), "sem": 0.1}}}
            for c in seeded.cells}
        wind = sensitivity_panels(seeded, records)[0]
        np.testing.assert_allclose(wind.lines[0].mean, [2.0, 2.2])
        for c in seeded.cells:
            if c.seed == 1 and key(c)[0] == 4.0:
                del records[c.id]
        wind = sensitivity_panels(seeded, records)[0]
        np.testing.assert_array_equal(wind.lines[0].x, [2.0])
        assert "1 point left out" in wind.note


def test_an_empty_sweep_file_is_refused(tmp_path):
    # every key has a default: an empty file was the paper's full training in every cell
    for text in ("", "\n# only a comment\n"):
        p = tmp_path / "empty.toml"
        p.write_text(text)
        with pytest.raises(ScenarioError, match="empty.toml: the sweep file is empty"):
            load_sweep(p)
    # nor do empty tables, or a name alone: [axes] with nothing under it had run the paper's
    # 1.5-million-episode training (about 38 minutes here) without a word
    for text in ("[axes]\n", '[sweep]\nname = "x"\n', '[sweep]\nbase = "paper"\n[axes]\n'
                 "[scenario]\n[agents]\n"):
        p = tmp_path / "bare.toml"
        p.write_text(text)
        with pytest.raises(ScenarioError, match="bare.toml: the sweep file sets no axis"):
            load_sweep(p)
    # a key that is not one is still named at its line, not called nothing
    for text, said in (('[sweep]\nname = "w"\nseeds = [0, 1]\n', "line 3: sweep.seeds"),
                       ("sweep = 5\n", "line 1: sweep = 5 is not allowed: must be a table"),
                       ("[axis]\n", "axis")):
        p = tmp_path / "bare.toml"
        p.write_text(text)
        with pytest.raises(ScenarioError, match=said) as err:
            load_sweep(p)
        assert "sets no axis" not in str(err.value)


def test_a_sweep_to_standard_output_is_refused(tmp_path, capsys, monkeypatch):
    # train and reproduce refused --out -; a sweep wrote a folder named "-"
    monkeypatch.chdir(tmp_path)
    (tmp_path / "s.toml").write_text(EXAMPLE_SWEEP)
    assert main(["sweep", "s.toml", "--out", "-"]) == 2
    assert "--out -: a sweep's folder cannot go to standard output" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.toml"]


def test_a_cell_that_cannot_be_written_names_its_own_folder(tmp_path, monkeypatch):
    # the message had named cells/.tmp-<id>.<pid>.<token>/cell.json, a folder removed since
    import fluxpilot.experiments.sweep as sw
    from fluxpilot.experiments.sweep import CellTask, run_cell
    from fluxpilot.files import os_error

    f = tmp_path / "s.toml"
    f.write_text('[sweep]\nname = "w"\n[axes]\nagent = ["tomax"]\n[evaluation]\nflights = 2\n'
                 'starts = ["upwind"]\n')
    cell = load_sweep(f).cells[0]
    real = sw.write_json

    def full(path, data, **kw):
        if Path(path).name == "cell.json":
            raise os_error(path, OSError(27, "File too large"))
        return real(path, data, **kw)

    monkeypatch.setattr(sw, "write_json", full)
    for cells in (tmp_path / "cells", tmp_path / ("long-" * 25) / "cells"):
        cells.mkdir(parents=True)
        res = run_cell(CellTask(cell, str(cells)))
        assert res["status"] == "failed"
        assert ".tmp-" not in res["error"] and list(cells.iterdir()) == []
        assert cell.id in res["error"] and "cell.json" in res["error"]
    assert f"{tmp_path / 'cells' / cell.id}/cell.json: cannot be written" in run_cell(
        CellTask(cell, str(tmp_path / "cells")))["error"]


def test_cell_ids_hash_the_starts_and_known_cells_the_toml_leaves_out():
    # the resolved TOML writes the wind's starts as a comment and leaves a known cell's
    # x_m, y_m and count to the cells: the ids still hash them, as computed before
    from fluxpilot.config.toml import scenario_from_mapping

    cells = scenario_from_mapping({"source": {"cells": [[3, 4]]}})
    wind = scenario_from_mapping({"weather": {"wind_direction_deg": 140.0}})
    assert [cell_id(s, "tomax", None, 0, [("upwind", s.starts["upwind"])])
            for s in (PAPER, cells, wind)] == ["363d723cd98b50f2", "5fe2b65ee12702c0",
                                               "a9e4324f76802f3c"]


def test_a_policy_registered_only_in_the_sweeps_process_is_a_cell_error_that_says_why(
        tmp_path):
    # the workers had said only "unknown policy 'test-mine'; choose one of: ..."
    from fluxpilot.agents.base import POLICIES, get_policy, register_policy
    from fluxpilot.experiments.sweep import run_sweep

    register_policy("test-mine", "tomax under another name")(
        lambda scenario, footprint: get_policy("tomax", scenario, footprint))
    try:
        f = tmp_path / "mine.toml"
        f.write_text('[sweep]\nname = "mine"\n[axes]\nagent = ["test-mine", "tomax"]\n'
                     '[evaluation]\nflights = 2\nstarts = ["upwind"]\n')
        report = run_sweep(load_sweep(f), tmp_path / "out", jobs=1, show_progress=False)
    finally:
        POLICIES.pop("test-mine")
    assert len(report.computed) == 1 and len(report.failed) == 1
    error, = report.failed.values()
    assert "policy 'test-mine' is not registered in this worker process" in error, error
    assert "--preload" in error


def test_sweep_json_counts_the_cells_as_they_finish_and_names_its_process(tmp_path,
                                                                          monkeypatch):
    # it had been written at the start and the end only: "running, 0 done" the whole run,
    # and so for good after the sweep process was killed, with nothing to tell it was gone
    from fluxpilot.experiments import sweep as sweep_module

    seen = []
    real = sweep_module.write_json

    def watch(path, data, **kw):
        if Path(path).name == "sweep.json":
            seen.append((data["status"], data["done"], data["client"]))
        return real(path, data, **kw)

    monkeypatch.setattr(sweep_module, "write_json", watch)
    monkeypatch.setattr(sweep_module, "STATUS_EVERY_S", 0.0)
    f = tmp_path / "s.toml"
    f.write_text('[sweep]\nname = "t"\n[axes]\nagent = ["tomax", "grid", "optimal"]\n'
                 '[evaluation]\nflights = 4\nstarts = ["upwind"]\n')
    sweep_module.run_sweep(load_sweep(f), tmp_path / "o", jobs=1, show_progress=False)
    me = {"host": socket.gethostname(), "pid": os.getpid()}
    assert seen == [("running", 0, me), ("running", 1, me), ("running", 2, me),
                    ("running", 3, me), ("complete", 3, me)], seen
    assert json.loads((tmp_path / "o" / "sweep.json").read_text())["client"] == me


def test_a_damaged_or_lost_sweep_json_keeps_the_done_cells(tmp_path, capsys):
    # sweep.json records the sessions only; damaged or deleted, it had left --force (every
    # cell computed again) as the one way on
    f = tmp_path / "s.toml"
    f.write_text('[sweep]\nname = "t"\n[axes]\nagent = ["tomax", "grid"]\n'
                 '[evaluation]\nflights = 4\nstarts = ["upwind"]\n')
    out = tmp_path / "o"
    assert _sweep(f, "--jobs", "1", "--out", out) == 0
    table = (out / "results.csv").read_text()
    for damage in ("", "{\"name\": ", None):
        if damage is None:
            (out / "sweep.json").unlink()
        else:
            (out / "sweep.json").write_text(damage)
        capsys.readouterr()
        assert _sweep(f, "--jobs", "1", "--out", out) == 0
        assert "2 done before, 0 computed" in capsys.readouterr().out
        assert (out / "results.csv").read_text() == table
        assert json.loads((out / "sweep.json").read_text())["name"] == "t"   # rewritten
    # a folder of the user's holding copies of the resolved files (no cells/) is no sweep's:
    # its results.csv had been replaced without --force
    proj = tmp_path / "proj"
    proj.mkdir()
    for name in ("sweep.toml", "base_scenario.toml"):
        (proj / name).write_bytes((out / name).read_bytes())
    (proj / "results.csv").write_text("my,data\n")
    assert _sweep(proj / "sweep.toml", "--jobs", "1", "--out", proj) == 2
    assert "holds no sweep" in capsys.readouterr().err
    assert (proj / "results.csv").read_text() == "my,data\n"
    # a damaged record without the resolved copy beside it is still refused, naming its line
    (out / "sweep.json").write_text("")
    (out / "sweep.toml").unlink()
    assert _sweep(f, "--jobs", "1", "--out", out) == 2
    assert "sweep.json, line 1: invalid JSON" in capsys.readouterr().err


def test_a_rerun_keeping_a_plug_ins_cells_says_that_its_code_is_not_in_their_ids(tmp_path):
    # a rerun after the plug-in's code changed had kept its old numbers without a word
    (tmp_path / "sw.toml").write_text('[sweep]\nname = "t"\n[axes]\n'
                                      'agent = ["test-mine", "tomax"]\n'
                                      '[evaluation]\nflights = 4\nstarts = ["upwind"]\n')
    (tmp_path / "script.py").write_text(
        "from fluxpilot.agents import get_policy\n"
        "from fluxpilot.agents.base import register_policy\n"
        "register_policy('test-mine', 'x')(lambda s, k: get_policy('tomax', s, k))\n"
        "if __name__ == '__main__':\n"
        "    from fluxpilot.cli.main import main\n"
        "    print('rc', main(['sweep', 'sw.toml', '--jobs', '1', '--out', 'out', '--quiet']))\n")
    said = []
    for _ in range(2):
        done = subprocess.run([sys.executable, "script.py"], cwd=tmp_path, capture_output=True,
                              text=True, timeout=300)
        assert done.stdout.splitlines()[-1] == "rc 0", done.stdout + done.stderr
        said.append(done.stderr)
    assert "registered in Python" not in said[0]
    assert ("note: cells of policy 'test-mine' (registered in Python) were done before and are "
            "kept: a cell's id holds a plug-in's name, not its code" in said[1]), said[1]


def test_plugins_of_names_a_cells_registered_policy_reward_and_teacher():
    from fluxpilot.agents import get_policy
    from fluxpilot.agents.base import POLICIES, register_policy
    from fluxpilot.env.rewards import REWARDS, register_reward
    from fluxpilot.experiments.sweep import plugins_of, sweep_from_mapping

    register_policy("test-own", "x")(lambda s, k: get_policy("tomax", s, k))
    register_policy("test-alias", "fluxpilot's factory")(POLICIES["grid"].build)
    register_reward("test-r", "x", needs_truth=False)(lambda b: -b.sd)
    try:
        sw = sweep_from_mapping({"axes": {"agent": ["qlearning", "ppo", "test-own",
                                                    "test-alias", "grid"],
                                          "reward": ["test-r", "crps"]},
                                 "agents": {"qlearning": {"episodes": 10},
                                            "ppo": {"episodes": 512, "teacher": "test-own",
                                                    "teacher_episodes": 256}}})
        said = {(c.agent, c.reward): plugins_of(c) for c in sw.cells}
    finally:
        POLICIES.pop("test-own"), POLICIES.pop("test-alias"), REWARDS.pop("test-r")
    assert said == {("qlearning", "test-r"): ["reward 'test-r'"], ("qlearning", "crps"): [],
                    ("ppo", "test-r"): ["policy 'test-own'", "reward 'test-r'"],
                    ("ppo", "crps"): ["policy 'test-own'"],
                    ("test-own", None): ["policy 'test-own'"], ("test-alias", None): [],
                    ("grid", None): []}


@pytest.mark.parametrize("force", [False, True])
def test_a_stopped_sweep_says_how_to_continue_it(tiny, tmp_path, monkeypatch, capsys, force):
    # after --force, "rerun the same command to continue" had computed every cell again
    import fluxpilot.experiments.sweep as sweeps

    out = tmp_path / "o"
    out.mkdir()
    (out / "results.csv").write_text("cell,status\n")

    def stopped(*args, **kwargs):
        raise sweeps.SweepInterrupted("SIGINT", 130)

    monkeypatch.setattr(sweeps, "run_sweep", stopped)
    assert _sweep(tiny, "--out", out, "--jobs", "1", *(["--force"] if force else [])) == 130
    err = capsys.readouterr().err
    assert f"stopped by SIGINT; the cells done so far are in {out}" in err
    assert ("rerun it without --force to continue (that keeps every done cell, those of "
            "before this run among them), or with --force to compute every cell again"
            in err) == force
    assert ("rerun the same command to continue" in err) != force


def test_a_tail_warning_names_the_command_that_referees_the_cell(tmp_path, capsys):
    # the evaluation's "(evaluate --exact)" had reached the sweep's warning, a flag the sweep
    # has not: it names the evaluate command of the cell's own folder instead, which runs
    f = tmp_path / "tail.toml"
    f.write_text('[sweep]\nname = "tail"\n[axes]\nagent = ["tomax"]\nseed = [0]\n'
                 '[scenario]\nevaluation.flux = 3000.0\n'
                 '[evaluation]\nstarts = ["upwind"]\nflights = 10\n')
    out = tmp_path / "o"
    assert _sweep(f, "--jobs", "1", "--out", out) == 0
    err = capsys.readouterr().err
    (cid,) = [c.name for c in (out / "cells").iterdir()]
    command = (f"fluxpilot evaluate tomax --scenario {out / 'cells' / cid / 'scenario.toml'} "
               "--start upwind --exact")
    assert "3.1 prior sds above" in err and f"(`{command}`)" in err
    assert "(evaluate --exact)" not in err
    assert main(command.split()[1:] + ["--quiet", "--flights", "5"]) == 0
    assert "exact posterior" in capsys.readouterr().out


def test_the_referee_command_of_a_trained_cell_is_its_run_folder(tmp_path):
    from fluxpilot.cli.sweep import _exact_command

    class Cell:
        agent = "qlearning"

    assert _exact_command(tmp_path / "my cells" / "ab", Cell(), "downwind") == (
        f"fluxpilot evaluate '{tmp_path / 'my cells' / 'ab'}' --start downwind --exact")


def test_a_cell_whose_evaluation_overflowed_writes_strict_json_and_warns(tmp_path, capsys):
    # NaN had been written into results.json and cell.json (strict parsers, JavaScript's,
    # refuse them), and the cell was "done" without a word: --strict exited 0
    f = tmp_path / "nan.toml"
    f.write_text('[sweep]\nname = "nan"\ndesign = "one-at-a-time"\n[axes]\n'
                 'evaluation.flux = [250.0, 1e5, 1e7]\nagent = ["tomax"]\nseed = [0]\n'
                 '[evaluation]\nstarts = ["upwind"]\nflights = 10\n')
    out = tmp_path / "o"

    def strict(p):
        return json.loads(p.read_text(), parse_constant=lambda c: pytest.fail(f"{c} in {p}"))

    assert _sweep(f, "--jobs", "1", "--out", out, "--strict") == 3
    err = capsys.readouterr().err
    assert "warning: cell" in err and "evaluation.flux = 100000.0" in err
    assert "start upwind: ES-MDA's ensemble overflowed floating point" in err
    assert "RuntimeWarning" not in err        # numpy's own words had reached stderr too
    results = strict(out / "results.json")
    bad = next(c for c in results["cells"] if c["values"]["evaluation.flux"] == 1e5)
    assert bad["status"] == "done" and bad["summary"]["final_crps"]["mean"] is None
    for cell in (out / "cells").iterdir():
        strict(cell / "cell.json")
    rows = (out / "results.csv").read_text()
    assert ",inf," not in rows and ",nan," in rows     # 1e7 overflows to inf: nan, as read back
    # read back from their strict JSON the cells are done, not damaged, and the table the same
    assert _sweep(f, "--jobs", "1", "--out", out) == 0
    assert "3 done before, 0 computed" in capsys.readouterr().out
    assert (out / "results.csv").read_text() == rows
    # a cell written before the files were strict JSON (NaN in it, its hash over that form)
    # is done too, not computed again
    from fluxpilot.experiments.sweep import _record_sha256

    cell = out / "cells" / bad["cell"] / "cell.json"
    rec = json.loads(cell.read_text())
    rec["summary"]["final_crps"]["mean"] = float("nan")
    rec["record_sha256"] = _record_sha256(rec, strict=False)
    cell.write_text(json.dumps(rec, indent=2))
    assert "NaN" in cell.read_text()
    assert _sweep(f, "--jobs", "1", "--out", out) == 0
    assert "3 done before, 0 computed" in capsys.readouterr().out


def test_one_at_a_time_refuses_an_axis_the_base_draws_per_flight():
    # the survey base draws the stability (B, C, D) and the direction: its base cell had no
    # value on the axis, and results.json failed ("not JSON serialisable: Distribution")
    # after every cell had been computed
    for key, values, drawn in (("stability", ["A", "F"], '{choice = ["B", "C", "D"]}'),
                               ("wind_direction_deg", [350.0, 10.0],
                                "{uniform = [280.0, 360.0]}")):
        data = {"sweep": {"base": "survey", "design": "one-at-a-time"},
                "axes": {"weather": {key: values}, "agent": ["grid"]},
                "evaluation": {"starts": ["upwind"], "flights": 10}}
        with pytest.raises(ScenarioError, match=re.escape(f"drawn per flight ({drawn})")):
            sweep_from_mapping(data)
        data["sweep"]["design"] = "grid"          # every cell sets it: nothing drawn there
        assert len(sweep_from_mapping(data)) == 2


def test_a_sweep_warns_of_qlearning_cells_blind_to_their_worlds(tmp_path, capsys):
    # train warns of it; a sweep's training is the same and had said nothing, even --strict
    f = tmp_path / "s.toml"
    f.write_text('[sweep]\nname = "blind"\nbase = "survey"\n[axes]\nagent = ["qlearning", '
                 '"grid"]\nreward = ["crps-flux"]\n[agents.qlearning]\nepisodes = 1000\n'
                 '[evaluation]\nflights = 10\n')
    assert main(["sweep", str(f), "--out", str(tmp_path / "o"), "--dry-run", "--strict"]) == 3
    err = capsys.readouterr().err
    assert ("1 qlearning cell trains on worlds that draw each flight's weather and source, "
            "which a Q-table over (cell, time) does not see") in err
    f.write_text(f.read_text().replace('base = "survey"', 'base = "paper"').replace(
        "crps-flux", "kl"))
    assert main(["sweep", str(f), "--out", str(tmp_path / "o"), "--dry-run", "--strict"]) == 0



def test_a_cells_evaluation_steps_as_evaluate_does_and_only_changed_cells_change_ids(
        tmp_path):
    # the sweep had stepped every cell's flights 8192 at a time: a 300 x 300 survey cell
    # asked for 13.4 GiB where `evaluate` steps 11 flights at a time; the ids of cells at the
    # full batch (most) are the ids computed before
    from fluxpilot.agents import get_policy
    from fluxpilot.env.dynamics import SamplingDynamics
    from fluxpilot.experiments.budget import evaluation_batch
    from fluxpilot.experiments.evaluation import evaluate
    from fluxpilot.experiments.sweep import CellTask, _evaluation_rng, run_cell
    from fluxpilot.model.footprint import build_footprint

    starts = [("upwind", (0, 9))]
    assert cell_id(PAPER, "tomax", None, 0, starts) == "363d723cd98b50f2"    # as before
    sweep = sweep_from_mapping({"scenario": {"flight": {"observations": 3}},
                                "axes": {"assimilation": {"members": [100, 3000]},
                                         "agent": ["tomax"]},
                                "evaluation": {"starts": ["upwind"], "flights": 1500}})
    small, large = sweep.cells
    assert evaluation_batch(small.scenario) == 8192
    assert evaluation_batch(large.scenario) == 2**22 // 3000 < 1500
    (tmp_path / "cells").mkdir()
    rec = run_cell(CellTask(large, str(tmp_path / "cells")))["record"]
    s = large.scenario
    direct = evaluate(get_policy("tomax", s, build_footprint(s)),
                      SamplingDynamics(s, reward=None), (0, 9), flights=1500,
                      rng=_evaluation_rng(0, (0, 9)), batch=evaluation_batch(s))
    got = rec["evaluation"]["starts"]["upwind"]["final_crps"]["mean"]
    assert got == direct.crps_summary["mean"]


def _many_cells(design: str, agents: str, seeds: int, speeds: int, more: str = "",
                per_m_s: int = 10) -> str:
    """A sweep file of ``seeds`` seeds and ``speeds`` wind speeds from 1.0 m/s by
    1 / ``per_m_s``."""
    values = ", ".join(f"{v / per_m_s}" for v in range(per_m_s, per_m_s + speeds))
    return (f'[sweep]\ndesign = "{design}"\n[axes]\nagent = [{agents}]\n'
            f'seed = [{", ".join(map(str, range(seeds)))}]\n[axes.weather]\n'
            f"wind_speed_m_s = [{values}]\n{more}\n")


@pytest.mark.parametrize("text, said", [
    # the same cell twice had been two strata: the sem 0.105 where one start gives 0.148
    ('[axes]\nagent = ["tomax"]\n[evaluation]\nflights = 20\nstarts = ["upwind", "0,9"]\n',
     'line 5: evaluation.starts = ["upwind", "0,9"] is not allowed: '
     "'upwind' and '0,9' are "
     "the same cell (0, 9): its flights would count twice"),
    # a start the base does not have: a KeyError traceback
    ('[axes]\nagent = ["tomax"]\nstarts.upwnid = [[0, 9], [0, 8]]\n',
     "line 3: axes.starts.upwnid = [[0, 9], [0, 8]] is not allowed: an axis moves one of the "
     "base's starts (upwind, crosswind, downwind)"),
    # trainings that cannot fit: the run had made its folder, then failed the cell
    ('[axes]\nagent = ["qlearning"]\n[agents.qlearning]\nepisodes = 1000000000000\n',
     "training 1,000,000,000,000 episodes, 4,096 flights a batch would need about 14.6 TiB"),
    # a planner's tables, as evaluate refuses them: the cell had failed on numpy's
    # MemoryError, telling the user to rerun to retry
    ('[scenario]\ngrid.nx = 1000\ngrid.ny = 1000\nflight.observations = 10000\n'
     'source.x_m = 150\nsource.y_m = 850\n[axes]\nagent = ["optimal"]\n[evaluation]\n'
     'starts = ["0,0"]\nflights = 10\n',
     'line 8: axes.agent = "optimal" is not allowed: in the base point: policy optimal on a '
     "1000 x 1000 grid with 10000 observations per flight would need about 745.1 GiB"),
    # no cap: a ~64,000-cell grid spent 34 s and 730 MB validating before it was refused
    (_many_cells("grid", '"tomax", "grid"', 40, 50, 'stability = ["A", "B", "C", "D", "E", "F"]'),
     "s.toml: the axes give 24,000 cells (300 scenario points from weather.wind_speed_m_s "
     "(50) x weather.stability (6), times 80 agent, reward and seed cells each); a sweep has at "
     "most 20,000"),
    # one-at-a-time: 100 speeds, one of them the base's, x 201 seeds; the base's speed is the
    # base point again (20,100 cells, not 20,301)
    (_many_cells("one-at-a-time", '"grid"', 201, 100),
     "s.toml: the axes give at least 20,100 cells (100 scenario points from the base point and "
     "weather.wind_speed_m_s (100), times 201 agent, reward and seed cells each)"),
    # one at a time, refused before its points are built (at least 1 + 24,999 of them)
    (_many_cells("one-at-a-time", '"grid"', 1, 25000, per_m_s=1000),
     "s.toml: the axes give at least 25,000 cells (25,000 scenario points from the base "
     "point and weather.wind_speed_m_s (25000), times 1 agent"),
    # a BOM had cost the line
    ('\ufeff[sweep]\nname = "t"\ndesign = "grd"\n[axes]\nagent = ["tomax"]\n',
     'line 3: sweep.design = "grd" is not allowed'),
])
def test_a_sweep_file_is_refused_in_one_line_naming_its_line(text, said, tmp_path, capsys):
    f = tmp_path / "s.toml"
    f.write_text(text, encoding="utf-8")
    assert main(["sweep", str(f), "--dry-run", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert said in err and err.count("\n") == 1, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.toml"]


def test_a_dry_run_refuses_the_folders_the_run_would_and_names_a_bad_default_name(tmp_path,
                                                                                   capsys):
    f = tmp_path / "ok.toml"
    f.write_text('[axes]\nagent = ["tomax"]\n[evaluation]\nflights = 20\n')
    (tmp_path / "afile").write_text("x")
    (tmp_path / "dangling").symlink_to(tmp_path / "nowhere")
    for out, said in ((tmp_path / "afile" / "sub", "afile is not a folder"),
                      (tmp_path / "dangling", "exists and is not a folder (a link to nothing)")):
        assert main(["sweep", str(f), "--dry-run", "--out", str(out)]) == 2
        assert said in capsys.readouterr().err
    bad = tmp_path / "_x.toml"          # its default name begins with "_"
    bad.write_text(f.read_text())
    assert main(["sweep", str(bad), "--dry-run", "--out", str(tmp_path / "o")]) == 2
    assert ("the file's name gives the sweep's default name '_x', which is not one"
            in capsys.readouterr().err)


def test_a_reward_axis_no_cell_reads_and_a_nan_epsilon_are_named(tmp_path, capsys):
    # rewards beside planners only were accepted and ignored; a nan epsilon_start had been
    # blamed on epsilon_decay, which the file never set
    f = tmp_path / "s.toml"
    for text, said in (('[axes]\nagent = ["tomax"]\nreward = ["crps", "kl"]\n',
                        'axes.reward = ["crps", "kl"] is not allowed: is read by no cell'),
                       ('[axes]\nagent = ["qlearning"]\n[agents.qlearning]\nepisodes = 10\n'
                        'epsilon_start = nan\n', "epsilon_start nan")):
        f.write_text(text)
        assert main(["sweep", str(f), "--dry-run", "--out", str(tmp_path / "o")]) == 2
        err = capsys.readouterr().err
        assert said in err and "epsilon_decay" not in err, err


def test_a_sweep_from_a_script_piped_on_stdin_is_refused_before_it_starts(tmp_path):
    # the workers import the main script again: from `python -` every cell had failed as
    # "the worker process died (killed, out of memory or crashed)"
    sweep = tmp_path / "sw.toml"
    sweep.write_text('[sweep]\nname = "t"\n[axes]\nagent = ["tomax"]\n'
                     '[evaluation]\nflights = 10\nstarts = ["upwind"]\n')
    script = ("from fluxpilot.experiments.sweep import load_sweep, run_sweep\n"
              "from fluxpilot.errors import FluxpilotError\n"
              "try:\n"
              f"    run_sweep(load_sweep({str(sweep)!r}), {str(tmp_path / 'out')!r}, jobs=1)\n"
              "except FluxpilotError as exc:\n"
              "    print('refused:', exc)\n")
    done = subprocess.run([sys.executable, "-"], input=script, capture_output=True, text=True,
                          timeout=120)
    assert "refused: the sweep's worker processes import the main script again, <stdin>" \
        in done.stdout, done.stdout + done.stderr
    assert not (tmp_path / "out").exists()


def test_a_sweep_at_a_scripts_top_level_is_named_in_the_workers_that_import_it(tmp_path):
    # each worker, importing the script again, started the sweep again and met the first
    # one's lock ("another fluxpilot process is writing this folder"), unexplained
    (tmp_path / "sw.toml").write_text('[sweep]\nname = "t"\n[axes]\nagent = ["tomax"]\n'
                                      '[evaluation]\nflights = 10\nstarts = ["upwind"]\n')
    (tmp_path / "script.py").write_text(
        "from fluxpilot.cli.main import main\n"
        "rc = main(['sweep', 'sw.toml', '--jobs', '1', '--out', 'out', '--quiet'])\n"
        "print('rc', rc)\n")
    done = subprocess.run([sys.executable, "script.py"], cwd=tmp_path, capture_output=True,
                          text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert ("a sweep's worker process, importing the main script again, reached this sweep at "
            "the script's top level: start the sweep under `if __name__ == \"__main__\":`"
            in done.stderr), done.stderr
    assert "another fluxpilot process" not in done.stderr
    assert done.stdout.splitlines()[-1] == "rc 0"     # the worker went on, and the cell ran


def test_the_engine_line_counts_in_words():
    # "1 workers, 1 threads"
    from fluxpilot.cli.sweep import _engine_text

    assert _engine_text({"kind": "dask", "address": "tcp://h:8786", "workers": 1,
                         "threads": 1}) == "Dask at tcp://h:8786 (1 worker, 1 thread)"
    assert _engine_text({"kind": "dask", "address": "s.json", "workers": 3, "threads": 6}
                        ) == "Dask at s.json (3 workers, 6 threads)"
    assert _engine_text({"kind": "local", "jobs": 1}) == "1 local process"


def test_a_port_that_is_no_dask_scheduler_is_refused_not_waited_on(dask_cluster):
    # distributed's Client bounds the TCP connect only: a port that accepted and never
    # answered (a silent listener), or answered as a web server (the dashboard's port), had
    # left `sweep --dask` waiting for ever without a word; a worker's address had been
    # refused with a dask-internal TypeError
    import socket
    import threading

    from distributed import Client

    from fluxpilot.errors import FluxpilotError
    from fluxpilot.experiments.engines import DaskEngine

    silent = socket.create_server(("127.0.0.1", 0))
    web = socket.create_server(("127.0.0.1", 0))

    def answer_as_a_web_server():
        conn, _ = web.accept()
        conn.recv(4096)
        conn.sendall(b"HTTP/1.0 400 Bad Request\r\n\r\n")
        conn.close()

    threading.Thread(target=answer_as_a_web_server, daemon=True).start()
    with Client(scheduler_file=str(dask_cluster), timeout=30) as client:
        worker = min(client.scheduler_info()["workers"])
    said = {}
    try:
        for name, address in (("silent", f"tcp://127.0.0.1:{silent.getsockname()[1]}"),
                              ("web", f"tcp://127.0.0.1:{web.getsockname()[1]}"),
                              ("worker", worker)):
            raised = []

            def connect():
                try:
                    DaskEngine(address, timeout_s=1.0).connect()
                except FluxpilotError as exc:
                    raised.append(str(exc))

            # in a thread: a connect that waits for ever fails the test, not the suite
            waiting = threading.Thread(target=connect, daemon=True)
            waiting.start()
            waiting.join(6.0)
            assert not waiting.is_alive() and len(raised) == 1, (name, raised)
            said[name] = raised[0]
    finally:
        silent.close()
        web.close()
    assert said["silent"].endswith("nothing answered as a Dask scheduler within 2 s (is it "
                                   "the scheduler's port, 8786 by default, not its "
                                   "dashboard's?)"), said
    assert "something other than a Dask scheduler answered" in said["web"] and said[
        "web"].endswith("not its dashboard's?"), said
    assert said["worker"] == (f"--dask {worker}: no Dask scheduler at {worker}: a Dask worker "
                              "answered: give the scheduler's address (its scheduler file, or "
                              "the address `dask scheduler` prints)"), said
    # under require_encryption distributed refuses a tcp:// address before it connects, in
    # its own words: the probe had read that as "something other than a Dask scheduler"
    import dask

    from fluxpilot.experiments.engines import _probe_scheduler

    with dask.config.set({"distributed.comm.require-encryption": True}):
        assert _probe_scheduler(worker, 1.0) is None
    engine = DaskEngine(str(dask_cluster), timeout_s=5.0)      # the scheduler itself: welcome
    try:
        engine.connect()
        assert engine.describe()["workers"] == 2
    finally:
        engine.close()


def test_the_dask_engine_lets_go_of_each_finished_task(dask_cluster):
    # finished futures were held until the sweep ended: a worker lost later took their
    # results with it, and the scheduler computed those cells again, writing them after
    # the sweep had exited
    import operator

    from fluxpilot.experiments.engines import DaskEngine

    engine = DaskEngine(str(dask_cluster))
    try:
        engine.connect()
        engine.start()
        run = engine.run(operator.neg, [1, 2, 3])
        first = next(done for done in run if done is not None)
        assert first.result == -first.task
        deadline = time.monotonic() + 10
        while len(engine.client.futures) > 2 and time.monotonic() < deadline:
            time.sleep(0.1)
        assert len(engine.client.futures) <= 2
        rest = [done for done in run if done is not None]
        assert sorted(d.result for d in [first, *rest]) == [-3, -2, -1]
    finally:
        engine.close()


def test_a_dask_worker_is_checked_with_every_task_not_only_at_the_start(dask_cluster,
                                                                         tmp_path):
    # a worker that joined after the sweep checked the cluster (an adaptive one) computed
    # cells with another fluxpilot without a word: the check now runs with each task
    import operator

    from fluxpilot.experiments.engines import DaskEngine
    from fluxpilot.experiments.sweep import _worker_check

    engine = DaskEngine(str(dask_cluster))
    try:
        engine.connect()
        engine.start()                       # no check yet: as a worker that joined later
        engine.check, engine.check_args = _worker_check, (str(tmp_path), "9.9.9")
        done = [d for d in engine.run(operator.neg, [1, 2]) if d is not None]
        assert len(done) == 2 and all(d.error is not None for d in done)
        assert all(re.search(r"worker tcp://127\.0\.0\.1:\d+: runs fluxpilot \S+, the sweep "
                             r"9\.9\.9", str(d.error)) for d in done), [str(d.error) for d in done]
    finally:
        engine.close()


def test_a_failed_cells_error_is_kept_whole_in_the_tables(tiny):
    # cut at 300 characters, a PrecisionError had lost its remedy mid-sentence, unmarked
    from fluxpilot.experiments.sweep import table_rows

    sweep = load_sweep(tiny)
    cid = sweep.cells[0].id
    long = "PrecisionError: " + "the noise sd is too small " * 20 + "give the realistic noise"
    row = next(r for r in table_rows(sweep, {}, {cid: {"error": long}}) if r["cell"] == cid)
    assert row["error"] == long and len(long) > 300
    longer = "x" * 3000
    row = next(r for r in table_rows(sweep, {}, {cid: {"error": longer}}) if r["cell"] == cid)
    assert len(row["error"]) == 2000 and row["error"].endswith("...")


def test_a_sweep_base_named_like_a_builtin_beside_a_file_of_that_name_is_refused(tmp_path):
    # --scenario refuses it; the sweep's base had taken the built-in without a word
    from fluxpilot.experiments.sweep import load_sweep

    (tmp_path / "paper").write_text('name = "mine"\n')
    f = tmp_path / "s.toml"
    f.write_text('[sweep]\nbase = "paper"\n[axes]\nreward = ["kl"]\n')
    with pytest.raises(ScenarioError, match="names both the built-in scenario paper and the "
                       "file"):
        load_sweep(f)


def test_a_sweep_warns_as_train_and_evaluate_of_its_cells_worlds(tmp_path, capsys):
    # evaluate --start upwind warns where the winds have no central direction, and train
    # of training fluxes far in the prior's tail; the sweep flew and trained such cells
    # without a word, and --strict exited 0
    base = tmp_path / "allround.toml"
    base.write_text('name = "allround"\n[source]\nlocation = "unknown"\ncandidates = "grid"\n'
                    '[weather]\nwind_direction_deg = { uniform = [0.0, 360.0] }\n'
                    'stability = ["B", "C", "D"]\n')
    f = tmp_path / "s.toml"
    f.write_text('[sweep]\nname = "allround"\nbase = "allround.toml"\n[axes]\n'
                 'weather.wind_speed_m_s = [3.0, 4.0]\nagent = ["tomax"]\n[evaluation]\n'
                 'starts = ["upwind", "0,0"]\nflights = 4\n')
    assert main(["sweep", str(f), "--out", str(tmp_path / "o"), "--dry-run", "--strict"]) == 3
    err = capsys.readouterr().err
    assert err.count("warning:") == 1 and (
        "2 cells (the first: tomax, weather.wind_speed_m_s = 3.0, seed 0): evaluation.starts "
        "'upwind': the scenario's wind directions have no central direction (mean resultant "
        "length 0.00), so upwind (4, 0) is placed for a wind from 180 degrees, which few "
        'flights draw; give the start as "X,Y"') in err
    f.write_text(f.read_text().replace('"upwind", ', '" upwind", '))   # read as upwind
    assert main(["sweep", str(f), "--out", str(tmp_path / "o"), "--dry-run", "--strict"]) == 3
    assert "so upwind (4, 0) is placed for a wind from 180" in capsys.readouterr().err
    f.write_text(f.read_text().replace('" upwind", ', ""))
    assert main(["sweep", str(f), "--out", str(tmp_path / "o"), "--dry-run", "--strict"]) == 0
    f.write_text('[sweep]\nname = "tail"\nbase = "paper"\n[scenario]\n'
                 'training.flux_min = 20000.0\ntraining.flux_max = 30000.0\n'
                 'evaluation.flux = 250.0\n[axes]\nagent = ["qlearning", "tomax"]\n'
                 'reward = ["crps"]\n[agents.qlearning]\nepisodes = 512\nbatch = 512\n')
    assert main(["sweep", str(f), "--out", str(tmp_path / "t"), "--dry-run", "--strict"]) == 3
    err = capsys.readouterr().err
    assert err.count("warning:") == 1 and (
        "cell (rl-crps, seed 0): training.flux_max = 30000 lies 5.2 prior sds above the prior "
        "median (100), where ES-MDA's linear updates fail") in err
    # a plume no flight can see, as train and evaluate warn of it: the sweep had scored the
    # prior at 1000 m without a word (once for the cells of that point, none for the other)
    f.write_text('[sweep]\nname = "high"\nbase = "paper"\n[axes]\nagent = ["grid", "tomax"]\n'
                 '"grid.altitude_m" = [10.0, 1000.0]\n')
    assert main(["sweep", str(f), "--out", str(tmp_path / "h"), "--dry-run", "--strict"]) == 3
    err = capsys.readouterr().err
    assert err.count("warning:") == 1 and (
        "2 cells (the first: grid, grid.altitude_m = 1000.0, seed 0): no flight can see the "
        "plume") in err


def test_a_fixed_paths_cells_say_where_its_flights_began(tmp_path, capsys):
    # grid flies from its own first cell (1, 1) whatever the start: its records had named
    # starts its flights never saw, and its columns per start looked like starts
    f = tmp_path / "s.toml"
    f.write_text('[sweep]\nname = "fixed"\nbase = "paper"\n[axes]\nagent = ["grid", "tomax"]\n'
                 '[evaluation]\nstarts = ["upwind", "downwind"]\nflights = 20\n')
    assert _sweep(f, "--out", tmp_path / "o", "--jobs", 1) == 0
    cells = json.loads((tmp_path / "o" / "results.json").read_text())["cells"]
    starts = {c["agent"]: c["evaluation"]["starts"] for c in cells}
    assert [s["start_cell"] for s in starts["grid"].values()] == [[1, 1], [1, 1]]
    assert [s["start_cell"] for s in starts["tomax"].values()] == [
        s["start"] for s in starts["tomax"].values()]
    err = capsys.readouterr().err
    assert err.count("note: ") == 1 and (
        "note: grid flies a fixed path from its own first cell (1, 1) whatever the start: its "
        "columns for downwind, upwind are flights of that one path under other draws "
        "(start_cell in results.json)") in err


def test_a_base_scenario_of_two_sources_is_blamed_not_the_first_cells_values(tmp_path,
                                                                             capsys):
    (tmp_path / "two.toml").write_text('name = "twohot"\n[source]\nlocation = "unknown"\n'
                                       'candidates = "grid"\ncount = 2\n')
    f = tmp_path / "s.toml"
    f.write_text('[sweep]\nname = "two"\nbase = "two.toml"\n[axes]\n'
                 'weather.wind_speed_m_s = [2.0, 3.0]\nagent = ["tomax"]\n')
    assert _sweep(f, "--out", tmp_path / "o", "--dry-run") == 2
    err = capsys.readouterr().err
    assert f"the base scenario {tmp_path / 'two.toml'}: " in err and "2.0" not in err
    # an axis of its own is blamed with its values, as before
    f.write_text(f.read_text().replace("weather.wind_speed_m_s = [2.0, 3.0]",
                                       "source.count = [1, 2]").replace("count = 2\n", ""))
    (tmp_path / "two.toml").write_text((tmp_path / "two.toml").read_text().replace(
        "count = 2\n", ""))
    assert _sweep(f, "--out", tmp_path / "o", "--dry-run") == 2
    assert "the cell with source.count = 2: " in capsys.readouterr().err
