"""Closed-loop evaluation: ES-MDA against the exact posterior, also far in the prior's tail."""

import json
import math

import numpy as np
import pytest

from fluxpilot.agents import get_policy
from fluxpilot.agents.qlearning import QLearningConfig, train
from fluxpilot.config.scenario import PAPER, Assimilation, Training
from fluxpilot.env.dynamics import SamplingDynamics
from fluxpilot.experiments.evaluation import evaluate
from fluxpilot.model.footprint import build_footprint

K = build_footprint(PAPER)
DYN = SamplingDynamics(PAPER, reward=None, footprint=K)
RESTRICTED = PAPER.replace(assimilation=Assimilation(step_limit=3.0))    # not the paper's rule
DYN3 = SamplingDynamics(RESTRICTED, reward=None, footprint=K)


@pytest.mark.parametrize("flux", [250.0, 1000.0, 2000.0, 5000.0, 1e4])
def test_es_mda_stays_within_10_percent_of_the_exact_posterior_in_the_tail(flux):
    # with assimilation.step_limit = 3; unrestricted (the paper's update), 2000 gives a mean
    # CRPS of 4,808 on these flights and 1e4 one of 4e23
    res = evaluate(get_policy("optimal", PAPER, K), DYN3, PAPER.starts["upwind"], flights=300,
                   flux=flux, rng=np.random.default_rng(1), exact=True)
    enkf, exact = res.final_crps.mean(), res.exact_crps.mean()
    assert np.isfinite(enkf) and 0.95 < enkf / exact < 1.10
    assert res.trusted and res.capped == 0.0
    assert (res.restricted > 0.5) == (flux >= 2000.0)
    json.dumps(res.to_dict(), allow_nan=False)        # valid JSON: no NaN, no Infinity


def test_the_paper_scenario_has_the_papers_update_which_a_step_limit_leaves_alone_there():
    # the conventions' ES-MDA has no restricted step, so the paper scenario has none; on
    # training flights (random edge starts and moves, true fluxes U(200, 300)) a step limit
    # of 3 would never act, so the two give the same numbers
    assert PAPER.assimilation.step_limit == 0.0
    states = []
    for dyn in (DYN, DYN3):
        rng = np.random.default_rng(0)
        st = dyn.reset(8192, rng)
        for _ in range(15):
            mask = dyn.action_mask(st)
            a = np.argmax(np.cumsum(mask, 1) > (rng.random(st.size) * mask.sum(1))[:, None], 1)
            dyn.step(st, a, rng)
        assert np.all(st.steps == PAPER.assimilation.iterations)
        states.append(st)
    np.testing.assert_array_equal(states[0].log_flux, states[1].log_flux)
    # far in the tail the paper's update overshoots, and evaluation says so against --exact
    res = evaluate(get_policy("optimal", PAPER, K), DYN, PAPER.starts["upwind"], flights=300,
                   flux=2000.0, rng=np.random.default_rng(1), exact=True)
    assert res.restricted == 0.0 and not res.trusted
    assert res.final_crps.mean() > 10 * res.exact_crps.mean()


def test_an_ensemble_that_overflows_floating_point_is_reported():
    # a true 1e5 (6.3 prior sds up): the paper's update overshoots past exp(709) in half the
    # flights, whose scores turn nan; the restricted update does not
    res = evaluate(get_policy("tomax", PAPER, K), DYN, PAPER.starts["upwind"], flights=200,
                   flux=1e5, rng=np.random.default_rng(1))
    lost = ~np.isfinite(res.final_crps)
    assert 0 < lost.mean() < 1 and not res.trusted
    w = [x for x in res.warnings() if "overflowed" in x]
    assert w and f"in {lost.mean():.1%} of flights" in w[0] and "step_limit = 3" in w[0]
    # an ensemble that is not finite in ln flux has no interval: its coverage is unknown,
    # not a miss (it had read 0); one finite there but past exp's range is a miss
    cover = res.final["coverage_90"]
    unknown = np.isnan(cover)
    assert unknown.any() and not unknown[~lost].any()
    assert set(cover[~unknown].tolist()) <= {0.0, 1.0} and (cover[lost & ~unknown] == 0).all()
    # an ensemble finite in ln flux past exp's range keeps its interval and is a miss (not
    # unknown): there are such flights here, so the line above is no empty test
    assert (lost & ~unknown).any()
    held = evaluate(get_policy("tomax", PAPER, K), DYN3, PAPER.starts["upwind"], flights=200,
                    flux=1e5, rng=np.random.default_rng(1))
    assert np.isfinite(held.final_crps).all() and not any("overflowed" in x
                                                           for x in held.warnings())


