"""`fluxpilot train`, `policy`, `evaluate` and `reproduce` on the command line."""

import json
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from fluxpilot.cli.main import main
from fluxpilot.files import load_npz
from fluxpilot.experiments.runs import load_run

SMALL = ["--episodes", "3000", "--batch", "500", "--epsilon-decay", "0.999", "--quiet"]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "kl"
    assert main(["train", "--reward", "kl", "--out", str(out), *SMALL]) == 0
    return out


def test_a_run_given_another_scenario_is_told_which_key_differs(run_dir, tmp_path, capsys):
    # both files named "paper": the message had read as 'paper' differing from 'paper'
    assert main(["scenario"]) == 0
    text = capsys.readouterr().out.replace("observations = 16", "observations = 32")
    f = tmp_path / "ob32.toml"
    f.write_text(text)
    assert main(["evaluate", str(run_dir), "--start", "upwind", "--flights", "5",
                 "--scenario", str(f)]) == 2
    err = capsys.readouterr().err
    assert "(flight.observations: 16 in the run, 32 given)" in err, err


def test_train_writes_a_complete_run_folder(run_dir):
    names = sorted(p.name for p in run_dir.iterdir())
    assert names == ["learning_curve.npz", "q_table.npz", "run.json", "scenario.toml"]
    info = json.loads((run_dir / "run.json").read_text())
    assert info["status"] == "complete" and info["reward"] == "kl" and info["batch"] == 500
    assert info["episodes"] == info["episodes_done"] == 3000
    assert info["epsilon"]["decay"] == 0.999 and info["seed"] == 0
    assert info["episodes_per_s"] > 0 and info["wall_time_s"] > 0 and info["peak_rss_mb"] > 0
    assert {"numpy", "numba", "gymnasium", "fluxpilot", "python"} <= set(info["versions"])
    assert info["versions"]["numba_threads"] >= 1     # the timings depend on it
    curve = load_npz(run_dir / "learning_curve.npz")["returns"]
    assert curve.shape == (3000,) and curve.dtype == np.float64
    run = load_run(run_dir)
    assert run.arrays["q"].shape == (10, 10, 16, 5)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="Linux resets the peak")
def test_a_trainings_peak_memory_is_its_own_not_the_processs(tmp_path):
    # a study trains several in one process: each had recorded the highest of all before it
    import resource

    np.ones(60_000_000).sum()          # 458 MiB resident, then freed
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    assert main(["train", "--reward", "kl", "--out", str(tmp_path / "r"), *SMALL]) == 0
    info = json.loads((tmp_path / "r" / "run.json").read_text())
    assert 0 < info["peak_rss_mb"] < before - 300


def test_train_refuses_to_overwrite(run_dir, capsys):
    before = (run_dir / "q_table.npz").read_bytes()
    assert main(["train", "--reward", "kl", "--out", str(run_dir), *SMALL]) == 2
    assert "--force" in capsys.readouterr().err
    assert (run_dir / "q_table.npz").read_bytes() == before


def test_force_never_replaces_the_commands_own_input(tmp_path, capsys):
    # a hand-written scenario kept in the run folder as scenario.toml (or a sweep file as
    # sweep.toml) was replaced by the resolved copy under --force, comments and all
    site = tmp_path / "site"
    site.mkdir()
    mine = site / "scenario.toml"
    mine.write_text("# my notes\n[weather]\nwind_speed_m_s = 5.0\n")
    assert main(["train", "--reward", "kl", "--scenario", str(mine), "--out", str(site),
                 "--force", *SMALL]) == 2
    assert "is this command's input" in capsys.readouterr().err
    assert mine.read_text().startswith("# my notes") and sorted(site.iterdir()) == [mine]
    sweep = tmp_path / "sw" / "sweep.toml"
    sweep.parent.mkdir()
    from fluxpilot.experiments.sweep import EXAMPLE_SWEEP
    sweep.write_text("# mine\n" + EXAMPLE_SWEEP)
    assert main(["sweep", str(sweep), "--out", str(sweep.parent), "--force"]) == 2
    assert "is this command's input" in capsys.readouterr().err
    assert sweep.read_text().startswith("# mine")
    # without --force, it had been taken for the start of a training and replaced (exit 0),
    # whether it was the input or not
    for given in (["--scenario", str(mine)], []):
        assert main(["train", "--reward", "kl", *given, "--out", str(site), *SMALL]) == 2
        err = capsys.readouterr().err
        assert "folder holds files that are not a run's (scenario.toml)" in err, err
        assert mine.read_text().startswith("# my notes") and sorted(site.iterdir()) == [mine]


def test_a_refused_resume_leaves_no_folders(tmp_path, capsys):
    # the lock removed the run folder it had made, not the parents it had made with it
    for agent in ("qlearning", "ppo"):
        assert main(["train", "--agent", agent, "--resume", "--out",
                     str(tmp_path / "a" / "b" / "c")]) == 2
        assert "nothing to resume" in capsys.readouterr().err
        assert list(tmp_path.iterdir()) == []
    assert main(["train", "--reward", "kl", "--out", ""]) == 2
    assert "--out is given an empty value ('')" in capsys.readouterr().err


def test_one_episode_is_counted_in_the_singular_at_its_rate(tmp_path, capsys):
    # "1 episodes in 0:02 (0 episodes/s, measured)"
    assert main(["train", "--reward", "kl", "--episodes", "1", "--batch", "1", "--quiet",
                 "--out", str(tmp_path / "run")]) == 0
    from fluxpilot.experiments.progress import format_rate

    said = re.search(r"'kl': 1 episode in \S+ \((\S+) episodes/s, measured\)",
                     capsys.readouterr().out)
    kept = json.loads((tmp_path / "run" / "run.json").read_text())["episodes_per_s"]
    assert said and kept > 0 and said.group(1) == format_rate(kept), said
    # an empty folder holds nothing to name
    (tmp_path / "empty").mkdir()
    assert main(["train", "--resume", "--out", str(tmp_path / "empty")]) == 2
    assert "nothing to resume: it needs a run's scenario.toml and a readable run.json or " \
        "checkpoint.npz; run the same command" in capsys.readouterr().err
    for k in range(3):
        (tmp_path / "empty" / f"note{k}.txt").write_text("mine")
    assert main(["train", "--resume", "--out", str(tmp_path / "empty")]) == 2
    assert "holds only files that are not a run's: note0.txt, note1.txt, note2.txt; run" \
        in capsys.readouterr().err


