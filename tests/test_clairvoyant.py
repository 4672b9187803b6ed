"""The clairvoyant teacher: one-cell moves chosen with the flight's truth in hand."""

import numpy as np
import pytest

from fluxpilot.agents import get_policy
from fluxpilot.agents.clairvoyant import ClairvoyantTeacher
from fluxpilot.config.scenario import PAPER, SURVEY
from fluxpilot.env.dynamics import SamplingDynamics
from fluxpilot.experiments.evaluation import step_scores
from fluxpilot.model.grid import N_MOVES


def _fly(dyn, flights, choose, rng):
    for _ in range(dyn.horizon - 1):
        dyn.step(flights, choose(flights), rng)
    return step_scores(dyn, flights, np.random.default_rng(7))


def test_clairvoyant_moves_are_available_and_leave_the_flights_alone():
    dyn = SamplingDynamics(SURVEY, None)
    rng = np.random.default_rng(0)
    f = dyn.reset(120, rng, start=(0, 0))           # a corner: two moves leave the grid
    for _ in range(3):
        dyn.step(f, np.full(f.size, 4), rng)       # hover: a belief with some data
    before = f.select(np.arange(f.size))
    a = ClairvoyantTeacher(SURVEY, chunk=50).moves(f, np.random.default_rng(1))
    assert a.shape == (120,) and a.dtype == np.int64
    assert np.all((0 <= a) & (a < N_MOVES))
    assert dyn.action_mask(f)[np.arange(f.size), a].all()
    for name in ("x", "y", "t", "info", "score", "source", "true_flux"):
        np.testing.assert_array_equal(getattr(f, name), getattr(before, name), err_msg=name)
    np.testing.assert_array_equal(f.posterior.p, before.posterior.p)
    # its moves depend on the flight alone, not on the chunking or on the generator
    again = ClairvoyantTeacher(SURVEY, chunk=120).moves(f, np.random.default_rng(9))
    np.testing.assert_array_equal(a, again)


def test_clairvoyant_flies_to_the_true_source():
    # the same flights flown by infotaxis and by the clairvoyant: knowing the source, it
    # ends with far more belief in the true cell (1,000 flights from the downwind corner:
    # P(true cell) 0.60 against infotaxis's 0.42, benchmarks/bench_oracle.py)
    dyn = SamplingDynamics(SURVEY, None)
    info = get_policy("infotaxis", SURVEY, None)
    teacher = ClairvoyantTeacher(SURVEY)
    look = np.random.default_rng(2)
    scores = {}
    for name, choose in {
            "infotaxis": lambda f: info.act(dyn.observation(f), dyn.action_mask(f), None),
            "clairvoyant": lambda f: teacher.moves(f, look)}.items():
        rng = np.random.default_rng(4)
        scores[name] = _fly(dyn, dyn.reset(200, rng, start=(9, 0)), choose, rng)
    p_info = scores["infotaxis"]["p_true_cell"].mean()
    p_clair = scores["clairvoyant"]["p_true_cell"].mean()
    assert p_clair > p_info + 0.08, (p_info, p_clair)
    # told a wrong source, it flies elsewhere: the moves are the truth's, not the belief's
    rng = np.random.default_rng(4)
    f = dyn.reset(200, rng, start=(9, 0))
    dyn.step(f, np.full(f.size, 4), rng)
    right = teacher.moves(f, look)
    f.source = (f.source + 55) % len(dyn.candidates)
    assert np.mean(teacher.moves(f, look) != right) > 0.3


def test_clairvoyant_needs_an_unknown_source_and_a_horizon():
    with pytest.raises(ValueError, match="unknown cell"):
        ClairvoyantTeacher(PAPER)
    for bad in (0, 1.5, True):
        with pytest.raises(ValueError, match="horizon"):
            ClairvoyantTeacher(SURVEY, horizon=bad)
    # with fewer moves left than its horizon it looks as far as the battery goes
    dyn = SamplingDynamics(SURVEY, None)
    rng = np.random.default_rng(3)
    f = dyn.reset(20, rng)
    for _ in range(dyn.horizon - 2):
        dyn.step(f, np.full(f.size, 4), rng)
    a = ClairvoyantTeacher(SURVEY, horizon=3).moves(f, rng)
    assert dyn.action_mask(f)[np.arange(f.size), a].all()
    dyn.step(f, a, rng)
    with pytest.raises(ValueError, match="all its observations"):
        ClairvoyantTeacher(SURVEY).moves(f, rng)
