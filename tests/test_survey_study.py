"""The survey study (``fluxpilot reproduce --study survey``) on a budget a test can afford:
every promised file, the targets computed from the table, the same numbers from the same
seed, and a rerun that keeps the finished trainings."""

import csv
import json
from dataclasses import replace

import numpy as np
import pytest

pytest.importorskip("torch")

from fluxpilot.config.scenario import SURVEY  # noqa: E402
from fluxpilot.config.toml import load_scenario  # noqa: E402
from fluxpilot.files import OutputExistsError  # noqa: E402

from fluxpilot.experiments.survey_study import (START_ORDER, StudySettings,  # noqa: E402
                                                _dqn, _ppo, run_study)


def _tiny(seed: int = 0) -> StudySettings:
    return StudySettings(ppo=replace(_ppo(512, 256), flights=256, hidden=(16,)),
                         dqn=replace(_dqn(), episodes=512, flights=256, learning_starts=256,
                                     hidden=(16,)),
                         generalisation=replace(_ppo(256, 256), flights=256, hidden=(16,)),
                         planners=("infotaxis", "infotaxis-path", "grid"), flights=24, curve_flights=8,
                         generalisation_flights=12, examples=1, seed=seed)


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    out = tmp_path_factory.mktemp("study") / "s"
    return out, run_study(out, settings=_tiny(), show_progress=False)


def test_the_study_writes_its_report_table_and_figures(study):
    out, data = study
    for name in ("report.md", "table.csv", "results.json", "learning_curves.png",
                 "example_worlds.png", *(f"metrics_{s}.png" for s in START_ORDER)):
        assert (out / name).exists(), name
    # the folder holds the scenario it studied, fully resolved
    assert load_scenario(out / "scenario.toml") == SURVEY
    for png in out.glob("*.png"):
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", png
    for run in ("ppo", "dqn", "ppo-280-320"):
        info = json.loads((out / "runs" / run / "run.json").read_text())
        assert info["status"] == "complete" and info["versions"]["torch_threads"] == 1
    rows = data["rows"]
    # 5 policies on the whole scenario, 4 generalisation rows; each from 3 starts
    assert len(rows) == (5 + 4) * 3
    assert {r["policy"] for r in rows if r["range"] == "all"} == {
        "ppo", "dqn", "infotaxis", "infotaxis-path", "grid"}
    with open(out / "table.csv", newline="") as fh:
        assert len(list(csv.DictReader(fh))) == len(rows)
    for r in rows:
        assert np.isfinite(r["final_crps"]["mean"]) and 0 <= r["p_true_cell"]["mean"] <= 1
    assert json.loads((out / "results.json").read_text())["rows"] == json.loads(
        json.dumps(rows))
    report = (out / "report.md").read_text()
    assert "infotaxis" in report and "![" in report and "total wall time" in report
    assert "| CRPS / infotaxis-path |" in report
    # the curves' last points are not the table's (a subset of the flights): said in the
    # report, not only in the figures' titles
    assert "means over the first 8 of each row's 24 flights" in report
    # the generalisation loss says when it mixes in a smaller training budget
    assert "includes the smaller budget (256 training episodes against 512)" in report
    # a quick study says what its budgets are against the full one's (it had said "a small
    # budget" only, above a targets table of "no"s)
    assert ("PPO trained 512 episodes (the full study 400,000), DQN 512 (150,000), 24 "
            "flights per row (5,000): the neural policies, and the targets' verdicts, are not "
            "representative.") in report


def test_the_targets_follow_from_the_rows(study):
    _, data = study
    tg = data["targets"]
    best = tg["best_neural"]
    assert best in ("ppo", "dqn")
    for s in START_ORDER:
        a = next(r for r in data["rows"] if (r["policy"], r["range"], r["start"]) ==
                 (best, "all", s))
        b = next(r for r in data["rows"] if (r["policy"], r["range"], r["start"]) ==
                 ("infotaxis", "all", s))
        t = tg["starts"][s]
        assert t["crps_ratio"] == pytest.approx(a["final_crps"]["mean"] /
                                                b["final_crps"]["mean"])
        assert t["crps_target_met"] == (t["crps_ratio"] <= 0.9)
        c = next(r for r in data["rows"] if (r["policy"], r["range"], r["start"]) ==
                 ("infotaxis-path", "all", s))
        assert t["crps_ratio_infotaxis_path"] == pytest.approx(a["final_crps"]["mean"] /
                                                               c["final_crps"]["mean"])
    assert set(tg["generalisation"]) == set(START_ORDER)