def test_a_complete_run_is_not_offered_a_resume(tmp_path, capsys):
    # --resume on it says "already complete; nothing to resume"
    out = str(tmp_path / "run")
    flags = ["--reward", "kl", "--episodes", "500", "--batch", "250", "--out", out, "--quiet"]
    assert main(["train", *flags, "--json"]) == 0
    info = json.loads(capsys.readouterr().out)     # the same keys as a neural agent's
    assert info["agent"] == "qlearning" and info["trained"] is True
    assert main(["train", "--resume", "--out", out, "--json"]) == 0
    # the complete folder's answer: the same keys, from its run.json (it had held five)
    assert json.loads(capsys.readouterr().out) == {**info, "trained": False}
    assert main(["train", *flags]) == 2
    err = capsys.readouterr().err
    assert "holds a complete run; pass --force to overwrite it" in err and "--resume" not in err
    (tmp_path / "run" / "notes.txt").write_text("field notes")     # and beside other files
    assert main(["train", *flags]) == 2
    err = capsys.readouterr().err
    assert "holds a complete run; pass --force to overwrite it (the files that are not the " \
        "run's are kept)" in err and "--resume" not in err
    # a table that no longer loads is not "already complete" (exit 0; policy refused it)
    table = tmp_path / "run" / "q_table.npz"
    table.write_bytes(table.read_bytes()[:100])
    assert main(["train", "--resume", "--out", out]) == 2
    err = capsys.readouterr().err
    assert "q_table.npz" in err and "its outputs do not load; it was trained by `fluxpilot " \
        f"train --reward kl --episodes 500 --batch 250 --out {out} --quiet --json`, which with " \
        "--force, and without --resume, trains it again)" in err, err


