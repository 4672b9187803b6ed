"""Issue 12, items 2, 3, 5 and 6: what used to crash, leave a dead-end folder or trip a newcomer.

Every test here failed before its fix: a segfault or a wrong-shape table from a tampered
checkpoint, a traceback from a corrupt file, an interrupt or an output that cannot be
written, a folder that neither ``--resume`` nor a rerun would continue, and the small
surprises of the command line. The interrupt stress (SIGINT, SIGTERM and SIGKILL at random
moments) is ``benchmarks/bench_interrupts.py``; the fuzzer is ``benchmarks/bench_fuzz.py``.
"""

import contextlib
import dataclasses
import errno
import fcntl
import io
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest

from fluxpilot.cli.main import main
from fluxpilot.config import PAPER

SMALL = ["--episodes", "1000", "--batch", "500", "--epsilon-decay", "0.999", "--quiet"]


def _run(argv, stdin: bytes | None = None, monkeypatch=None) -> tuple[int, str, str]:
    """The CLI in-process; an exception other than SystemExit propagates and fails the test."""
    out, err = io.StringIO(), io.StringIO()
    if stdin is not None:
        monkeypatch.setattr(sys, "stdin", io.TextIOWrapper(io.BytesIO(stdin)))
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main([str(a) for a in argv])
    return code, out.getvalue(), err.getvalue()


def _one_line_refusal(code: int, err: str) -> None:
    assert code == 2, err
    assert err.count("\n") == 1 and "Traceback" not in err and ": error: " in err, err


def _cli(*argv, timeout=120, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "fluxpilot", *map(str, argv)],
                          capture_output=True, text=True, timeout=timeout, **kw)


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("robust") / "kl"
    code, _, err = _run(["train", "--reward", "kl", "--out", out, *SMALL])
    assert code == 0, err
    return out


def _copy(run_dir: Path, dest: Path) -> Path:
    shutil.copytree(run_dir, dest)
    return dest


def _unfinished(run_dir: Path, dest: Path, *, q=None, done: int = 500, meta: dict | None = None,
                status: str = "interrupted", checkpoint: bool = True) -> Path:
    """A copy of ``run_dir`` as a training stopped after ``done`` episodes (files by hand)."""
    dest.mkdir()
    shutil.copy(run_dir / "scenario.toml", dest)
    info = json.loads((run_dir / "run.json").read_text())
    info.update(status=status, episodes_done=done)
    info.pop("sha256", None)  # as a training stopped early writes it: the scenario's only
    (dest / "run.json").write_text(json.dumps(info))
    if checkpoint:
        table = np.load(run_dir / "q_table.npz")["q"] if q is None else q
        m = {"episodes_done": done, "wall_time_s": 1.0, "config": info["config"],
             "rng_state": np.random.default_rng(7).bit_generator.state}
        m.update(meta or {})
        np.savez(dest / "checkpoint.npz", q=table, returns=np.zeros(done),
                 meta=np.array(json.dumps(m)))
    return dest


# -- 2. memory safety: arrays from a folder are checked before any compiled kernel ----------

@pytest.mark.parametrize("change", ["smaller", "larger", "2-d", "float32", "nan"])
def test_resume_refuses_a_checkpoint_table_that_does_not_fit_the_scenario(run_dir, tmp_path,
                                                                        change):
    q = np.load(run_dir / "q_table.npz")["q"]
    q = {"smaller": q[:5], "larger": np.concatenate([q, q[:1]]), "2-d": q.reshape(100, -1),
         "float32": q.astype(np.float32), "nan": np.where(np.isnan(q), np.nan, np.nan)}[change]
    folder = _unfinished(run_dir, tmp_path / "run", q=q)
    # a subprocess: the unchecked table crashed the interpreter (exit 139 or 134)
    r = _cli("train", "--resume", "--out", folder, "--quiet")
    _one_line_refusal(r.returncode, r.stderr)
    assert "checkpoint.npz: its table 'q' is" in r.stderr
    assert not (folder / "q_table.npz").exists()


@pytest.mark.parametrize("rng_state", [
    {"bit_generator": "PCG64", "state": {"state": 2**200, "inc": 1}, "has_uint32": 0,
     "uinteger": 0},
    {"bit_generator": "MT19937", "state": {"key": [1, 2, 3], "pos": 10**30}},
])
def test_resume_refuses_a_bad_rng_state_in_one_line(run_dir, tmp_path, rng_state):
    folder = _unfinished(run_dir, tmp_path / "run", meta={"rng_state": rng_state})
    code, _, err = _run(["train", "--resume", "--out", folder, "--quiet"])
    _one_line_refusal(code, err)
    assert "checkpoint" in err


def test_resume_refuses_returns_that_do_not_match_and_nested_meta(run_dir, tmp_path):
    folder = _unfinished(run_dir, tmp_path / "a", meta={"episodes_done": 10**12})
    _one_line_refusal(*_run(["train", "--resume", "--out", folder, "--quiet"])[::2])
    folder = _unfinished(run_dir, tmp_path / "b")
    z = dict(np.load(folder / "checkpoint.npz"))
    z["meta"] = np.array("[" * 100_000 + "]" * 100_000)
    np.savez(folder / "checkpoint.npz", **z)
    _one_line_refusal(*_run(["train", "--resume", "--out", folder, "--quiet"])[::2])


@pytest.mark.parametrize("damage", ["truncated", "bad crc", "npy", "not a zip", "object array",
                                    "nan at a move", "no q"])