@pytest.mark.parametrize("flux, side", [(5.0, "below"), (2000.0, "above")])
def test_a_truth_far_in_the_tail_is_not_trusted_without_the_exact_posterior(flux, side):
    # 2.7 prior sds either side: the plain update's CRPS (thousands at 2,000, 1,000 times
    # the exact posterior's) looked as sound as any before
    kw = dict(flights=100, flux=flux)
    res = evaluate(get_policy("tomax", PAPER, K), DYN, PAPER.starts["upwind"],
                   rng=np.random.default_rng(1), **kw)
    assert res.truth_sds == pytest.approx((np.log(flux) - np.log(100.0)) / np.log(3.0))
    w = [x for x in res.warnings() if "prior sds" in x]
    assert not res.trusted and w and f"2.7 prior sds {side} the prior median" in w[0]
    assert ("step_limit = 3" in w[0]) == (side == "above")
    # with the referee the verdict is the comparison's; in the prior's bulk, no word
    refereed = evaluate(get_policy("tomax", PAPER, K), DYN, PAPER.starts["upwind"],
                        rng=np.random.default_rng(1), exact=True, **kw)
    assert not any("prior sds" in x for x in refereed.warnings())
    bulk = evaluate(get_policy("tomax", PAPER, K), DYN, PAPER.starts["upwind"], flights=100,
                    flux=1000.0, rng=np.random.default_rng(1))
    assert bulk.trusted and bulk.warnings() == []
    # a scenario that restricts its steps already is not told to
    held = evaluate(get_policy("tomax", PAPER, K), DYN3, PAPER.starts["downwind"],
                    flights=100, flux=1700.0, rng=np.random.default_rng(1))
    w = [x for x in held.warnings() if "prior sds" in x]
    assert held.restricted == 0 and w and "step_limit" not in w[0]


def test_truths_drawn_from_the_prior_into_its_tail_are_not_trusted_unrefereed():
    # 13 of 1,000 prior draws over 2.5 sds out raised a mean CRPS of 1.9 to 18.5 (sd 516),
    # which was called trusted with no word; as a fixed truth there is not trusted, neither
    # is a drawn one, whose CRPS cannot tell a failed update from a wide posterior
    policy = get_policy("tomax", PAPER, K)
    res = evaluate(policy, DYN, PAPER.starts["upwind"], flights=1000, flux="prior",
                   rng=np.random.default_rng(0))
    tail = np.abs(res.truths_sds) > 2.5
    bulk, every = res.final_crps[~tail].mean(), res.final_crps.mean()
    assert every > 5 * bulk and not res.trusted
    said = [w for w in res.warnings() if "flights drew a true flux" in w]
    assert said == [f"{tail.sum()} of 1000 flights drew a true flux over 2.5 prior sds from "
                    "the prior median, where ES-MDA's linear updates can fail unnoticed (the "
                    f"mean CRPS is {every:.4g} with them, {bulk:.4g} without): compare with "
                    "the exact posterior (evaluate --exact)"]
    assert res.to_dict()["assimilation"]["trusted"] is False
    # the same flights refereed by the exact posterior: its comparison decides
    refereed = evaluate(policy, DYN, PAPER.starts["upwind"], flights=1000, flux="prior",
                        rng=np.random.default_rng(0), exact=True)
    assert not any("flights drew a true flux" in w for w in refereed.warnings())
    np.testing.assert_array_equal(refereed.final_crps, res.final_crps)
    # no draw beyond: no word (seed 4's 50 flights all lie within 2.5 sds)
    few = evaluate(policy, DYN, PAPER.starts["upwind"], flights=50, flux="prior",
                   rng=np.random.default_rng(4))
    assert np.abs(few.truths_sds).max() <= 2.5 and few.trusted and few.warnings() == []