@pytest.mark.parametrize("agent", ["qlearning", "ppo"])
def test_a_finished_table_beside_a_lost_run_json_is_not_overwritten_without_force(
        agent, tmp_path, capsys):
    # a truncated or deleted run.json had let a plain train replace the trained table or
    # weights, with another seed or reward, as "an unfinished training"
    out = tmp_path / "run"
    flags = ["--agent", agent, "--reward", "kl", "--episodes", "512", "--out", str(out),
             "--quiet"] + (["--batch", "256"] if agent == "qlearning" else [])
    assert main(["train", *flags]) == 0
    table = "q_table.npz" if agent == "qlearning" else "weights.npz"
    trained = (out / table).read_bytes()
    for damage in ("truncate", "delete"):
        if damage == "truncate":
            text = (out / "run.json").read_text()
            (out / "run.json").write_text(text[:len(text) // 2])
        else:
            (out / "run.json").unlink()
        capsys.readouterr()
        assert main(["train", *flags, "--seed", "7"]) == 2
        err = capsys.readouterr().err
        assert f"holds a training's {table}, and " in err and "pass --force" in err, err
        assert ("is unreadable" if damage == "truncate" else "it has no run.json") in err
        assert (out / table).read_bytes() == trained
    assert main(["train", *flags, "--seed", "7", "--force"]) == 0
    assert (out / table).read_bytes() != trained
    # a run.json whose status fluxpilot does not write is said so (not "no run.json")
    info = json.loads((out / "run.json").read_text())
    (out / "run.json").write_text(json.dumps({**info, "status": "paused"}))
    capsys.readouterr()
    assert main(["train", *flags]) == 2
    assert "its run.json's status 'paused' is none fluxpilot writes" in capsys.readouterr().err


def test_a_resume_without_its_scenario_says_what_it_needs_and_what_is_there(tmp_path,
                                                                            capsys):
    # it had said "no run.json, scenario.toml or checkpoint.npz" beside the run.json
    out = tmp_path / "run"
    assert main(["train", "--reward", "kl", "--episodes", "500", "--batch", "250", "--out",
                 str(out), "--quiet"]) == 0
    (out / "scenario.toml").unlink()
    (out / "q_table.npz").unlink()
    capsys.readouterr()
    assert main(["train", "--resume", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "nothing to resume: it needs a run's scenario.toml and a readable run.json or " \
        "checkpoint.npz, and it holds a training without its q_table.npz" in err, err


def test_a_folder_of_other_files_is_not_offered_a_resume(tmp_path, capsys):
    (tmp_path / "notes.txt").write_text("field notes")
    assert main(["train", "--reward", "kl", "--episodes", "100", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "holds files that are not a run's (notes.txt)" in err and "--resume" not in err
    # --resume had called it "the start of a training, no run.json yet (no checkpoint)"
    for agent in ("qlearning", "ppo"):
        assert main(["train", "--agent", agent, "--resume", "--out", str(tmp_path)]) == 2
        assert f"{tmp_path}: nothing to resume: it needs a run's scenario.toml and a readable " \
            "run.json or checkpoint.npz, and it holds only files that are not a run's: " \
            "notes.txt; run the same command without --resume" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt"]


@pytest.mark.parametrize("argv, said", [
    (["field", "--plot", ""], "--plot is given an empty value"),    # exit 0, no figure
    (["field", "--plot="], "--plot is given an empty value"),
    (["plan", "tomax", "--start", "upwind", "--out", " "], "--out is given an empty value"),
    (["train", "--agent", "ppo", "--reward", "kl", "--encoder", ""], "--encoder is given"),
    (["policy", "", "--start", "upwind"], "an argument is empty"),   # ".: not a run folder"
    (["infer", ""], "an argument is empty"),
    # a flag, a value or -- before an empty positional is not blamed for it
    (["infer", "--strict", ""], "an argument is empty"),
    (["infer", "--rotation-deg", "-30", ""], "an argument is empty"),
    (["infer", "--strict", "--", ""], "an argument is empty"),
    (["field", "--pl", ""], "--pl is given an empty value")])
def test_an_empty_value_is_refused_by_name(argv, said, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert said in err and len(err.splitlines()) == 1
    assert list(tmp_path.iterdir()) == []


def test_resuming_a_complete_run_with_other_settings_is_refused(run_dir, capsys):
    # it said "already complete" (exit 0) and ignored a reward or episodes that differ
    before = sorted(p.name for p in run_dir.iterdir())
    assert main(["train", "--resume", "--out", str(run_dir), "--quiet"]) == 0
    assert "already complete" in capsys.readouterr().out
    assert main(["train", "--resume", "--out", str(run_dir), "--reward", "crps"]) == 2
    assert "--reward crps differs from the run being resumed (kl)" in capsys.readouterr().err
    assert main(["train", "--resume", "--out", str(run_dir), "--episodes", "6000"]) == 2
    assert "complete at 3,000 episodes" in capsys.readouterr().err
    assert sorted(p.name for p in run_dir.iterdir()) == before


def test_same_seed_same_table_through_the_cli(run_dir, tmp_path):
    out = tmp_path / "again"
    assert main(["train", "--reward", "kl", "--out", str(out), *SMALL]) == 0
    np.testing.assert_array_equal(load_run(out).arrays["q"], load_run(run_dir).arrays["q"])


def test_bad_train_flags_exit_2(tmp_path, capsys):
    with pytest.raises(SystemExit) as info:
        main(["train", "--reward", "mse"])
    assert info.value.code == 2
    assert main(["train", "--out", str(tmp_path / "x")]) == 2
    assert "--reward is required" in capsys.readouterr().err
    assert main(["train", "--resume", "--out", str(tmp_path / "nothing")]) == 2
    assert "nothing to resume" in capsys.readouterr().err
    assert not (tmp_path / "nothing").exists()   # a refusal leaves no folder behind


def test_policy_text_json_and_plot(run_dir, tmp_path, capsys):
    assert main(["policy", str(run_dir), "--start", "upwind", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["start"] == [0, 9] and len(data["path"]) == 16 and len(data["actions"]) == 15
    assert set(data["actions"]) <= {"+x", "-x", "+y", "-y", "hover"}
    png = tmp_path / "p.png"
    assert main(["policy", str(run_dir), "--start", "3,4", "--plot", str(png)]) == 0
    assert "obs 15" in capsys.readouterr().out
    assert png.read_bytes()[:4] == b"\x89PNG"
    assert main(["policy", str(tmp_path), "--start", "upwind"]) == 2
    assert "not a complete fluxpilot run folder" in capsys.readouterr().err


def test_policy_and_field_in_worlds_without_one_field_or_one_flux(tmp_path, capsys):
    # the survey world has no single concentration field: the path is shown without ppm
    assert main(["policy", "grid", "--scenario", "survey", "--start", "upwind"]) == 0
    out = capsys.readouterr().out
    assert "obs 15" in out and "ppm" not in out
    # evaluation fluxes drawn from the prior: the field is shown at the prior median
    s = tmp_path / "prior.toml"
    s.write_text('[evaluation]\nflux = "prior"\n')
    png = tmp_path / "prior.png"
    assert main(["policy", "grid", "--scenario", str(s), "--start", "upwind", "--plot",
                 str(png)]) == 0
    assert "ppm at 100 mg m^-2 s^-1 (the prior median)" in capsys.readouterr().out
    assert png.read_bytes()[:4] == b"\x89PNG"
    assert main(["field", "--scenario", str(s)]) == 0
    assert "source flux of 100 mg m^-2 s^-1 (the prior median)" in capsys.readouterr().out


def test_evaluate_json_has_the_documented_keys(run_dir, capsys):
    for policy in ("optimal", "random", str(run_dir)):
        assert main(["evaluate", policy, "--start", "crosswind", "--flights", "200",
                     "--json"]) == 0
        d = json.loads(capsys.readouterr().out)
        assert {"policy", "start", "flights", "flux", "final_crps", "crps_by_step",
                "path"} <= set(d)
        assert set(d["final_crps"]) == {"mean", "std", "sem"}
        assert d["start"] == [0, 0] and d["flights"] == 200 and d["flux"] == 250.0
        assert len(d["crps_by_step"]) == 16
        assert (d["path"] is None) == (policy == "random")
        assert d["seed"] == 0            # the default; flights of another seed differ
    assert main(["evaluate", "random", "--start", "upwind", "--flights", "5", "--seed", "7",
                 "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["seed"] == 7
    # one flight of random agrees with itself: it had printed that flight's cells as the path
    assert main(["evaluate", "random", "--start", "upwind", "--flights", "1", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["path"] is None
    assert main(["evaluate", "random", "--start", "upwind", "--flights", "1"]) == 0
    assert "path: drawn at random for every flight" in capsys.readouterr().out
    assert main(["evaluate", "sideways", "--start", "upwind"]) == 2
    assert "grid, tomax, random, optimal" in capsys.readouterr().err


def test_a_runs_own_scenario_gives_its_warnings_at_training_only(tmp_path, capsys):
    # an inflation that does not spend the update is warned of where the scenario is given;
    # a run accepts no other, and policy and plan of it had failed --strict on that advice
    f = tmp_path / "infl.toml"
    f.write_text('name = "infl"\n[assimilation]\ninflation = 100.0\n')
    out = tmp_path / "run"
    assert main(["train", "--reward", "crps", "--scenario", str(f), "--episodes", "64",
                 "--batch", "64", "--out", str(out), "--quiet"]) == 0
    assert "sum to 0.04, not 1" in capsys.readouterr().err
    for command in (["policy", str(out)], ["plan", str(out)]):
        assert main([*command, "--start", "upwind"]) == 0
        assert "sum to 0.04" not in capsys.readouterr().err


def test_evaluate_flights_have_one_ceiling_on_the_command_line_and_in_files(tmp_path, capsys):
    # --flights 20,000,000 had run (an ETA of 26 min) where evaluation.flights = 2e7 in a
    # file was refused, its bound printed as 1e+07
    assert main(["evaluate", "tomax", "--start", "upwind", "--flights", "20,000,000"]) == 2
    assert ("--flights 20,000,000 is more than the 10,000,000 flights an evaluation flies"
            in capsys.readouterr().err)
    f = tmp_path / "many.toml"
    f.write_text("[evaluation]\nflights = 20000000\n")
    assert main(["evaluate", "tomax", "--start", "upwind", "--scenario", str(f)]) == 2
    assert "must be an integer >= 1 and <= 10,000,000" in capsys.readouterr().err


def test_evaluate_text(capsys):
    assert main(["evaluate", "grid", "--start", "upwind", "--flights", "300", "--seed", "1"]) == 0
    out = capsys.readouterr().out
    assert "final CRPS" in out and "(1,1) (3,1) (6,1) (8,1) (8,3)" in out
    # the grid flies from its own first cell, and says so rather than "from upwind (0, 9)"
    assert "from its own first cell (1, 1) (a fixed path: --start upwind does not apply)" in out
    assert main(["policy", "optimal", "--start", "upwind"]) == 0
    assert "path of optimal from upwind (0, 9):" in capsys.readouterr().out
    # and plan, whose CSV goes to standard output: it had said nothing there
    assert main(["plan", "grid", "--start", "upwind"]) == 0
    out, err = capsys.readouterr()
    assert out.startswith("waypoint,") and err == (
        "flight plan of grid from its own first cell (1, 1) (a fixed path: --start upwind "
        "does not apply)\n")
    assert main(["plan", "tomax", "--start", "upwind"]) == 0
    assert capsys.readouterr().err == ""
    for command in (["policy"], ["evaluate", "--flights", "20"]):     # and in JSON
        assert main([command[0], "grid", "--start", "upwind", *command[1:], "--json"]) == 0
        d = json.loads(capsys.readouterr().out)
        assert d["start"] == [0, 9] and d["start_cell"] == [1, 1]


def test_ctrl_c_leaves_a_resumable_checkpoint(tmp_path):
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "fluxpilot", "train", "--reward", "entropy", "--out",
           str(out), "--episodes", "400000", "--batch", "1000", "--checkpoint-every", "1000",
           "--seed", "3", "--epsilon-decay", "0.9999"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 60
    while not (out / "checkpoint.npz").exists() and time.time() < deadline:
        time.sleep(0.2)
    time.sleep(0.5)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "--resume" in err
    info = json.loads((out / "run.json").read_text())
    assert info["status"] == "interrupted"
    done = info["episodes_done"]
    assert 0 < done < 400000
    # resume to a small total; equal to an uninterrupted run of that length
    total = str(done + 2000)
    assert main(["train", "--resume", "--out", str(out), "--episodes", total, "--quiet"]) == 0
    # equal, bit for bit, to an uninterrupted run of that length with the same decay (epsilon
    # depends only on the episode index; the checkpoint holds the table and generator state)
    ref = tmp_path / "ref"
    assert main(["train", "--reward", "entropy", "--out", str(ref), "--episodes", total,
                 "--batch", "1000", "--seed", "3", "--epsilon-decay", "0.9999", "--quiet"]) == 0
    np.testing.assert_array_equal(load_run(out).arrays["q"], load_run(ref).arrays["q"])
    np.testing.assert_array_equal(load_run(out).learning_curve(), load_run(ref).learning_curve())
    info = json.loads((out / "run.json").read_text())
    assert info["status"] == "complete"
    assert not (out / "checkpoint.npz").exists()
    # the run's sessions, the first's command the one that set the run up (the last alone,
    # --resume, had been all that run.json kept)
    first, resumed = info["sessions"]
    assert first["command"] == info["sessions"][0]["command"] and "--reward entropy" in \
        first["command"] and "--resume" in resumed["command"]
    assert resumed["resumed_from"] == done == info["resumed_from"]


@pytest.mark.parametrize("signum, status, said", [(signal.SIGINT, 130, "interrupted"),
                                                    (signal.SIGTERM, 143, "terminated")])
def test_a_stop_while_the_lock_is_awaited_cancels_a_forced_training(
        run_dir, tmp_path, stop_while_locking, capsys, signum, status, said):
    # a Ctrl-C while `train --force` waited for its folder's lock (another run held it) had
    # still had the finished run removed and a 0-episode checkpoint written in its place
    import shutil

    out = tmp_path / "kl"
    shutil.copytree(run_dir, out)
    before = {f.name: f.read_bytes() for f in out.iterdir()}
    stop_while_locking(signum)
    assert main(["train", "--reward", "kl", "--out", str(out), "--force", *SMALL]) == status
    assert f"fluxpilot train: {said} before it changed anything" in capsys.readouterr().err
    assert {f.name: f.read_bytes() for f in out.iterdir()} == before


@pytest.mark.parametrize("study", ["paper", "survey"])
def test_a_stop_before_a_forced_study_begins_keeps_the_old_one(tmp_path, monkeypatch, capsys,
                                                               study):
    # the same for `reproduce --force`: the old trainings had been cleared for a stop
    import contextlib
    import importlib
    import os

    module = importlib.import_module("fluxpilot.experiments."
                                     + ("vanhove2023" if study == "paper" else "survey_study"))
    out = tmp_path / "study"
    (out / "runs" / "rl-crps").mkdir(parents=True)
    (out / "report.md").write_text("an old study\n")
    (out / "runs" / "rl-crps" / "run.json").write_text("{}")
    lock = module.folder_lock

    @contextlib.contextmanager
    def awaited(path):
        os.kill(os.getpid(), signal.SIGINT)
        with lock(path) as held:
            yield held

    monkeypatch.setattr(module, "folder_lock", awaited)
    assert main(["reproduce", "--study", study, "--quick", "--out", str(out), "--force",
                 "--quiet"]) == 130
    assert (f"fluxpilot reproduce: stopped by SIGINT before it changed anything: {out} is as "
            "it was") in capsys.readouterr().err
    assert (out / "report.md").read_text() == "an old study\n"
    assert (out / "runs" / "rl-crps" / "run.json").read_text() == "{}"


def test_a_study_whose_stop_came_before_it_raises_its_own_stop(tmp_path):
    # from Python the study's own exception, as its docstring promises (a bare
    # KeyboardInterrupt had come out)
    from fluxpilot.experiments.signals import StopRequest
    from fluxpilot.experiments.survey_study import StudyStopped, run_study
    from fluxpilot.experiments.vanhove2023 import ReproductionStopped, reproduce

    for study, stopped in ((reproduce, ReproductionStopped), (run_study, StudyStopped)):
        stop = StopRequest()
        stop.set(signal.SIGTERM)
        with pytest.raises(stopped, match="stopped during start") as info:
            study(tmp_path / study.__name__, force=True, stop=stop, show_progress=False)
        assert info.value.stage == "start"


def test_a_folder_of_other_files_is_not_called_a_reproduction(tmp_path, capsys):
    # "pass --force to overwrite the reproduction in it": there was none, and --force keeps
    # the user's files
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("mine\n")
    assert main(["reproduce", "--quick", "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert (f"{out}: folder holds files that are not a reproduction's (notes.txt): give "
            "another --out, or pass --force to write the reproduction beside them (they are "
            "kept)") in err
    # the files --force would overwrite beside them are named too
    (out / "table.csv").write_text("my,own,table\n")
    (out / "scenario.toml").write_text("name = 'mine'\n")
    (out / "runs").mkdir()
    assert main(["reproduce", "--quick", "--out", str(out), "--quiet"]) == 2
    assert ("(they are kept; scenario.toml and table.csv are overwritten; the reproduction's "
            "trainings in runs/ start over)") in capsys.readouterr().err
    (out / "report.md").write_text("old\n")
    assert main(["reproduce", "--quick", "--out", str(out), "--quiet"]) == 2
    assert "pass --force to overwrite the reproduction in it" in capsys.readouterr().err


def test_reproduce_quick_writes_every_promised_file(tmp_path):
    out = tmp_path / "rep"
    r = subprocess.run([sys.executable, "-m", "fluxpilot", "reproduce", "--quick", "--out",
                        str(out), "--quiet"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    # the terminal's table is said to be the quick mode's, as the report says
    assert "quick mode: small budgets for a first look" in r.stdout
    for name in ("report.md", "table.csv", "results.json", "scenario.toml",
                 "learning_curves.png", "paths_crps.png", "paths_kl.png", "paths_entropy.png",
                 "crps_by_step.png"):
        assert (out / name).exists(), name
    for png in out.glob("*.png"):
        data = png.read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20000, png
    data = json.loads((out / "results.json").read_text())
    assert {"scenario", "versions", "timings_s", "rows"} <= set(data)
    policies = {r["policy"] for r in data["rows"]}
    assert policies == {"rl-crps", "rl-kl", "rl-entropy", "grid", "tomax", "optimal", "random"}
    assert {r["start"] for r in data["rows"]} == {"upwind", "crosswind", "downwind"}
    for row in data["rows"]:
        assert {"policy", "start", "flights", "final_crps", "crps_by_step", "path"} <= set(row)
        assert row["flights"] == 500 and len(row["crps_by_step"]) == 16
    report = (out / "report.md").read_text()
    assert "Table 1" in report and "paper 20.3" in report and "![learning curves]" in report
    assert "quick mode" in report
    lines = (out / "table.csv").read_text().splitlines()
    assert len(lines) == 1 + 21
    for run in ("rl-crps", "rl-kl", "rl-entropy"):
        assert load_run(out / "runs" / run).arrays["q"].shape == (10, 10, 16, 5)
    # a second reproduction into the same folder needs --force
    r = subprocess.run([sys.executable, "-m", "fluxpilot", "reproduce", "--quick", "--out",
                        str(out), "--quiet"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 2 and "--force" in r.stderr


def test_a_resumed_run_keeps_the_scenario_text_its_checkpoint_names(tmp_path):
    # a run paused by the previous version holds `stability = 2`; rewriting it as "B" when
    # resumed broke the checkpoint's SHA-256 until the next checkpoint, so a run killed in
    # between could only start over
    from dataclasses import replace

    from fluxpilot.config import PAPER, scenario_to_toml
    from fluxpilot.experiments.runs import RunFolder

    folder = RunFolder(tmp_path)
    header = ("# run r1: the scenario this run was trained on; run.json holds its SHA-256, "
              "and a run whose file was edited does not load\n")
    old = header + scenario_to_toml(PAPER).replace('stability = "B"', "stability = 2")
    (tmp_path / "scenario.toml").write_text(old)
    folder.write_scenario(PAPER, "r1")
    assert (tmp_path / "scenario.toml").read_text() == old         # the same scenario: kept
    folder.write_scenario(PAPER, "r2")                              # another run's: rewritten
    assert (tmp_path / "scenario.toml").read_text().startswith("# run r2")
    other = PAPER.replace(weather=replace(PAPER.weather, wind_speed_m_s=5.0))
    folder.write_scenario(other, "r2")
    assert "wind_speed_m_s = 5.0" in (tmp_path / "scenario.toml").read_text()


def test_a_run_folder_reading_its_scenario_back_does_not_warn_of_it_again(tmp_path):
    # the scenario's warnings are given where it is made (train, the sweep's process); a
    # cell trained by a sweep's local worker read its scenario.toml back and printed the
    # light-wind warning again, raw, among the progress lines, uncounted by --strict
    import warnings

    from fluxpilot.config import PAPER
    from fluxpilot.experiments.runs import RunFolder

    with pytest.warns(UserWarning, match="below 1 m/s"):
        calm = PAPER.replace(weather=PAPER.weather.__class__(wind_speed_m_s=0.8))
    folder = RunFolder(tmp_path)
    folder.write_scenario(calm, "r1")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        folder.write_scenario(calm, "r1")
        folder.write_scenario(PAPER, "r1")
    assert "wind_speed_m_s = 4.0" in (tmp_path / "scenario.toml").read_text()


def test_the_path_note_sees_a_policy_that_departs_on_few_flights():
    # a neural policy's path may differ on a few flights in ten; three more flights had
    # missed it and `policy --json` had said "same_path_every_flight": true
    from types import SimpleNamespace

    from fluxpilot.agents.base import BasePolicy
    from fluxpilot.cli.main import policy_flight, readings_note
    from fluxpilot.config.scenario import PAPER
    from fluxpilot.env.dynamics import SamplingDynamics
    from fluxpilot.experiments.evaluation import fly_paths
    from fluxpilot.model.footprint import build_footprint

    class Rare(BasePolicy):
        """Hovers, but steps +x once where its first reading made the belief's mean high."""
        name = "rare"

        def __init__(self, above):
            self.above = above

        def act(self, observation, action_mask, rng):
            high = (observation.t == 0) & (observation.mean > self.above)
            return np.where(high & action_mask[:, 0], 0, 4).astype(np.int64)

    fp = build_footprint(PAPER)
    start = (2, 7)
    probe = SimpleNamespace(scenario=PAPER, footprint=fp, run=None)
    dyn = SamplingDynamics(PAPER, reward=None, footprint=fp)
    state = dyn.reset(400, np.random.default_rng(5), start=np.tile(start, (400, 1)), flux=250.0)
    means = np.sort(dyn.observation(state).mean)
    probe.policy = Rare(means[-12])         # about 3% of flights depart
    flight = policy_flight(probe, start, seed=0)
    # flights with the next three seeds fly the path shown; the batch does not
    assert all(policy_flight(probe, start, s).cells == flight.cells for s in (1, 2, 3))
    assert (fly_paths(probe.policy, dyn, start, 256, flux=250.0,
                      rng=np.random.default_rng(1)) != np.asarray(flight.cells)).any()
    assert "the policy acts on its readings" in readings_note(probe, start, flight, 0)
    probe.policy = Rare(np.inf)             # never departs
    assert readings_note(probe, start, policy_flight(probe, start, 0), 0) is None


def test_a_run_being_trained_now_is_not_offered_a_resume(run_dir, tmp_path):
    # `evaluate` on a folder another process trains said "continue it with fluxpilot train
    # --resume", which that process's lock then refused
    import shutil

    from fluxpilot.errors import InputFileError
    from fluxpilot.files import folder_lock

    folder = tmp_path / "r"
    shutil.copytree(run_dir, folder)
    info = json.loads((folder / "run.json").read_text())
    (folder / "run.json").write_text(json.dumps({**info, "status": "running"}))
    with folder_lock(folder), pytest.raises(InputFileError, match="another fluxpilot "
                                            "process is training it now .*wait for it"):
        load_run(folder)
    with pytest.raises(InputFileError, match="continue it with `fluxpilot train --resume"):
        load_run(folder)


def test_a_q_table_flies_one_path_in_every_drawn_world(tmp_path, capsys):
    # in a scenario whose weather varies, `policy` called a Q-table's path "one sampled
    # path" and same_path_every_flight false, though it acts on the cell and time only
    s = tmp_path / "wx.toml"
    s.write_text('[weather]\nwind_speed_m_s = { uniform = [3.0, 6.0] }\n'
                 'stability = ["B", "C"]\n')
    assert main(["train", "--reward", "kl", "--scenario", str(s), "--out", str(tmp_path / "q"),
                 *SMALL]) == 0
    assert "a Q-table over (cell, time) does not see" in capsys.readouterr().err
    paths = []
    for seed in (0, 7):
        assert main(["policy", str(tmp_path / "q"), "--start", "upwind", "--seed", str(seed),
                     "--json"]) == 0
        out = json.loads(capsys.readouterr().out)
        assert out["same_path_every_flight"] is True and "world" not in out
        paths.append(out["path"])
    assert paths[0] == paths[1]
    assert main(["policy", "tomax", "--start", "upwind", "--scenario", str(s), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["same_path_every_flight"] is False and out["world"]["stability"] in ("B", "C")


def test_a_start_named_after_a_wind_without_a_central_direction_warns(tmp_path, capsys):
    # winds from 0 or 180 degrees: "upwind" was placed for 90 degrees, crosswind of both,
    # without a word
    s = tmp_path / "opp.toml"
    s.write_text("[weather]\nwind_direction_deg = [0.0, 180.0]\n")
    assert main(["policy", "tomax", "--start", "upwind", "--scenario", str(s)]) == 0
    assert "wind directions have no central direction" in capsys.readouterr().err
    assert main(["policy", "tomax", "--start", "2,3", "--scenario", str(s)]) == 0
    assert "central direction" not in capsys.readouterr().err
    assert main(["evaluate", "tomax", "--start", "upwind", "--scenario", "survey",
                 "--flights", "8"]) == 0                     # 280-360 degrees: one
    assert "central direction" not in capsys.readouterr().err


def test_a_run_trained_with_a_python_reward_says_it_is_not_registered(tmp_path, capsys):
    # loading it in another process had said "invalid training configuration"
    from fluxpilot.env.rewards import REWARDS, register_reward

    register_reward("test-neg-sd", "x", needs_truth=False)(lambda b: -b.sd)
    try:
        assert main(["train", "--reward", "test-neg-sd", "--episodes", "1000", "--out",
                     str(tmp_path / "run"), "--quiet"]) == 0
        load_run(tmp_path / "run")
    finally:
        REWARDS.pop("test-neg-sd")
    capsys.readouterr()
    assert main(["evaluate", str(tmp_path / "run"), "--start", "upwind", "--flights", "5"]) == 2
    err = capsys.readouterr().err
    assert "reward 'test-neg-sd', which is not registered in this process" in err, err


def test_a_runs_sessions_keep_the_first_command_across_every_resume(tmp_path):
    # a run resumed by the previous version (no sessions, its last resumed_from), or killed
    # before its first checkpoint (a restart from episode 0 under the same id), had lost the
    # command that set it up
    from types import SimpleNamespace

    from fluxpilot.experiments.runs import RunFolder, session_header

    folder = RunFolder(tmp_path / "r")
    folder.path.mkdir()
    (folder.path / "run.json").write_text(json.dumps(
        {"run_id": "abc", "started": "t1", "command": "fluxpilot train --resume",
         "resumed_from": 5}))
    h = session_header(folder, "fluxpilot train --resume --out r", SimpleNamespace(
        episodes_done=9), "abc")
    assert h["resumed_from"] == 9 and h["sessions"] == [
        {"started": "t1", "command": "fluxpilot train --resume", "resumed_from": 5},
        {"started": h["started"], "command": "fluxpilot train --resume --out r",
         "resumed_from": 9}]
    (folder.path / "run.json").write_text(json.dumps(
        {"run_id": "abc", "started": "t0", "command": "fluxpilot train --reward kl"}))
    h = session_header(folder, "fluxpilot train --resume", None, "abc")   # from episode 0
    assert "resumed_from" not in h
    assert [s["command"] for s in h["sessions"]] == ["fluxpilot train --reward kl",
                                                     "fluxpilot train --resume"]
    assert "sessions" not in session_header(folder, "x", None, "another run")


def test_the_recorded_command_runs_as_given_with_spaces_in_a_path(tmp_path):
    out = tmp_path / "run 1"
    assert main(["train", "--reward", "kl", "--episodes", "1000", "--batch", "500", "--out",
                 str(out), "--quiet"]) == 0
    command = json.loads((out / "run.json").read_text())["command"]
    import shlex

    assert shlex.split(command)[-3:] == ["--out", str(out), "--quiet"]


def test_a_training_into_a_complete_run_without_prepare_is_refused(tmp_path):
    # from Python, run_training on a folder holding a complete run (prepare not called) had
    # overwritten its q_table.npz and run.json without a word
    from fluxpilot.agents.qlearning import QLearningConfig
    from fluxpilot.config import PAPER
    from fluxpilot.experiments.runs import RunFolder, run_training
    from fluxpilot.files import OutputExistsError

    folder = RunFolder(tmp_path / "run")
    folder.prepare(force=False)
    cfg = QLearningConfig(episodes=500, batch=250, seed=1)
    run_training(folder, PAPER, cfg)
    before = (tmp_path / "run" / "q_table.npz").read_bytes()
    with pytest.raises(OutputExistsError, match=r"holds a complete run; prepare the folder "
                                                r"first \(RunFolder.prepare\(force=True\)"):
        run_training(folder, PAPER, QLearningConfig(episodes=500, batch=250, seed=2))
    assert (tmp_path / "run" / "q_table.npz").read_bytes() == before
    folder.prepare(force=True)
    run_training(folder, PAPER, QLearningConfig(episodes=500, batch=250, seed=2))
    assert (tmp_path / "run" / "q_table.npz").read_bytes() != before


def test_a_plume_above_pure_gas_and_training_fluxes_in_the_tail_are_warned_of(tmp_path,
                                                                               capsys):
    # field printed a peak of 5.6e11 ppm and evaluate a near-perfect CRPS without a word; a
    # training on fluxes 3.6 prior sds out learned from overflowing rewards as silently
    near = tmp_path / "near.toml"
    near.write_text("[grid]\naltitude_m = 0.0\n[source]\nx_m = 149.999\ny_m = 850.001\n")
    for argv in (["field", "--scenario", str(near)],
                 ["evaluate", "tomax", "--start", "upwind", "--flights", "5", "--scenario",
                  str(near)]):
        assert main(argv) == 0
        err = capsys.readouterr().err
        assert "warning: the plume reaches 5.61e+11 ppm in cell (1, 8)" in err, argv
    assert main(["field"]) == 0 and "warning" not in capsys.readouterr().err
    tail = tmp_path / "tail.toml"
    tail.write_text("[training]\nflux_min = 1000.0\nflux_max = 5000.0\n")
    assert main(["train", "--reward", "crps", "--episodes", "500", "--batch", "250",
                 "--scenario", str(tail), "--out", str(tmp_path / "r"), "--quiet"]) == 0
    assert ("warning: training.flux_max = 5000 lies 3.6 prior sds above the prior median "
            "(100)") in capsys.readouterr().err
    assert main(["train", "--reward", "crps", "--episodes", "500", "--batch", "250",
                 "--out", str(tmp_path / "p"), "--quiet"]) == 0
    assert "warning" not in capsys.readouterr().err



def test_a_plume_no_flight_can_see_is_warned_of_before_training_and_evaluation(tmp_path,
                                                                              capsys):
    # a plume 1000 m below the drone, or one blown off the grid from its corner, had been
    # trained on and scored (the prior's CRPS, 85.28) without a word
    unseen = ("warning: no flight can see the plume: even at the prior's 90th percentile flux "
              "(408.7 mg m^-2 s^-1)")
    # 300 m: 0.045 of the noise sd at the prior median, 0.18 at its 90th percentile; the
    # flights end at the prior's CRPS (a test at the 99.9th percentile had let it pass)
    for body in ("[grid]\naltitude_m = 1000.0\n", "[source]\nx_m = 0.0\ny_m = 0.0\n",
                 "[grid]\naltitude_m = 300.0\n"):
        f = tmp_path / "s.toml"
        f.write_text(body)
        assert main(["evaluate", "grid", "--start", "upwind", "--flights", "5", "--scenario",
                     str(f), "--quiet", "--json"]) == 0
        out, err = capsys.readouterr()
        assert unseen in err and any(w.startswith(unseen[9:]) for w in
                                     json.loads(out)["warnings"]), body
        assert main(["train", "--reward", "crps", "--episodes", "500", "--batch", "250",
                     "--scenario", str(f), "--out", str(tmp_path / body[1:5]), "--quiet",
                     "--force"]) == 0
        assert unseen in capsys.readouterr().err, body
    assert main(["evaluate", "grid", "--start", "upwind", "--flights", "5", "--quiet"]) == 0
    assert "warning" not in capsys.readouterr().err
    # a weak plume is no unseen one: 10 m cells see 0.81 of the noise sd at the prior median,
    # and their flights bring the CRPS from 84.6 to 72.1
    f.write_text("[grid]\ncell_size_m = 10.0\n[source]\nx_m = 15.0\ny_m = 85.0\n")
    assert main(["evaluate", "grid", "--start", "upwind", "--flights", "5", "--quiet",
                 "--scenario", str(f)]) == 0
    assert "see the plume" not in capsys.readouterr().err
    # nor is one the flights' own true flux lights: 0.12 of the noise sd at the prior's 90th
    # percentile, 29 at a true 100,000 (whose CRPS falls 20-fold)
    f.write_text("[grid]\naltitude_m = 30.0\ncell_size_m = 10.0\n[source]\nx_m = 15.0\n"
                 "y_m = 85.0\n")
    assert main(["evaluate", "grid", "--start", "upwind", "--flights", "5", "--quiet",
                 "--scenario", str(f)]) == 0
    assert unseen in capsys.readouterr().err
    assert main(["evaluate", "grid", "--start", "upwind", "--flights", "5", "--quiet",
                 "--scenario", str(f), "--flux", "100000"]) == 0
    assert "see the plume" not in capsys.readouterr().err


def test_a_writer_waits_out_a_readers_probe_and_a_reader_names_the_writer(tmp_path):
    # a reader's folder_locked probe (load_run on a run not complete) holds a shared lock for
    # an instant; a trainer's lock attempt in that instant had been refused, naming a writer
    # that did not exist (47 of 3000 attempts beside a polling notebook). flock locks belong
    # to open files, so one process's two descriptors stand for two processes here.
    import fcntl
    import os
    import threading

    from fluxpilot.errors import InputFileError
    from fluxpilot.files import LOCK_PATIENCE_S, FolderLockedError, folder_lock

    folder = tmp_path / "run"
    folder.mkdir()
    fd = os.open(folder, os.O_RDONLY)
    fcntl.flock(fd, fcntl.LOCK_SH)        # a probe in the way, let go 0.1 s later
    threading.Timer(0.1, os.close, (fd,)).start()
    with folder_lock(folder):
        # meanwhile a reader is told who is writing, not that the folder is broken
        with pytest.raises(InputFileError, match="another fluxpilot process is writing it now "
                                                 r"\(its run.json, scenario.toml not yet"):
            load_run(folder)
        t0 = time.monotonic()
        with pytest.raises(FolderLockedError, match="another fluxpilot process is writing"):
            with folder_lock(folder):     # a real second writer is still refused
                pass
        assert time.monotonic() - t0 >= LOCK_PATIENCE_S
    with pytest.raises(InputFileError, match="not a complete fluxpilot run folder"):
        load_run(folder)



def _interrupted_qlearning(path, **settings):
    """A Q-learning run folder (kl, 4,000 episodes of 500) stopped, as by SIGINT, after
    1,000 episodes with its checkpoint written."""
    from fluxpilot.agents.qlearning import QLearningConfig, TrainingInterrupted
    from fluxpilot.config import PAPER
    from fluxpilot.experiments.runs import RunFolder, open_training, run_training
    from fluxpilot.experiments.signals import StopRequest

    class StopAfter(StopRequest):           # asked before every batch: stop at the third
        def __init__(self):
            super().__init__()
            self.asked = 0

        def __call__(self):
            self.asked += 1
            if self.asked > 2:
                self.set(signal.SIGINT)
            return super().__call__()

    cfg = QLearningConfig(reward="kl", episodes=4000, batch=500, **settings)
    folder = RunFolder(path)
    with folder.lock():
        start = open_training(folder, scenario=PAPER, config=cfg)
        with pytest.raises(TrainingInterrupted):
            run_training(folder, PAPER, cfg, run_id=start.run_id, stop=StopAfter())
    assert json.loads((path / "run.json").read_text())["episodes_done"] == 1000
    return folder


def test_a_resumed_qlearning_training_keeps_the_budget_its_default_decay_is_laid_over(
        tmp_path, capsys):
    # the default epsilon decays over the budget: --resume --episodes 20,000 of a 600,000
    # run had kept the old decay without a word (epsilon 0.93 at the last episode, not 0.1)
    from dataclasses import replace

    from fluxpilot.agents.qlearning import QLearningConfig
    from fluxpilot.experiments.runs import open_training

    folder = _interrupted_qlearning(tmp_path / "r")
    before = {p.name: p.read_bytes() for p in folder.path.iterdir()}
    assert main(["train", "--resume", "--out", str(folder.path), "--episodes", "2000",
                 "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "--episodes 2,000 differs from the run's budget of 4,000: its epsilon decays " \
        "over that budget (the default --epsilon-decay 0.9994243755)" in err, err
    assert err.count("\n") == 1
    assert {p.name: p.read_bytes() for p in folder.path.iterdir()} == before
    # before any checkpoint the training starts again, with the new budget's own decay
    (folder.path / "checkpoint.npz").unlink()
    with folder.lock():
        again = open_training(folder, resume=True,
                              merge=lambda base: replace(base, episodes=2000))
    assert again.state is None
    assert again.config.epsilon_decay == QLearningConfig(episodes=2000).epsilon_decay
    # a decay given as a rate is no budget's: such a run resumes under another
    rate = _interrupted_qlearning(tmp_path / "g", epsilon_decay=0.999)
    assert main(["train", "--resume", "--out", str(rate.path), "--episodes", "2000",
                 "--quiet"]) == 0
    assert json.loads((rate.path / "run.json").read_text())["status"] == "complete"


def test_a_0_1_run_folder_loads_and_one_out_of_todays_bounds_says_why_not(run_dir, tmp_path,
                                                                          capsys):
    # 0.1 wrote run.json without agent, run id or SHA-256s (format 1) and took values the
    # bounds now refuse (iterations up to 1000): its refusal had not said what to do
    import shutil

    old = tmp_path / "old"
    shutil.copytree(run_dir, old)
    info = json.loads((old / "run.json").read_text())
    for key in ("agent", "run_id", "sha256"):
        info.pop(key)
    info.update(format=1, versions=dict(info["versions"], fluxpilot="0.1.0"))
    (old / "run.json").write_text(json.dumps(info))
    assert main(["evaluate", str(old), "--start", "upwind", "--flights", "5"]) == 0
    capsys.readouterr()
    text = (old / "scenario.toml").read_text()
    assert text.count("iterations = 4\n") == 1
    (old / "scenario.toml").write_text(text.replace("iterations = 4\n", "iterations = 120\n"))
    assert main(["evaluate", str(old), "--start", "upwind", "--flights", "5"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "assimilation.iterations = 120" in err, err
    assert "written by an older fluxpilot (run.json format 1, version 0.1.0)" in err
    assert "train it again with a value allowed now" in err
    # one written by a newer fluxpilot is not called older
    info["versions"]["fluxpilot"] = "9.1.0"
    (old / "run.json").write_text(json.dumps(info))
    assert main(["evaluate", str(old), "--start", "upwind", "--flights", "5"]) == 2
    err = capsys.readouterr().err
    assert "written by fluxpilot 9.1.0, newer than this" in err and "an older" not in err, err


def test_runs_that_differ_only_in_their_starts_are_told_of_the_wind_placed_starts():
    # a 0.1 run of a file without [starts] kept the paper's cells; the same file now places
    # them by the wind, and the refusal had read as if the user had changed settings
    from fluxpilot.agents.qlearning import QLearningConfig
    from fluxpilot.config import PAPER
    from fluxpilot.experiments.runs import settings_differences

    from fluxpilot.config.scenario import site_starts

    w200 = PAPER.replace(weather=PAPER.weather.__class__(wind_direction_deg=200.0))
    turned = w200.replace(starts=site_starts(w200.grid, w200.source, w200.weather))
    old = w200.replace(starts=dict(PAPER.starts))             # what 0.1 kept
    cfg = QLearningConfig()
    text = settings_differences(old, cfg, turned, cfg)
    assert text.startswith("starts.upwind [0, 9], not ")
    assert "placed by the wind since fluxpilot 0.2" in text
    other = turned.replace(flight=turned.flight.__class__(observations=8))
    assert "placed by the wind" not in settings_differences(old, cfg, other, cfg)
    assert "placed by the wind" not in settings_differences(
        old, cfg, turned, QLearningConfig(seed=3))
    # starts named in both files: no 0.1 story to tell
    mine = turned.replace(starts={"upwind": (1, 9), "crosswind": (0, 0), "downwind": (9, 0)})
    assert "placed by the wind" not in settings_differences(old, cfg, mine, cfg)


def test_evaluate_and_infer_print_a_small_fluxs_scores_and_background_in_digits(tmp_path,
                                                                               capsys):
    # a methane site's CRPS of ~5e-5 printed as 0.000 (every policy perfect) and its
    # inferred background 1.8997 +- 0.0003 ppm as 1.90 +- 0.00
    site = tmp_path / "ch4.toml"
    site.write_text('name = "landfill"\n[gas]\nname = "CH4"\n[weather]\nbackground_ppm = 1.9\n'
                    "background_sd_ppm = 0.02\n[sensor]\nnoise_sd_ppm = 0.002\n[prior]\n"
                    "median = 0.5\n[training]\nflux_min = 0.3\nflux_max = 1.0\n[evaluation]\n"
                    "flux = 0.6\n")
    assert main(["evaluate", "optimal", "--scenario", str(site), "--start", "upwind",
                 "--flights", "50"]) == 0
    out = capsys.readouterr().out
    crps = re.search(r"final CRPS  (\S+) \+- (\S+) \(sem\)  std (\S+)", out).groups()
    assert all(float(v) > 0 for v in crps) and len(crps[0].split(".")[1]) == 6, out
    steps = out.split("after each observation:\n")[1].split("\n")[0].split()
    assert len(steps) == 16 and all(float(v) > 0 for v in steps), out
    log = tmp_path / "c.csv"
    assert main(["simulate", "optimal", "--scenario", str(site), "--start", "upwind",
                 "--flux", "0.6", "--out", str(log)]) == 0
    capsys.readouterr()
    assert main(["infer", str(log), "--scenario", str(site)]) == 0
    line = capsys.readouterr().out.splitlines()[-1]
    mean, sd = re.search(r"background, inferred: (\S+) \+- (\S+) ppm", line).groups()
    assert float(sd) > 0 and len(mean.split(".")[1]) == 5, line
    # the log's own sigma_ppm sets the decimals where it has one: 0.001 ppm readings under a
    # 30 ppm sensor's scenario had printed 400.00 +- 0.00
    rows = log.read_text().splitlines()
    log.write_text("\n".join([rows[0] + ",sigma_ppm"]
                             + [r.rsplit(",", 1)[0] + ",400.0003,0.001" for r in rows[1:]]) + "\n")
    bgs = tmp_path / "bgs.toml"
    bgs.write_text('name = "bgs"\n[weather]\nbackground_sd_ppm = 5.0\n')
    assert main(["infer", str(log), "--scenario", str(bgs)]) == 0
    line = capsys.readouterr().out.splitlines()[-1]
    mean, sd = re.search(r"background, inferred: (\S+) \+- (\S+) ppm", line).groups()
    assert float(sd) > 0 and len(mean.split(".")[1]) == 5, line


def test_a_diverging_training_names_its_cause_without_numpys_warnings(tmp_path, capsys):
    # a belief collapsed to sd 0 gave "divide by zero encountered in divide (RuntimeWarning)"
    # before the refusal that says what went wrong
    site = tmp_path / "dv.toml"
    site.write_text("[sensor]\nnoise_sd_ppm = 0.002\n[prior]\nmedian = 0.5\n")
    assert main(["train", "--reward", "kl", "--scenario", str(site), "--episodes", "1000",
                 "--batch", "500", "--out", str(tmp_path / "dv"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "the rewards overflowed" in err and "RuntimeWarning" not in err, err


def test_a_newer_fluxpilots_run_is_not_resumed_or_taken_over(run_dir, tmp_path, capsys):
    # a run.json of format 4 with a status this version does not know: `policy` had sent the
    # user to `train --resume`, which retrained it from episode 0 and rewrote it as format 3
    import shutil

    newer = tmp_path / "newer"
    shutil.copytree(run_dir, newer)
    info = json.loads((newer / "run.json").read_text())
    info.update(format=4, status="paused")
    (newer / "run.json").write_text(json.dumps(info))
    before = {p.name: p.read_bytes() for p in newer.iterdir()}
    for argv in (["policy", str(newer), "--start", "upwind"],
                 ["train", "--resume", "--out", str(newer), "--quiet"],
                 ["train", "--reward", "kl", "--out", str(newer), *SMALL],
                 ["train", "--agent", "ppo", "--resume", "--out", str(newer), "--quiet"]):
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert "format = 4 is not one this fluxpilot reads (1 to 3); a newer fluxpilot" in err
    assert {p.name: p.read_bytes() for p in newer.iterdir()} == before