def test_a_damaged_q_table_is_a_one_line_error(run_dir, tmp_path, damage):
    folder = _copy(run_dir, tmp_path / "run")
    p = folder / "q_table.npz"
    raw = p.read_bytes()
    q = np.load(p)["q"]
    if damage == "truncated":
        p.write_bytes(raw[:len(raw) // 2])
    elif damage == "bad crc":
        b = bytearray(raw)
        b[raw.index(b"\x93NUMPY") + 200] ^= 0xFF
        p.write_bytes(bytes(b))
    elif damage == "npy":
        with open(p, "wb") as fh:
            np.save(fh, q)
    elif damage == "not a zip":
        p.write_bytes(b"PK\x03\x04" + os.urandom(300))
    elif damage == "object array":
        np.savez(p, q=np.array([{"a": 1}], dtype=object))
    elif damage == "nan at a move":
        q[3, 3, 2, 4] = np.nan
        np.savez(p, q=q)
    else:
        np.savez(p, table=q)
    info = json.loads((folder / "run.json").read_text())
    # the checksum of the damaged file: the damage must be found by the checks of the array
    from fluxpilot.files import sha256_file
    info["sha256"]["q_table.npz"] = sha256_file(p)
    (folder / "run.json").write_text(json.dumps(info))
    code, _, err = _run(["policy", folder, "--start", "upwind"])
    _one_line_refusal(code, err)
    assert "q_table.npz" in err


def test_deeply_nested_or_huge_run_json_is_a_one_line_error(run_dir, tmp_path):
    folder = _copy(run_dir, tmp_path / "run")
    (folder / "run.json").write_text("[" * 200_000 + "]" * 200_000)
    _one_line_refusal(*_run(["policy", folder, "--start", "upwind"])[::2])
    (folder / "run.json").write_text('{"config": ' + "9" * 5000 + "}")
    _one_line_refusal(*_run(["policy", folder, "--start", "upwind"])[::2])


def test_a_table_with_a_non_finite_value_is_never_saved(monkeypatch):
    from fluxpilot.agents.qlearning import QLearningConfig, TrainingDiverged, train
    from fluxpilot.env import rewards

    # a reward that overflows, as the rewards did for fluxes far in the prior's tail
    monkeypatch.setitem(rewards.REWARDS, "overflow", rewards.Reward(
        "overflow", "test", False, lambda b: np.where(b.mean > -1e300, np.inf, 0.0)))
    cfg = QLearningConfig(reward="overflow", episodes=1000, batch=500, seed=0)
    with pytest.raises(TrainingDiverged) as info:
        train(PAPER, cfg)
    assert "non-finite" in str(info.value) and info.value.state.episodes_done == 0
    # rolled back to the fresh table: NaN only for the moves off the grid, no inf anywhere
    from fluxpilot.agents.qlearning import new_q_table

    q = info.value.state.q
    assert not np.isinf(q).any()
    np.testing.assert_array_equal(np.isnan(q), np.isnan(new_q_table(10, 10, 16)))


def test_write_final_refuses_a_non_finite_table(tmp_path):
    from fluxpilot.agents.qlearning import TrainingState, new_q_table
    from fluxpilot.experiments.runs import RunFolder

    q = new_q_table(10, 10, 16)
    q[2, 2, 3, 0] = -np.inf
    state = TrainingState(q=q, returns=np.zeros(3), episodes_done=3,
                          rng=np.random.default_rng(0))
    with pytest.raises(Exception, match="non-finite"):
        RunFolder(tmp_path).write_final(state)
    assert not (tmp_path / "q_table.npz").exists()


# -- 3. tracebacks to clean errors -----------------------------------------------------------

def test_an_output_that_cannot_be_written_is_one_line(monkeypatch, tmp_path, run_dir):
    import tempfile

    def denied(*a, **k):
        raise PermissionError(errno.EACCES, "Permission denied")

    monkeypatch.setattr(tempfile, "mkstemp", denied)
    for argv in (["field", "--plot", tmp_path / "f.png"],
                 ["simulate", "grid", "--start", "upwind", "--flux", "250", "--out",
                  tmp_path / "s.csv"],
                 ["plan", "grid", "--start", "upwind", "--out", tmp_path / "p.csv"],
                 ["policy", run_dir, "--start", "upwind", "--plot", tmp_path / "p.png"],
                 ["train", "--reward", "kl", "--out", tmp_path / "r", *SMALL]):
        code, _, err = _run(argv)
        _one_line_refusal(code, err)
        assert "Permission denied" in err, argv
    assert not list(tmp_path.iterdir())


def test_reproduce_into_a_folder_it_cannot_create_is_one_line(monkeypatch, tmp_path):
    def denied(self, *a, **k):
        raise PermissionError(errno.EACCES, "Permission denied")

    monkeypatch.setattr(Path, "mkdir", denied)
    code, _, err = _run(["reproduce", "--quick", "--quiet", "--out", tmp_path / "rep"])
    _one_line_refusal(code, err)


def test_infer_prints_its_result_when_only_its_plot_fails(monkeypatch, tmp_path):
    from matplotlib.figure import Figure

    log = tmp_path / "f.csv"
    assert _run(["simulate", "optimal", "--start", "upwind", "--flux", "250", "--out",
                 log])[0] == 0

    def full(self, *a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(Figure, "savefig", full)
    code, out, err = _run(["infer", log, "--plot", tmp_path / "post.png"])
    _one_line_refusal(code, err)
    assert "ES-MDA" in out and "90% credible interval" in out and "No space left" in err
    code, out, err = _run(["infer", log, "--plot", tmp_path / "post.png", "--json"])
    assert code == 2 and json.loads(out)["plot"] is None


def test_a_name_too_long_for_the_file_system_is_one_line(tmp_path):
    long = tmp_path / ("a" * 300 + ".png")
    code, _, err = _run(["field", "--plot", long])
    _one_line_refusal(code, err)
    assert "too long" in err and len(err) < 600
    assert err.count("(") == err.count(")")     # the cut path's own parenthesis is closed
    _one_line_refusal(*_run(["policy", tmp_path / ("b" * 300), "--start", "upwind"])[::2])
    # a run folder's name: the message had lost its closing parenthesis and said "5 bytes"
    # of the folder below it
    code, _, err = _run(["train", "--reward", "kl", "--episodes", "100", "--quiet",
                         "--out", tmp_path / ("c" * 300)])
    _one_line_refusal(code, err)
    assert "(300 bytes; at most" in err and err.count("(") == err.count(")")


def test_output_names_of_any_bytes_slashes_and_wide_characters(tmp_path):
    # a name with a byte that is not UTF-8 had crashed every single-file output with a
    # UnicodeEncodeError traceback; "plans/" had written a file named plans; a 252-byte name
    # of 4-byte characters had been "too long" (its temporary file's name was over 255)
    odd = tmp_path / os.fsdecode(b"\xff.png")
    code, _, err = _run(["field", "--plot", odd])
    assert code == 0 and odd.is_file(), err
    long_odd = tmp_path / os.fsdecode(b"\xff" * 300)
    _one_line_refusal(*_run(["train", "--reward", "kl", "--episodes", "100", "--quiet",
                             "--out", long_odd])[::2])
    code, _, err = _run(["plan", "grid", "--start", "upwind", "--out", f"{tmp_path}/plans/"])
    _one_line_refusal(code, err)
    assert "ends in '/', which names a folder" in err and not (tmp_path / "plans").exists()
    wide = tmp_path / ("\U0001F332" * 62 + ".csv")              # 252 bytes
    code, _, err = _run(["plan", "grid", "--start", "upwind", "--out", wide])
    assert code == 0 and wide.is_file(), err
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([odd.name, wide.name])


def _race_writer(folder, files, barrier, won):
    from fluxpilot.files import OutputExistsError, write_text

    for k in range(files):
        barrier.wait()
        try:
            write_text(Path(folder) / f"f{k}.txt", f"writer {os.getpid()}\n")
            won.put(k)
        except OutputExistsError:
            pass


def test_a_sweeps_two_tables_are_put_in_place_together_or_not_at_all(tmp_path, monkeypatch):
    # results.csv had been written, then results.json: a full disk between them left the
    # new csv beside the old json, two sweeps' tables and nothing to tell
    from fluxpilot.errors import InputFileError
    from fluxpilot.experiments import sweep as sweep_module

    spec = tmp_path / "s.toml"
    spec.write_text('[axes]\nagent = ["grid", "tomax"]\n[evaluation]\nflights = 10\n')
    sw = sweep_module.load_sweep(spec)
    out = tmp_path / "out"
    out.mkdir()
    for name in ("results.csv", "results.json"):
        (out / name).write_text("old\n")
    real = Path.write_bytes

    def full(self, data):
        if self.name.startswith(".results.json"):
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(self, data)

    monkeypatch.setattr(Path, "write_bytes", full)
    with pytest.raises(InputFileError, match="results.json: cannot be written .No space"):
        sweep_module._write_tables(out, sw, {}, {})
    assert sorted(p.name for p in out.iterdir()) == ["results.csv", "results.json"]
    assert all((out / n).read_text() == "old\n" for n in ("results.csv", "results.json"))
    monkeypatch.setattr(Path, "write_bytes", real)
    sweep_module._write_tables(out, sw, {}, {})
    rows = (out / "results.csv").read_text().splitlines()
    assert len(rows) == 3 and len(json.loads((out / "results.json").read_text())["cells"]) == 2


def test_a_full_kernel_cache_is_named_not_called_standard_output(monkeypatch, capsys):
    # numba's cache write fails without a file name, which the command had called
    # "standard output: cannot be written" whatever its output
    import importlib

    cli_main = importlib.import_module("fluxpilot.cli.main")
    where = os.path.join("site-packages", "numba", "core", "caching.py")
    scope = {"errno": errno}
    # the index's writer (filepath) and the data's (_save_data's path), as numba names them
    exec(compile("def save(filepath):\n    raise OSError(errno.ENOSPC, 'No space left on "
                 "device')\ndef _save_data(self, name, data):\n    path = name\n    raise "
                 "OSError(errno.EFBIG, 'File too large')\n", where, "exec"), scope)
    for call, why in ((lambda: scope["save"]("/cache/kernels_0/f.nbi"),
                       "No space left on device"),
                      (lambda: scope["_save_data"](None, "/cache/kernels_0/f.nbc", b""),
                       "File too large")):
        monkeypatch.setattr(cli_main, "resolve_policy_arg", lambda *a, c=call: c())
        assert main(["evaluate", "grid", "--start", "upwind", "--flights", "1"]) == 2
        err = capsys.readouterr().err
        assert err == ("fluxpilot evaluate: error: /cache/kernels_0: the kernel cache cannot "
                       f"be written ({why}), which numba needs as it compiles: free space "
                       "there, or set NUMBA_CACHE_DIR to a folder with room\n")
    monkeypatch.setattr(cli_main, "resolve_policy_arg", lambda *a: (_ for _ in ()).throw(
        OSError(errno.ENOSPC, "No space left on device")))
    assert main(["evaluate", "grid", "--start", "upwind", "--flights", "1"]) == 2
    assert "error: standard output: cannot be written" in capsys.readouterr().err


def test_of_two_writers_of_one_new_file_one_is_refused(tmp_path):
    # a check that the name is free, then a rename: for 388 of 3,000 files both writers
    # said they had written it, and the second's file had replaced the first's
    import multiprocessing as mp
    import queue

    ctx = mp.get_context("fork")
    barrier, won, files = ctx.Barrier(2), ctx.Queue(), 300
    procs = [ctx.Process(target=_race_writer, args=(str(tmp_path), files, barrier, won))
             for _ in range(2)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(60)                  # 300 small items: the queue's pipe holds them all
        assert p.exitcode == 0
    wins = []
    with contextlib.suppress(queue.Empty):
        while True:
            wins.append(won.get(timeout=0.5))
    assert sorted(wins) == list(range(files))       # each file written once, by one writer
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(f"f{k}.txt" for k in range(files))


def test_a_dangling_link_is_an_existing_output(tmp_path):
    # a symbolic link to nothing read as no file: replaced by the output without --force
    (tmp_path / "field.png").symlink_to(tmp_path / "nowhere.png")
    code, _, err = _run(["field", "--plot", tmp_path / "field.png"])
    _one_line_refusal(code, err)
    assert "already exists; pass --force" in err
    assert (tmp_path / "field.png").is_symlink()


def test_a_file_where_an_outputs_folder_goes_is_named_as_a_file(tmp_path):
    # "the folder afile does not exist" had sent the user looking for a missing folder
    (tmp_path / "afile").write_text("x")
    for out in (tmp_path / "afile" / "x.png", tmp_path / "afile" / "sub" / "x.png"):
        code, _, err = _run(["field", "--plot", out])
        _one_line_refusal(code, err)
        assert f"{tmp_path / 'afile'} is a file, not a folder" in err
    code, _, err = _run(["field", "--plot", tmp_path / "none" / "x.png"])
    _one_line_refusal(code, err)
    assert f"the folder {tmp_path / 'none'} does not exist" in err


def test_an_output_replaced_with_force_keeps_its_mode_and_odd_environments_work(tmp_path):
    # --force had made a private (0600) output world-readable; a stdout that cannot encode a
    # non-ASCII name, or an MPLBACKEND named wrongly, had failed with a traceback
    import os
    import stat

    out = tmp_path / "f.png"
    assert _run(["field", "--plot", out])[0] == 0
    out.chmod(0o600)
    assert _run(["field", "--plot", out, "--force"])[0] == 0
    assert stat.S_IMODE(out.stat().st_mode) == 0o600
    env = dict(os.environ, PYTHONIOENCODING="ascii", MPLBACKEND="nonexistent")
    scen = tmp_path / "site.toml"
    scen.write_text('name = "Ørsted-nord"\n')
    r = subprocess.run([sys.executable, "-m", "fluxpilot", "field", "--scenario", str(scen),
                        "--plot", str(tmp_path / "ø.png")], env=env, capture_output=True,
                       text=True, encoding="utf-8", errors="replace", timeout=120)
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr
    assert (tmp_path / "ø.png").is_file()


SURVEY_GRID = ('[grid]\nnx = {n}\nny = {n}\ncell_size_m = 10.0\n[source]\n'
               'location = "unknown"\ncandidates = "grid"\n[weather]\n'
               'wind_direction_deg = {{ uniform = [280.0, 360.0] }}\n'
               'stability = ["B", "C", "D"]\n[training]\nsource_flux = "prior"\n'
               '[evaluation]\nflux = "prior"\n')


def test_a_large_survey_world_is_budgeted_with_its_kernels_and_beliefs(tmp_path):
    # the estimates counted the ensembles only: 32.5 MiB for a 100 x 100 survey whose
    # flights' kernels and location sums took 5.6 GiB, and a 300 x 300 one ended in
    # numpy's MemoryError traceback (evaluate) or one beside a "running" folder (train)
    from fluxpilot.config.toml import load_scenario
    from fluxpilot.experiments import budget

    f = tmp_path / "sv300.toml"
    f.write_text(SURVEY_GRID.format(n=300))
    s = load_scenario(f)
    per = budget.survey_flight_bytes(s)
    assert per == 2 * 599 * 599 * 8 + 24 * 8 * 90_000
    # an evaluation steps fewer flights at a time instead: 256 MiB of them
    assert budget.evaluation_batch(s) == 2**28 // per == 11
    # beside the flights, each thread of the flux scoring holds up to a table a candidate
    import numba

    assert budget.scoring_bytes(s) == numba.get_num_threads() * 3 * 259 * 8 * 90_000
    assert budget.evaluation_bytes(s, 5000) < 2**29 + budget.scoring_bytes(s)
    assert budget.survey_flight_bytes(load_scenario("paper")) == 0
    assert budget.scoring_bytes(load_scenario("paper")) == 0
    # a training cannot: refused, and nothing made
    code, _, err = _run(["train", "--reward", "crps-flux", "--scenario", f, "--episodes", "5000",
                         "--out", tmp_path / "t", "--quiet"])
    _one_line_refusal(code, err)
    assert "4,096 flights a batch, on a 300 x 300 grid" in err    # no ensemble there
    assert not (tmp_path / "t").exists()
    # the measured peak of a 60 x 60 survey's flights (tracemalloc over a reset and three
    # steps: 22 float64 per candidate, 639 kB a flight) is within the bound
    small = s.replace(grid=dataclasses.replace(s.grid, nx=60, ny=60))
    assert 639_337 <= budget.survey_flight_bytes(small) <= 2 * 639_337


def test_a_survey_log_whose_footprints_cannot_fit_is_refused(tmp_path, monkeypatch):
    # infer on a long log over many candidates had run out of memory in footprints_at_points
    f = tmp_path / "sv.toml"
    f.write_text(SURVEY_GRID.format(n=20))
    log = tmp_path / "sv.csv"
    assert _run(["simulate", "grid", "--scenario", f, "--start", "upwind", "--flux", "250",
                 "--out", log])[0] == 0
    from fluxpilot.experiments import budget

    monkeypatch.setattr(budget, "available_bytes", lambda: 2**20)
    code, _, err = _run(["infer", log, "--scenario", f])
    _one_line_refusal(code, err)
    assert ("sv.csv: the footprints of its 192 readings at 400 candidate cell(s) x 3 "
            "stability class(es) would need about 5.3 MiB of memory") in err


def test_an_allocation_that_fails_anyway_is_one_line(monkeypatch):
    # a process memory limit (ulimit -v), which the estimates do not read, had ended in
    # numpy's MemoryError traceback
    import importlib

    cli_main = importlib.import_module("fluxpilot.cli.main")

    def scenario(args):
        raise MemoryError("Unable to allocate 13.4 GiB for an array with shape (5000, 599, 599)")

    monkeypatch.setitem(cli_main.COMMANDS, "scenario", scenario)
    code, out, err = _run(["scenario"])
    _one_line_refusal(code, err)
    assert "error: out of memory (Unable to allocate 13.4 GiB" in err and out == ""


def test_the_flux_scorings_tables_are_in_the_evaluations_budget(tmp_path, monkeypatch):
    # 6.2 KB a candidate in each thread had been left out: a 600 x 600 survey's evaluation
    # estimated at 0.5 GiB took 0.5 GiB more a thread, and ended in a traceback under a
    # memory limit
    from fluxpilot.experiments import budget

    f = tmp_path / "sv600.toml"
    f.write_text(SURVEY_GRID.format(n=600))
    monkeypatch.setattr(budget, "available_bytes", lambda: 2**30 + 2**29)
    monkeypatch.setattr(budget, "scoring_bytes", lambda s: 2 * 3 * 259 * 8 * 360_000)
    code, _, err = _run(["evaluate", "grid", "--scenario", f, "--start", "upwind",
                         "--flights", "1"])
    _one_line_refusal(code, err)
    assert "would need about" in err and "1.5 GiB is available" in err


def test_a_compiled_kernels_failed_allocation_is_one_line(tmp_path, monkeypatch):
    # numba hands a kernel's MemoryError on as a SystemError ("returned a result with an
    # exception set"): a traceback and exit 1, and train left run.json "running"
    import importlib

    cli_main = importlib.import_module("fluxpilot.cli.main")
    runs = importlib.import_module("fluxpilot.experiments.runs")

    def kernel_failed(*args, **kwargs):
        try:
            raise MemoryError("Allocation failed (probably too large).")
        except MemoryError as exc:
            raise SystemError("CPUDispatcher(<function _marginal_kernel>) returned a result "
                              "with an exception set") from exc

    monkeypatch.setattr(runs, "train", kernel_failed)
    code, out, err = _run(["train", "--reward", "kl", "--episodes", "100", "--out",
                           tmp_path / "r", "--quiet"])
    _one_line_refusal(code, err)
    assert "error: out of memory (Allocation failed (probably too large).)" in err
    info = json.loads((tmp_path / "r" / "run.json").read_text())
    assert info["status"] == "failed" and "Allocation failed" in info["error"]
    # another SystemError is a bug, and stays one
    monkeypatch.setitem(cli_main.COMMANDS, "scenario",
                        lambda args: (_ for _ in ()).throw(SystemError("a bug")))
    with pytest.raises(SystemError, match="a bug"):
        _run(["scenario"])


def test_every_fluxpilot_exception_pickles_whole():
    # ScenarioError (and the others whose __init__ takes more than a message) could not be
    # unpickled: a process pool whose worker raised one broke or hung
    import importlib
    import inspect
    import pickle
    import pkgutil
    import types

    import fluxpilot
    from fluxpilot.agents.qlearning import TrainingDiverged
    from fluxpilot.errors import ScenarioError, reduce_exception

    classes = set()
    for m in pkgutil.walk_packages(fluxpilot.__path__, "fluxpilot."):
        if m.name.endswith("__main__") or m.name.startswith("fluxpilot.env.sb3"):
            continue
        for c in vars(importlib.import_module(m.name)).values():
            if (inspect.isclass(c) and issubclass(c, BaseException)
                    and c.__module__.startswith("fluxpilot")):
                classes.add(c)
    assert len(classes) > 15
    own_init = [c for c in classes
                if any("__init__" in k.__dict__ for k in c.__mro__
                       if k.__module__.startswith("fluxpilot"))]
    assert all(c.__reduce__ is reduce_exception for c in own_init), own_init
    for c in classes - set(own_init):       # a message alone (MemoryBudgetError had failed)
        e = pickle.loads(pickle.dumps(c("a message")))
        assert type(e) is c and str(e) == "a message", c
    e = pickle.loads(pickle.dumps(ScenarioError("grid.nx", 0, "1 to 1000", file="s.toml",
                                                line=4)))
    assert str(e) == "s.toml, line 4: grid.nx = 0 is not allowed: 1 to 1000" and e.line == 4
    e = pickle.loads(pickle.dumps(TrainingDiverged("diverged", types.SimpleNamespace(n=3))))
    assert str(e) == "diverged" and e.state.n == 3


def test_counts_that_cannot_fit_in_memory_are_refused_up_front(tmp_path):
    code, _, err = _run(["train", "--reward", "kl", "--episodes", str(10**12), "--out",
                         tmp_path / "r", "--quiet"])
    _one_line_refusal(code, err)
    assert "would need about 14.6 TiB" in err and not (tmp_path / "r").exists()
    code, _, err = _run(["evaluate", "grid", "--start", "upwind", "--flights", str(10**19)])
    _one_line_refusal(code, err)        # (an evaluation steps its flights in batches)
    assert "is more than the 10,000,000 flights an evaluation flies" in err
    big = tmp_path / "big.toml"
    big.write_text("[grid]\nnx = 1000\nny = 1000\n[source]\nx_m = 150.0\ny_m = 850.0\n"
                   "[flight]\nobservations = 10000\n")
    code, _, err = _run(["train", "--reward", "kl", "--scenario", big, "--out", tmp_path / "b",
                         "--quiet"])
    _one_line_refusal(code, err)
    assert "1000 x 1000 grid with 10000 observations" in err
    # a neural training's learning curve is counted: it had ended in a traceback
    code, _, err = _run(["train", "--agent", "ppo", "--reward", "crps", "--episodes",
                         str(10**12), "--out", tmp_path / "n", "--quiet"])
    _one_line_refusal(code, err)
    assert "for 1,000,000,000,000 episodes" in err and not (tmp_path / "n").exists()
    # the planner's (time, cell) table is optimal's alone: grid keeps a path (it had been
    # refused for a table it never holds; 230 MB measured)
    code, _, err = _run(["policy", "optimal", "--start", "0,0", "--scenario", big])
    _one_line_refusal(code, err)
    assert "policy optimal on a 1000 x 1000 grid" in err
    code, out, err = _run(["policy", "grid", "--start", "0,0", "--scenario", big, "--json"])
    assert code == 0 and len(json.loads(out)["path"]) == 10000, err


def test_a_long_evaluation_shows_its_progress(monkeypatch):
    # a terminal with cursor control and room for the count, whatever the machine running
    # the suite has (under TERM=dumb the bar prints plain lines, by design)
    monkeypatch.setenv("TERM", "xterm")
    monkeypatch.setenv("COLUMNS", "80")
    from fluxpilot.agents import get_policy
    from fluxpilot.env.dynamics import SamplingDynamics
    from fluxpilot.experiments.budget import evaluation_batch
    from fluxpilot.experiments.evaluation import evaluate
    from fluxpilot.experiments.progress import Progress, ReportingPolicy
    from fluxpilot.model.footprint import build_footprint

    class Tty(io.StringIO):
        def isatty(self):
            return True

    big = PAPER.replace(assimilation=PAPER.assimilation.__class__(members=100_000))
    assert evaluation_batch(big) == 41 and evaluation_batch(PAPER) == 8192
    k = build_footprint(PAPER)
    stream = Tty()
    bar = Progress(15 * 3, desc="evaluate", unit="steps", stream=stream, interval=0.0)
    policy = ReportingPolicy(get_policy("grid", PAPER, k), bar)
    res = evaluate(policy, SamplingDynamics(PAPER, reward=None, footprint=k), (0, 9), flights=30,
                   rng=np.random.default_rng(0), batch=10)
    assert res.policy == "grid" and res.final_crps.shape == (30,)
    assert stream.getvalue().count("\r") == 45 and "45/45 steps" in stream.getvalue()


def test_evaluate_edges_one_flight_a_flux_past_the_range_and_exact_without_an_ensemble():
    # one flight: sems are 0, not NaN with numpy's warnings (which --strict made exit 3)
    code, out, err = _run(["evaluate", "tomax", "--start", "upwind", "--flights", "1",
                           "--exact", "--strict"])
    assert code == 0 and "nan" not in out and err == "", err
    assert ": 1 flight, true flux" in out                        # not "1 flights"
    # a true flux beyond evaluation.flux's range overflowed the scores to a NaN exit 0
    r = _cli("evaluate", "tomax", "--start", "upwind", "--flux", "1e308")
    _one_line_refusal(r.returncode, r.stderr)
    assert "1e-06 to 1e+09" in r.stderr and r.stdout == ""
    # --exact where the belief is the exact posterior already: said, not silently ignored
    code, out, err = _run(["evaluate", "tomax", "--scenario", "survey", "--start", "upwind",
                           "--flights", "5", "--exact"])
    assert code == 0 and "has no ensemble" in err and "(posterior vs truth)" in out


def test_a_non_finite_crps_is_not_trusted():
    from fluxpilot.experiments.evaluation import EvaluationResult

    z = np.zeros(3)
    res = EvaluationResult(policy="p", start=(0, 0), start_name=None, flights=3, flux=250.0,
                           final_crps=np.array([1.0, np.nan, 2.0]), crps_by_step=z,
                           final_rmse=z, final_log_mean=z, final_log_sd=z, path=None)
    assert not res.trusted and res.to_dict()["assimilation"]["trusted"] is False


def test_evaluate_shows_a_bar_only_when_the_evaluation_is_long(monkeypatch, capsys):
    # the command's own decision, not a bar built by the test: past the delay a plain
    # progress line (TERM=dumb), before it none. The delay had been a count of
    # member-observations, which left a planner's 40 s survey evaluation silent
    import re

    cli = sys.modules["fluxpilot.cli.main"]       # the module (fluxpilot.cli.main is main())
    monkeypatch.setenv("TERM", "dumb")
    assert cli.main(["evaluate", "grid", "--start", "upwind", "--flights", "30"]) == 0
    assert "steps" not in capsys.readouterr().err
    monkeypatch.setattr(cli, "EVALUATION_BAR_DELAY_S", 0.0)
    assert cli.main(["evaluate", "infotaxis", "--scenario", "survey", "--start", "upwind",
                     "--flights", "30"]) == 0
    assert re.search(r"evaluate: \d+/\d+ steps", capsys.readouterr().err)


def test_a_bar_on_a_narrow_terminal_drops_its_count_before_its_fields(monkeypatch):
    # at 80 columns a training's bar had never shown epsilon or the mean reward
    from fluxpilot.experiments.progress import Progress

    class Tty(io.StringIO):
        def isatty(self):
            return True

    monkeypatch.setenv("TERM", "xterm")
    monkeypatch.setenv("COLUMNS", "80")
    bar = Progress(1_500_000, desc="train kl", unit="ep", stream=Tty())
    bar._first, bar.done = (bar.t0, 0), 176_128          # 33,296 episodes/s after 5.29 s
    line = bar._line({"eps": "0.994", "reward": "4.256"}, bar.t0 + 5.29).strip("\r")
    assert "eps 0.994  reward 4.256" in line and "|" in line and "ETA" in line, line
    assert len(line.replace("\x1b[K", "")) <= 79


def test_sigint_in_the_first_half_second_of_train_is_one_line(tmp_path):
    # the interpreter's own start-up (before any fluxpilot code runs) is outside our reach:
    # measure it here, on this machine and its load, and signal after it
    t = time.perf_counter()
    subprocess.run([sys.executable, "-c", "import os, abc"], check=True)
    startup = time.perf_counter() - t
    for i, delay in enumerate((startup + 0.05, startup + 0.2, startup + 0.5)):
        out = tmp_path / f"r{i}"
        p = subprocess.Popen([sys.executable, "-m", "fluxpilot", "train", "--reward", "kl",
                              "--out", str(out), *SMALL], stderr=subprocess.PIPE, text=True)
        time.sleep(delay)
        p.send_signal(signal.SIGINT)
        err = p.communicate(timeout=120)[1]
        assert p.returncode in (0, 130), err
        assert "Traceback" not in err and err.count("\n") <= 1, err
        # whatever it left, a rerun of the same command finishes the training (a training
        # that finished before the signal, on an idle machine, is complete: kept as it is)
        r = _cli("train", "--reward", "kl", "--out", out, *SMALL)
        if p.returncode == 0:
            assert r.returncode == 2 and "holds a complete run" in r.stderr, r.stderr
            from fluxpilot.experiments.runs import load_run

            assert load_run(out).info["status"] == "complete"
        else:
            assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr


def _python_module(tmp_path, name: str, code: str) -> subprocess.CompletedProcess:
    """Run ``code`` as ``python -m name`` (the way the tests start fluxpilot) from tmp_path,
    with SIGINT and SIGTERM at Python's defaults (not as inherited: a suite started in the
    background gets SIGINT ignored)."""
    reset = ("import signal as _s\n_s.signal(_s.SIGINT, _s.default_int_handler)\n"
             "_s.signal(_s.SIGTERM, _s.SIG_DFL)\n")
    (tmp_path / f"{name}.py").write_text(reset + code)
    return subprocess.run([sys.executable, "-m", name], cwd=tmp_path, capture_output=True,
                          text=True, timeout=120)


def test_an_interrupt_handled_inside_exec_still_exits_130(tmp_path):
    # CPython flags an interrupt raised in exec'd code (dataclasses and numba build functions
    # so while they import) as unhandled even when it was caught; under `python -m` the
    # process then killed itself with SIGINT (returncode -2), whatever main returned
    fake = ("import sys\nimport fluxpilot.cli\nm = sys.modules['fluxpilot.cli.main']\n"
            "def main(argv=None):\n    try:\n        exec('raise KeyboardInterrupt')\n"
            "    except KeyboardInterrupt:\n        return 130\n"
            "m.main = main\n")
    r = _python_module(tmp_path, "exec_interrupt", fake + "sys.exit(fluxpilot.cli.console())\n")
    assert r.returncode == 130, r.stderr


@pytest.mark.parametrize("sig", ["SIGINT", "SIGTERM"])
def test_a_signal_after_the_command_returned_does_not_kill_it(tmp_path, sig):
    # the work is over: a Ctrl-C or a scheduler's SIGTERM while the interpreter shuts down
    # must not turn status 0 into a death by the signal
    code = ("import os, signal, sys\nimport fluxpilot.cli\n"
            "sys.modules['fluxpilot.cli.main'].main = lambda argv=None: 0\n"
            f"status = fluxpilot.cli.console()\nos.kill(os.getpid(), signal.{sig})\n"
            "sys.exit(status)\n")
    r = _python_module(tmp_path, f"late_{sig}", code)
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr


def test_an_interrupt_during_an_import_is_raised_when_the_import_is_over(tmp_path):
    # raised inside the import system, KeyboardInterrupt can be swallowed ("Exception ignored"
    # in the module lock's weakref callback) or leave the module half-imported
    (tmp_path / "slow_module.py").write_text(
        "import os, signal, time\nos.kill(os.getpid(), signal.SIGINT)\n"
        "t = time.perf_counter()\nwhile time.perf_counter() - t < 0.3:\n    pass\nDONE = True\n")
    said = _raised_after(tmp_path, "import_interrupt", "", "import slow_module",
                         "sys.modules['slow_module'].DONE")
    assert said == "raised after: True SIGINT", said


def _raised_after(tmp_path, name: str, setup: str, body: str, shown: str) -> str:
    """What a script prints that runs ``body`` (which sends itself SIGINT) under
    interrupts_recorded, then sleeps: "raised after: <shown> SIGNAL" where the interrupt came
    once ``body`` was over, "not raised" where it never came; stderr beside it otherwise."""
    code = ("import os, signal, sys, time\n"
            "from fluxpilot.experiments.signals import interrupts_recorded\n" + setup +
            "try:\n    with interrupts_recorded() as request:\n        " + body + "\n"
            "        time.sleep(5)\n    print('not raised')\nexcept KeyboardInterrupt:\n"
            "    print('raised after:', " + shown + ", request.name)\n")
    r = _python_module(tmp_path, name, code)
    return r.stdout.strip() + ("" if r.stdout.strip() else r.stderr)


def test_an_interrupt_inside_numba_or_llvmlite_is_raised_once_back_in_our_code(tmp_path):
    # raised in llvmlite's callbacks from C while numba compiled a kernel, it was reported
    # as "Exception ignored" and the command went on to exit 0 (or freeing the half-built
    # module segfaulted); a frame of those packages is stood in for by its module name
    setup = ("g = {'__name__': 'llvmlite.binding.shim', 'os': os, 'signal': signal, "
             "'time': time}\n"
             "exec('def busy():\\n    os.kill(os.getpid(), signal.SIGINT)\\n"
             "    t = time.perf_counter()\\n    while time.perf_counter() - t < 0.3:\\n"
             "        pass\\n    return True\\n', g)\n"
             "done = False\n")
    said = _raised_after(tmp_path, "compiler_interrupt", setup, "done = g['busy']()", "done")
    assert said == "raised after: True SIGINT", said


def test_holding_signals_gives_every_handler_and_the_mask_back(monkeypatch):
    # a second Ctrl-C as SIGINT's handler was put back had left SIGTERM's recorder in place
    # (swallowing every later SIGTERM) and both signals masked
    from fluxpilot import files

    def state():
        return (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM),
                signal.pthread_sigmask(signal.SIG_BLOCK, []))

    before = state()
    with files._signals_held():
        assert files.signals_held_now()
        assert {signal.SIGINT, signal.SIGTERM} <= state()[2]
    assert state() == before and not files.signals_held_now()
    real = signal.signal
    calls = []

    def interrupted(s, h):          # a signal that was waiting raises as soon as SIGINT's is in
        calls.append(s)
        real(s, h)
        if len(calls) == 1:
            raise KeyboardInterrupt
    monkeypatch.setattr(files.signal, "signal", interrupted)
    with pytest.raises(KeyboardInterrupt):
        files._put_back([(signal.SIGINT, before[0]), (signal.SIGTERM, before[1])])
    assert calls == [signal.SIGINT, signal.SIGTERM]


_HELD_PRELUDE = (
    "import os, signal, sys, threading, time\n"
    "from fluxpilot import files\n"
    "h = threading.Thread(target=threading.Event().wait, daemon=True); h.start()\n"
    "def spin(t):\n    e = time.time() + t\n    while time.time() < e:\n        pass\n")
"""The start of the held-signal scripts: a helper thread (the kernel may hand it a signal
meant for the process, as an OpenBLAS worker) and a busy wait that runs bytecode."""


def test_a_signal_held_back_is_raised_once_and_not_carried_to_a_later_block(tmp_path):
    # the second of two signals raised out of the mask's restore, before the first was taken
    # from the deferred list: a later block, in a process whose handler was gone, raised a
    # KeyboardInterrupt nobody sent; and outside the command line (Python's own handler) a
    # Ctrl-C in the block was not held at all, leaving the temporary file
    code = _HELD_PRELUDE + (
        "from fluxpilot.experiments.signals import interrupts_recorded\n"
        "raised = 0\n"
        "with interrupts_recorded():\n"
        "    try:\n"
        "        with files._signals_held():\n"
        "            signal.pthread_kill(h.ident, signal.SIGINT); spin(0.05)\n"
        "            signal.pthread_kill(threading.main_thread().ident, signal.SIGINT)\n"
        "            spin(0.05)\n"
        "    except KeyboardInterrupt:\n"
        "        raised += 1\n"
        "    spin(0.2)\n"
        "print('deferred', files._DEFERRED, 'raised', raised)\n"
        "with files._signals_held():\n"
        "    pass\n"
        "print('later block quiet')\n"
        "os.mkdir('out')\n"
        "try:\n"
        "    with files._signals_held():\n"
        "        signal.pthread_kill(h.ident, signal.SIGINT); spin(0.05)\n"
        "        open('out/tmp', 'w').close()\n"
        "        made = True\n"
        "except KeyboardInterrupt:\n"
        "    print('plain python: raised after the block', made)\n")
    r = _python_module(tmp_path, "held_twice", code)
    assert r.stdout.splitlines() == ["deferred [] raised 1", "later block quiet",
                                     "plain python: raised after the block True"], \
        r.stdout + r.stderr


def test_held_signals_nested_two_kinds_and_one_as_the_block_starts(tmp_path):
    # a signal in a nested block had been dropped, a SIGTERM after a SIGINT in one block
    # lost, and one raised as the block set the mask had left the thread masked for good
    # and the block count at -1 (every later block then held nothing)
    code = _HELD_PRELUDE + (
        "def state():\n"
        "    return (signal.pthread_sigmask(signal.SIG_BLOCK, []), files._HELD[0],\n"
        "            list(files._DEFERRED))\n"
        "before = state()\n"
        "try:\n"
        "    with files._signals_held():\n"
        "        with files._signals_held():\n"
        "            signal.pthread_kill(h.ident, signal.SIGINT); spin(0.05)\n"
        "except KeyboardInterrupt:\n"
        "    print('nested: raised')\n"
        "terms = []\n"
        "signal.signal(signal.SIGTERM, lambda s, f: terms.append(s))\n"
        "try:\n"
        "    with files._signals_held():\n"
        "        signal.pthread_kill(h.ident, signal.SIGINT); spin(0.05)\n"
        "        signal.pthread_kill(h.ident, signal.SIGTERM); spin(0.05)\n"
        "except KeyboardInterrupt:\n"
        "    print('two kinds: raised, SIGTERM handled', len(terms))\n"
        "signal.signal(signal.SIGTERM, signal.SIG_DFL)\n"
        "fired = []\n"
        "def prof(frame, event, arg):\n"
        "    if (event == 'c_return' and getattr(arg, '__name__', '') == 'pthread_sigmask'\n"
        "            and len(fired) == 1):\n"
        "        signal.pthread_kill(h.ident, signal.SIGINT); time.sleep(0.02)\n"
        "    if event == 'c_return' and getattr(arg, '__name__', '') == 'pthread_sigmask':\n"
        "        fired.append(1)\n"
        "sys.setprofile(prof)\n"
        "try:\n"
        "    with files._signals_held():\n"
        "        sys.setprofile(None)\n"
        "except KeyboardInterrupt:\n"
        "    sys.setprofile(None)\n"
        "    print('as it starts: raised')\n"
        "print('state kept', state() == before)\n")
    r = _python_module(tmp_path, "held_kinds", code)
    assert r.stdout.splitlines() == ["nested: raised", "two kinds: raised, SIGTERM handled 1",
                                     "as it starts: raised", "state kept True"], \
        r.stdout + r.stderr


def test_an_interrupt_right_after_a_temporary_file_is_made_leaves_no_file(tmp_path):
    # a SIGINT between making the writability probe (or the atomic write's temporary file)
    # and the code that removes it had left .fluxpilot-probe.XXXXXXXX in the output folder
    (tmp_path / "o").mkdir()
    for prefix in ("probe", ".p.csv."):
        code = ("import os, signal, tempfile\nimport fluxpilot.files as F\n"
                "real = tempfile.mkstemp\n"
                "def mk(*a, **k):\n    r = real(*a, **k)\n"
                f"    if {prefix!r} in k.get('prefix', ''):\n"
                "        os.kill(os.getpid(), signal.SIGINT)\n    return r\n"
                "F.tempfile.mkstemp = mk\nfrom fluxpilot.cli.main import main\n"
                f"print(main(['plan', 'grid', '--start', 'upwind', '--out', "
                f"{str(tmp_path / 'o' / 'p.csv')!r}]))\n")
        r = _python_module(tmp_path, f"held_{prefix.strip('.').replace('.', '_')}", code)
        assert r.stdout.strip() == "130", r.stdout + r.stderr
        assert list((tmp_path / "o").iterdir()) == [], r.stderr


# -- 5. no dead-end folders ------------------------------------------------------------------

def _training_past_its_first_checkpoint(out: Path) -> subprocess.Popen:
    """A 400,000-episode training into ``out``, once its first checkpoint is written."""
    p = subprocess.Popen([sys.executable, "-m", "fluxpilot", "train", "--reward", "kl", "--out",
                          str(out), "--episodes", "400000", "--batch", "1000",
                          "--checkpoint-every", "1000", "--quiet"],
                         stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 60
    while not (out / "checkpoint.npz").exists() and time.time() < deadline:
        time.sleep(0.05)
    return p


def test_sigterm_writes_a_checkpoint_like_sigint(tmp_path):
    out = tmp_path / "run"
    p = _training_past_its_first_checkpoint(out)
    p.send_signal(signal.SIGTERM)
    err = p.communicate(timeout=60)[1]
    assert p.returncode == 143, err
    assert "SIGTERM" in err and "--resume" in err and "Traceback" not in err
    info = json.loads((out / "run.json").read_text())
    assert info["status"] == "interrupted" and info["signal"] == "SIGTERM"
    assert 0 < info["episodes_done"] < 400000


def test_a_scenario_file_edited_while_the_run_trains_still_resumes(tmp_path):
    # the checkpoint had hashed the edited file, which the next header wrote back: "Continue
    # with --resume" was then refused for another scenario.toml
    out = tmp_path / "run"
    p = _training_past_its_first_checkpoint(out)
    f = out / "scenario.toml"
    f.write_text(f.read_text().replace("wind_speed_m_s = 4.0", "wind_speed_m_s = 7.0"))
    time.sleep(0.3)                      # a few more checkpoints after the edit
    p.send_signal(signal.SIGINT)
    err = p.communicate(timeout=60)[1]
    assert p.returncode == 130, err
    assert "wind_speed_m_s = 4.0" in f.read_text()          # the run's own text, back
    code, _, err = _run(["train", "--resume", "--out", out, "--episodes", "400000", "--quiet"])
    assert code == 0, err


def test_resume_without_a_checkpoint_trains_from_the_start(run_dir, tmp_path):
    folder = _unfinished(run_dir, tmp_path / "run", status="running", checkpoint=False)
    code, out, err = _run(["train", "--resume", "--out", folder, "--quiet"])
    assert code == 0, err
    assert "no checkpoint was written yet" in err
    np.testing.assert_array_equal(np.load(folder / "q_table.npz")["q"],
                                  np.load(run_dir / "q_table.npz")["q"])


def test_a_rerun_with_other_settings_keeps_an_unfinished_checkpoint(run_dir, tmp_path):
    # an interrupted training's checkpoint is work: other settings do not discard it unasked
    folder = _unfinished(run_dir, tmp_path / "run")
    before = (folder / "checkpoint.npz").read_bytes()
    code, _, err = _run(["train", "--reward", "entropy", "--out", folder, *SMALL])
    _one_line_refusal(code, err)
    # naming what differs: it had said "of another scenario or other settings" only
    assert ("(500 episodes, a checkpoint) of other settings than those given (reward "
            "'kl', not 'entropy')") in err
    assert "--resume continues it" in err and "--force starts over" in err
    assert (folder / "checkpoint.npz").read_bytes() == before
    code, _, err = _run(["train", "--agent", "ppo", "--reward", "crps", "--out", folder,
                         "--episodes", "4096", "--quiet"])
    _one_line_refusal(code, err)
    # another agent kind's: the message names the agent that continues it
    assert "of the 'qlearning' agent; fluxpilot train --agent 'qlearning' --resume" in err
    assert (folder / "checkpoint.npz").read_bytes() == before
    # the same settings continue it; --force starts over
    code, _, err = _run(["train", "--reward", "entropy", "--out", folder, *SMALL, "--force"])
    assert code == 0, err
    assert json.loads((folder / "run.json").read_text())["reward"] == "entropy"


def test_a_studys_own_training_of_other_settings_is_kept_unless_forced(run_dir, tmp_path):
    # a rerun of an interrupted reproduction with another --seed (or --quick after a full
    # run) had trained its finished and checkpointed trainings again without a word, under
    # a note saying "finished trainings are kept"
    from fluxpilot.agents.qlearning import QLearningConfig
    from fluxpilot.config.scenario import PAPER
    from fluxpilot.experiments.runs import RunFolder, open_training
    from fluxpilot.files import OutputExistsError

    other = QLearningConfig(reward="entropy", episodes=1000, batch=500)
    folder = RunFolder(_unfinished(run_dir, tmp_path / "run"))
    before = (tmp_path / "run" / "checkpoint.npz").read_bytes()
    with folder.lock(), pytest.raises(OutputExistsError,
                                      match=r"of other settings than those given \(reward "):
        open_training(folder, scenario=PAPER, config=other, reuse_complete=True)
    assert (tmp_path / "run" / "checkpoint.npz").read_bytes() == before
    with folder.lock():
        start = open_training(folder, scenario=PAPER, config=other, reuse_complete=True,
                              force=True)
    assert start.state is None and not start.complete
    assert not (tmp_path / "run" / "checkpoint.npz").exists()
    done = RunFolder(_copy(run_dir, tmp_path / "done"))
    with done.lock(), pytest.raises(OutputExistsError, match="holds a complete training of "
                                    "other settings than those given .reward 'kl', not "
                                    "'entropy'.*pass --force to start it over"):
        open_training(done, scenario=PAPER, config=other, reuse_complete=True)


def _unreadable(monkeypatch, target: Path) -> None:
    """open() of ``target`` raises PermissionError, as a file of mode 000 does to a user who
    is not root (the suite may run as root, whom chmod does not stop)."""
    import builtins

    real = builtins.open

    def guarded(file, *args, **kw):
        if isinstance(file, (str, os.PathLike)) and Path(file).resolve() == target.resolve():
            raise PermissionError(errno.EACCES, "Permission denied", str(file))
        return real(file, *args, **kw)

    monkeypatch.setattr(builtins, "open", guarded)


def test_a_studys_complete_training_it_cannot_read_now_is_refused_not_deleted(run_dir, tmp_path,
                                                                              monkeypatch):
    # a rerun of the reproduction read an unreadable q_table.npz (no permission, out of
    # memory) as a damaged training, and deleted the complete training without a word
    from fluxpilot.experiments.runs import RunFolder, load_run, open_training
    from fluxpilot.errors import InputFileError

    done = RunFolder(_copy(run_dir, tmp_path / "done"))
    run = load_run(done.path)
    before = sorted(p.name for p in done.path.iterdir())
    _unreadable(monkeypatch, done.path / "q_table.npz")
    with done.lock(), pytest.raises(InputFileError,
                                    match=r"q_table.npz: cannot be read \(Permission denied"):
        open_training(done, scenario=run.scenario, config=run.config, reuse_complete=True)
    assert sorted(p.name for p in done.path.iterdir()) == before


def test_a_checkpoint_that_cannot_be_read_now_is_refused_not_started_over(run_dir, tmp_path,
                                                                          monkeypatch):
    # plain train had taken it for a broken checkpoint and started the training over
    folder = _unfinished(run_dir, tmp_path / "run")
    before = (folder / "checkpoint.npz").read_bytes()
    _unreadable(monkeypatch, folder / "checkpoint.npz")
    code, _, err = _run(["train", "--reward", "kl", "--out", folder, *SMALL])
    assert code == 2 and "checkpoint.npz: cannot be read (Permission denied)" in err, err
    monkeypatch.undo()
    assert (folder / "checkpoint.npz").read_bytes() == before
    assert json.loads((folder / "run.json").read_text())["status"] == "interrupted"


def test_running_out_of_memory_reading_an_npz_is_not_called_a_damaged_file(tmp_path,
                                                                         monkeypatch):
    # load_npz had caught MemoryError as "not a readable .npz array file": a sound
    # checkpoint or Q-table was called damaged (and a study's replaced). A header that
    # claims more than its member holds, numpy's own cause of it, is refused before reading
    from fluxpilot.errors import InputFileError
    from fluxpilot.files import load_npz

    np.savez(tmp_path / "a.npz", q=np.zeros(3))

    def no_memory(*args, **kw):
        raise MemoryError("Unable to allocate 8 GiB")

    monkeypatch.setattr(np.lib.format, "read_array", no_memory)
    with pytest.raises(MemoryError):
        load_npz(tmp_path / "a.npz")
    monkeypatch.undo()
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, {"descr": "<f8", "fortran_order": False,
                                                  "shape": (10**11,)})
    with zipfile.ZipFile(tmp_path / "lie.npz", "w") as z:
        z.writestr("q.npy", header.getvalue() + bytes(16))
    with pytest.raises(InputFileError, match=r"lie.npz: not a readable .npz array file \(its "
                       r"header's shape \(100000000000,\) of float64 needs 800,000,000,000 "
                       "bytes, and the member holds 144"):
        load_npz(tmp_path / "lie.npz")


def test_a_reproduction_of_other_settings_is_refused_without_saying_it_continues(run_dir,
                                                                                  tmp_path):
    # "continuing the unfinished reproduction in it" had come first, then the refusal
    out = tmp_path / "rq"
    (out / "runs").mkdir(parents=True)
    _copy(run_dir, out / "runs" / "rl-crps")
    code, _, err = _run(["reproduce", "--quick", "--out", out])
    _one_line_refusal(code, err)
    assert "other settings than those given" in err and "continuing" not in err


def test_another_agents_training_is_not_resumed_as_ours(run_dir, tmp_path):
    folder = _unfinished(run_dir, tmp_path / "run")
    code, _, err = _run(["train", "--agent", "ppo", "--resume", "--out", folder])
    _one_line_refusal(code, err)
    assert "holds a training of the 'qlearning' agent, not ppo: resume it with --agent " \
        "qlearning" in err


@pytest.mark.parametrize("change, fragment", [
    ({"sha256": "x"}, "records no SHA-256 for scenario.toml"),
    ({"sha256": {}}, "records no SHA-256 for scenario.toml"),
    ({"format": 99}, "format = 99 is not one this fluxpilot reads (1 to 3)"),
    ({"format": "3"}, "format = '3' is not one"),
])
def test_a_run_json_that_skips_its_integrity_check_is_refused(run_dir, tmp_path, change,
                                                             fragment):
    folder = _copy(run_dir, tmp_path / "run")
    info = json.loads((folder / "run.json").read_text())
    info.update(change)
    (folder / "run.json").write_text(json.dumps(info))
    code, _, err = _run(["policy", folder, "--start", "upwind"])
    _one_line_refusal(code, err)
    assert fragment in err


def test_a_refused_reward_leaves_no_folder_and_keeps_a_finished_run(run_dir, tmp_path):
    code, _, err = _run(["train", "--reward", "crps", "--scenario", "survey", "--out",
                         tmp_path / "new", *SMALL])
    _one_line_refusal(code, err)
    assert not (tmp_path / "new").exists()
    done = _copy(run_dir, tmp_path / "done")
    files = sorted(p.name for p in done.iterdir())
    code, _, err = _run(["train", "--reward", "crps", "--scenario", "survey", "--out", done,
                         *SMALL, "--force"])
    _one_line_refusal(code, err)
    assert sorted(p.name for p in done.iterdir()) == files


def test_a_plain_rerun_takes_over_an_unfinished_folder_and_says_so(run_dir, tmp_path):
    folder = _unfinished(run_dir, tmp_path / "run", status="running", checkpoint=False)
    (folder / ".run.json.x1y2.json").write_text("{")  # a killed atomic write's leftover
    code, _, err = _run(["train", "--reward", "kl", "--out", folder, *SMALL])
    assert code == 0, err
    assert "starting it over" in err
    assert sorted(p.name for p in folder.iterdir()) == ["learning_curve.npz", "q_table.npz",
                                                         "run.json", "scenario.toml"]
    np.testing.assert_array_equal(np.load(folder / "q_table.npz")["q"],
                                  np.load(run_dir / "q_table.npz")["q"])
    # a complete folder is still refused without --force
    _one_line_refusal(*_run(["train", "--reward", "kl", "--out", folder, *SMALL])[::2])


def test_a_folder_being_written_by_another_process_is_refused(tmp_path):
    folder = tmp_path / "run"
    folder.mkdir()
    fd = os.open(folder, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # as a running `fluxpilot train` does
        code, _, err = _run(["train", "--reward", "kl", "--out", folder, "--force", *SMALL])
        _one_line_refusal(code, err)
        assert "another fluxpilot process" in err and not any(folder.iterdir())
    finally:
        os.close(fd)
    assert _run(["train", "--reward", "kl", "--out", folder, "--force", *SMALL])[0] == 0


def test_files_that_do_not_belong_together_do_not_load(run_dir, tmp_path):
    folder = _copy(run_dir, tmp_path / "edited")
    toml = folder / "scenario.toml"
    toml.write_text(toml.read_text().replace("wind_speed_m_s = 4.0", "wind_speed_m_s = 4.5"))
    code, _, err = _run(["policy", folder, "--start", "upwind"])
    _one_line_refusal(code, err)
    assert "scenario.toml: does not match the run.json" in err
    other = tmp_path / "other"
    assert _run(["train", "--reward", "kl", "--out", other, "--seed", "1", *SMALL])[0] == 0
    mixed = _copy(run_dir, tmp_path / "mixed")
    shutil.copy(other / "q_table.npz", mixed / "q_table.npz")
    code, _, err = _run(["policy", mixed, "--start", "upwind"])
    _one_line_refusal(code, err)
    assert "q_table.npz: does not match the run.json" in err


# -- 6. what a newcomer tripped over ---------------------------------------------------------

def test_the_progress_bar_fits_the_terminal_and_is_plain_on_a_dumb_one(monkeypatch):
    from fluxpilot.experiments.progress import Progress

    class Tty(io.StringIO):
        def isatty(self):
            return True

    monkeypatch.setenv("TERM", "xterm")
    for columns in (40, 60, 80, 120):
        monkeypatch.setenv("COLUMNS", str(columns))
        stream = Tty()
        bar = Progress(1_500_000, desc="train entropy", unit="ep", stream=stream)
        bar.update(750_000, eps="0.316", reward="-12.3456")
        line = stream.getvalue().removeprefix("\r").removesuffix("\x1b[K")
        assert 10 < len(line) < columns, (columns, line)
    monkeypatch.setenv("TERM", "dumb")
    stream = Tty()
    Progress(10, desc="x", stream=stream).update(5)
    assert "\r" not in stream.getvalue() and "\x1b" not in stream.getvalue()
    assert stream.getvalue().endswith("\n")


def test_the_progress_bar_measures_the_terminal_it_draws_on(monkeypatch):
    # shutil measures stdout's terminal: with stdout redirected (--json > out.json), a bar
    # on a 40-column terminal's stderr had been drawn 80 wide, and every redraw wrapped
    import fcntl
    import pty
    import struct
    import termios

    from fluxpilot.experiments.progress import Progress

    monkeypatch.delenv("COLUMNS", raising=False)
    monkeypatch.setenv("TERM", "xterm")
    leader, follower = pty.openpty()
    try:
        fcntl.ioctl(follower, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 40, 0, 0))
        with open(follower, "w", closefd=False) as tty:
            bar = Progress(1_500_000, desc="train entropy", unit="ep", stream=tty)
            bar.update(750_000, eps="0.316", reward="-12.3456")
            bar.close()
        text = os.read(leader, 4096).decode()
    finally:
        os.close(leader)
        os.close(follower)
    line = text.split("\r")[1].split("\x1b[K")[0]
    assert 10 < len(line) < 40, line
    from fluxpilot.experiments.progress import terminal_columns

    monkeypatch.setenv("COLUMNS", "55")                 # where set, as shutil reads it
    assert terminal_columns(io.StringIO()) == 55
    monkeypatch.delenv("COLUMNS")
    assert terminal_columns(io.StringIO(), 100) >= 1   # no descriptor: shutil's fallback


def test_a_slow_progress_shows_its_rate_in_two_digits(monkeypatch):
    from fluxpilot.experiments import progress

    monkeypatch.setenv("TERM", "dumb")
    # the first row after 60 s of start-up, then 5 rows in 25 s: 0.2 rows/s, not "0 rows/s",
    # and not the 6 rows in 85 s that would count the start-up as the work's pace
    clock = iter([0.0, 60.0, 85.0])
    monkeypatch.setattr(progress.time, "perf_counter", lambda: next(clock))
    stream = io.StringIO()
    bar = progress.Progress(33, desc="evaluate", unit="rows", stream=stream, interval=0.0)
    bar.update(1)
    assert "1/33 rows (3%), ? rows/s  ETA ?" in stream.getvalue()   # one row: no pace yet
    bar.update(6)
    assert "0.2 rows/s" in stream.getvalue() and "ETA 2:15" in stream.getvalue()


def test_a_first_batch_that_is_long_in_coming_is_said_once(monkeypatch, tmp_path):
    # a survey evaluation on a fresh kernel cache had printed nothing for over 100 s: the
    # kernels compile inside its first step, before the bar's first update
    import threading

    from fluxpilot.experiments import progress

    monkeypatch.setenv("TERM", "dumb")
    monkeypatch.setattr(progress, "WAITING_NOTE_S", 0.05)
    stream = io.StringIO()
    bar = progress.Progress(10, desc="evaluate", unit="steps", stream=stream, interval=0.0,
                            waiting=progress.FIRST_BATCH_NOTE)
    deadline = time.monotonic() + 10.0
    while not stream.getvalue() and time.monotonic() < deadline:
        time.sleep(0.01)
    assert stream.getvalue() == ("evaluate: the first batch is still running (on a first run "
                                 "after an install, the numerical kernels compile in it: a "
                                 "minute or two)\n")
    bar.update(10)
    bar.close()
    assert stream.getvalue().count("\n") == 2 and "10/10 steps" in stream.getvalue()
    # said only where no update has come, and never after the bar is closed, whose timer
    # ends with it
    for came in (True, False):
        stream = io.StringIO()
        bar = progress.Progress(10, desc="x", stream=stream, interval=0.0, waiting="late")
        timer = bar._timer
        bar.update(1) if came else bar.close()
        time.sleep(0.2)
        assert "late" not in stream.getvalue()
        bar.close()
        timer.join(1.0)
        assert not timer.is_alive()
    monkeypatch.setattr(progress, "WAITING_NOTE_S", 60.0)
    bar = progress.Progress(10, desc="x", stream=io.StringIO(), waiting="late")
    timer = bar._timer
    bar.close()
    timer.join(1.0)
    assert not timer.is_alive()                 # cancelled, not left to wait its minute
    monkeypatch.setattr(progress, "WAITING_NOTE_S", 0.05)
    # evaluate and train give it (the first step held back)
    from fluxpilot.agents import baselines

    slow = baselines.GridSurvey.act

    held = [0.3]

    def act(self, *args):
        time.sleep(held.pop() if held else 0.0)        # the first step only
        return slow(self, *args)

    monkeypatch.setattr(baselines.GridSurvey, "act", act)
    monkeypatch.setattr(sys.modules["fluxpilot.cli.main"], "EVALUATION_BAR_DELAY_S", 0.01)
    said = io.StringIO()
    monkeypatch.setattr(sys, "stderr", said)
    assert main(["evaluate", "grid", "--start", "upwind", "--flights", "4"]) == 0
    assert said.getvalue().startswith("evaluate: the first batch is still running")
    # and train, each agent: its first batch held back the same way
    from fluxpilot.env.dynamics import SamplingDynamics

    reset = SamplingDynamics.reset

    def slow_reset(self, *args, **kwargs):
        time.sleep(held.pop() if held else 0.0)
        return reset(self, *args, **kwargs)

    monkeypatch.setattr(SamplingDynamics, "reset", slow_reset)
    for agent, flags in (("qlearning", ["--episodes", "1", "--batch", "1"]),
                         ("ppo", ["--episodes", "512", "--flights", "256"])):
        held[:] = [0.3]
        said.seek(0)
        said.truncate()
        assert main(["train", "--agent", agent, "--reward", "kl", *flags, "--out",
                     str(tmp_path / agent)]) == 0, said.getvalue()
        assert said.getvalue().startswith("train ") and "the first batch is still running " \
            "(on a first run after an install" in said.getvalue().splitlines()[0]
    assert not [t for t in threading.enumerate() if isinstance(t, threading.Timer)]


def test_dash_is_stdin_for_logs_and_stdout_for_out(monkeypatch, tmp_path):
    code, log, err = _run(["simulate", "optimal", "--start", "upwind", "--flux", "250",
                           "--out", "-"])
    assert code == 0 and log.startswith("x_m,y_m,z_m,") and "simulated" in err
    assert not (Path.cwd() / "-").exists()
    code, out, err = _run(["infer", "-", "--json"], stdin=log.encode(), monkeypatch=monkeypatch)
    assert code == 0, err
    assert json.loads(out)["readings"] == 192
    code, out, _ = _run(["next", "optimal", "--log", "-", "--json"], stdin=log.encode()[:2000],
                        monkeypatch=monkeypatch)
    assert code == 0 and json.loads(out)["observations"] >= 1
    code, out, _ = _run(["plan", "grid", "--start", "upwind", "--out", "-"])
    assert code == 0 and out.startswith("waypoint,")


def test_plot_writes_the_format_its_extension_names(tmp_path):
    for ext, magic in ((".png", b"\x89PNG"), (".pdf", b"%PDF"), (".svg", b"<?xml"),
                       (".SVG", b"<?xml")):
        out = tmp_path / f"field{ext}"
        assert _run(["field", "--plot", out, "--force"])[0] == 0
        assert out.read_bytes().startswith(magic), ext


def test_plot_refuses_an_extension_it_cannot_write(tmp_path):
    for name in ("field.jpg", "field", "field.png.txt"):
        code, _, err = _run(["field", "--plot", tmp_path / name])
        _one_line_refusal(code, err)
        assert "PNG, PDF or SVG" in err
    assert not list(tmp_path.iterdir())


def test_every_command_that_prints_results_has_json(tmp_path, run_dir):
    log = tmp_path / "f.csv"
    assert _run(["simulate", "grid", "--start", "upwind", "--flux", "250", "--out", log])[0] == 0
    commands = [
        ["field"], ["scenario"], ["policy", "grid", "--start", "upwind"],
        ["evaluate", "grid", "--start", "upwind", "--flights", "50"],
        ["simulate", "grid", "--start", "upwind", "--flux", "250", "--out", tmp_path / "g.csv"],
        ["infer", log], ["next", "grid", "--log", log],
        ["plan", "grid", "--start", "upwind", "--out", tmp_path / "p.csv"],
        ["train", "--reward", "kl", "--out", tmp_path / "r", *SMALL],
    ]
    for argv in commands:
        code, out, err = _run(argv + ["--json"])
        assert code == 0, (argv, err)
        json.loads(out, parse_constant=lambda c: pytest.fail(f"{argv}: {c} in JSON"))


def test_json_never_holds_nan_or_infinity(capsys):
    from fluxpilot.cli.main import print_json

    print_json({"a": float("nan"), "b": [np.inf, -np.inf, 1.0], "c": np.array([np.nan, 2.0])})
    text = capsys.readouterr().out
    assert json.loads(text) == {"a": None, "b": [None, None, 1.0], "c": [None, 2.0]}


def test_plan_and_next_warn_when_the_policy_never_reaches_the_plume(tmp_path):
    far = "path:" + ";".join(["9,9"] * 16)
    code, out, err = _run(["plan", far, "--start", "9,9"])
    assert code == 0 and "never reaches the plume" in err and "warning" not in out
    assert _run(["plan", far, "--start", "9,9", "--strict"])[0] == 3
    log = tmp_path / "far.csv"
    log.write_text("x_m,y_m,z_m,co2_ppm\n" + "950,950,10,400.5\n" * 12)
    code, _, err = _run(["next", far, "--log", log])
    assert code == 0 and "never reaches the plume" in err
    code, _, err = _run(["plan", "optimal", "--start", "upwind"])
    assert code == 0 and "warning" not in err
    # at 50 m/s no single observation's signal reaches the noise, but the 16 of the path
    # together do (CRPS 84.7 -> 24.4): it had been told to "choose another start or policy"
    windy = tmp_path / "windy.toml"
    windy.write_text("[weather]\nwind_speed_m_s = 50.0\n")
    code, _, err = _run(["plan", "optimal", "--start", "upwind", "--scenario", windy])
    assert code == 0 and "warning" not in err
    # and where no path can, it says so rather than send the user to another policy
    windy.write_text("[weather]\nwind_speed_m_s = 50.0\n[sensor]\nnoise_sd_ppm = 2000.0\n")
    code, _, err = _run(["plan", "optimal", "--start", "upwind", "--scenario", windy])
    assert code == 0 and "never reaches the plume" in err and "no path can: 16 observations" in err
    assert "another start" not in err
    # next judges the one flight, flown part and plan's rest: the flown cells beside the
    # whole plan had counted 32 observations, and a path plan warns of went quiet
    windy.write_text("[sensor]\nnoise_sd_ppm = 1100.0\n")
    code, _, err = _run(["plan", "optimal", "--start", "upwind", "--scenario", windy])
    assert code == 0 and "reach 0.89 of the noise sd" in err
    flown = tmp_path / "flown.csv"
    assert _run(["simulate", "optimal", "--start", "upwind", "--flux", "100", "--scenario",
                 windy, "--out", flown])[0] == 0
    lines = flown.read_text().splitlines(keepends=True)
    half = tmp_path / "half.csv"
    half.write_text("".join(lines[:97]))                   # 8 of the 16 observations
    for log in (flown, half):
        code, _, err = _run(["next", "optimal", "--log", log, "--scenario", windy])
        assert code == 0 and "reach 0.89 of the noise sd" in err, err
    # a figure below 1 is never printed as 1 (0.998 had read "reach 1 of the noise sd")
    code, _, err = _run(["plan", "random", "--start", "downwind"])
    assert "reach 1 of" not in err


def test_counts_take_the_thousands_separators_help_prints():
    from fluxpilot.cli.argtypes import positive_int

    assert positive_int("1,500,000") == positive_int("1_500_000") == 1_500_000
    for bad in ("1,50,000", "1,5", ",100", "1e6"):
        with pytest.raises(Exception):
            positive_int(bad)
    code, _, err = _run(["train", "--reward", "kl", "--episodes", "1,500,000", "--resume",
                         "--force"])
    assert code == 2 and "exclude each other" in err   # parsed, then refused for the flags


def test_help_shows_a_single_percent_sign():
    r = _cli("infer", "--help")
    assert r.returncode == 0 and "90% credible" in r.stdout.replace("\n", " ")
    assert "%%" not in r.stdout


def test_an_unknown_option_is_blamed_on_its_command_and_its_help():
    # argparse reports leftovers from the top parser: "fluxpilot: error ... see `fluxpilot
    # --help`", a page that lists no command's options
    for argv, command in ((["field", "--bogus"], "field"), (["field", "extra"], "field"),
                          (["next", "tomax", "--log", "x.csv", "--sequential"], "next"),
                          (["--bogus", "field"], "")):      # fluxpilot's own, before it
        with pytest.raises(SystemExit) as exit_, contextlib.redirect_stderr(io.StringIO()) as e:
            main(argv)
        err = e.getvalue()
        name = f"fluxpilot {command}".strip()
        assert exit_.value.code == 2 and err.startswith(f"{name}: error: unrecog")
        assert f"see `{name} --help`" in err


def test_scenario_help_offers_a_run_folder_only_where_one_is_taken():
    for command, takes_run in (("field", False), ("scenario", False), ("infer", False),
                               ("evaluate", True), ("plan", True), ("next", True)):
        help_text = " ".join(_cli(command, "--help").stdout.split())
        assert ("a run folder's own scenario" in help_text) is takes_run, command


def test_argparse_refusals_are_one_line():
    r = _cli("train", "--episodes", "many")
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "usage" not in r.stderr


def test_a_large_grids_small_probabilities_are_not_printed_as_zero(tmp_path):
    # three decimals read "P(true cell) 0.000 +- 0.000" for every policy from 50 x 50 on
    f = tmp_path / "sv50.toml"
    f.write_text(SURVEY_GRID.format(n=50))
    code, out, _ = _run(["evaluate", "tomax", "--scenario", f, "--start", "upwind",
                         "--flights", "4"])
    assert code == 0
    p = re.search(r"P\(true cell\)\s+(\S+) \+- (\S+)", out)
    assert p and float(p.group(1)) > 0 and p.group(1) != "0.000", out


def test_a_learning_curves_teacher_episodes_are_drawn_apart_from_the_policys():
    # PPO's first teacher_episodes are flown by infotaxis (cloned): they had been drawn as
    # PPO's early returns, the moving average straddling the switch
    from fluxpilot.viz.figures import learning_curves_figure

    r = np.r_[np.full(400, -1.0), np.full(600, -3.0)]
    fig = learning_curves_figure({"ppo": r, "dqn": np.full(1000, -2.0)}, window=50,
                                 ylabel="return", taught={"ppo": 400})
    ax = fig.axes[0]
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert labels[0] == "ppo (faint: its first 400 episodes, flown by the teacher)"
    faint, own = ax.lines[0], ax.lines[1]
    assert faint.get_alpha() == 0.4 and faint.get_xdata().max() <= 400
    assert own.get_xdata().min() > 400 and np.allclose(own.get_ydata(), -3.0)


def test_a_large_grids_maps_draw_no_cell_edges():
    # white edges of 0.2-0.3 pt covered cells a pixel or two wide: a 200 x 200 grid's map was
    # white, and its one probable cell could not be seen
    from fluxpilot.viz.figures import field_figure
    from fluxpilot.viz.location import location_maps_figure

    for n, edged in ((10, True), (61, False)):
        s = PAPER.replace(grid=dataclasses.replace(PAPER.grid, nx=n, ny=n))
        mesh = field_figure(s, 250.0).axes[0].collections[0]
        assert bool(mesh.get_linewidth()[0] > 0) is edged, n
        p = np.full((n, n), 1.0 / n**2)
        fig = location_maps_figure(s, np.array([[0, 0], [1, 0]]), {2: p}, true_cell=(1, 1))
        assert bool(fig.axes[0].collections[0].get_linewidth()[0] > 0) is edged, n


def test_figures_use_the_papers_colours_names_and_hover_counts():
    from matplotlib.colors import to_hex

    from fluxpilot.experiments.vanhove2023 import START_COLOURS
    from fluxpilot.viz.figures import crps_by_step_figure, reward_figure

    assert START_COLOURS == {"upwind": "#d95f02", "crosswind": "#1b9e77",
                             "downwind": "#7570b3"}
    up = [(0, 9), (1, 9), (1, 8), (1, 7), (2, 7)] + [(2, 7)] * 11
    down = [(9, 0)] + [(x, 0) for x in range(8, 1, -1)] + [(2, y) for y in range(1, 8)] + [(2, 7)]
    paths = {"upwind (0, 9)": up, "downwind (9, 0)": down}
    post = {k: (np.log([250.0]), np.array([0.1])) for k in paths}
    fig = reward_figure(PAPER, "t", paths, up, post, flux=250.0,
                        colours={"upwind (0, 9)": START_COLOURS["upwind"],
                                 "downwind (9, 0)": START_COLOURS["downwind"]})
    lines = {ln.get_label(): ln for ln in fig.axes[0].get_lines()}
    assert to_hex(lines["upwind (0, 9)"].get_color()) == "#d95f02"
    assert to_hex(lines["downwind (9, 0)"].get_color()) == "#7570b3"
    texts = [t.get_text() for t in fig.axes[0].texts]
    assert "\u00d712" in texts and "\u00d72" in texts   # hover counts at the hotspot
    rows = [{"policy": p, "start": "upwind", "crps_by_step": list(range(16, 0, -1))}
            for p in ("rl-crps", "rl-kl", "rl-entropy", "grid")]
    fig = crps_by_step_figure(rows, ["upwind"], labels={"rl-crps": "r = -CRPS",
                                                        "rl-kl": "r = D_KL",
                                                        "rl-entropy": "r = -H",
                                                        "grid": "grid path"})
    lines = fig.axes[0].get_lines()
    assert [ln.get_label() for ln in lines] == ["r = -CRPS", "r = D_KL", "r = -H", "grid path"]
    # identical curves stay distinguishable: different markers at different observations
    assert len({ln.get_marker() for ln in lines[:3]}) == 3
    assert len({str(ln.get_markevery()) for ln in lines[:3]}) == 3


def test_learning_curves_are_normalised_by_the_returns_range_then_averaged():
    # the paper's Fig. 2 (conventions.md): the range-normalised sum of rewards per episode,
    # then its 1,000-episode moving average; one outlier episode sets the range, so the
    # averaged curve stays well inside [0, 1] (averaging first would stretch it to fill it)
    from fluxpilot.viz.figures import learning_curves_figure, moving_average

    returns = np.r_[np.full(5000, -10.0), np.full(5000, -5.0)]
    returns[7000] = 40.0
    fig = learning_curves_figure({"r = -CRPS": returns}, window=1000, points=10000)
    (line,) = fig.axes[0].get_lines()
    want = moving_average((returns + 10.0) / 50.0, 1000)[999:]
    np.testing.assert_allclose(line.get_ydata(), want, rtol=0, atol=1e-12)
    assert line.get_ydata().max() < 0.2


def test_hotspot_ladder_paths_take_k_hotspot_observations():
    from fluxpilot.experiments.vanhove2023 import hotspot_ladder_path

    route = [(9, 0)] + [(x, 0) for x in range(8, 1, -1)] + [(2, y) for y in range(1, 8)] + \
        [(2, 7)]
    for k in (1, 2):
        cells = hotspot_ladder_path(route, (2, 7), 16, k)
        assert len(cells) == 16 and cells.count((2, 7)) == k and cells[0] == (9, 0)
    with pytest.raises(ValueError):
        hotspot_ladder_path(route, (2, 7), 16, 3)  # 14 moves leave room for two at most


def test_npz_reader_refuses_a_member_larger_than_allowed(tmp_path):
    from fluxpilot.errors import InputFileError
    from fluxpilot.files import load_npz

    np.savez(tmp_path / "a.npz", q=np.zeros(1000))
    with pytest.raises(InputFileError, match="more than the 4,000"):
        load_npz(tmp_path / "a.npz", max_bytes=4000)
    with zipfile.ZipFile(tmp_path / "a.npz") as z:
        assert z.namelist() == ["q.npy"]


def test_an_interrupted_reproduction_keeps_its_finished_trainings(tmp_path, monkeypatch):
    from fluxpilot.agents.qlearning import QLearningConfig
    from fluxpilot.experiments import vanhove2023
    from fluxpilot.experiments.signals import StopRequest

    settings = vanhove2023.ReproduceSettings(QLearningConfig(episodes=1000, batch=500),
                                             flights=10)
    out = tmp_path / "rep"
    stop, real = StopRequest(), vanhove2023.run_training

    def train_then_sigterm(*args, **kw):  # SIGTERM arrives while the first training finishes
        result = real(*args, **kw)
        stop.set(signal.SIGTERM)
        return result

    monkeypatch.setattr(vanhove2023, "run_training", train_then_sigterm)
    with pytest.raises(vanhove2023.ReproductionStopped):
        vanhove2023.reproduce(out, settings=settings, show_progress=False, stop=stop)
    monkeypatch.setattr(vanhove2023, "run_training", real)
    table = (out / "runs" / "rl-crps" / "q_table.npz").read_bytes()
    assert not (out / "runs" / "rl-kl").exists() and not (out / "report.md").exists()
    data = vanhove2023.reproduce(out, settings=settings, show_progress=False,  # run it again
                                 command="fluxpilot reproduce --quick --seed 3")
    assert [t["reused"] for t in data["training"].values()] == [True, False, False]
    # the trainings record the command line that set them up, not a bare "fluxpilot
    # reproduce", which trains the paper's 1.5 M episodes
    info = json.loads((out / "runs" / "rl-kl" / "run.json").read_text())
    assert info["command"] == "fluxpilot reproduce --quick --seed 3 (reward kl)"
    # common random numbers: from one start every policy flies the same flights and noise,
    # so tomax and optimal, where they fly one path (from downwind and crosswind), score
    # the same to the bit
    rows = {(r["policy"], r["start"]): r for r in data["rows"]}
    same = [st for st in ("upwind", "downwind", "crosswind")
            if rows[("tomax", st)]["path"] == rows[("optimal", st)]["path"]]
    assert len(same) >= 2
    for st in same:
        assert rows[("tomax", st)]["final_crps"] == rows[("optimal", st)]["final_crps"], st
    assert (out / "runs" / "rl-crps" / "q_table.npz").read_bytes() == table
    report = (out / "report.md").read_text()
    assert "## Hotspot ladder" in report and "k = 1:" in report
    with pytest.raises(Exception, match="--force"):   # a finished one is not overwritten
        vanhove2023.reproduce(out, settings=settings, show_progress=False)
    # --force stopped half-way: the old report goes first, so the plain command continues
    # the forced one rather than refusing a folder with a finished report beside new runs
    stop = StopRequest()
    monkeypatch.setattr(vanhove2023, "run_training", train_then_sigterm)
    with pytest.raises(vanhove2023.ReproductionStopped):
        vanhove2023.reproduce(out, settings=settings, force=True, show_progress=False,
                              stop=stop)
    monkeypatch.setattr(vanhove2023, "run_training", real)
    assert not [p for p in out.iterdir() if p.name != "runs"]
    # ... and the old trainings went at once: the plain command had continued with the old
    # kl and entropy runs the forced one had not reached yet, beside its new crps run
    assert not (out / "runs" / "rl-kl" / "run.json").exists()
    data = vanhove2023.reproduce(out, settings=settings, show_progress=False)
    assert [t["reused"] for t in data["training"].values()] == [True, False, False]
    # --force removes the study's own files by name, nothing else in the folder
    (out / "holiday_photo.png").write_bytes(b"x")
    from fluxpilot.experiments.runs import prepare_report_folder

    prepare_report_folder(out, True, vanhove2023._OUTPUTS, "reproduction")
    assert sorted(p.name for p in out.iterdir()) == ["holiday_photo.png", "runs"]


def test_a_signal_while_the_reproduction_draws_stops_it_before_the_report(tmp_path,
                                                                          monkeypatch):
    # the figures stage never looked at the stop: a Ctrl-C there was swallowed, the report
    # written and the exit status 0
    from fluxpilot.agents.qlearning import QLearningConfig
    from fluxpilot.experiments import vanhove2023
    from fluxpilot.experiments.signals import StopRequest

    settings = vanhove2023.ReproduceSettings(QLearningConfig(episodes=1000, batch=500),
                                             flights=10)
    stop, real = StopRequest(), vanhove2023.figures.save_figure

    def save_then_sigint(*args, **kw):
        real(*args, **kw)
        stop.set(signal.SIGINT)

    monkeypatch.setattr(vanhove2023.figures, "save_figure", save_then_sigint)
    out = tmp_path / "rep"
    with pytest.raises(vanhove2023.ReproductionStopped, match="during the figures"):
        vanhove2023.reproduce(out, settings=settings, show_progress=False, stop=stop)
    assert not (out / "report.md").exists() and not (out / "table.csv").exists()


def test_a_signal_during_a_survey_evaluation_row_stops_it_after_the_step():
    # the survey study looked at the stop only between rows: one infotaxis-path row of 5,000
    # flights runs about 40 s, all that time without an answer to Ctrl-C
    from fluxpilot.agents import get_policy
    from fluxpilot.config.scenario import SURVEY
    from fluxpilot.env.dynamics import SamplingDynamics
    from fluxpilot.experiments import survey_study
    from fluxpilot.experiments.signals import StopRequest

    stop, grid = StopRequest(), get_policy("grid", SURVEY, None)
    steps = []

    class SigintAtTheSecondStep:
        def reset(self, starts, mask=None):
            return grid.reset(starts, mask)

        def act(self, observation, mask, rng):
            steps.append(1)
            if len(steps) == 2:
                stop.set(signal.SIGINT)
            return grid.act(observation, mask, rng)

    dyn = SamplingDynamics(SURVEY, reward=None)
    rng, scoring = survey_study._streams(0, "upwind")
    with pytest.raises(survey_study.StudyStopped, match="during the evaluation"):
        survey_study._evaluate_row(SigintAtTheSecondStep(), dyn, SURVEY.starts["upwind"], 8, 4,
                                   rng, scoring, stop)
    assert len(steps) == 2 < dyn.horizon - 1
    # without a stop the row is flown to its end
    row = survey_study._evaluate_row(grid, dyn, SURVEY.starts["upwind"], 8, 4, rng, scoring)
    assert len(row["by_step"]["crps"]) == dyn.horizon


def test_a_second_ctrl_c_while_the_checkpoint_is_written_does_not_escape(tmp_path,
                                                                        monkeypatch):
    # the flaky failure of test_ctrl_c_leaves_a_resumable_checkpoint, made certain: SIGINT
    # lands in the handler that writes the checkpoint after the first one
    from fluxpilot.agents.qlearning import QLearningConfig, TrainingInterrupted
    from fluxpilot.experiments.runs import RunFolder, run_training

    real = RunFolder.write_checkpoint

    def interrupted_write(self, *args, **kw):
        os.kill(os.getpid(), signal.SIGINT)
        return real(self, *args, **kw)

    class CtrlC:  # a progress sink that presses Ctrl-C after the second batch
        def update(self, done, **kw):
            if done == 1000:
                os.kill(os.getpid(), signal.SIGINT)

        def close(self, *a):
            pass

    monkeypatch.setattr(RunFolder, "write_checkpoint", interrupted_write)
    folder = RunFolder(tmp_path / "run")
    folder.prepare(force=False)
    cfg = QLearningConfig(reward="kl", episodes=5000, batch=500, epsilon_decay=0.999)
    with pytest.raises(TrainingInterrupted) as info:
        run_training(folder, PAPER, cfg, progress=CtrlC(), checkpoint_every=10**6)
    assert info.value.state.episodes_done == 1000
    assert json.loads((folder.path / "run.json").read_text())["status"] == "interrupted"
    assert np.load(folder.path / "checkpoint.npz")["returns"].shape == (1000,)
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # restored


def test_a_checkpoint_of_another_run_is_started_over_without_pointing_at_resume(tmp_path,
                                                                                capsys):
    # the note had said "--resume would continue it with its own", and --resume refuses a
    # checkpoint that belongs to another run
    from fluxpilot.agents.qlearning import QLearningConfig, TrainingInterrupted
    from fluxpilot.experiments.runs import RunFolder, run_training
    from fluxpilot.experiments.signals import StopRequest

    class StopAtOnce(StopRequest):
        def __call__(self):
            self.set(signal.SIGINT)
            return super().__call__()

    cfg = QLearningConfig(reward="kl", episodes=5000, batch=500, epsilon_decay=0.999)
    for name in ("a", "b"):
        folder = RunFolder(tmp_path / name)
        folder.prepare(force=False)
        with pytest.raises(TrainingInterrupted):
            run_training(folder, PAPER, cfg, checkpoint_every=500, run_id=name,
                         stop=StopAtOnce())
    shutil.copy(tmp_path / "b" / "checkpoint.npz", tmp_path / "a" / "checkpoint.npz")
    args = ["train", "--reward", "kl", "--episodes", "5000", "--batch", "500",
            "--epsilon-decay", "0.999", "--out", str(tmp_path / "a"), "--quiet"]
    assert main([*args, "--resume"]) == 2
    assert "belongs to run" in capsys.readouterr().err
    assert main(args) == 0
    err = capsys.readouterr().err
    assert "its checkpoint cannot be continued (unreadable, or another run's)" in err
    assert "--resume would" not in err


def test_matplotlibs_own_complaints_carry_the_commands_prefix(tmp_path):
    # an MPLCONFIGDIR (or a HOME) that cannot be written: matplotlib's logging said
    # "Matplotlib created a temporary cache directory ..." bare on stderr
    import logging

    not_a_folder = tmp_path / "file"
    not_a_folder.write_text("")
    r = _cli("field", "--plot", tmp_path / "f.png",
             env={**os.environ, "MPLCONFIGDIR": str(not_a_folder)})
    assert r.returncode == 0 and (tmp_path / "f.png").is_file(), r.stderr
    lines = r.stderr.splitlines()
    assert any(line.startswith("fluxpilot field: matplotlib: Matplotlib created a temporary "
                               "cache directory") for line in lines), r.stderr
    assert all(line.startswith("fluxpilot field: ") for line in lines), r.stderr
    # in-process, the logger is left as it was
    before = list(logging.getLogger("matplotlib").handlers)
    assert main(["field", "--json"]) == 0
    assert logging.getLogger("matplotlib").handlers == before


def test_a_q_learning_checkpoint_edited_to_another_valid_table_is_refused(tmp_path, capsys):
    # checkpoint.npz had no checksum: a table shifted by 0.5 (finite, the right shape) was
    # resumed as the run's own
    from fluxpilot.agents.qlearning import QLearningConfig, TrainingInterrupted
    from fluxpilot.experiments.runs import RunFolder, run_training
    from fluxpilot.experiments.signals import StopRequest

    class StopAtOnce(StopRequest):
        def __call__(self):
            self.set(signal.SIGINT)
            return super().__call__()

    cfg = QLearningConfig(reward="kl", episodes=5000, batch=500, epsilon_decay=0.999)
    folder = RunFolder(tmp_path / "a")
    folder.prepare(force=False)
    with pytest.raises(TrainingInterrupted):
        run_training(folder, PAPER, cfg, checkpoint_every=500, stop=StopAtOnce())
    ck = folder.path / "checkpoint.npz"
    original = dict(np.load(ck))
    assert len(json.loads(str(original["meta"]))["digest"]) == 64
    q = original["q"].copy()
    q[np.isfinite(q)] += 0.5
    np.savez(ck, **{**original, "q": q})
    resume = ["train", "--resume", "--out", str(folder.path), "--quiet"]
    code, _, err = _run(resume)
    _one_line_refusal(code, err)
    assert f"{ck}: its content is not what it was written with" in err, err
    np.savez(ck, **original)                        # as written: resumed to the end
    assert main(resume) == 0
    assert json.loads((folder.path / "run.json").read_text())["status"] == "complete"


# -- the Python API refuses what the command line never passes it ------------------------------

def test_a_training_state_of_another_scenario_or_a_longer_training_is_refused():
    # its table had been trained on as it was: (10, 10, 16, 5) for an 8-observation flight
    import dataclasses

    from fluxpilot.agents.qlearning import QLearningConfig, train

    cfg = dict(reward="kl", batch=500, epsilon_decay=0.999)
    state = train(PAPER, QLearningConfig(episodes=1000, **cfg))
    short = dataclasses.replace(PAPER, flight=dataclasses.replace(PAPER.flight, observations=8))
    with pytest.raises(ValueError, match=r"shaped \(10, 10, 16, 5\), expected \(10, 10, 8, 5\)"):
        train(short, QLearningConfig(episodes=2000, **cfg), state)
    with pytest.raises(ValueError, match="1,000 episodes done, more than config.episodes = 500"):
        train(PAPER, QLearningConfig(episodes=500, **cfg), state)
    assert train(PAPER, QLearningConfig(episodes=1500, **cfg), state).episodes_done == 1500


@pytest.mark.parametrize("kw", [dict(flights=0), dict(flights=-5), dict(flights=2.5),
                                dict(batch=0)])
def test_evaluate_refuses_counts_below_one(kw):
    from fluxpilot.agents import get_policy
    from fluxpilot.env.dynamics import SamplingDynamics
    from fluxpilot.experiments.evaluation import evaluate

    dyn = SamplingDynamics(PAPER, reward=None)
    with pytest.raises(ValueError, match=f"`{next(iter(kw))}` must be an integer >= 1"):
        evaluate(get_policy("tomax", PAPER, dyn.footprint), dyn, (0, 9),
                 rng=np.random.default_rng(0), **{"flights": 5, **kw})


def test_the_field_and_a_plan_refuse_what_no_flight_can_have():
    from fluxpilot.model.footprint import concentration_field
    from fluxpilot.survey.plans import flight_plan

    for flux in (-1000.0, float("nan")):      # had given -416 ppm, or NaN everywhere
        with pytest.raises(ValueError, match="`flux` must be finite and >= 0"):
            concentration_field(PAPER, flux)
    with pytest.raises(ValueError, match=r"cell \(12, 0\), observation 2 of the path, is off"):
        flight_plan([(0, 0), (12, 0)], PAPER)   # had put a waypoint 250 m off the grid
    with pytest.raises(ValueError, match="at least one observation cell"):
        flight_plan([], PAPER)


def test_inference_and_simulation_need_a_generator_or_a_seed():
    # rng=None had drawn unseeded numbers: two calls, two answers
    from fluxpilot.model.footprint import build_footprint
    from fluxpilot.survey.infer import infer_flux
    from fluxpilot.survey.logs import group_readings
    from fluxpilot.survey.simulate import simulate_log

    import random

    k = build_footprint(PAPER)
    with pytest.raises(TypeError, match="`rng` must be .* got None .a seed is required"):
        simulate_log([(2, 7)] * 3, PAPER, k, flux=250.0, rng=None)
    obs = group_readings(simulate_log([(2, 7)] * 3, PAPER, k, flux=250.0, rng=1), PAPER)
    with pytest.raises(TypeError, match="`rng` must be .* got None .a seed is required"):
        infer_flux(obs, PAPER, rng=None)
    # numpy's "SeedSequence expects int or sequence of ints" had named no argument
    for bad in (random.Random(0), 3.0, -1, True):
        with pytest.raises(TypeError, match=r"`rng` must be a numpy.random.Generator or an "
                                            r"integer seed >= 0, got (Random|float|int|bool)"):
            infer_flux(obs, PAPER, rng=bad)
        with pytest.raises(TypeError, match="`rng` must be a numpy.random.Generator or an"):
            simulate_log([(2, 7)] * 3, PAPER, k, flux=250.0, rng=bad)
    assert (infer_flux(obs, PAPER, rng=np.int64(2)).enkf.median
            == infer_flux(obs, PAPER, rng=np.random.default_rng(2)).enkf.median
            == infer_flux(obs, PAPER, rng=np.random.SeedSequence(2)).enkf.median
            == infer_flux(obs, PAPER, rng=np.random.PCG64(2)).enkf.median)
    assert infer_flux(obs, PAPER, rng=2).enkf.median == infer_flux(obs, PAPER, rng=2).enkf.median


def test_a_scenario_name_where_a_scenario_goes_says_how_to_load_one():
    # "'str' object has no attribute 'paper_world'" (or 'grid', 'source') had come from inside
    from fluxpilot.config import load_scenario
    from fluxpilot.env.dynamics import SamplingDynamics
    from fluxpilot.model.footprint import build_footprint, concentration_field
    from fluxpilot.survey.infer import infer_flux, infer_location
    from fluxpilot.survey.logs import group_readings
    from fluxpilot.survey.simulate import simulate_log

    k = build_footprint(PAPER)
    log = simulate_log([(2, 7)] * 3, PAPER, k, flux=250.0, rng=1)
    obs = group_readings(log, PAPER)
    for call in (lambda: build_footprint("paper"), lambda: concentration_field("paper", 250.0),
                 lambda: simulate_log([(2, 7)], "paper", k, flux=250.0, rng=1),
                 lambda: group_readings(log, "paper"), lambda: infer_flux(obs, "paper", rng=4),
                 lambda: infer_location(obs, "survey"), lambda: SamplingDynamics("paper")):
        with pytest.raises(TypeError, match=r"`scenario` must be a fluxpilot Scenario "
                                            r"\(fluxpilot.load_scenario\('(paper|survey)'\) "
                                            r"gives it\), got str"):
            call()
    assert load_scenario(PAPER) is PAPER               # had been "expected str, ... not Scenario"
    # a FlightLog before group_readings had met "'FlightLog' object has no attribute ..."
    for call in (lambda: infer_flux(log, PAPER, rng=4), lambda: infer_location(log, PAPER)):
        with pytest.raises(TypeError, match=r"`obs` must be the Observations of a flight "
                                            r"\(group_readings\(log, scenario\) averages"):
            call()
    with pytest.raises(TypeError, match=r"`log` must be a FlightLog \(read_log"):
        group_readings(obs, PAPER)


def test_counts_that_are_not_whole_numbers_are_refused_not_cut():
    # int() had made 2.7 flights 2, and 2.5 ES-MDA iterations 2 (another inflation budget)
    from fluxpilot.inference.esmda import esmda_update, prior_log_ensemble
    from fluxpilot.inference.exact import exact_posterior, posterior_grids

    g = np.random.default_rng(0)
    assert prior_log_ensemble(100.0, 3.0, np.int64(2), 5, g).shape == (2, 5)
    for flights, members, key in ((2.7, 5, "flights"), (-1, 5, "flights"), (2, 0, "members")):
        with pytest.raises(ValueError, match=f"`{key}` must be an integer >= 1"):
            prior_log_ensemble(100.0, 3.0, flights, members, g)
    u = prior_log_ensemble(100.0, 3.0, 2, 8, g)
    kw = dict(background_ppm=400.0, obs_var=75.0, rng=g)
    for bad, key in ((dict(iterations=2.5), "iterations"), (dict(max_steps=6.0), "max_steps")):
        with pytest.raises(ValueError, match=f"`{key}` must be an integer >= 1, got"):
            esmda_update(u, np.full(2, 420.0), np.full(2, 0.1), **kw, **bad)
    ex = dict(background_ppm=400.0, obs_var=75.0, prior_median=100.0, prior_geometric_sd=3.0)
    with pytest.raises(ValueError, match="`points` must be an integer >= 2, got 3.5"):
        exact_posterior(np.array([420.0]), np.array([0.1]), points=3.5, **ex)
    with pytest.raises(ValueError, match="`coarse` must be an integer >= 2, got 1"):
        posterior_grids([1.0], [1.0], prior_log_mean=4.6, prior_log_sd=1.1, coarse=1)


def test_the_survey_envs_info_names_its_centre_a_geometric_mean():
    # exp(mean ln flux) of a mixture marginal is not its median (316.6 against 230.3 seen)
    import gymnasium as gym

    import fluxpilot.env  # noqa: F401

    from fluxpilot.config.toml import scenario_from_mapping

    varying = scenario_from_mapping({"weather": {"wind_direction_deg": {"uniform": [300.0,
                                                                               340.0]}}})
    for env_id, kw, median in (("fluxpilot/DroneFlux-v0", {}, True),
                               # a known source under weather drawn per flight: an ensemble
                               ("fluxpilot/DroneFlux-v0", {"scenario": varying}, True),
                               ("fluxpilot/DroneSurvey-v0", {}, False)):
        if kw:      # DroneFlux-v0's (x, y, t) does not show the weather drawn
            with pytest.warns(UserWarning, match="draws each flight's weather"):
                env = gym.make(env_id, **kw)
        else:
            env = gym.make(env_id, **kw)
        _, info = env.reset(seed=0)
        assert {"action_mask", "flux_geometric_mean", "log_flux_sd", "true_flux"} <= set(info)
        assert ("flux_median" in info) is median


def test_a_sweep_checks_its_planners_worlds_without_building_their_tables(tmp_path, monkeypatch):
    # the check had built optimal's (T, nx, ny) table for every point: 7.45 GiB on a
    # 1000 x 1000 grid of 1000 observations, a traceback under a memory limit
    import fluxpilot.agents.baselines as baselines
    from fluxpilot.experiments.sweep import load_sweep

    import fluxpilot.experiments.budget as budget

    monkeypatch.setattr(baselines, "InformationOptimal",
                        lambda *a, **k: pytest.fail("optimal's table was built"))
    # a machine where the tables fit (their size is checked, not built: test_sweep.py)
    monkeypatch.setattr(budget, "available_bytes", lambda: 2**50)
    f = tmp_path / "s.toml"
    f.write_text('[sweep]\nname = "big"\n[scenario]\ngrid.nx = 1000\ngrid.ny = 1000\n'
                 'flight.observations = 1000\n[axes]\nweather.wind_speed_m_s = [2.0, 3.0]\n'
                 'agent = ["optimal", "tomax"]\n')
    assert len(load_sweep(f)) == 4


def test_a_path_too_long_in_all_is_not_called_a_long_name():
    from fluxpilot.files import os_error

    err = OSError(errno.ENAMETOOLONG, os.strerror(errno.ENAMETOOLONG))
    assert "the path is too long for the file system (4504 bytes)" in str(
        os_error("x/../" * 900 + "run2", err))
    assert "(300 bytes; at most" in str(os_error("a" * 300, err))


def test_an_update_of_several_sources_refuses_a_prediction_that_is_not_finite():
    from fluxpilot.inference.esmda_vector import esmda_sources

    th = np.zeros((4, 50, 1, 3))
    th[..., 0] = np.log(100.0) + np.random.default_rng(0).standard_normal((4, 50, 1))
    th[..., 1:] = 500.0
    with pytest.raises(ValueError, match="`predict` returned values that are not finite"):
        esmda_sources(th, np.full(4, 600.0), lambda xy: np.full(xy.shape[:-1], 0.8),
                      background_ppm=float("nan"), obs_var=75.0, rng=np.random.default_rng(1))


def test_one_hundred_plain_iterations_are_not_a_capped_update():
    # every observation takes its 100 iterations: they had all been counted "capped" and the
    # evaluation called untrustworthy at the prior's median
    import dataclasses

    from fluxpilot.agents import get_policy
    from fluxpilot.env.dynamics import SamplingDynamics
    from fluxpilot.experiments.evaluation import evaluate

    s = PAPER.replace(assimilation=dataclasses.replace(PAPER.assimilation, iterations=100,
                                                       members=20))
    dyn = SamplingDynamics(s, reward=None)
    res = evaluate(get_policy("tomax", s, dyn.footprint), dyn, (9, 0), flights=8, flux=100.0,
                   rng=np.random.default_rng(0))
    assert res.capped == 0.0 and res.trusted


# -- standard streams and file systems that refuse writes -------------------------------------

def _sh(cmd: str, cwd) -> subprocess.CompletedProcess:
    return subprocess.run(["bash", "-c", cmd], cwd=cwd, capture_output=True, text=True,
                          env={**os.environ, "PYTHONUNBUFFERED": "1"})


def test_output_that_standard_output_cannot_take_is_an_error_not_a_cut_file(tmp_path):
    # a full disk or a size limit had given exit 0 with the log cut short (unbuffered), or
    # "Exception ignored ..." and status 120; a closed stdout, a traceback
    fp = f"{sys.executable} -m fluxpilot"
    r = _sh(f"ulimit -f 4; exec {fp} simulate grid --start upwind --flux 5 --out - > log.csv",
            tmp_path)
    assert r.returncode == 2 and "standard output: cannot be written (File too large)" in r.stderr
    r = _sh(f"{fp} evaluate grid --start upwind --flights 20 --json > /dev/full", tmp_path)
    assert r.returncode == 2 and "standard output: cannot be written" in r.stderr
    assert "Exception ignored" not in r.stderr
    # one write without a newline after it (scenario, sweep --example) had been cut silently
    r = _sh(f"ulimit -f 1; exec {fp} sweep --example > s.toml", tmp_path)    # 1,266 bytes
    assert r.returncode == 2 and "standard output: cannot be written" in r.stderr
    for cmd in ("plan grid --start upwind", "evaluate grid --start upwind --flights 5 --json"):
        r = _sh(f"{fp} {cmd} >&-", tmp_path)
        assert r.returncode == 2 and "standard output is closed" in r.stderr, r.stderr
    r = _sh(f"{fp} plan grid --start upwind --out p.csv >&-", tmp_path)   # results to a file
    assert r.returncode == 0 and (tmp_path / "p.csv").stat().st_size > 0, r.stderr
    r = _sh(f"{fp} evaluate grid --start upwind --flights 20 --json | true", tmp_path)
    assert r.returncode == 0 and r.stderr == ""                 # a reader gone: quiet


def test_a_callers_stderr_that_fails_is_left_as_the_caller_had_it(tmp_path):
    # in-process: the wrapper had pointed the caller's own file descriptor at /dev/null
    import contextlib

    with open(tmp_path / "mine.log", "w") as mine:
        class Failing(io.StringIO):
            def write(self, text):
                raise OSError(28, "No space left on device")

            def fileno(self):
                return mine.fileno()

        with contextlib.redirect_stderr(Failing()):
            assert main(["field", "--scenario", str(tmp_path / "none.toml")]) == 2
        os.write(mine.fileno(), b"still mine\n")
    assert (tmp_path / "mine.log").read_text() == "still mine\n"


def test_a_progress_line_that_cannot_be_written_does_not_stop_the_work():
    from fluxpilot.experiments.progress import Progress

    class Gone(io.StringIO):
        def write(self, text):
            raise BrokenPipeError(32, "Broken pipe")

    bar = Progress(100, desc="train", stream=Gone(), enabled=True, interval=0.0)
    bar.update(50)                        # had raised, ending a training at its first line
    bar.update(100)
    bar.close("done")
    assert not bar.enabled


@pytest.mark.parametrize("buffered", [True, False])
def test_a_standard_error_that_cannot_be_written_stops_no_work(tmp_path, buffered):
    # a broken pipe on stderr had stopped a training (exit 0, run "running") or, buffered,
    # turned a finished one into "Exception ignored" and exit status 120; a sweep stopped
    # after its first progress line
    unset = "env -u PYTHONUNBUFFERED " if buffered else ""
    fp = f"{unset}{sys.executable} -m fluxpilot"
    r = _sh(f"{fp} train --reward kl --episodes 12000 --batch 1000 --out r 2>&1 | head -c 1;"
            " exit ${PIPESTATUS[0]}", tmp_path)
    assert r.returncode == 0
    assert json.loads((tmp_path / "r" / "run.json").read_text())["status"] == "complete"
    (tmp_path / "s.toml").write_text('[sweep]\nname = "s"\n[axes]\n'
                                     'weather.wind_speed_m_s = [2.0, 3.0, 4.0]\n'
                                     'agent = ["tomax"]\n[evaluation]\nflights = 2\n')
    r = _sh(f"{fp} sweep s.toml --out o --jobs 1 > so.txt 2> >(head -c 1 > /dev/null)",
            tmp_path)
    assert r.returncode == 0, r.stderr
    info = json.loads((tmp_path / "o" / "sweep.json").read_text())
    assert info["status"] == "complete" and len(list((tmp_path / "o" / "cells").iterdir())) == 3


def test_a_pdf_that_the_disk_cannot_take_is_one_line(tmp_path):
    # the PDF backend had turned the write error into an AttributeError traceback
    r = _sh(f"ulimit -f 8; exec {sys.executable} -m fluxpilot field --plot f.pdf", tmp_path)
    assert r.returncode == 2 and "f.pdf: cannot be written (File too large)" in r.stderr
    assert "Traceback" not in r.stderr and list(tmp_path.iterdir()) == []


def test_the_python_api_names_bad_arguments():
    # from Python these had been AttributeErrors from inside a draw, silent answers (every
    # member clipped to 0, a negative footprint assimilated, a CRPS of -84) or a refusal of
    # numpy's own integers
    from fluxpilot.config.scenario import PAPER, SURVEY, Grid, Scenario
    from fluxpilot.errors import ScenarioError
    from fluxpilot.env.dynamics import SamplingDynamics
    from fluxpilot.inference.esmda import esmda_flight, esmda_update, prior_log_ensemble
    from fluxpilot.inference.scores import crps_lognormal
    from fluxpilot.model.weather import draw_weather

    g = np.random.default_rng(0)
    u = g.standard_normal((2, 50)) + 4.0
    kw = dict(background_ppm=400.0, obs_var=75.0)
    for call in (lambda r: esmda_update(u, [600, 600], [0.8, 0.8], rng=r, **kw),
                 lambda r: prior_log_ensemble(100.0, 3.0, 2, 10, r),
                 lambda r: draw_weather(SURVEY.weather, 3, r),
                 lambda r: SamplingDynamics(PAPER, reward=None).reset(2, r)):
        for bad in (5, None):
            with pytest.raises(TypeError, match="`rng` must be a numpy.random.Generator"):
                call(bad)
    with pytest.raises(ValueError, match="`footprint` must be >= 0"):
        esmda_update(u, [600, 600], [-0.8, 0.8], rng=g, **kw)
    obs, k = np.full((2, 3), 600.0), np.full((2, 3), 0.8)
    with pytest.raises(ValueError, match=r"`log_bounds` must be \(lo, hi\) with lo <= hi"):
        esmda_flight(u, obs, k, rng=g, log_bounds=(10, 0), **kw)
    with pytest.raises(ValueError, match="`log_flux` must be finite"):
        esmda_flight(np.where(np.arange(50) == 3, np.nan, u), obs, k, rng=g, **kw)
    with pytest.raises(ValueError, match="`sd_log` must be >= 0"):
        crps_lognormal(np.log(100.0), -np.log(3.0), 250.0)
    # sections of the wrong kind are named; numpy's scalars are numbers
    with pytest.raises(ScenarioError, match="gas = 'Sensor' is not allowed: must be a Gas"):
        Scenario(gas=PAPER.sensor)
    with pytest.raises(ScenarioError, match=r"grid = \{'nx': 5\} is not allowed: must be a Grid"):
        PAPER.replace(grid={"nx": 5})
    assert Grid(nx=np.int64(5)).nx == 5 and Grid(cell_size_m=np.float32(50.0)).cell_size_m == 50
    assert PAPER.replace(starts={**PAPER.starts, "a": (np.int64(1), 2)}).starts["a"] == (1, 2)


def test_the_python_api_checks_quote_what_was_given():
    # a class 9 beside all six valid ones had been reported as "got [1, 2, 3, 4, 5, 6]", a
    # cell 1e20 as -9223372036854775808 (the cast), and numpy's int64(4) refused as a class
    from fluxpilot.config.scenario import PAPER, Weather
    from fluxpilot.errors import ScenarioError
    from fluxpilot.model.weather import WeatherDraw, offset_kernels
    from fluxpilot.survey.simulate import checked_cells

    draw = WeatherDraw(np.full(7, 3.0), np.full(7, 270.0), np.array([1, 2, 3, 4, 5, 6, 9]))
    with pytest.raises(ValueError, match=r"integers 1-6, got \[9\] \(int64\)"):
        offset_kernels(PAPER.grid, draw, source_z_m=0.0, weather=PAPER.weather,
                       molar_mass=44.01)
    with pytest.raises(ValueError, match=r"cell \(1e\+20, 7\), observation 1 of the path"):
        checked_cells([(1e20, 7.0)], PAPER)
    assert Weather(stability=np.int64(4)).stability == 4
    assert Weather(stability=[np.int64(2), np.int64(3)]).stability.params == (2, 3)
    with pytest.raises(ScenarioError, match="must be 1-6 or A-F"):
        Weather(stability=10**400)


@pytest.mark.parametrize("argv, said", [
    (["field", "--force"], "--force overwrites the --plot file"),
    (["policy", "tomax", "--start", "upwind", "--force"], "--force overwrites the --plot file"),
    (["plan", "grid", "--start", "upwind", "--force"], "--force overwrites the --out file"),
    (["sweep", "--example", "--out", "x"], "--out would do nothing"),
    (["sweep", "--example", "--jobs", "3", "--dry-run"], "--jobs, --dry-run would do nothing"),
    (["sweep", "--example", "--jobs", "100000000"], "--jobs"),
    (["train", "--agent", "ppo", "--reward", "kl", "--epochs", "101", "--episodes", "64"],
     "--epochs 101 is not allowed: at most 100"),
])
def test_an_option_that_would_do_nothing_or_never_end_is_refused(argv, said, tmp_path,
                                                                  monkeypatch):
    # these ran to exit 0 doing nothing (--force without an output, sweep --example with a
    # run's options), or started a PPO iteration of 1e8 passes that Ctrl-C could not stop
    pytest.importorskip("torch")
    monkeypatch.chdir(tmp_path)
    code, out, err = _run(argv)
    assert code == 2 and said in err and len(err.strip().splitlines()) == 1, err
    assert out == "" and list(tmp_path.iterdir()) == []


def test_a_sweep_refuses_a_huge_jobs_count_by_name():
    # [None] * 1e12 workers ended in "out of memory ... (fewer flights, episodes ...)"
    from fluxpilot.errors import FluxpilotError
    from fluxpilot.experiments.engines import MAX_JOBS, LocalEngine

    with pytest.raises(FluxpilotError, match=f"--jobs must be from 1 to {MAX_JOBS}"):
        LocalEngine(10**12)
    assert LocalEngine(MAX_JOBS).slots == MAX_JOBS


def test_new_neural_trainings_bound_the_work_of_one_iteration():
    # a run trained before the bound (epochs 101) is still loaded: only new trainings refuse
    pytest.importorskip("torch")
    from fluxpilot.agents.dqn import MAX_REPLAY_RATIO, DQNConfig
    from fluxpilot.agents.ppo import MAX_EPOCHS, PPOConfig
    from fluxpilot.errors import FluxpilotError
    from fluxpilot.experiments.neural import check_neural_config

    check_neural_config(PPOConfig(epochs=MAX_EPOCHS), PAPER)
    check_neural_config(DQNConfig(replay_ratio=MAX_REPLAY_RATIO), PAPER)
    for config, said in ((PPOConfig(epochs=10**8), "`epochs` = 100000000 is not allowed"),
                         (DQNConfig(replay_ratio=1e9), "`replay_ratio` = 1000000000.0 is not")):
        with pytest.raises(FluxpilotError, match=said):
            check_neural_config(config, PAPER)
        check_neural_config(config, PAPER, new=False)      # a run folder's, as trained


def test_an_unused_ensemble_size_does_not_change_a_survey_evaluation():
    # members 1000 had halved the survey's batch (4194 flights, not 8192), and so changed its
    # random streams and numbers (CRPS 69.76 against 68.39), though a source at an unknown
    # cell has no ensemble
    from fluxpilot.config.scenario import SURVEY
    from fluxpilot.experiments.budget import ensemble_members, evaluation_batch, evaluation_bytes

    many = SURVEY.replace(assimilation=dataclasses.replace(SURVEY.assimilation, members=1000))
    assert ensemble_members(many) == 0 and evaluation_batch(many) == evaluation_batch(SURVEY)
    assert evaluation_bytes(many, 5000) == evaluation_bytes(SURVEY, 5000)
    assert ensemble_members(PAPER) == 100


def test_a_librarys_deprecation_of_another_library_is_not_a_warning_of_ours(monkeypatch):
    # matplotlib 3.8 under pyparsing 3.3: eleven "'parseAll' argument is deprecated" lines
    # on every figure, and --strict exit 3
    import warnings

    import importlib

    cli = importlib.import_module("fluxpilot.cli.main")

    def noisy(args):
        warnings.warn_explicit("'parseAll' argument is deprecated", DeprecationWarning,
                               "/somewhere/site-packages/matplotlib/_mathtext.py", 1)
        return 0

    monkeypatch.setitem(cli.COMMANDS, "field", noisy)
    code, _, err = _run(["field", "--strict"])
    assert code == 0 and err == ""

    def ours(args):
        warnings.warn_explicit("a warning of ours", DeprecationWarning, cli.__file__, 1)
        warnings.warn_explicit("a library's runtime warning", RuntimeWarning,
                               "/somewhere/site-packages/numpy/x.py", 1)
        return 0

    monkeypatch.setitem(cli.COMMANDS, "field", ours)
    code, _, err = _run(["field", "--strict"])
    assert code == 3 and "a warning of ours" in err and "runtime warning" in err


def _decoy_run(path: Path) -> dict:
    """A folder of files that must survive, and their bytes."""
    path.mkdir(parents=True)
    for name in ("run.json", "scenario.toml", "q_table.npz", "notes.txt"):
        (path / name).write_text(f"theirs: {name}\n")
    return {p.name: p.read_bytes() for p in path.iterdir()}


def test_a_studys_trainings_and_a_sweeps_cells_behind_links_are_refused(tmp_path):
    # reproduce --force through runs/rl-kl -> another project's run had deleted its files,
    # and a sweep with cells -> elsewhere removed every .tmp-* / .old-* folder there
    from fluxpilot.errors import FluxpilotError
    from fluxpilot.experiments.runs import prepare_report_folder
    from fluxpilot.experiments.sweep import check_out, sweep_from_mapping

    theirs = _decoy_run(tmp_path / "outside" / "myrun")
    for link in ("runs/rl-kl", "runs"):
        out = tmp_path / f"handed-{link.replace('/', '-')}"
        (out / link).parent.mkdir(parents=True, exist_ok=True)
        target = tmp_path / "outside" / ("myrun" if link.endswith("kl") else "")
        (out / link).symlink_to(target, target_is_directory=True)
        for force in (True, False):
            with pytest.raises(FluxpilotError, match=r"is a link \(to .*\), and fluxpilot "
                               r"writes the reproduction's trainings there"):
                prepare_report_folder(out, force, frozenset({"report.md", "runs"}),
                                      "reproduction", trainings=["rl-kl"])
    assert {p.name: p.read_bytes() for p in (tmp_path / "outside" / "myrun").iterdir()} == theirs
    work = tmp_path / "outside" / "work"
    (work / ".tmp-draft").mkdir(parents=True)
    out = tmp_path / "sweep"
    out.mkdir()
    (out / "cells").symlink_to(work, target_is_directory=True)
    sweep = sweep_from_mapping({"axes": {"agent": ["tomax"]},
                                "evaluation": {"starts": ["upwind"], "flights": 10}})
    for force in (True, False):
        with pytest.raises(FluxpilotError, match=r"cells: is a link .* the sweep's cells"):
            check_out(out, sweep, force)
    assert (work / ".tmp-draft").is_dir()


def test_a_handed_over_folder_cannot_make_fluxpilot_read_outside_or_forever(tmp_path,
                                                                           monkeypatch, capsys):
    # cell.json's "../" names had outside files opened and hashed; a run's scenario.toml
    # linked out had its lines printed; a link to /dev/zero was hashed or read forever
    from fluxpilot.config.toml import read_text
    from fluxpilot.errors import FluxpilotError
    from fluxpilot.experiments import sweep as sw
    from fluxpilot.files import sha256_file

    cell = tmp_path / "cells" / "abc"
    cell.mkdir(parents=True)
    (cell / "evaluation.npz").write_bytes(b"x")
    secret = tmp_path / "secret.txt"
    secret.write_text("token")
    for name in ("../../secret.txt", str(secret)):
        rec = {"kind": "fluxpilot sweep cell", "id": "abc",
               "files": {"evaluation.npz": sha256_file(cell / "evaluation.npz"),
                         name: sha256_file(secret)}}
        (cell / "cell.json").write_text(json.dumps(rec))
        opened = []
        monkeypatch.setattr(sw, "sha256_file", lambda p: opened.append(str(p)) or sha256_file(p))
        assert sw._read_record(cell) is None                 # damaged: computed again
        assert not any("secret" in p for p in opened), opened
    with pytest.raises(FluxpilotError, match="is not a regular file"):
        sha256_file("/dev/zero")
    with pytest.raises(FluxpilotError, match="is larger than 16 MiB"):
        read_text("/dev/zero")
    from fluxpilot.files import load_npz
    from fluxpilot.survey.formats import load_log_options
    with pytest.raises(FluxpilotError, match="is larger than 16 MiB: not a log options"):
        load_log_options("/dev/zero")
    # an old run (format 1, no SHA-256s) reads its tables without a hash: a FIFO had blocked
    fifo = tmp_path / "fifo.npz"
    os.mkfifo(fifo)
    with pytest.raises(FluxpilotError, match="is not a regular file"):
        load_npz(fifo)
    with pytest.raises(FluxpilotError, match="is not a regular file"):
        load_npz("/dev/zero")
    # run.json, sweep.json, cell.json: a FIFO had blocked for good, /dev/zero filled the memory
    from fluxpilot.files import read_json
    json_fifo = tmp_path / "fifo.json"
    os.mkfifo(json_fifo)
    for bad in (json_fifo, "/dev/zero"):
        with pytest.raises(FluxpilotError, match="is not a regular file, expected a JSON file"):
            read_json(bad)
    big = tmp_path / "big.json"
    with open(big, "wb") as fh:
        fh.truncate(257 * 2**20)            # sparse: no disk used
    with pytest.raises(FluxpilotError, match=r"big.json: is larger than 256 MiB, not a JSON "
                                             r"file fluxpilot wrote$"):
        read_json(big)
    run = tmp_path / "run"
    assert main(["train", "--reward", "kl", "--episodes", "100", "--batch", "50", "--out",
                 str(run), "--quiet"]) == 0
    (run / "scenario.toml").unlink()
    (run / "scenario.toml").symlink_to(secret)
    assert main(["evaluate", str(run), "--start", "upwind", "--flights", "2"]) == 2
    err = capsys.readouterr().err
    assert "scenario.toml" in err and "token" not in err and err.count("\n") == 1
    # without the SHA-256s of run.json (a run of fluxpilot 0.1) the link itself is refused
    info = json.loads((run / "run.json").read_text())
    info.pop("sha256", None)
    (run / "run.json").write_text(json.dumps(info))
    with pytest.raises(FluxpilotError, match="its scenario.toml is a link"):
        from fluxpilot.experiments.runs import RunFolder, _folder_scenario
        _folder_scenario(RunFolder(run), info)
    assert main(["policy", str(run), "--start", "upwind"]) == 2     # loading it, too
    assert "its scenario.toml is a link" in capsys.readouterr().err


def test_a_study_folder_keeps_a_users_files_under_its_names_and_drops_its_own_strays(tmp_path):
    # a user's scenario.toml and table.csv in a folder without runs/ had been taken for an
    # unfinished reproduction and overwritten without --force; a killed write's temporary
    # file stayed beside the finished report, --force or not
    from fluxpilot.config.toml import scenario_to_toml
    from fluxpilot.experiments import survey_study, vanhove2023
    from fluxpilot.experiments.runs import prepare_report_folder
    from fluxpilot.files import OutputExistsError

    for k, ours in enumerate((vanhove2023._OUTPUTS, survey_study._OURS)):
        out = tmp_path / f"u{k}"
        out.mkdir()
        (out / "scenario.toml").write_text('name = "mysite"\n')
        (out / "table.csv").write_text("my,own,table\n")
        with pytest.raises(OutputExistsError, match="without the runs/ folder of its "
                           "trainings, not an unfinished"):
            prepare_report_folder(out, False, ours, "study")
        # runs/ beside a scenario of the user's, one `fluxpilot scenario` wrote among them
        # (its header is the study's own)
        (out / "runs").mkdir()
        theirs = scenario_to_toml(PAPER.replace(name="mysite"))
        ours_text = {"scenario.toml": scenario_to_toml(PAPER)}
        for text in ('name = "mysite"\n', theirs):
            (out / "scenario.toml").write_text(text)
            with pytest.raises(OutputExistsError, match="scenario.toml unlike the study's own"):
                prepare_report_folder(out, False, ours, "study", expected=ours_text)
            assert (out / "scenario.toml").read_text() == text
        (out / "scenario.toml").write_text(ours_text["scenario.toml"])
        stray, other = out / ".table.csv.1g45bzru.csv", out / ".keepme"
        swap = out / ".scenario.toml.swp"              # an editor's: not a write of ours
        for f in (stray, other, swap):
            f.write_bytes(b"x")
        assert "continuing the unfinished study" in prepare_report_folder(
            out, False, ours, "study", expected=ours_text)
        assert not stray.exists() and other.exists() and swap.exists()
        stray.write_bytes(b"")
        prepare_report_folder(out, True, ours, "study")
        assert sorted(p.name for p in out.iterdir()) == [".keepme", ".scenario.toml.swp",
                                                          "runs"]


def test_force_does_not_replace_the_commands_own_input(tmp_path, run_dir):
    # simulate --out onto its --scenario, plan --out into the run folder it flies and infer
    # --plot onto its log had replaced them under --force (a run then failed to load)
    site = tmp_path / "site.toml"
    site.write_text("[weather]\nwind_speed_m_s = 5.0\n")
    kept = site.read_text()
    code, _, err = _run(["simulate", "tomax", "--scenario", site, "--start", "upwind",
                         "--flux", "250", "--out", site, "--force"])
    _one_line_refusal(code, err)
    assert "is this command's input (its --scenario)" in err and site.read_text() == kept
    run = tmp_path / "run"
    shutil.copytree(run_dir, run)
    before = (run / "scenario.toml").read_bytes()
    code, _, err = _run(["plan", run, "--start", "upwind", "--out", run / "scenario.toml",
                         "--force", "--format", "csv"])
    _one_line_refusal(code, err)
    assert "is in the run folder" in err and (run / "scenario.toml").read_bytes() == before
    log = tmp_path / "log.png"
    assert _run(["simulate", "tomax", "--start", "upwind", "--flux", "250", "--out", log])[0] == 0
    text = log.read_text()
    code, _, err = _run(["infer", log, "--plot", log, "--force"])
    _one_line_refusal(code, err)
    assert "(its log)" in err and log.read_text() == text
    # a new file, or one that is not an input, is written as before
    assert _run(["plan", run, "--start", "upwind", "--out", tmp_path / "p.csv"])[0] == 0
    assert _run(["plan", run, "--start", "upwind", "--out", tmp_path / "p.csv", "--force"])[0] == 0


def test_a_folder_named_like_a_baseline_is_not_taken_for_a_run_by_the_input_guard(
        tmp_path, monkeypatch):
    # `plan grid --out grid/plan.csv --force` had been refused as writing into "the run
    # folder grid", though a folder without run.json flies the baseline
    monkeypatch.chdir(tmp_path)
    (tmp_path / "grid").mkdir()
    for _ in range(2):
        code, _, err = _run(["plan", "grid", "--start", "upwind", "--out", "grid/plan.csv",
                             "--force"])
        assert code == 0, err


def test_outputs_never_replace_a_fifo_or_a_device_and_refuse_an_unexpanded_home(tmp_path,
                                                                                monkeypatch):
    # --force had replaced a FIFO (or, as root, /dev/null itself) with a regular file, and a
    # quoted '~/runs/a' had made a folder named '~' in the current one
    monkeypatch.chdir(tmp_path)
    fifo = tmp_path / "ofifo"
    os.mkfifo(fifo)
    link = tmp_path / "to-fifo"
    link.symlink_to(fifo)
    simulate = ["simulate", "grid", "--start", "upwind", "--flux", "250", "--out"]
    # (not /dev/null itself: code that replaced it would break the machine the suite runs on)
    for target, kind in ((fifo, "is a FIFO (named pipe)"), (link, "is a link to a FIFO")):
        for force in ([], ["--force"]):
            code, _, err = _run(simulate + [target, *force])
            _one_line_refusal(code, err)
            assert kind in err and "not a regular file" in err, err
    assert fifo.is_fifo() and link.is_symlink()
    for argv in (simulate + ["~/x.csv"], ["train", "--reward", "kl", "--out", "~/runs/a", *SMALL],
                 ["plan", "grid", "--start", "upwind", "--out", "~/p.csv"]):
        code, _, err = _run(argv)
        _one_line_refusal(code, err)
        assert "begins with '~', which only the shell expands" in err, err
    assert not Path("~").exists()
    # a name that only begins with one (no such user) is a name
    assert _run(simulate + ["~draft.csv"])[0] == 0 and Path("~draft.csv").is_file()
    # a folder of that name that is there already is the user's to write into
    Path("~").mkdir()
    assert _run(simulate + ["~/x.csv"])[0] == 0 and Path("~/x.csv").is_file()


def test_flight_logs_and_path_files_are_read_up_to_a_cap(tmp_path, monkeypatch):
    # /dev/zero or a sparse file had been read until the memory ran out, and the message
    # then had named no file
    from fluxpilot.survey import logs

    monkeypatch.setattr(logs, "MAX_LOG_BYTES", 4096)
    big = tmp_path / "big.csv"
    with open(big, "wb") as fh:
        fh.truncate(10 * 4096)                   # sparse: refused by its size, unread
    for argv, stdin in ((["infer", big], None), (["infer", "/dev/zero"], None),
                        (["next", "grid", "--log", "/dev/zero"], None),
                        (["infer", "-"], b"x" * 5000)):
        code, _, err = _run(argv, stdin=stdin, monkeypatch=monkeypatch)
        _one_line_refusal(code, err)
        assert "is larger than 0 GiB" not in err and "more than a flight log holds" in err, err
        assert (str(argv[-1]) if stdin is None else "standard input") in err, err
    code, _, err = _run(["policy", "path:/dev/zero", "--start", "upwind"])
    _one_line_refusal(code, err)
    assert "/dev/zero: is larger than 16 MiB: not a path file" in err, err


def test_a_log_name_with_control_characters_is_shown_escaped(tmp_path, monkeypatch):
    # an ESC in a file's name had reached the terminal raw through the log reader's message
    monkeypatch.chdir(tmp_path)
    code, _, err = _run(["infer", "a\x1b[31mRED.csv"])
    _one_line_refusal(code, err)
    assert "\x1b" not in err and "a\\x1b[31mRED.csv: flight log not found" in err, err


def test_out_of_memory_under_a_process_limit_names_the_limit_not_the_machines_memory(
        monkeypatch):
    # under ulimit -v 1.2 GB the line had said "22.4 GiB is available"
    import importlib

    cli_main = importlib.import_module("fluxpilot.cli.main")

    def scenario(args):
        raise MemoryError("Unable to allocate 2.00 GiB for an array with shape (4096, 65536)")

    monkeypatch.setitem(cli_main.COMMANDS, "scenario", scenario)
    monkeypatch.setattr(cli_main, "_address_space_limit", lambda: 1_200_000 * 1024)
    code, _, err = _run(["scenario"])
    _one_line_refusal(code, err)
    assert "this process may use at most 1.1 GiB (a limit such as ulimit -v" in err, err
    assert "is available" not in err and "raise the limit" in err, err
    monkeypatch.setattr(cli_main, "_address_space_limit", lambda: None)
    code, _, err = _run(["scenario"])
    assert "is available: ask for less" in err and "ulimit" not in err, err


def test_a_closed_stdout_refuses_json_before_the_work_and_a_zero_wide_terminal_is_unknown(
        tmp_path, monkeypatch):
    # train --json >&- had trained to the end, then been refused, naming --out
    monkeypatch.setattr(sys, "stdout", None)
    out = tmp_path / "run"
    code, err = 0, io.StringIO()
    with contextlib.redirect_stderr(err):
        code = main(["train", "--reward", "kl", "--out", str(out), "--json", *SMALL])
    _one_line_refusal(code, err.getvalue())
    assert "--json prints there: give it a file (> FILE), or leave --json out" in err.getvalue()
    assert not out.exists()
    monkeypatch.undo()
    # a pseudo-terminal with no size set reports 0 columns: the bar had been one character
    import pty

    from fluxpilot.experiments.progress import terminal_columns

    monkeypatch.delenv("COLUMNS", raising=False)
    leader, follower = pty.openpty()
    try:
        with open(follower, "w", closefd=False) as tty:
            assert os.get_terminal_size(follower).columns == 0
            assert terminal_columns(tty, 77) == 77
    finally:
        os.close(leader)
        os.close(follower)