def test_training_far_in_the_tail_gives_a_finite_table():
    s = RESTRICTED.replace(training=Training(flux_min=1e4, flux_max=1e5))
    state = train(s, QLearningConfig(reward="crps", episodes=4000, batch=500, seed=1))
    q = state.q
    masked = np.isnan(q)
    assert masked.sum() == 640                    # exactly the moves that leave the grid
    assert np.all(np.isfinite(q[~masked])) and np.all(np.isfinite(state.returns))


def test_survey_scores_against_a_direct_recomputation_and_calibration():
    # the location scores, recomputed cell by cell from the final posterior, and the 90%
    # interval's coverage when the true fluxes are drawn from the prior (a calibrated
    # posterior covers them 90% of the time)
    from fluxpilot.config.scenario import SURVEY
    from fluxpilot.experiments.evaluation import step_scores

    dyn, rng = SamplingDynamics(SURVEY, reward=None), np.random.default_rng(11)
    policy = get_policy("tomax", SURVEY, None)
    st = dyn.reset(300, rng, start=(9, 0))
    for _ in range(8):
        dyn.step(st, policy.act(dyn.observation(st), dyn.action_mask(st), rng), rng)
    s = step_scores(dyn, st, rng)
    size = SURVEY.grid.cell_size_m
    for f in range(0, 300, 7):
        p = st.posterior.p[f]
        src = dyn.candidates[st.source[f]]
        assert s["p_true_cell"][f] == p[st.source[f]]
        assert s["map_correct"][f] == float(tuple(dyn.candidates[np.argmax(p)]) == tuple(src))
        x = sum(pc * (c[0] + 0.5) * size for pc, c in zip(p, dyn.candidates))
        y = sum(pc * (c[1] + 0.5) * size for pc, c in zip(p, dyn.candidates))
        err = np.hypot(x - (src[0] + 0.5) * size, y - (src[1] + 0.5) * size)
        assert s["location_error_m"][f] == pytest.approx(err, rel=1e-9, abs=1e-9)
    res = evaluate(policy, dyn, (9, 0), flights=1500, flux="prior",
                   rng=np.random.default_rng(12))
    assert abs(res.final["coverage_90"].mean() - 0.90) < 0.025      # 3.2 binomial sd
    assert 0.0 < res.final["map_correct"].mean() < 1.0


def test_the_scenarios_fixed_source_is_the_truth_of_every_flight_flown():
    # evaluation.source_cells reached evaluate only: sweeps, simulate, plan and policy drew
    # the source per flight
    from fluxpilot.config import SURVEY, scenario_from_mapping
    from fluxpilot.experiments.evaluation import fly_one

    fixed = scenario_from_mapping({"evaluation": {"source_cells": [[7, 2]], "flights": 20}},
                                  SURVEY)
    dyn = SamplingDynamics(fixed, reward=None)
    policy = get_policy("infotaxis", fixed, None)
    for seed in range(3):
        flight = fly_one(policy, dyn, (0, 9), flux=250.0, rng=np.random.default_rng(seed))
        assert flight.source == (7, 2)
    a = evaluate(policy, dyn, (0, 9), flights=20, flux=250.0, rng=np.random.default_rng(0))
    b = evaluate(policy, dyn, (0, 9), flights=20, flux=250.0, rng=np.random.default_rng(0),
                 source=(7, 2))
    np.testing.assert_array_equal(a.final_crps, b.final_crps)
    free = SamplingDynamics(SURVEY, reward=None)
    assert len({fly_one(policy, free, (0, 9), flux=250.0, rng=np.random.default_rng(s)).source
                for s in range(6)}) > 1