def test_the_same_seed_gives_the_same_study_and_a_rerun_keeps_the_trainings(study, tmp_path):
    out, data = study
    again = run_study(tmp_path / "s", settings=_tiny(), show_progress=False)
    assert again["rows"] == data["rows"]
    # a study stopped before its report continues: the finished trainings are kept
    weights = tmp_path / "s" / "runs" / "ppo" / "weights.npz"
    mtime = weights.stat().st_mtime_ns
    (tmp_path / "s" / "report.md").unlink()
    third = run_study(tmp_path / "s", settings=_tiny(), show_progress=False)
    assert third["rows"] == data["rows"]
    assert weights.stat().st_mtime_ns == mtime
    # and says so: its report had given the kept trainings 0 s each
    assert [t["reused"] for t in third["training"].values()] == [True] * len(third["training"])
    assert not any(t["reused"] for t in again["training"].values())
    first = (tmp_path / "s" / "report.md").read_text().splitlines()[2]
    assert "training ppo kept from an earlier run" in first and "ppo 0 s" not in first
    # a finished study is not overwritten without --force
    with pytest.raises(OutputExistsError, match="--force"):
        run_study(tmp_path / "s", settings=_tiny(), show_progress=False)


def test_an_out_named_reproduction_is_taken_as_given(tmp_path, monkeypatch, capsys):
    # --out reproduction (the paper study's default) was swapped for survey-study
    from fluxpilot.cli.main import main

    monkeypatch.chdir(tmp_path)
    (tmp_path / "reproduction").write_text("a file where the report folder would go")
    assert main(["reproduce", "--study", "survey", "--out", "reproduction", "--quick"]) == 2
    assert "reproduction: exists and is not a folder" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["reproduction"]


@pytest.mark.parametrize("direction, arc", [({"normal": [320.0, 10.0]}, [0.0, 360.0]),
                                            ({"uniform": [350.0, 370.0]}, [350.0, 370.0]),
                                            ({"choice": [300.0, 330.0, 350.0]}, [300.0, 350.0]),
                                            ({"choice": [350.0, 10.0, 5.0]}, [350.0, 370.0])])
def test_a_study_of_any_declared_wind_draws_its_example_worlds_and_labels_its_range(direction,
                                                                                     arc):
    # the example worlds took every direction as a uniform's [lo, hi]: a normal raised "high -
    # low < 0" after the whole study had run, a range across north drew 368 degrees
    from fluxpilot.experiments.survey_study import _example_worlds, _range_of, _world_words

    sc = SURVEY.replace(weather=replace(SURVEY.weather, wind_direction_deg=direction,
                                        wind_speed_m_s={"uniform": [2.0, 6.0]}))
    worlds = _example_worlds({}, sc, StudySettings(examples=6, dqn=None, generalisation=None))
    d = np.array([w["wind_direction_deg"] for w in worlds])
    assert len(worlds) == 6 and np.all((d >= 0) & (d < 360))
    if "choice" in direction:
        assert set(d) <= set(direction["choice"])
    assert _range_of(sc) == arc
    words = _world_words(sc)
    assert "the wind speed and stability B-D drawn for every flight" in words
    assert words.startswith("the source at an unknown cell of the 10 x 10 grid (uniform prior)")
    fixed = SURVEY.replace(weather=replace(SURVEY.weather, wind_direction_deg=direction,
                                           stability="C"))
    assert _world_words(fixed).endswith(" drawn for every flight, stability C")
    assert _world_words(SURVEY) == ("the source at an unknown cell of the 10 x 10 grid (uniform "
                                    "prior), the wind from 280-360 degrees and stability B-D "
                                    "drawn for every flight")
