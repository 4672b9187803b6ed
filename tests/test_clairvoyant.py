"""The clairvoyant teacher: one-cell moves chosen with the flight's truth in hand."""

import itertools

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
    a = ClairvoyantTeacher(SURVEY, chunk=50).moves(f)
    assert a.shape == (120,) and a.dtype == np.int64
    assert np.all((0 <= a) & (a < N_MOVES))
    assert dyn.action_mask(f)[np.arange(f.size), a].all()
    for name in ("x", "y", "t", "info", "score", "source", "true_flux"):
        np.testing.assert_array_equal(getattr(f, name), getattr(before, name), err_msg=name)
    np.testing.assert_array_equal(f.posterior.p, before.posterior.p)
    # its moves depend on the flight alone, not on the chunking
    np.testing.assert_array_equal(a, ClairvoyantTeacher(SURVEY, chunk=120).moves(f))


def _referee_moves(dyn, f, horizon):
    """The clairvoyant's rule flown through the dynamics: every path on copies of the
    flights, their readings noise-free (the sensor's sd set to zero for the draw only)."""
    look = SamplingDynamics(SURVEY, None)
    look.obs_sd = 0.0
    paths = np.array(list(itertools.product(range(N_MOVES), repeat=horizon)))
    copies = f.select(np.repeat(np.arange(f.size), len(paths)))
    acts = np.tile(paths, (f.size, 1))
    inside = np.ones(copies.size, dtype=bool)
    rng = np.random.default_rng(0)
    for s in range(horizon):
        ok = look.action_mask(copies)[np.arange(copies.size), acts[:, s]]
        inside &= ok
        look.step(copies, np.where(ok, acts[:, s], 4), rng)
    p = copies.posterior.p[np.arange(copies.size), copies.source]
    value = np.where(inside, np.log(np.maximum(p, 1e-300)), -np.inf).reshape(f.size, -1)
    return paths[value.argmax(axis=1), 0], value


def test_clairvoyant_scores_the_paths_as_the_dynamics_would_fly_them():
    dyn = SamplingDynamics(SURVEY, None)
    rng = np.random.default_rng(8)
    f = dyn.reset(60, rng)
    for _ in range(4):
        dyn.step(f, rng.integers(0, N_MOVES, f.size), rng)
    for horizon in (1, 2):
        want, value = _referee_moves(dyn, f, horizon)
        got = ClairvoyantTeacher(SURVEY, horizon=horizon).moves(f)
        # the same move, or (rounding) one whose path scored as well to 1e-9
        best = value.max(axis=1)
        got_value = np.array([value[i, np.flatnonzero(_first(horizon) == got[i])].max()
                              for i in range(f.size)])
        assert np.mean(got == want) > 0.95
        np.testing.assert_allclose(got_value, best, rtol=0, atol=1e-9)


def _first(horizon):
    return np.array(list(itertools.product(range(N_MOVES), repeat=horizon)))[:, 0]


def test_clairvoyant_flies_to_the_true_source():
    # the same flights flown by infotaxis and by the clairvoyant: knowing the source, it
    # ends with far more belief in the true cell (1,000 flights from the downwind corner:
    # P(true cell) 0.60 against infotaxis's 0.42, benchmarks/bench_oracle.py)
    dyn = SamplingDynamics(SURVEY, None)
    info = get_policy("infotaxis", SURVEY, None)
    teacher = ClairvoyantTeacher(SURVEY)
    scores = {}
    for name, choose in {
            "infotaxis": lambda f: info.act(dyn.observation(f), dyn.action_mask(f), None),
            "clairvoyant": lambda f: teacher.moves(f)}.items():
        rng = np.random.default_rng(4)
        scores[name] = _fly(dyn, dyn.reset(200, rng, start=(9, 0)), choose, rng)
    p_info = scores["infotaxis"]["p_true_cell"].mean()
    p_clair = scores["clairvoyant"]["p_true_cell"].mean()
    assert p_clair > p_info + 0.08, (p_info, p_clair)
    # told a wrong source, it flies elsewhere: the moves are the truth's, not the belief's
    rng = np.random.default_rng(4)
    f = dyn.reset(200, rng, start=(9, 0))
    dyn.step(f, np.full(f.size, 4), rng)
    right = teacher.moves(f)
    f.source = (f.source + 55) % len(dyn.candidates)
    assert np.mean(teacher.moves(f) != right) > 0.3


def test_clairvoyant_needs_an_unknown_source_and_a_horizon():
    with pytest.raises(ValueError, match="unknown cell"):
        ClairvoyantTeacher(PAPER)
    for bad in (0, 1.5, True, np.bool_(True), np.int64(0)):
        with pytest.raises(ValueError, match="horizon"):
            ClairvoyantTeacher(SURVEY, horizon=bad)
        with pytest.raises(ValueError, match="chunk"):
            ClairvoyantTeacher(SURVEY, chunk=bad)
    # a numpy integer is an integer (np.int64(2) had been refused as a horizon)
    taken = ClairvoyantTeacher(SURVEY, horizon=np.int64(2), chunk=np.int32(64))
    assert (type(taken.horizon), taken.horizon, type(taken.chunk)) == (int, 2, int)
    # with fewer moves left than its horizon it looks as far as the battery goes
    dyn = SamplingDynamics(SURVEY, None)
    rng = np.random.default_rng(3)
    f = dyn.reset(20, rng)
    for _ in range(dyn.horizon - 2):
        dyn.step(f, np.full(f.size, 4), rng)
    a = ClairvoyantTeacher(SURVEY, horizon=3).moves(f)
    assert dyn.action_mask(f)[np.arange(f.size), a].all()
    dyn.step(f, a, rng)
    with pytest.raises(ValueError, match="all its observations"):
        ClairvoyantTeacher(SURVEY).moves(f)