def test_the_exact_referee_takes_a_footprint_whose_square_underflows():
    # class A: the cell (0, 7) sees the source at 2.6e-266 ppm per unit flux, whose square is
    # 0; the paper's world kept k (c - b) / R in the score without k^2 / R in the info, and
    # --exact ended in "a `score` without `info`" (a traceback)
    from dataclasses import replace

    s = PAPER.replace(weather=replace(PAPER.weather, stability="A"))
    k = build_footprint(s)
    assert 0 < k.values[0, 0, 7] < 1e-150
    from fluxpilot.agents.baselines import PathPolicy

    path = PathPolicy([(0, 7)] * s.flight.observations, s)
    res = evaluate(path, SamplingDynamics(s, reward=None, footprint=k), (0, 7), flights=20,
                   rng=np.random.default_rng(0), exact=True)
    # no information: the referee is the prior's CRPS, the same for every flight
    assert np.all(np.isfinite(res.exact_crps)) and np.ptp(res.exact_crps) == 0.0


def test_the_reported_spread_is_the_flights_sample_std_and_its_sem():
    # conventions.md reports the mean and standard deviation over the flights; only the
    # keys had been checked, and a std 10% off passed every test
    res = evaluate(get_policy("tomax", PAPER, K), DYN, PAPER.starts["upwind"], flights=50,
                   rng=np.random.default_rng(4))
    c = res.final_crps
    n = c.size
    std = math.sqrt(sum((v - c.mean()) ** 2 for v in c) / (n - 1))
    assert res.crps_summary["mean"] == pytest.approx(sum(c) / n, rel=1e-12)
    assert res.crps_summary["std"] == pytest.approx(std, rel=1e-12)
    assert res.crps_summary["sem"] == pytest.approx(std / math.sqrt(n), rel=1e-12)


def test_the_paper_agreement_rule():
    # |ours - paper| <= 3 x (our sem (+) the paper's std / sqrt(5000)) + 0.05 for rounding
    from fluxpilot.experiments.vanhove2023 import _agreement

    combined = math.hypot(0.19, 13.4 / math.sqrt(5000))
    edge = 3 * combined + 0.05
    assert _agreement(20.3 + edge - 1e-9, 0.19, (20.3, 13.4))[0]
    ok, z = _agreement(20.3 - edge - 1e-6, 0.19, (20.3, 13.4))
    assert not ok and z == pytest.approx((edge + 1e-6) / combined)


def test_the_dynamics_reward_does_not_change_an_evaluation():
    # crps-flux draws 256 samples a step from the flights' rng: evaluate had given 66.37
    # instead of 73.62 on 30 survey flights when handed the training's dynamics
    from fluxpilot.config.scenario import SURVEY

    pol = get_policy("tomax", SURVEY, None)
    res = [evaluate(pol, SamplingDynamics(SURVEY, reward), (0, 9), flights=12,
                    rng=np.random.default_rng(0))
           for reward in (None, "kl-joint", "crps-flux")]
    for r in res[1:]:
        np.testing.assert_array_equal(r.final_crps, res[0].final_crps)
        np.testing.assert_array_equal(r.final["p_true_cell"], res[0].final["p_true_cell"])


