"""The benchmark scripts refuse bad arguments as the CLI does: one line, exit status 2, no
traceback, and nothing computed or written first."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


def _run(script: str, *args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(BENCHMARKS / script), *args], cwd=cwd,
                          capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize("script, args, words", [
    ("bench_assimilation.py", ["--repeats", "0"], "--repeats: expected an integer >= 1"),
    ("bench_assimilation.py", ["--flights", "-5"], "--flights: expected an integer >= 1"),
    ("bench_assimilation.py", ["--members", "1"], "--members must be at least 2"),
    ("bench_neural.py", ["--repeats", "0"], "--repeats: expected an integer >= 1"),
    ("bench_neural.py", ["--dqn-episodes", "-1"], "--dqn-episodes: expected an integer >= 0"),
    ("bench_location_gap.py", ["--members", "0"], "--members: expected an integer >= 1"),
    ("bench_interrupts.py", ["--max-delay", "nan"], "--max-delay: expected a number > 0"),
    ("bench_evaluate.py", ["--baseline-src", "/nonexistent"], "no fluxpilot 0.1 there"),
])
def test_bad_arguments_are_one_line_refusals(tmp_path, script, args, words):
    r = _run(script, *args, cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    assert words in r.stderr
    assert "Traceback" not in r.stderr
    assert list(tmp_path.iterdir()) == []


def test_survey_figures_are_not_replaced_without_force(tmp_path):
    out = tmp_path / "survey-figures"
    out.mkdir()
    mine = out / "location_maps.png"
    mine.write_text("my own figure")
    r = _run("bench_survey.py", "--flights", "2", "--policies", "grid", cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    assert "already there; pass --force" in r.stderr and "Traceback" not in r.stderr
    assert mine.read_text() == "my own figure"
    assert sorted(p.name for p in out.iterdir()) == ["location_maps.png"]