def test_a_fractional_start_or_a_flux_array_is_refused_and_a_start_name_is_taken():
    # evaluate, rollout and fly_paths truncated (2.9, 7.9) to (2, 7), which the dynamics
    # and the Gymnasium views refuse; a name or one flux per flight failed deep in numpy
    from fluxpilot.experiments.evaluation import fly_one, fly_paths, rollout

    k = build_footprint(PAPER)
    dyn = SamplingDynamics(PAPER, footprint=k, reward="crps")
    pol = get_policy("grid", PAPER, k)
    named = evaluate(pol, dyn, "upwind", flights=8, rng=np.random.default_rng(1))
    cell = evaluate(pol, dyn, PAPER.starts["upwind"], flights=8, rng=np.random.default_rng(1))
    assert named.start == cell.start and np.array_equal(named.final_crps, cell.final_crps)
    rng = np.random.default_rng(1)
    for call in (lambda: evaluate(pol, dyn, (2.9, 7.9), flights=4, rng=rng),
                 lambda: rollout(pol, dyn, (2.5, 7.5), flux=250.0, rng=rng),
                 lambda: fly_paths(pol, dyn, (12, 3), 2, flux=250.0, rng=rng),
                 lambda: fly_one(pol, dyn, "uphill", flux=250.0, rng=rng)):
        with pytest.raises(ValueError, match="`start`"):
            call()
    with pytest.raises(ValueError, match="`flux` must be one number"):
        evaluate(pol, dyn, (0, 9), flights=4, flux=np.full(4, 250.0), rng=rng)
    with pytest.raises(ValueError, match="`flux` must be a number .* or 'prior', got 'prio'"):
        fly_one(pol, dyn, (0, 9), flux="prio", rng=rng)
    with pytest.raises(ValueError, match="`flights` must be an integer >= 1, got 2.5"):
        fly_paths(pol, dyn, (0, 9), 2.5, flux=250.0, rng=rng)
    # a start of whole floats and a flux array of one flight's, as before
    assert rollout(pol, dyn, (0.0, 9.0), flux=np.array([250.0]), rng=rng) == rollout(
        pol, dyn, (0, 9), flux=250.0, rng=rng)
    paths = fly_paths(pol, dyn, (0, 9), 3, flux=np.array([100.0, 200.0, 300.0]), rng=rng)
    assert paths.shape == (3, PAPER.flight.observations, 2)


def test_the_commonest_path_is_reported_where_the_flights_part():
    # 1,999 of 2,000 flights on one path had been "path: different for every flight"
    from fluxpilot.agents.base import BasePolicy

    class Strays(BasePolicy):
        """Hovers, but a flight whose belief's mean lies far above the prior's flies +x."""
        name = "test-strays"

        def act(self, observation, action_mask, rng):
            far = observation.mean > observation.prior_mean + 1.0 * observation.prior_sd
            return np.where(far & action_mask[:, 0], 0, 4)

    dyn = SamplingDynamics(PAPER, None)
    res = evaluate(Strays(), dyn, (2, 7), flights=60, rng=np.random.default_rng(0),
                   flux="prior", batch=25)            # in the plume, beside the source
    assert res.path is None and 30 < res.commonest_flights < 60
    assert res.commonest_path == [(2, 7)] * PAPER.flight.observations
    d = res.to_dict()
    assert d["commonest_path"][0] == [2, 7] and d["commonest_path_flights"] == \
        res.commonest_flights
    # two flights on two paths: no one path, and of the tied paths the first met (the
    # batch's paths in sorted order: hovering before moving +x)
    two = evaluate(Strays(), dyn, (2, 7), flights=2, rng=np.random.default_rng(3), flux="prior")
    assert two.path is None and two.commonest_flights == 1
    assert two.commonest_path == [(2, 7)] * PAPER.flight.observations
    same = evaluate(get_policy("grid", PAPER, K), dyn, (0, 9), flights=5,
                    rng=np.random.default_rng(0))
    assert same.commonest_path == same.path and same.commonest_flights == 5


def test_the_start_cell_is_where_most_flights_began():
    # taken from the commonest path, it had named the cell one flight of ten began in
    # where every path differed and the tie went to the lowest
    from fluxpilot.agents.base import BasePolicy

    class OneElsewhere(BasePolicy):
        name, deterministic = "one-elsewhere", False

        def reset(self, starts, mask=None):
            s = np.asarray(starts, dtype=np.int64).reshape(-1, 2).copy()
            s[0] = (0, 0)
            return s

        def act(self, obs, mask, rng):
            return np.array([rng.choice(np.flatnonzero(r)) for r in np.asarray(mask)[:, :4]])

    r = evaluate(OneElsewhere(), SamplingDynamics(PAPER), (4, 9), flights=10,
                 rng=np.random.default_rng(0), batch=10)
    assert r.commonest_path[0] == (0, 0) and r.commonest_flights == 1
    assert r.start_cell == (4, 9) and r.to_dict()["start_cell"] == [4, 9]
    grid = evaluate(get_policy("grid", PAPER, K), SamplingDynamics(PAPER), (4, 9), flights=4,
                    rng=np.random.default_rng(0))
    assert grid.to_dict()["start_cell"] == [1, 1] and grid.to_dict()["start"] == [4, 9]
