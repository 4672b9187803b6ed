"""Field numerics: simulated readings, inference from a log (ES-MDA and exact), plans, next step."""

import math
import re
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fluxpilot.agents.qlearning import QTablePolicy, new_q_table
from fluxpilot.config.scenario import PAPER, Assimilation, Prior, Site
from fluxpilot.env.dynamics import SamplingDynamics
from fluxpilot.experiments.evaluation import rollout
from fluxpilot.errors import FluxpilotError, InputFileError, ScenarioError
from fluxpilot.experiments.policies import resolve_policy
from fluxpilot.inference.esmda import esmda_flight, prior_log_ensemble
from fluxpilot.model.footprint import build_footprint
from fluxpilot.survey import infer, plans, simulate
from fluxpilot.survey import logs as fieldlog

K = build_footprint(PAPER).of(0)
HOTSPOT = [(0, 9), (1, 9), (2, 9), (2, 8)] + [(2, 7)] * 12   # upwind start, then hover
FAR = [(9, 9)] * 16                                          # never near the plume


def _observe(cells, flux, seed, scenario=PAPER):
    rng = np.random.default_rng(seed)
    log = simulate.simulate_log(cells, scenario, build_footprint(scenario), flux=flux, rng=rng)
    # through the CSV text, as in the field
    log = fieldlog.parse_log(fieldlog.format_log(log), scenario, name="sim.csv")
    return fieldlog.group_readings(log, scenario)


def _with_readings(obs, value):
    return replace(obs, obs_ppm=np.full(len(obs), float(value)))


# -- simulation -------------------------------------------------------------------------------

def test_simulated_readings_have_the_plume_mean_and_the_sensor_noise():
    cells = [(2, 7)] * 50
    log = simulate.simulate_log(cells, PAPER, build_footprint(PAPER), flux=250.0, rng=np.random.default_rng(0))
    assert len(log) == 50 * 12 and log.sigma_ppm is None
    expected = 400.0 + K[2, 7] * 250.0
    assert log.co2_ppm.mean() == pytest.approx(expected, abs=4 * 30 / math.sqrt(600))
    assert log.co2_ppm.std() == pytest.approx(30.0, rel=0.1)
    np.testing.assert_array_equal(log.x_m, 250.0)
    np.testing.assert_array_equal(log.z_m, PAPER.grid.altitude_m)
    # 12 readings at 0.1 Hz per location, locations 120 s apart when hovering
    np.testing.assert_allclose(log.time_s[:13], list(np.arange(12) * 10.0) + [120.0])


def test_simulation_is_seeded_by_the_generator_passed_in():
    a = simulate.simulate_log(HOTSPOT, PAPER, build_footprint(PAPER), flux=250.0, rng=np.random.default_rng(5))
    b = simulate.simulate_log(HOTSPOT, PAPER, build_footprint(PAPER), flux=250.0, rng=np.random.default_rng(5))
    c = simulate.simulate_log(HOTSPOT, PAPER, build_footprint(PAPER), flux=250.0, rng=np.random.default_rng(6))
    np.testing.assert_array_equal(a.co2_ppm, b.co2_ppm)
    assert not np.array_equal(a.co2_ppm, c.co2_ppm)


def test_simulation_refuses_a_flux_beyond_the_log_format():
    with pytest.raises(FluxpilotError, match="above the flight log's limit of 100000 ppm"):
        simulate.simulate_log(HOTSPOT, PAPER, build_footprint(PAPER), flux=1e6, rng=0)
    with pytest.raises(FluxpilotError, match="must be a number > 0"):
        simulate.simulate_log(HOTSPOT, PAPER, build_footprint(PAPER), flux=-1.0, rng=0)


def test_schedule_uses_sampling_time_and_speed():
    arrival, hover = simulate.observation_schedule([(0, 0), (1, 0), (1, 1), (1, 1)], PAPER)
    np.testing.assert_allclose(hover, 120.0)
    np.testing.assert_allclose(arrival, [0.0, 140.0, 280.0, 400.0])   # 100 m at 5 m/s = 20 s


# -- inference --------------------------------------------------------------------------------

def test_informative_flight_recovers_the_flux_and_both_methods_agree():
    obs = _observe(HOTSPOT, 250.0, seed=1)
    res = infer.infer_flux(obs, PAPER, rng=np.random.default_rng(2))
    assert res.observations == 16 and res.readings == 192
    assert res.crossed_plume and res.constrained and res.model_fits and res.warnings == ()
    for s in (res.exact, res.enkf):
        assert s.lower < s.median < s.upper and s.covers(250.0)
    assert res.enkf.median == pytest.approx(res.exact.median, rel=0.05)
    # the exact posterior: log-normal-ish and narrow, its mean the grid's expectation
    post = res.posterior
    assert res.exact.mean == pytest.approx(float(np.trapezoid(post.flux * post.density,
                                                              post.log_flux)))
    assert res.exact.upper / res.exact.lower < 1.2
    # the prior summary is the lognormal's
    assert res.prior.median == pytest.approx(100.0)
    assert res.prior.upper == pytest.approx(100.0 * 3.0 ** 1.6448536269514722)


def test_tonnes_per_year_is_flux_times_cell_area_over_a_julian_year():
    # 1 mg m^-2 s^-1 over 100 m x 100 m = 10 g/s = 315.576 t/yr
    assert float(infer.flux_to_tonnes_per_year(1.0, PAPER)) == pytest.approx(315.576)
    res = infer.infer_flux(_observe(HOTSPOT, 250.0, seed=1), PAPER, rng=0)
    d = res.exact.as_dict(res.tonnes_per_year_per_flux)
    assert d["t_per_year"]["median"] == pytest.approx(d["median"] * 315.576)
    assert d["t_per_year"]["interval90"][1] == pytest.approx(d["interval90"][1] * 315.576)


def test_a_weak_path_past_a_strong_source_crossed_the_plume():
    # 41, 23 and 45 ppm over a noise of 8.7 at a true 1,000: at the prior median (100) the
    # path expects under its noise, and it was said never to have crossed the plume
    res = infer.infer_flux(_observe([(5, 5), (6, 4), (4, 6)], 1000.0, seed=0), PAPER, rng=0)
    assert res.crossed_plume and res.exact.covers(1000.0)
    assert not any("never crossed" in w for w in res.warnings)


def test_a_log_that_never_crosses_the_plume_is_flagged_and_gives_the_prior():
    res = infer.infer_flux(_observe(FAR, 250.0, seed=3), PAPER, rng=4)
    assert not res.crossed_plume and not res.constrained
    assert any("never crossed the plume" in w for w in res.warnings)
    assert any("cannot constrain" in w for w in res.warnings)
    assert res.exact.median == pytest.approx(100.0, rel=1e-3)
    assert res.exact.lower == pytest.approx(res.prior.lower, rel=0.01)


@pytest.mark.parametrize("value, warning", [
    (0.0, "below the background"),                   # far below background
    (50_000.0, "does not fit"),                       # far above anything the prior expects
    (400.0, None),                                    # all identical, at background
    (1000.0, "does not fit"),                         # all identical, everywhere
])
def test_extreme_readings_stay_finite_and_are_reported(value, warning):
    obs = _with_readings(_observe(HOTSPOT, 250.0, seed=1), value)
    res = infer.infer_flux(obs, PAPER, rng=5)
    for s in (res.exact, res.enkf, res.prior):
        v = np.array([s.median, s.mean, s.lower, s.upper])
        assert np.all(np.isfinite(v)) and np.all(v > 0)
    assert np.all(np.isfinite(res.ensemble_log_flux))
    if warning is None:
        assert res.model_fits and res.exact.upper < 20.0   # readings at background: a small flux
    else:
        assert not res.model_fits and any(warning in w for w in res.warnings)


def test_readings_at_the_clip_bound_are_reported_as_an_ensemble_failure():
    res = infer.infer_flux(_with_readings(_observe(HOTSPOT, 250.0, seed=1), 50_000.0), PAPER,
                           rng=5)
    # the exact posterior finds the flux the readings imply; ES-MDA overshoots: say so
    k_hot = K[2, 7]
    assert res.exact.median == pytest.approx((50_000.0 - 400.0) / k_hot, rel=0.3)
    assert any("disagree" in w for w in res.warnings)


def test_the_scenario_step_limit_restricts_the_whole_flight_update_far_in_the_tail():
    # a true 5,000 under the paper's prior (median 100, geometric sd 3: 3.6 prior sds out)
    obs = _observe(HOTSPOT, 5000.0, seed=2)
    plain = infer.infer_flux(obs, PAPER, rng=5)
    hint = [w for w in plain.warnings if "disagree" in w]
    assert hint and "assimilation.step_limit = 3" in hint[0]
    assert plain.enkf.median > 10 * plain.exact.upper and plain.exact.covers(5000.0)
    held = PAPER.replace(assimilation=replace(PAPER.assimilation, step_limit=3.0))
    res = infer.infer_flux(obs, held, rng=5)
    assert res.enkf.covers(5000.0) and not any("disagree" in w for w in res.warnings)
    assert res.enkf.median == pytest.approx(res.exact.median, rel=0.01)
    # in the paper's regime the restriction never acts: the same numbers
    obs = _observe(HOTSPOT, 250.0, seed=2)
    assert infer.infer_flux(obs, held, rng=5).enkf == infer.infer_flux(obs, PAPER, rng=5).enkf


def test_an_ensemble_interval_holding_little_exact_probability_is_reported():
    # a true 5, 2.1 prior sds below the median: the linear updates stay too high and too
    # narrow, and the intervals overlap; what the ensemble's holds of the exact posterior says so
    res = infer.infer_flux(_observe(HOTSPOT, 5.0, seed=7), PAPER, rng=5)
    assert res.exact.covers(5.0) and not res.enkf.covers(5.0)
    assert res.enkf.lower < res.exact.upper                     # they overlap
    hint = [w for w in res.warnings if "disagree" in w]
    assert hint and "the ensemble's holds 37% of the exact posterior's probability" in hint[0]
    assert "step_limit" not in hint[0]              # a restriction of steps does not help here
    for seed in range(4):                           # the paper's regime: never reported
        res = infer.infer_flux(_observe(HOTSPOT, 250.0, seed=seed), PAPER, rng=5)
        assert not any("disagree" in w for w in res.warnings)


def test_an_ensemble_too_coarse_for_a_tiny_noise_is_reported_as_such():
    # a 0.001 ppm sensor: the exact posterior is a few thousandths wide, the ensemble's
    # interval far wider though it holds it; the warning had blamed readings far from the
    # prior and offered a step limit, which changes nothing
    s = PAPER.replace(sensor=replace(PAPER.sensor, noise_sd_ppm=0.001))
    res = infer.infer_flux(_observe(HOTSPOT, 250.0, seed=1, scenario=s), s, rng=5)
    (hint,) = [w for w in res.warnings if "disagree" in w]
    assert "100 members cannot resolve a posterior this narrow" in hint
    assert "step_limit" not in hint and "far from what the prior expects" not in hint
    assert " 250 to 250 " not in hint          # the digits that tell the bounds apart


def test_readings_far_from_the_flight_altitude_are_reported():
    obs = _observe(HOTSPOT, 250.0, seed=1)
    assert not any("altitude" in w for w in infer.infer_flux(obs, PAPER, rng=0).warnings)
    high = replace(obs, z_m=np.full(len(obs), 40.0))
    res = infer.infer_flux(high, PAPER, rng=0)
    assert any("30 m away from the scenario's flight altitude of 10 m" in w for w in res.warnings)
    # heights above the altitude say what they may be (heights above sea level at a site 35 m
    # up had been told only that the footprints allow for them: a flux 94 times too high),
    # and that the flux is only as right as they are
    said = next(w for w in res.warnings if "altitude of 10 m" in w)
    assert "the flux is only as right as those heights" in said
    assert "altitudes above sea level need the ground's subtracted" in said
    # a posterior wider than the prior is not "essentially the prior" (a misfit or a
    # mixture over cells); one about as wide is
    assert infer._prior_words(2.0 * 1.645, 1.0) == "the estimate is essentially the prior"
    assert "wider than the prior's" in infer._prior_words(1.78 * 2.0 * 1.645, 1.0)
    low = infer.infer_flux(replace(obs, z_m=np.full(len(obs), 4.0)), PAPER, rng=0)
    said = next(w for w in low.warnings if "altitude of 10 m" in w)
    assert "6 m away" in said and "sea level" not in said


@settings(max_examples=100, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 9), st.integers(0, 9),
                          st.floats(0.0, fieldlog.MAX_PPM), st.integers(1, 30)),
                min_size=1, max_size=20),
       st.integers(0, 2**32 - 1))
def test_any_valid_observations_give_a_finite_posterior(rows, seed):
    cell = np.array([(i, j) for i, j, _, _ in rows])
    n = np.array([r[3] for r in rows])
    obs = fieldlog.Observations(cell=cell, obs_ppm=np.array([r[2] for r in rows]),
                                sd_ppm=30.0 / np.sqrt(n), footprint=K[cell[:, 0], cell[:, 1]],
                                readings=n, x_m=(cell[:, 0] + 0.5) * 100,
                                y_m=(cell[:, 1] + 0.5) * 100, z_m=np.full(len(rows), 10.0))
    res = infer.infer_flux(obs, PAPER, rng=seed)
    for s in (res.exact, res.enkf):
        assert all(math.isfinite(v) and v > 0 for v in (s.median, s.mean, s.lower, s.upper))
        assert s.lower <= s.median <= s.upper


def test_a_prior_too_wide_for_floating_point_is_a_scenario_error():
    # refused when the scenario is built: the +-12 sd the inference covers must stay finite
    with pytest.raises(ScenarioError, match="prior.geometric_sd"):
        Prior(median=100.0, geometric_sd=1e30)


def test_a_prior_far_from_the_data_gives_finite_numbers_or_a_clean_error():
    obs = _observe(HOTSPOT, 250.0, seed=1)
    # found by the property tests: the ensemble's (16, 16) solve is singular in float64 here
    far = PAPER.replace(prior=Prior(median=1432980232.0, geometric_sd=3.0))
    res = infer.infer_flux(obs, far, rng=0)
    assert all(math.isfinite(v) for v in (res.enkf.median, res.enkf.upper, res.exact.upper))
    # the quadrature reaches the data 14 prior sd away (the fit is good); the ensemble does not
    assert res.model_fits and 200.0 < res.exact.median < 300.0
    assert any("disagree" in w for w in res.warnings)
    # a prior 4e7 times the truth (the largest median a scenario allows, 43 prior sd away):
    # the quadrature follows the data out there (whose likelihood outweighs the prior, so the
    # model fits), the ensemble cannot, and that is reported
    beyond = PAPER.replace(prior=Prior(median=1e10, geometric_sd=1.5))
    res = infer.infer_flux(obs, beyond, rng=0)
    assert 200.0 < res.exact.median < 350.0 and math.isfinite(res.enkf.median)
    assert any("disagree" in w for w in res.warnings)


def test_many_observations_are_compressed_without_changing_the_ensemble_update():
    scenario = PAPER.replace(assimilation=Assimilation(members=2000, iterations=4))
    cells = [(2, 7), (3, 6)] * 201                  # 402 observations, above the limit of 400
    obs = _observe(cells, 40.0, seed=7, scenario=scenario)
    assert len(obs) > infer.MAX_ENSEMBLE_OBSERVATIONS
    for seed in (8, 9):
        res = infer.infer_flux(obs, scenario, rng=np.random.default_rng(seed))   # compressed
        # the same prior ensemble (infer_flux draws it first), all 402 observations
        p = scenario.prior
        u = prior_log_ensemble(p.median, p.geometric_sd, 1, 2000, np.random.default_rng(seed))
        full = esmda_flight(u, obs.obs_ppm[None], obs.footprint[None], background_ppm=400.0,
                            obs_var=obs.sd_ppm[None] ** 2, iterations=4,
                            rng=np.random.default_rng(seed + 100), log_bounds=(-9.0, 18.0))
        sd = full.sd[0]
        assert abs(np.mean(res.ensemble_log_flux) - full.mean[0]) < 0.1 * sd
        assert np.std(res.ensemble_log_flux) == pytest.approx(sd, rel=0.1)


# -- coverage of the 90 % interval, simulate then infer (benchmarks/bench_coverage.py: 1000s) ----

def test_coverage_of_the_90_percent_interval_over_200_flights():
    # True fluxes drawn from the prior: then a calibrated 90 % credible interval covers the
    # truth in 90 % of flights. Binomial tolerance: 3 sd of 200 Bernoulli(0.9), +-0.064.
    rng = np.random.default_rng(2024)
    policies = [resolve_policy(n, PAPER) for n in ("grid", "tomax", "optimal", "random")]
    dyn = SamplingDynamics(PAPER, reward=None, footprint=policies[0].footprint)
    starts = list(PAPER.starts.values())
    flights, hits = 200, {"enkf": 0, "exact": 0}
    for f in range(flights):
        policy, start = policies[f % 4].policy, starts[(f // 4) % 3]
        cells = rollout(policy, dyn, start, flux=250.0, rng=rng)
        truth = float(np.exp(rng.normal(PAPER.prior.log_mean, PAPER.prior.log_sd)))
        log = simulate.simulate_log(cells, PAPER, build_footprint(PAPER), flux=truth, rng=rng)
        obs = fieldlog.group_readings(fieldlog.parse_log(fieldlog.format_log(log), PAPER), PAPER)
        res = infer.infer_flux(obs, PAPER, rng=rng)
        hits["enkf"] += res.enkf.covers(truth)
        hits["exact"] += res.exact.covers(truth)
    tol = 3 * math.sqrt(0.9 * 0.1 / flights)
    for method, h in hits.items():
        assert abs(h / flights - 0.9) <= tol, f"{method}: coverage {h / flights:.3f}"


# -- plans and the next step -----------------------------------------------------------------

def test_flight_plan_merges_hovers_and_times_them():
    site = PAPER.replace(site=Site(origin_lat_deg=59.94, origin_lon_deg=10.72))
    plan = plans.flight_plan(HOTSPOT, site)
    assert plan.cell.tolist() == [[0, 9], [1, 9], [2, 9], [2, 8], [2, 7]]
    assert plan.observations.tolist() == [1, 1, 1, 1, 12]
    np.testing.assert_allclose(plan.hover_s, [120, 120, 120, 120, 1440])
    np.testing.assert_allclose(plan.arrival_s, [0, 140, 280, 420, 560])
    assert plan.lon is not None and plans.flight_plan(HOTSPOT, PAPER).lon is None


def test_next_step_follows_the_q_table_from_the_logged_state():
    q = new_q_table(10, 10, 16)
    q[2, 7, 4, :] = [0.0, 0.0, 0.0, 5.0, 1.0]   # after observation index 4 at (2, 7): -y
    obs = _observe(HOTSPOT[:5], 250.0, seed=0)
    policy = QTablePolicy(q)
    st = plans.next_step(policy, obs, PAPER, rng=np.random.default_rng(0))
    assert (st.observations, st.cell, st.action, st.next_cell) == (5, (2, 7), "-y", (2, 6))
    assert (st.x_m, st.y_m, st.transit_s, st.hover_s) == (250.0, 650.0, 20.0, 120.0)
    assert st.readings_missing == 0 and not st.done
    # an observation still being taken
    part = fieldlog.group_readings(replace(
        simulate.simulate_log(HOTSPOT[:5], PAPER, build_footprint(PAPER), flux=250.0, rng=0),
        **{f: getattr(simulate.simulate_log(HOTSPOT[:5], PAPER, build_footprint(PAPER), flux=250.0, rng=0), f)[:-4]
           for f in ("x_m", "y_m", "z_m", "co2_ppm", "time_s")}), PAPER)
    st = plans.next_step(policy, part, PAPER, rng=np.random.default_rng(0))
    assert st.observations == 5 and st.readings_missing == 4 and st.action == "-y"
    # the budget used up
    st = plans.next_step(policy, _observe(HOTSPOT, 250.0, seed=0), PAPER,
                         rng=np.random.default_rng(0))
    assert st.done and st.action is None and st.observations == 16


def test_simulating_and_inferring_need_a_generator_or_a_seed():
    # both drew from an unseeded generator by default: the same call, other numbers
    k = build_footprint(PAPER)
    with pytest.raises(TypeError, match="rng"):
        simulate.simulate_log([(2, 7)] * 16, PAPER, k, flux=250.0)
    obs = _observe(HOTSPOT, 250.0, seed=0)
    with pytest.raises(TypeError, match="rng"):
        infer.infer_flux(obs, PAPER)
    assert infer.infer_flux(obs, PAPER, rng=3).enkf == infer.infer_flux(obs, PAPER, rng=3).enkf


def _head(log, readings):
    """The first ``readings`` rows of a log."""
    return replace(log, **{f: None if getattr(log, f) is None else getattr(log, f)[:readings]
                           for f in ("x_m", "y_m", "z_m", "co2_ppm", "time_s", "line")})


def _continuous_log(cells, scenario, *, every_s, flux=250.0, seed=0):
    """A log that reads every ``every_s`` seconds through the whole flight, the transits
    included, flown as the plan of ``cells`` says (positions interpolated between hovers)."""
    plan = plans.flight_plan(cells, scenario)
    k = build_footprint(scenario).of(0)
    rng = np.random.default_rng(seed)
    end = float(plan.arrival_s[-1] + plan.hover_s[-1])
    rows = []
    for t in np.arange(0.0, end, every_s):
        i = int(np.searchsorted(plan.arrival_s, t, side="right")) - 1
        x, y = plan.x_m[i], plan.y_m[i]
        leave = plan.arrival_s[i] + plan.hover_s[i]
        if t >= leave and i + 1 < len(plan.x_m):
            f = (t - leave) / (plan.arrival_s[i + 1] - leave)
            x, y = x + f * (plan.x_m[i + 1] - x), y + f * (plan.y_m[i + 1] - y)
        ci, cj = min(int(x // 100), 9), min(int(y // 100), 9)
        c = 400.0 + 250.0 * k[ci, cj] + rng.normal(0.0, scenario.sensor.noise_sd_ppm)
        rows.append(f"{t:g},{x:g},{y:g},10,{c:.3f}")
    return fieldlog.parse_log("time,x_m,y_m,z_m,co2_ppm\n" + "\n".join(rows) + "\n", scenario)


def test_next_step_counts_hovers_not_the_readings_logged_in_transit():
    # a sensor that logs through the whole flight adds readings between the waypoints: each
    # had counted as one more observation, so `next` was two observations ahead after three
    # waypoints (and asked for 9 more readings where the observation was complete)
    policy = QTablePolicy(new_q_table(10, 10, 16))
    cells = [(0, 9), (1, 9), (2, 9), (2, 8)]
    log = _continuous_log(cells, PAPER, every_s=10.0)
    # flown up to the arrival at the fourth waypoint: three hovers done
    arrive = plans.flight_plan(cells, PAPER).arrival_s[3]
    cut = _head(log, int(np.searchsorted(log.time_s, arrive)))
    obs = fieldlog.group_readings(cut, PAPER)
    assert len(obs) > 3                     # the passes are kept for the inference
    st = plans.next_step(policy, obs, PAPER, rng=np.random.default_rng(0))
    assert (st.observations, st.readings_missing, st.cell) == (3, 0, (2, 9))
    assert st.passes == len(obs) - 3
    hover_only = fieldlog.group_readings(_head(
        fieldlog.parse_log("time,x_m,y_m,z_m,co2_ppm\n" + "".join(
            f"{t:g},{x:g},{y:g},10,400\n" for t, x, y in zip(cut.time_s, cut.x_m, cut.y_m)
            if x % 100 == 50 and y % 100 == 50), PAPER), 36), PAPER)
    ref = plans.next_step(policy, hover_only, PAPER, rng=np.random.default_rng(0))
    assert (ref.observations, ref.action, ref.next_cell) == (3, st.action, st.next_cell)
    # one reading into the fourth waypoint's hover: its observation is being taken
    more = _head(log, int(np.searchsorted(log.time_s, arrive)) + 2)
    st = plans.next_step(policy, fieldlog.group_readings(more, PAPER), PAPER,
                         rng=np.random.default_rng(0))
    assert (st.observations, st.cell) == (4, (2, 8)) and st.readings_missing > 0


def test_a_transit_as_long_as_half_the_hover_does_not_make_a_second_observation():
    # 1 Hz, 30 s hovers, 20 s transits (a methane survey's): the readings on the way in had
    # completed a cell's observation early, and the hover's last ten with the ten on the way
    # out had made a second one, so `next` counted every waypoint twice and sent the drone
    # home halfway through the flight
    s = PAPER.replace(sensor=replace(PAPER.sensor, samples_per_observation=30,
                                     sample_interval_s=1.0),
                      flight=replace(PAPER.flight, speed_m_s=5.0))
    policy = QTablePolicy(new_q_table(10, 10, 16))
    cells = [(0, 9), (1, 9), (2, 9), (3, 9), (4, 9), (5, 9), (6, 9), (7, 9)]
    log = _continuous_log(cells, s, every_s=1.0)
    arrive = plans.flight_plan(cells, s).arrival_s
    for k in (3, 7):     # flown up to the arrival at waypoint k: k hovers done, one begun
        obs = fieldlog.group_readings(_head(log, int(np.searchsorted(log.time_s, arrive[k]))),
                                      s)
        assert obs.per_observation == 30
        st = plans.next_step(policy, obs, s, rng=np.random.default_rng(0))
        assert (st.observations, st.cell, st.done) == (k + 1, cells[k], False)
        # the readings on the way in joined it; before the hover's outnumber them, the way
        # in is taken for the hover (its median and spread), so they count, as they did
        assert 20 <= st.readings_missing <= 30
    # a hover point's own readings are held, wherever in the cell it is and however the fix
    # wanders; the way in and out is not
    obs = fieldlog.group_readings(log, s)
    assert int(obs.full().sum()) == len(cells)    # the last tail: next asks the policy
    assert (obs.held <= obs.readings).all() and obs.held.sum() >= 30 * len(cells)
    small = PAPER.replace(grid=replace(PAPER.grid, cell_size_m=10.0),   # radius 5 m, not 1
                          source=replace(PAPER.source, x_m=15.0, y_m=85.0))
    rng = np.random.default_rng(1)
    fix = np.clip(rng.normal(0.0, 1.5, (24, 2)), -4.5, 4.5) + [15.0, 95.0]
    jitter = fieldlog.group_readings(fieldlog.parse_log("x_m,y_m,z_m,co2_ppm\n" + "".join(
        f"{x:.2f},{y:.2f},10,400\n" for x, y in fix), small), small)
    assert jitter.readings.tolist() == [12, 12] and jitter.held.tolist() == [12, 12]
    # a fix wandering 5 m (sd) about a hover of 16 observations in 100 m cells, all in one
    # cell: a fixed 10 m radius had left out 1 reading in 11, and next asked for more
    # hovering, observation after observation (14 of 16 at the end)
    s1 = PAPER.replace(sensor=replace(PAPER.sensor, samples_per_observation=120,
                                      sample_interval_s=1.0))
    fix = rng.normal(0.0, 5.0, (16 * 120, 2)) + [250.0, 750.0]
    wander = fieldlog.group_readings(fieldlog.parse_log("time,x_m,y_m,z_m,co2_ppm\n" + "".join(
        f"{t},{x:.2f},{y:.2f},10,600\n" for t, (x, y) in enumerate(fix)), s1), s1)
    assert wander.full().sum() == 16 and (wander.held >= 119).all()
    st = plans.next_step(policy, wander, s1, rng=np.random.default_rng(0))
    assert (st.observations, st.done, st.readings_missing) == (16, True, 0)


def test_a_hover_in_place_begun_counts_and_a_drone_leaving_does_not():
    # a few readings after a full observation in the same cell: the next observation there
    # begun if the policy hovers, the drone leaving if it moves on (a rule without the
    # policy dropped the hovers' observations in progress and told the drone 120 s more)
    text = fieldlog.format_log(simulate.simulate_log(HOTSPOT[:6], PAPER, build_footprint(PAPER),
                                                     flux=250.0, rng=0))
    log = fieldlog.parse_log(text, PAPER)
    obs = fieldlog.group_readings(_head(log, 61), PAPER)          # 5 full, then 1 reading
    assert obs.readings.tolist()[-2:] == [12, 1] and (obs.cell[-1] == obs.cell[-2]).all()
    hover = QTablePolicy(new_q_table(10, 10, 16))
    hover.q[2, 7, 4, 4] = 1.0                     # after observation index 4 at (2, 7): hover
    st = plans.next_step(hover, obs, PAPER, rng=np.random.default_rng(0))
    assert (st.observations, st.readings_missing, st.passes) == (6, 11, 0)
    leave = QTablePolicy(new_q_table(10, 10, 16))
    leave.q[2, 7, 4, 0] = 1.0                     # there: +x
    st = plans.next_step(leave, obs, PAPER, rng=np.random.default_rng(0))
    assert (st.observations, st.readings_missing, st.passes, st.action) == (5, 0, 1, "+x")
    # asked on a copy of the generator: the flight's own step draws what it drew before
    rng = np.random.default_rng(5)
    state = rng.bit_generator.state
    assert plans._leaving(hover, obs, PAPER, 12, rng) == (False, None)
    assert rng.bit_generator.state == state
    # a policy that draws its moves cannot be asked what it did: an observation begun (the
    # question drew a move of its own, and the answer then contradicted it half the time)
    from fluxpilot.agents import get_policy

    st = plans.next_step(get_policy("random", PAPER, None), obs, PAPER,
                         rng=np.random.default_rng(0))
    assert (st.observations, st.readings_missing, st.passes) == (6, 11, 0)
    # a reading in a new cell once the budget is used: the way home, not a 17th observation
    full = fieldlog.parse_log(fieldlog.format_log(simulate.simulate_log(
        HOTSPOT, PAPER, build_footprint(PAPER), flux=250.0, rng=0)) + "350,750,10,9999,400\n",
        PAPER)
    st = plans.next_step(hover, fieldlog.group_readings(full, PAPER), PAPER,
                         rng=np.random.default_rng(0))
    assert (st.observations, st.readings_missing, st.passes, st.done) == (16, 0, 1, True)
    # more there are a 17th observation, more than the flight: none to finish (7 of 12
    # readings had been "first finish observation 17: 5 more", then "return and land")
    seven = fieldlog.parse_log(fieldlog.format_log(simulate.simulate_log(
        HOTSPOT, PAPER, build_footprint(PAPER), flux=250.0, rng=0)) + "".join(
        f"550,550,10,{9000 + 10 * i},400\n" for i in range(7)), PAPER)
    st = plans.next_step(hover, fieldlog.group_readings(seven, PAPER), PAPER,
                         rng=np.random.default_rng(0))
    assert (st.observations, st.readings_missing, st.passes, st.done) == (17, 0, 0, True)


def test_readings_in_transit_on_the_way_to_the_next_waypoint_are_a_pass_not_an_observation():
    # a log ending with readings logged between two waypoints of a hop had its last stretch
    # counted as the observation being taken: `next` said to hover 110 s at the transit's
    # cell and then skipped the planned waypoint (a review's grid survey, 2026-12-16)
    from fluxpilot.agents.baselines import PathPolicy

    cells = [(0, 1), (3, 1), (6, 1)] + [(6, 4)] * 13
    policy = PathPolicy(cells, PAPER)
    rows = "".join(f"{t * 10},{50 + 100 * x},{50 + 100 * y},10,400\n"
                   for t, (x, y) in enumerate([(0, 1)] * 12 + [(3, 1)] * 12))
    transit = "".join(f"{300 + 10 * i},{50 + 100 * x},150,10,400\n"
                      for i, x in enumerate((4, 5)))
    for tail, cell in ((transit[:transit.index("\n") + 1], (4, 1)), (transit, (5, 1))):
        obs = fieldlog.group_readings(fieldlog.parse_log(
            "time,x_m,y_m,z_m,co2_ppm\n" + rows + tail, PAPER), PAPER)
        st = plans.next_step(policy, obs, PAPER, rng=np.random.default_rng(0))
        assert (st.cell, st.observations, st.readings_missing) == (cell, 2, 0)
        assert st.next_cell == (6, 1) and st.action == "transit"
    # a reading at the target is its observation begun; one off the way still counts (the
    # team flew elsewhere: only the log can say where the drone is)
    for tail, cell, missing in (("300,650,150,10,400\n", (6, 1), 11),
                                ("300,450,450,10,400\n", (4, 4), 11)):
        obs = fieldlog.group_readings(fieldlog.parse_log(
            "time,x_m,y_m,z_m,co2_ppm\n" + rows + tail, PAPER), PAPER)
        st = plans.next_step(policy, obs, PAPER, rng=np.random.default_rng(0))
        assert (st.cell, st.observations, st.readings_missing) == (cell, 3, missing)


def test_a_pass_before_the_last_waypoint_is_not_the_way_home():
    # after 15 of 16 observations a transit reading had counted as the 15th-and-a-half
    # observation "taken", so the budget looked used: the next reading was the way home and
    # the drone was told to take its last observation on the way (a review's field loop)
    from fluxpilot.agents.baselines import PathPolicy

    policy = PathPolicy([(0, 9)] * 15 + [(3, 9)], PAPER)
    rows = "".join(f"{t * 10},50,950,10,400\n" for t in range(15 * 12))

    def step(tail):
        obs = fieldlog.group_readings(fieldlog.parse_log(
            "time,x_m,y_m,z_m,co2_ppm\n" + rows + tail, PAPER), PAPER)
        return plans.next_step(policy, obs, PAPER, rng=np.random.default_rng(0))

    for tail in ("1800,150,950,10,400\n", "1800,150,950,10,400\n1810,250,950,10,400\n"):
        st = step(tail)
        assert (st.observations, st.done, st.next_cell, st.action) == (15, False, (3, 9),
                                                                       "transit")
    st = step("1800,150,950,10,400\n" + "".join(f"{1810 + 10 * i},350,950,10,400\n"
                                                 for i in range(3)))
    assert (st.observations, st.readings_missing, st.done) == (16, 9, True)
    # a next_step given observations of another scenario's grid says so (the policy had
    # indexed past its table)
    big = PAPER.replace(grid=replace(PAPER.grid, nx=20, ny=20))
    far = fieldlog.group_readings(fieldlog.parse_log(
        "time,x_m,y_m,z_m,co2_ppm\n" + "".join(f"{t * 10},1550,1550,10,400\n"
                                                  for t in range(12)), big), big)
    with pytest.raises(FluxpilotError, match=r"cell \(15, 15\), outside the scenario's 10 x 10"):
        plans.next_step(policy, far, PAPER, rng=np.random.default_rng(0))


def test_the_field_apis_refuse_empty_logs_and_bad_lags_and_footprints():
    # numpy's IndexError, a "lag longer than the log" for nan, a negative lag taken, and
    # numpy's broadcast error for a k of the wrong length
    empty = np.array([])
    with pytest.raises(InputFileError, match="no readings"):
        fieldlog.group_readings(fieldlog.FlightLog(empty, empty, empty, empty), PAPER)
    log = fieldlog.parse_log("time,x_m,y_m,z_m,co2_ppm\n0,50,50,10,400\n10,150,50,10,400\n",
                             PAPER)
    for lag in (float("nan"), -5.0, float("inf")):
        with pytest.raises(InputFileError, match="inlet lag must be a finite number"):
            fieldlog.shift_for_lag(log, lag)
    k = build_footprint(PAPER)
    for kw, message in ((dict(k=[0.1]), "`k` must be one finite footprint"),
                        (dict(k=[0.1, np.nan]), "`k` must be one finite footprint"),
                        (dict(footprint=None), "needs the source's `footprint`")):
        with pytest.raises(ValueError, match=message):
            simulate.simulate_log([(0, 0), (1, 0)], PAPER, kw.pop("footprint", k), flux=250.0,
                                  rng=0, **kw)
    with pytest.raises(ValueError, match="`cells` is empty"):
        simulate.simulate_log([], PAPER, k, flux=250.0, rng=0)


def test_a_log_at_another_rate_is_cut_by_the_sensors_sampling_time():
    # a 1 Hz analyser hovering the paper's 120 s gave 10 observations of 12 readings
    rows = "".join(f"{t},250,750,10,600\n" for t in range(120))
    log = fieldlog.parse_log("time,x_m,y_m,z_m,co2_ppm\n" + rows, PAPER)
    assert fieldlog.readings_per_observation(log, PAPER) == 120
    obs = fieldlog.group_readings(log, PAPER)
    assert obs.readings.tolist() == [120] and obs.per_observation == 120
    np.testing.assert_allclose(obs.sd_ppm, PAPER.sensor.noise_sd_ppm / math.sqrt(120))
    st = plans.next_step(QTablePolicy(new_q_table(10, 10, 16)), obs, PAPER,
                         rng=np.random.default_rng(0))
    assert (st.observations, st.readings_missing) == (1, 0)
    half = fieldlog.group_readings(_head(log, 60), PAPER)
    st = plans.next_step(QTablePolicy(new_q_table(10, 10, 16)), half, PAPER,
                         rng=np.random.default_rng(0))
    assert (st.observations, st.readings_missing, st.wait_s) == (1, 60, 60.0)
    # at the scenario's own rate, and without times, the scenario's count
    assert fieldlog.readings_per_observation(_head(log, 1), PAPER) == 12
    assert fieldlog.readings_per_observation(replace(log, time_s=None), PAPER) == 12
    # 2 Hz under whole-second stamps: two readings a stamp, counted (the median of the
    # positive steps read 1 Hz, and a flight of 6 hovers was 12 observations)
    rows = "".join(f"{t // 2},250,750,10,600\n" for t in range(480))
    two_hz = fieldlog.parse_log("time,x_m,y_m,z_m,co2_ppm\n" + rows, PAPER)
    assert fieldlog.readings_per_observation(two_hz, PAPER) == 241   # 479 steps in 239 s
    assert fieldlog.group_readings(two_hz, PAPER).readings.tolist() == [241, 239]
    # transit gaps between cells are no reading interval: two readings an observation at
    # the sensor's 10 s, 30 s between waypoints (the median step had read 20 s: 1 reading)
    two = PAPER.replace(sensor=replace(PAPER.sensor, samples_per_observation=2))
    rows = "".join(f"{t},{x},750,10,400\n" for t, x in ((0, 50), (10, 50), (40, 150),
                                                          (50, 150), (80, 250)))
    gaps = fieldlog.parse_log("time,x_m,y_m,z_m,co2_ppm\n" + rows, two)
    assert fieldlog.readings_per_observation(gaps, two) == 2
    # an observation a reading or two short of a long one is complete: the rate read from
    # time stamps is good to about that
    st = plans.next_step(QTablePolicy(new_q_table(10, 10, 16)),
                         fieldlog.group_readings(_head(two_hz, 240), PAPER), PAPER,
                         rng=np.random.default_rng(0))
    assert (st.observations, st.readings_missing) == (1, 0)


def _hover(times, scenario=PAPER):
    """A log of readings at ``times`` (s) in one cell, (2, 7)."""
    rows = "".join(f"{t},250,750,10,600\n" for t in times)
    return fieldlog.parse_log("time,x_m,y_m,z_m,co2_ppm\n" + rows, scenario)


@pytest.mark.parametrize("times, message", [
    # the README's 10 s sensor, or a 10 Hz analyser, with its times in milliseconds since
    # boot: every reading had been an observation of its own, and `next` ended the flight
    ([10_000 * k for k in range(12)],
     r"<flight log>: consecutive readings in one cell are 10000 s apart \(median\), over 2 "
     r"times the sensor's sampling time of 120 s.*milliseconds must be divided by 1000"),
    ([100 * k for k in range(600)],
     r"<flight log>: one visit of a cell lasts 59900 s by the log's times \(readings 100 s "
     r"apart, the sensor's every 10 s\), over 2 times the whole flight's 1920 s of "
     r"observations.*milliseconds must be divided by 1000"),
    # a 1 Hz analyser in milliseconds, from its second reading: steps over two observations
    ([1000 * k for k in range(4)],
     r"are 1000 s apart \(median\), over 2 times the sensor's sampling time of 120 s.*"
     r"milliseconds"),
    # ... and times in hours: 0.1 Hz read as 360 readings a second
    ([10 + k / 360 for k in range(60)],
     r"0.00277778 s apart \(median\), under 0.01 s: faster than any gas analyser.*minutes "
     r"or hours must be multiplied"),
])
def test_times_in_the_wrong_unit_are_refused(times, message):
    with pytest.raises(InputFileError, match=message):
        fieldlog.group_readings(_hover(times), PAPER)


def test_a_100_hz_or_faster_sensor_that_the_scenario_names_is_read():
    # simulate's 100 Hz log (times 0.000, 0.010, ... whose steps come out 0.0099999...) was
    # refused as "0.01 s apart (median), under 0.01 s"; a scenario's 1 kHz one as well
    for dt in (0.01, 0.001):
        s = PAPER.replace(sensor=replace(PAPER.sensor, sample_interval_s=dt,
                                         samples_per_observation=1000))
        log = simulate.simulate_log([(2, 7), (2, 6)], s, build_footprint(s), flux=250.0,
                                    rng=1)
        log = fieldlog.parse_log(fieldlog.format_log(log), s)
        assert fieldlog.readings_per_observation(log, s) == 1000, dt
    # times in hours at the scenario's 0.1 Hz are still refused
    with pytest.raises(InputFileError, match="under 0.01 s: faster than any gas analyser"):
        fieldlog.group_readings(_hover([10 + k / 360 for k in range(60)]), PAPER)


def test_a_pause_in_one_cell_is_not_the_logs_rate_and_slow_or_long_logs_are_taken():
    # a 1 Hz analyser that landed in its cell for 10 minutes (a battery swap), or lost its
    # link for 200 s, and went on: the gap had counted in the rate (240 readings had read as
    # 34 per observation, a 200 s dropout as 72 of 300), and `next` landed an observation early
    for gap in (600, 200, 5):
        log = _hover([t + gap * (t >= 120) for t in range(240)])
        assert fieldlog.readings_per_observation(log, PAPER) == 120, gap
    # a hover of readings a second apart is seconds, however long (a 70-minute one, and a
    # 20-minute warm-up before a flight of 30 s observations, had been refused)
    fast = PAPER.replace(sensor=replace(PAPER.sensor, sample_interval_s=1.0,
                                        samples_per_observation=30))
    for scenario, minutes, per in ((PAPER, 70, 120), (fast, 20, 30)):
        log = _hover(range(60 * minutes), scenario)
        assert fieldlog.readings_per_observation(log, scenario) == per
    # one averaged reading an observation, and a 20-minute hover at 1 Hz, are taken
    assert len(fieldlog.group_readings(_hover([120 * k for k in range(3)]), PAPER)) == 3
    assert len(fieldlog.group_readings(_hover(range(1200)), PAPER)) == 10
    # and in epoch milliseconds a flight spans weeks
    with pytest.raises(InputFileError, match=r"<flight log>, line 193: time = '1717237910000' "
                       r"is not allowed: 22\.1 days after the first reading's time \(line 2\)"):
        _hover([1717236000000 + 10_000 * k for k in range(192)])


def test_next_step_of_a_fixed_path_is_its_next_cell_wherever_the_drone_is():
    # the path's stored move was applied from the drone's cell: from (9, 9) it sent the
    # drone to (10, 9), off the grid, and from (5, 5) to (6, 5), on no path
    from fluxpilot.agents.baselines import PathPolicy
    from fluxpilot.agents.base import BasePolicy

    path = PathPolicy([(0, 9), (1, 9)] + [(1, 8)] * 14, PAPER)
    for where, action in (((0, 9), "+x"), ((9, 9), "transit"), ((5, 5), "transit"),
                          ((1, 9), "hover"), ((2, 9), "-x")):
        st = plans.next_step(path, _observe([where], 250.0, seed=0), PAPER,
                             rng=np.random.default_rng(0))
        assert (st.next_cell, st.action) == ((1, 9), action), where
    assert plans.next_step(path, _observe([(0, 9), (1, 9)], 250.0, seed=0), PAPER,
                           rng=np.random.default_rng(0)).next_cell == (1, 8)

    class AlwaysEast(BasePolicy):       # a policy that ignores the mask
        name = "east"

        def act(self, observation, action_mask, rng):
            return np.zeros(observation.x.shape, dtype=np.int64)

    with pytest.raises(FluxpilotError, match=r"moves \+x from cell \(9, 9\), off the 10 x 10"):
        plans.next_step(AlwaysEast(), _observe([(9, 9)], 250.0, seed=0), PAPER,
                        rng=np.random.default_rng(0))


def _survey_log(scenario, policy_name, seed):
    """A survey flight flown closed loop by a policy and logged with its wind (``simulate``)."""
    from fluxpilot.agents import get_policy
    from fluxpilot.experiments.evaluation import fly_one

    rng = np.random.default_rng(seed)
    flight = fly_one(get_policy(policy_name, scenario, None), SamplingDynamics(scenario, None),
                     scenario.starts["downwind"], flux=300.0, rng=rng)
    return flight, simulate.simulate_log(flight.cells, scenario, None, flux=300.0, rng=rng,
                                         k=flight.footprint,
                                         wind=(flight.wind_speed_m_s, flight.wind_direction_deg))


def _first(log, readings):
    return replace(log, **{f: getattr(log, f)[:readings] for f in
                           ("x_m", "y_m", "z_m", "co2_ppm", "time_s", "wind_speed_m_s",
                            "wind_direction_deg")})


def test_next_step_in_a_survey_world_sees_the_belief_and_weather_of_the_world():
    # a source at an unknown cell: the policy sees the exact location posterior of the log's
    # observations (the same as infer's), the measured wind and its plume kernel
    from fluxpilot.agents import get_policy
    from fluxpilot.config import SURVEY
    from fluxpilot.model.weather import footprints_at

    s = SURVEY.replace(weather=replace(SURVEY.weather, stability=3))     # one class: C
    flight, log = _survey_log(s, "infotaxis", seed=5)
    per = s.sensor.samples_per_observation
    obs = fieldlog.group_readings(_first(log, 6 * per), s)
    view = plans.flight_observation(obs, s, np.random.default_rng(0))
    assert (int(view.x[0]), int(view.y[0]), int(view.t[0])) == (*flight.cells[5], 5)
    assert view.weather.stability.tolist() == [3]
    assert view.weather.wind_direction_deg[0] == pytest.approx(flight.wind_direction_deg[5])
    cells = np.array(flight.cells[:6])
    np.testing.assert_allclose(footprints_at(np.repeat(view.kernels, 6, axis=0), cells[:, 0],
                                             cells[:, 1], view.candidates),
                               obs.footprints, rtol=1e-9, atol=1e-300)
    np.testing.assert_allclose(view.posterior.p[0], infer.infer_location(obs, s).p,
                               rtol=1e-9, atol=1e-15)
    st = plans.next_step(get_policy("infotaxis", s, None), obs, s,
                         rng=np.random.default_rng(0))
    assert st.observations == 6 and abs(st.next_cell[0] - st.cell[0]) + abs(
        st.next_cell[1] - st.cell[1]) <= 1
    # several stability classes: the most probable one is the policy's weather
    obs3 = fieldlog.group_readings(_first(log, 6 * per), SURVEY)
    view3 = plans.flight_observation(obs3, SURVEY, np.random.default_rng(0))
    assert int(view3.weather.stability[0]) in (2, 3, 4)
    for name in ("infotaxis", "infotaxis-hop", "tomax"):
        plans.next_step(get_policy(name, SURVEY, None), obs3, SURVEY,
                        rng=np.random.default_rng(0))


def test_a_log_or_path_built_in_code_gets_the_readers_checks():
    # a FlightLog made in Python skipped parse_log's: a nan position became cell
    # -9223372036854775808 (the prior's answer), x = -50 cell -1; simulate_log wrapped a
    # negative cell round to the far edge's readings ((2, -3) read the hotspot (2, 7))
    from fluxpilot.model.footprint import build_footprint
    from fluxpilot.survey.simulate import simulate_log

    def log(**kw):
        base = dict(x_m=np.full(12, 250.0), y_m=np.full(12, 750.0), z_m=np.full(12, 10.0),
                    co2_ppm=np.full(12, 600.0))
        return fieldlog.FlightLog(**{**base, **kw})
    for kw, said in [(dict(x_m=np.full(12, np.nan)), "FlightLog.x_m must be finite"),
                     (dict(sigma_ppm=np.zeros(12)), "FlightLog.sigma_ppm must be > 0"),
                     (dict(co2_ppm=np.full(12, -1.0)), "FlightLog.co2_ppm must be >= 0"),
                     (dict(y_m=np.full(3, 750.0)), r"FlightLog.y_m must be shaped \(readings,\)")]:
        with pytest.raises(ValueError, match=said):
            log(**kw)
    with pytest.raises(FluxpilotError, match=r"reading 1: x = -50, y = 750, z = 10 m is "
                       r"outside the domain \(0 <= x < 1000"):
        fieldlog.group_readings(log(x_m=np.full(12, -50.0)), PAPER)
    with pytest.raises(FluxpilotError, match=r"z = -500 m is outside the domain"):
        fieldlog.group_readings(log(z_m=np.full(12, -500.0)), PAPER)
    assert fieldlog.group_readings(log(co2_ppm=[600.0] * 12), PAPER).cell.tolist() == [[2, 7]]
    K = build_footprint(PAPER)
    for cells, said in [([(2, -3)], r"cell \(2, -3\), observation 1 of the path, is off"),
                        ([(12, 7)], "is off the 10 x 10 grid"),
                        ([(2.5, 7)], "integer cell indices")]:
        with pytest.raises(ValueError, match=said):
            simulate_log(cells, PAPER, K, flux=250.0, rng=1)


def test_simulating_given_observations_refuses_one_that_is_not_finite():
    # a nan had been blamed on the flux: "gives readings up to about nan ppm"
    from fluxpilot.errors import FluxpilotError

    k = build_footprint(PAPER)
    with pytest.raises(FluxpilotError, match=r"observed value 2 is nan: the observations' "
                                             r"means must be finite"):
        simulate.simulate_log([(2, 7), (2, 6)], PAPER, k, flux=250.0, rng=1,
                              observed=[600.0, float("nan")])
    log = simulate.simulate_log([(2, 7)], PAPER, k, flux=250.0, rng=1, observed=[600.0])
    assert log.co2_ppm.mean() == pytest.approx(600.0)


def test_mg_per_cubic_metre_is_told_at_the_logs_own_air():
    # a log at 795 hPa and 12 C, in mg m^-3, had been checked at the scenario's sea level
    # (1.799 mg m^-3 per ppm, not the air's 1.476): no unit hint, only "check the background"
    from fluxpilot.model.plume import gm3_to_ppm
    from fluxpilot.survey.logs import format_log, group_readings, parse_log

    log = simulate.simulate_log([(9, 0)] * 4 + [(2, 7)] * 12, PAPER, build_footprint(PAPER),
                                flux=250.0, rng=1)
    n = len(log.co2_ppm)
    per = 1e3 / float(gm3_to_ppm(1.0, temperature=285.15, pressure=79500.0, molar_mass=44.01))
    high = replace(log, co2_ppm=log.co2_ppm * per, temperature_c=np.full(n, 12.0),
                   pressure_hpa=np.full(n, 795.0))
    obs = group_readings(parse_log(format_log(high), PAPER), PAPER)
    np.testing.assert_allclose(obs.air_factor, (285.15 / 298.15) * (1013.25 / 795.0))
    said = [w for w in infer.infer_flux(obs, PAPER, rng=0).warnings if "mg m^-3" in w]
    assert said and f"at the log's air temperature and pressure): divide the concentration " \
        f"column by {per:.4g}" in said[0], said
    assert obs.head(3).air_factor.shape == (3,)


def test_readings_in_a_mole_fraction_get_a_unit_hint():
    obs = _observe(HOTSPOT, 250.0, seed=2)
    frac = replace(obs, obs_ppm=obs.obs_ppm * 1e-6, sd_ppm=obs.sd_ppm * 1e-6)
    res = infer.infer_flux(frac, PAPER, rng=0)
    assert "mole fraction" in res.warnings[0] and "1e6" in res.warnings[0]
    pct = replace(obs, obs_ppm=obs.obs_ppm * 1e-4, sd_ppm=obs.sd_ppm * 1e-4)   # CO2 in %
    w = infer.infer_flux(pct, PAPER, rng=0).warnings[0]
    assert "a percentage" in w and "by 1e4" in w
    assert not any("mole fraction" in w for w in infer.infer_flux(obs, PAPER, rng=0).warnings)
    # mg m^-3: CO2 at 25 C and 1013.25 hPa has 1.799 mg m^-3 per ppm
    mass = replace(obs, obs_ppm=obs.obs_ppm * 1.799, sd_ppm=obs.sd_ppm * 1.799)
    w = infer.infer_flux(mass, PAPER, rng=0).warnings[0]
    assert "mass concentration in mg m^-3" in w and "divide the concentration column by 1.799" in w
    assert not any("mg m^-3" in w for w in infer.infer_flux(obs, PAPER, rng=0).warnings)
    # ppb of CH4 (background 1.9 ppm) pass the 100,000 ppm bound: a flux 3,200 times too
    # high had come with "check the wind" only
    ch4 = PAPER.replace(gas=replace(PAPER.gas, name="CH4", molar_mass_g_mol=16.04),
                        weather=replace(PAPER.weather, background_ppm=1.9))
    near = replace(obs, obs_ppm=1.9 + (obs.obs_ppm - 400.0) * 1e-3, sd_ppm=obs.sd_ppm * 1e-3)
    assert not any("ppb" in w for w in infer.infer_flux(near, ch4, rng=0).warnings)
    ppb = replace(near, obs_ppm=near.obs_ppm * 1e3, sd_ppm=near.sd_ppm * 1e3)
    w = infer.infer_flux(ppb, ch4, rng=0).warnings
    assert any(x.startswith("the readings look like ppb, not ppm") and "by 1000" in x for x in w)
    # and CH4 as a mole fraction or in %: the check had asked for a background of 100 ppm
    for scale, what, example in ((1e-6, "a mole fraction", "1.9e-06 is 1.9 ppm"),
                                 (1e-4, "a percentage", "0.00019 % is 1.9 ppm")):
        odd = replace(near, obs_ppm=near.obs_ppm * scale, sd_ppm=near.sd_ppm * scale)
        w = infer.infer_flux(odd, ch4, rng=0).warnings
        assert any(x.startswith(f"the readings look like {what}, not ppm") and example in x
                   and f"by {1 / scale:.0e}".replace("e+0", "e") in x for x in w), w
    # N2O in ppm under CO2's default background (400): no percentage of it, which had
    # been "multiply by 1e4" (to 3,300 ppm), but the background named
    n2o = PAPER.replace(gas=replace(PAPER.gas, name="N2O"))
    w = infer.infer_flux(replace(near, obs_ppm=near.obs_ppm * 0.335 / 1.9), n2o, rng=0).warnings
    assert not any("percentage" in x or "mole fraction" in x for x in w), w
    assert any("far below the scenario's background of 400 ppm" in x and "weather.background_"
               "ppm (400 ppm, its default, is CO2's, not N2O's)" in x for x in w), w
    # ... which a background of the gas's own is not told; CO2 in % off by a 30 % gain is
    # still a percentage (either scale may bring the readings near the background)
    w = infer.infer_flux(replace(near, obs_ppm=near.obs_ppm * 0.005), ch4, rng=0).warnings
    assert any("far below the scenario's background of 1.9 ppm" in x for x in w), w
    assert not any("its default" in x for x in w), w
    gain = replace(obs, obs_ppm=obs.obs_ppm * 1.3e-4, sd_ppm=obs.sd_ppm * 1.3e-4)
    w = infer.infer_flux(gain, PAPER, rng=0).warnings
    assert any(x.startswith("the readings look like a percentage, not ppm") for x in w), w
    # a strong plume in ppm that the model fails to fit is no mass concentration
    strong = replace(obs, obs_ppm=obs.obs_ppm * 1.3)
    res = infer.infer_flux(strong, PAPER, rng=0)
    assert not res.model_fits and not any("mg m^-3" in w for w in res.warnings)
    # nor are ppm at 550 hPa, where CO2 has 1.004 mg m^-3 per ppm and the two look alike
    high = PAPER.replace(weather=replace(PAPER.weather, pressure_pa=55_000.0,
                                         temperature_k=290.0))
    spiked = replace(obs, obs_ppm=np.where(np.arange(len(obs)) == 5, 3000.0, obs.obs_ppm))
    res = infer.infer_flux(spiked, high, rng=0)
    assert not res.model_fits and not any("mg m^-3" in w for w in res.warnings)


def test_an_uncertain_background_that_absorbs_a_wrong_unit_is_flagged(tmp_path):
    # mg m^-3 of CO2 under background_sd_ppm = 50: the inferred background (706 ppm, 6 prior
    # sds out) soaked up the offset, the model fitted, and a flux 1.8 times too high came
    # with no warning, the unit check running only on a misfit
    obs = _observe(HOTSPOT, 250.0, seed=2)
    unsure = PAPER.replace(weather=replace(PAPER.weather, background_sd_ppm=50.0))
    mass = replace(obs, obs_ppm=obs.obs_ppm * 1.799, sd_ppm=obs.sd_ppm * 1.799)
    res = infer.infer_flux(mass, unsure, rng=0)
    assert res.model_fits and res.exact.median > 400.0
    assert "mass concentration in mg m^-3" in res.warnings[0]
    far = [w for w in res.warnings if "prior sds from weather.background_ppm = 400" in w]
    assert len(far) == 1 and "imply a background of 7" in far[0], res.warnings
    # ppm readings whose background is 2 prior sds off are not: no warning at all
    off = replace(obs, obs_ppm=obs.obs_ppm + 100.0)
    assert infer.infer_flux(off, unsure, rng=0).warnings == ()
    # and the same for a survey log (its checks are at the most probable cell)
    from fluxpilot.cli.main import main
    from fluxpilot.config import SURVEY

    at = SURVEY.replace(weather=replace(SURVEY.weather, background_sd_ppm=50.0))
    log = tmp_path / "s.csv"
    assert main(["simulate", "grid", "--start", "crosswind", "--scenario", "survey", "--flux",
                 "250", "--seed", "0", "--out", str(log)]) == 0
    s_obs = fieldlog.group_readings(fieldlog.parse_log(log.read_text(), at), at)
    assert not any("prior sds" in x for x in infer.infer_location(s_obs, at).warnings)
    w = infer.infer_location(replace(s_obs, obs_ppm=s_obs.obs_ppm * 1.799), at).warnings
    assert any("mass concentration in mg m^-3" in x for x in w), w


def test_sequential_es_mda_and_next_take_the_scenarios_step_limit():
    # infer --sequential and next assimilated with the library's default step limit whatever
    # the scenario said; the paper scenario's update is the conventions' plain one (no
    # limit), which overshoots a flux far in the prior's tail, and a file's limit tempers it
    obs = _observe([(0, 9), (1, 9), (1, 8), (2, 8), (2, 7)], 5000.0, seed=4)
    limited = PAPER.replace(assimilation=Assimilation(step_limit=3.0))
    plain = infer.infer_flux(obs, PAPER, rng=0, sequential=True)
    tempered = infer.infer_flux(obs, limited, rng=0, sequential=True)
    assert abs(tempered.enkf.median / 5000.0 - 1.0) < 0.1
    assert abs(plain.enkf.median / 5000.0 - 1.0) > 1.0
    seen = [plans.flight_observation(obs, s, np.random.default_rng(0)) for s in (PAPER, limited)]
    assert abs(math.exp(float(seen[1].log_flux.mean())) / 5000.0 - 1.0) < 0.1
    assert abs(math.exp(float(seen[0].log_flux.mean())) / 5000.0 - 1.0) > 1.0


def test_an_unknown_background_is_inferred_with_the_flux():
    # readings 25 ppm above the scenario's background: known, the flux takes it all; with a
    # background prior of sd 30 ppm, upwind observations pin the background and the flux
    # stays right (the exact posterior integrates the background out in closed form)
    cells = [(0, 9), (0, 8), (1, 9)] * 2 + [(2, 7)] * 10      # 6 upwind, 10 at the hotspot
    obs = _observe(cells, 250.0, seed=3)
    shifted = replace(obs, obs_ppm=obs.obs_ppm + 25.0)
    known = infer.infer_flux(shifted, PAPER, rng=0)
    unsure = PAPER.replace(weather=replace(PAPER.weather, background_sd_ppm=30.0))
    free = infer.infer_flux(shifted, unsure, rng=0)
    assert not known.exact.covers(250.0)
    for s in (free.exact, free.enkf):
        assert abs(s.median - 250.0) < 0.35 * abs(known.exact.median - 250.0)
        assert s.lower - 5.0 < 250.0 < s.upper + 5.0
    mean, sd = free.background
    assert abs(mean - 425.0) < 3 * sd and sd < 10.0
    # the misfit test measures the readings against the background they imply, not the
    # prior's 400 (chi-square 86 for 16 observations said "check the wind" on a good fit)
    assert free.model_fits and not any("does not fit" in w for w in free.warnings)
    assert free.chi_square < 40.0 and not known.model_fits
    with pytest.raises(FluxpilotError, match="--sequential"):
        infer.infer_flux(shifted, unsure, rng=0, sequential=True)


def test_one_candidate_cell_is_never_barely_constrained(tmp_path):
    # its p, the stability classes' summed, is 1 - 1e-16: an entropy of 1e-16 above the
    # bound 0.9 ln 1 = 0 had warned "barely constrained" (and failed --strict)
    from fluxpilot.cli.main import main
    from fluxpilot.config import SURVEY
    from fluxpilot.config.toml import scenario_to_toml
    from fluxpilot.survey.infer import infer_location

    one = SURVEY.replace(source=replace(SURVEY.source, candidates=((5, 5),)))
    f = tmp_path / "one.toml"
    f.write_text(scenario_to_toml(one))
    log = tmp_path / "one.csv"
    assert main(["simulate", "grid", "--start", "crosswind", "--scenario", str(f), "--flux",
                 "150", "--seed", "1", "--out", str(log)]) == 0
    obs = fieldlog.group_readings(fieldlog.parse_log(log.read_text(), one), one)
    res = infer_location(obs, one)
    assert 0.0 <= res.location_entropy < 1e-12
    # never -0.0, which --json had printed as "entropy_nats": -0.0
    assert math.copysign(1.0, res.location_entropy) == 1.0
    assert not any("barely constrained" in w for w in res.warnings), res.warnings


def test_a_survey_log_of_one_cell_or_far_from_the_prior_says_the_prior_picked_the_cell(
        tmp_path):
    # a flux 1e4 times the prior's: infotaxis-hop hovered at its start for the whole flight
    # (halving the flux's variance beat any move), and infer gave (8, 1) P 0.999 for the
    # true (5, 5) and a flux of 76,603 for 1e6, 76,599 to 76,607, without a word
    from fluxpilot.cli.main import main
    from fluxpilot.config import scenario_from_mapping
    from fluxpilot.config.toml import scenario_to_toml
    from fluxpilot.survey.infer import infer_location

    mid = scenario_from_mapping({"name": "mid", "source": {"location": "unknown"},
                                 "evaluation": {"source_cells": [[5, 5]]}})
    f = tmp_path / "mid.toml"
    f.write_text(scenario_to_toml(mid))

    def warnings_of(policy, flux):
        log = tmp_path / f"{policy}.csv"
        assert main(["simulate", policy, "--start", "downwind", "--scenario", str(f), "--flux",
                     str(flux), "--out", str(log), "--force"]) == 0
        obs = fieldlog.group_readings(fieldlog.parse_log(log.read_text(), mid), mid)
        res = infer_location(obs, mid)
        return res, [w for w in res.warnings if "one cell" in w or "prior sds" in w]

    res, said = warnings_of("infotaxis-hop", 1e6)
    assert res.top(1)[0][0] != (5, 5) and len(said) == 2, res.warnings
    assert said[0].startswith("every observation was taken at one cell, (9, 0), whose "
                              "readings 99 candidate cells fit alike (within a chi-square of 4 "
                              "of the best), each with its own flux: the flux prior picks")
    z = (math.log(res.flux.median) - mid.prior.log_mean) / mid.prior.log_sd
    assert said[1].startswith(f"the flux's posterior median, {res.flux.median:.4g} mg m^-2 "
                              f"s^-1, lies {z:.1f} prior sds above the prior median, 100: ")
    # a flight over the grid at a flux the prior allows: neither
    assert warnings_of("grid", 250)[1] == []
    # one cell whose readings only one candidate explains (the other not upwind): the
    # readings decide, whatever the prior (a warning on the cells flown had said otherwise)
    two = scenario_from_mapping({"source": {"location": "unknown",
                                            "candidates": [[1, 8], [6, 3]]}})
    log = fieldlog.parse_log("x_m,y_m,z_m,co2_ppm\n" + "250,750,10,600\n" * 12, two)
    res = infer_location(fieldlog.group_readings(log, two), two)
    assert res.top(1)[0][0] == (1, 8) and not any("one cell" in w for w in res.warnings)
    # nor where a turning wind swept the plume over the one cell: then it tells the cells
    # apart, and (5, 5) gets P 1.000 under any prior
    turning = scenario_from_mapping({
        "name": "turning", "source": {"location": "unknown"},
        "weather": {"stability": "C", "direction_drift_deg": 40.0},
        "evaluation": {"source_cells": [[5, 5]]}})
    f = tmp_path / "turning.toml"
    f.write_text(scenario_to_toml(turning))
    plan = tmp_path / "one.txt"
    plan.write_text(";".join(["6,4"] * 16) + "\n")
    log = tmp_path / "turning.csv"
    assert main(["simulate", f"path:{plan}", "--start", "upwind", "--scenario", str(f), "--flux",
                 "2000", "--seed", "3", "--out", str(log)]) == 0
    res = infer_location(fieldlog.group_readings(fieldlog.parse_log(log.read_text(), turning),
                                                 turning), turning)
    assert res.top(1)[0][0] == (5, 5) and not any("one cell" in w for w in res.warnings)
    # evaluate says it of the truth: its numbers (P(true cell) 4.7e-08) had come without one
    from fluxpilot.agents import get_policy
    from fluxpilot.experiments.evaluation import evaluate

    for flux, warned in ((1e6, True), (300.0, False)):
        res = evaluate(get_policy("tomax", mid, None), SamplingDynamics(mid, None),
                       mid.starts["downwind"], flights=2, flux=flux,
                       rng=np.random.default_rng(0))
        said = [w for w in res.warnings() if "prior sds" in w]
        assert bool(said) is warned, res.warnings()
    assert said == [] and res.location_truth_sds == pytest.approx(mid.prior.sds(300.0))


@pytest.mark.parametrize("flux, warned", [(0.01, True), (500.0, False)])
def test_a_survey_log_that_leaves_the_flux_at_its_prior_says_so(tmp_path, flux, warned):
    # at an unknown cell only the location's entropy was checked: a log that saw no plume
    # left the flux marginal at the prior without the known source's "cannot constrain"
    from fluxpilot.cli.main import main
    from fluxpilot.config import SURVEY
    from fluxpilot.survey.infer import infer_location

    log = tmp_path / "s.csv"
    assert main(["simulate", "grid", "--start", "crosswind", "--scenario", "survey", "--flux",
                 str(flux), "--seed", "0", "--out", str(log)]) == 0
    res = infer_location(fieldlog.group_readings(fieldlog.parse_log(log.read_text(), SURVEY),
                                                 SURVEY), SURVEY)
    said = [w for w in res.warnings if "cannot constrain the flux" in w]
    assert bool(said) is warned, res.warnings
    width = np.log(res.flux.upper / res.flux.lower) / np.log(res.prior.upper / res.prior.lower)
    assert bool(width >= 0.9) is warned
    if warned:
        assert f"is {100 * width:.0f}% as wide as the prior's" in said[0]


def test_a_survey_log_gets_the_fit_and_unit_checks_and_its_inferred_background():
    # in a survey the location posterior had run none of the known source's checks: 2000 ppm
    # everywhere gave a confident 20,587 mg m^-2 s^-1 at (0, 9) and no warning, and a mole
    # fraction the prior, and an uncertain background was integrated out but not reported
    from fluxpilot.config import SURVEY
    from fluxpilot.survey.infer import infer_location

    def log(ppm, scenario=SURVEY):
        rows = "".join(f"{x},550,10,{ppm},4,320\n" for x in (250, 350, 450) for _ in range(12))
        head = "x_m,y_m,z_m,co2_ppm,wind_speed_m_s,wind_direction_deg\n"
        return fieldlog.group_readings(fieldlog.parse_log(head + rows, scenario), scenario)

    far = infer_location(log(2000), SURVEY)
    assert not far.model_fits and far.chi_square > 1000
    assert any("the plume model does not fit the readings" in w and
               "at the most probable cell and its posterior median flux" in w
               for w in far.warnings)
    frac = infer_location(log(0.000405), SURVEY)
    assert frac.warnings[0].startswith("the readings look like a mole fraction, not ppm")
    assert infer_location(log(400.0), SURVEY).model_fits        # clean air fits
    # the background: inferred as with a known source (a mixture over the cells)
    uncertain = SURVEY.replace(weather=replace(SURVEY.weather, background_sd_ppm=20.0))
    res = infer_location(log(430.0, uncertain), uncertain)
    assert res.background is not None and res.model_fits
    assert 400.0 < res.background[0] < 431.0 and 0.0 < res.background[1] < 20.0
    assert infer_location(log(430.0), SURVEY).background is None


def test_a_disagreement_names_more_members_than_the_papers_too():
    # more members had passed for a remedy: a large ensemble samples the lognormal prior's
    # heavy tail, and the whole-flight interval widened 4.8 times the exact one's at 100,000
    from fluxpilot.config.scenario import Assimilation
    from fluxpilot.survey.infer import _own_settings

    assert _own_settings(Assimilation()) == ""
    for members in (50, 1000):
        assert f"assimilation.members = {members}" in _own_settings(Assimilation(members=members))
    assert "assimilation.iterations = 2" in _own_settings(Assimilation(iterations=2, inflation=2))


def test_a_misfit_names_the_sensor_where_the_clean_air_readings_show_its_fault():
    # a noise 3 times the scenario's, or a -30 ppm offset, on a log across the plume had
    # been told to "check the wind, the source position and the prior": the plume pulled
    # the readings' mean above the background, which alone had pointed at the calibration
    path = [(0, 9), (1, 9), (1, 8), (1, 7)] + [(2, 7)] * 6 + [(3, 7), (2, 7), (2, 6), (2, 6),
                                                              (2, 7), (2, 6)]
    noisy = PAPER.replace(sensor=replace(PAPER.sensor, noise_sd_ppm=90.0))
    turned = PAPER.replace(weather=replace(PAPER.weather, wind_direction_deg=340.0))
    said = {}
    for name, world, offset in (("honest", PAPER, 0.0), ("noise", noisy, 0.0),
                                ("offset", PAPER, -30.0), ("ambient", PAPER, 25.0),
                                ("wind", turned, 0.0)):
        hints = []
        for seed in range(6):
            log = simulate.simulate_log(path, world, build_footprint(world), flux=250.0,
                                        rng=seed)
            log = replace(log, co2_ppm=log.co2_ppm + offset)
            res = infer.infer_flux(fieldlog.group_readings(log, PAPER), PAPER, rng=0)
            hints += [w for w in res.warnings if "does not fit" in w]
        said[name] = hints
    assert said["honest"] == []
    assert len(said["noise"]) >= 4 and all("check the sensor's noise (sensor.noise_sd_ppm"
                                           in w for w in said["noise"])
    assert len(said["offset"]) == 6 and all("expects clean air average" in w and "below the "
                                            "background of 400 ppm" in w and "calibration" in w
                                            for w in said["offset"])
    # the site's ambient level above the scenario's background: even over the clean air
    assert len(said["ambient"]) == 6 and all("above the background of 400 ppm: check "
                                             "weather.background_ppm" in w
                                             for w in said["ambient"])
    # a plume the model misplaces only raises readings, and unevenly: never blamed on the
    # sensor's noise or the background
    assert len(said["wind"]) >= 4 and not any("noise" in w or "below" in w or "ambient" in w
                                              for w in said["wind"])


def test_a_misfit_from_an_inlet_lag_names_the_lag_not_the_sensors_noise():
    # the clean-air hovers just after the plume carry its air: their readings scatter, and
    # the hint had told the user to raise sensor.noise_sd_ppm, which was right
    quiet = PAPER.replace(sensor=replace(PAPER.sensor, noise_sd_ppm=2.0))
    path = [(3, 6), (6, 9), (4, 5), (7, 8)] * 4
    log = simulate.simulate_log(path, quiet, build_footprint(quiet), flux=250.0, rng=1)
    lagged = replace(log, co2_ppm=np.r_[log.co2_ppm[:1].repeat(2), log.co2_ppm[:-2]])
    res = infer.infer_flux(fieldlog.group_readings(lagged, quiet), quiet, rng=0)
    said = [w for w in res.warnings if "does not fit" in w]
    assert said and "check the inlet lag (sensor.inlet_lag_s)" in said[0]
    assert "sensor.noise_sd_ppm" not in said[0]


def _with_sentinel(text: str) -> tuple[str, int]:
    """A log's text with its highest reading replaced by 9999 ppm (a logger's missing
    value), and that reading's line."""
    rows = text.splitlines()
    col = rows[0].split(",").index("co2_ppm")
    top = max(range(1, len(rows)), key=lambda r: float(rows[r].split(",")[col]))
    cells = rows[top].split(",")
    cells[col] = "9999"
    rows[top] = ",".join(cells)
    return "\n".join(rows) + "\n", top + 1


def test_a_misfit_of_one_sentinel_reading_names_its_line_not_the_wind(tmp_path):
    # one reading of 9999 ppm (a logger's missing value) in the plume had moved a flux of
    # 250 to 330 without a line named, and the hint sent the user to the wind and the source
    from fluxpilot.cli.main import main
    from fluxpilot.config import SURVEY

    path = [(0, 9), (1, 9), (1, 8), (1, 7)] + [(2, 7)] * 6 + [(3, 7), (2, 7), (2, 6), (2, 6),
                                                              (2, 7), (2, 6)]
    log = simulate.simulate_log(path, PAPER, build_footprint(PAPER), flux=250.0, rng=0)
    text, line = _with_sentinel(fieldlog.format_log(log))
    obs = fieldlog.group_readings(fieldlog.parse_log(text, PAPER, name="f.csv"), PAPER)
    res = infer.infer_flux(obs, PAPER, rng=0)
    said = [w for w in res.warnings if "does not fit" in w]
    assert len(said) == 1 and "check the wind" not in said[0]
    o = int(np.flatnonzero((obs.lines[:, 0] <= line) & (obs.lines[:, 1] >= line))[0])
    first, last = obs.lines[o]
    assert (f"observation {o + 1} (cell ({obs.cell[o][0]}, {obs.cell[o][1]}), lines {first} "
            f"to {last}) alone makes the misfit") in said[0]
    assert (f"It holds 1 reading of a value that loggers write for a missing one (9999 ppm on "
            f"line {line}): leave it out where the logger wrote it for a missing reading") \
        in said[0]
    # the flux without that observation, as the warning says (the estimate takes it in)
    refit = float(said[0].split(" for 15 observations, at ")[1].split(" mg")[0])
    assert abs(refit - 250.0) < 15.0 and res.exact.median > 300.0
    readings = log.co2_ppm[first - 2:last - 1]          # line 2 is the first reading
    other = readings[readings != readings.max()]
    assert obs.sentinels.flagged["median_ppm"][0] == pytest.approx(float(np.median(other)))
    # ``next``'s warnings name it too
    assert [w for w in infer.fit_warnings(obs, PAPER) if "does not fit" in w] == said
    # in a survey whose plume one observation saw, its mean fits some cell: the source had
    # been put at the wrong one (probability 0.999) and the flux at 619, without a word
    out = tmp_path / "s.csv"
    assert main(["simulate", "grid", "--start", "crosswind", "--scenario", "survey", "--flux",
                 "250", "--seed", "0", "--out", str(out)]) == 0
    text, line = _with_sentinel(out.read_text())
    obs = fieldlog.group_readings(fieldlog.parse_log(text, SURVEY, name="s.csv"), SURVEY)
    res = infer.infer_location(obs, SURVEY)
    assert res.model_fits
    assert obs.sentinels.kind == "sentinel" and obs.sentinels.lines == ((line, line),)
    said = [w for w in infer.log_warnings(obs, SURVEY) if "missing reading" in w]
    assert len(said) == 1 and said[0].startswith(
        f"1 reading (line {line}) holds a value that loggers write for a missing reading "
        "(9999 ppm, ")
    assert "from the median of its observation's other readings" in said[0]
    assert said[0].endswith("(and a survey's source cell): leave it out where the logger "
                            "wrote it for a missing reading")
    assert fieldlog.group_readings(fieldlog.parse_log(out.read_text(), SURVEY),
                                   SURVEY).sentinels is None
    # one observation without a sentinel is not blamed: a wind 3 degrees off, on a precise
    # sensor, misfits most where the plume is strongest, and leaving that observation out
    # gave 224.9 for 250 without a word
    quiet = PAPER.replace(sensor=replace(PAPER.sensor, noise_sd_ppm=2.0,
                                         samples_per_observation=1200, sample_interval_s=0.1),
                          flight=replace(PAPER.flight, observations=8))
    turned = quiet.replace(weather=replace(quiet.weather, wind_direction_deg=317.0))
    log = simulate.simulate_log([(0, 0), (2, 7), (9, 9), (4, 5), (0, 4), (6, 3), (9, 5), (5, 9)],
                                quiet, build_footprint(quiet), flux=250.0, rng=0)
    said = [w for w in infer.infer_flux(fieldlog.group_readings(log, turned), turned,
                                        rng=0).warnings if "does not fit" in w]
    assert len(said) == 1 and "alone makes the misfit" not in said[0]
    assert "check the wind, the stability class, the source position" in said[0]


def _one_sentinel_in_16(first: float, lines0=(2, 13)):
    """``_one_observation``'s hint on 16 readings alternating 11.5, 8.5 ppm (k 1, R 1 ppm^2,
    background 0) but the first, ``first`` ppm, whose observation holds a 9999 on line 5."""
    from types import SimpleNamespace

    c = 10.0 + np.array([1.5, -1.5] * 8)
    c[0] = first
    lines = np.array([[2 + 12 * i, 13 + 12 * i] for i in range(16)])
    lines[0] = lines0
    obs = SimpleNamespace(
        sentinels=SimpleNamespace(flagged={"observation": np.array([0]),
                                           "ppm": np.array([9999.0]), "line": np.array([5])}),
        lines=lines, cell=np.array([[i, 0] for i in range(16)]), line_name="line")
    return infer._one_observation(c, np.ones(16), np.ones(16), 0.0, obs)


def test_one_observation_is_blamed_only_where_it_carries_three_quarters_of_the_misfit():
    # at 17 ppm the first observation carries 58 % of the chi-square (80.9, 33.6 without
    # it): naming it alone would send the user to a reading that is not the misfit
    assert _one_sentinel_in_16(17.0) == ""
    said = _one_sentinel_in_16(25.0)
    assert said.startswith("; observation 1 (cell (0, 0), lines 2 to 13) alone makes the "
                           "misfit: without it the chi-square is 33.6 for 15 observations")
    assert "(9999 ppm on line 5)" in said
    assert "(cell (0, 0), line 5) alone" in _one_sentinel_in_16(25.0, lines0=(5, 5))


def test_sentinel_words_name_a_first_one_only_where_there_are_lines():
    from types import SimpleNamespace

    def words(readings, lines):
        return infer._sentinel_words(SimpleNamespace(sentinels=SimpleNamespace(
            readings=readings, lines=lines, line_name="line")))

    assert words(2, ()) == "2 readings of a value that loggers write for a missing one"
    assert words(2, ((7, 7), (9, 9))) == ("2 readings of a value that loggers write for a "
                                          "missing one on line 7, the first")
    assert words(1, ((7, 7),)) == "1 reading of a value that loggers write for a missing one "\
        "on line 7"


def test_an_ensemble_past_ln_flux_709_is_summarised_without_a_warning():
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        s = infer.FluxSummary.ensemble([800.0, 0.0, 1.0, 2.0])
    assert s.mean == math.inf and s.median == pytest.approx(math.exp(1.5))
    assert math.isfinite(s.upper) and s.lower == pytest.approx(math.exp(0.15))


def test_an_ensemble_that_overflows_is_one_line_naming_the_exact_median():
    # a 9999 ppm in a CH4 log, assimilated one observation at a time, threw the members past
    # ln flux 709: an OverflowError traceback where the exact posterior was finite
    from fluxpilot.config import scenario_from_mapping

    ch4 = scenario_from_mapping({
        "gas": {"name": "CH4"}, "weather": {"background_ppm": 1.9},
        "sensor": {"noise_sd_ppm": 0.002, "samples_per_observation": 120,
                   "sample_interval_s": 1.0}, "prior": {"median": 1.0}})
    cells = [(1, 1), (3, 1), (6, 1), (8, 1), (8, 3), (6, 3), (3, 3), (1, 3), (1, 6), (3, 6),
             (6, 6), (8, 6), (8, 8), (6, 8), (3, 8), (1, 8)]
    log = simulate.simulate_log(cells, ch4, build_footprint(ch4), flux=1.0, rng=0)
    obs = fieldlog.group_readings(
        replace(log, co2_ppm=np.where(np.arange(len(log)) == 298, 9999.0, log.co2_ppm)), ch4)
    exact = infer.infer_flux(obs, ch4, rng=0).exact
    with pytest.raises(FluxpilotError, match=re.escape(
            f"ES-MDA's ensemble overflowed (its members' ln flux past 709: the linear updates "
            f"diverged for readings this far from what the prior expects), where the exact "
            f"posterior's median is {exact.median:.6g} mg m^-2 s^-1")) as err:
        infer.infer_flux(obs, ch4, rng=0, sequential=True)
    assert "check the readings (1 reading of a value that loggers write for a missing one)" \
        in str(err.value) and "assimilation.step_limit = 3" in str(err.value)


def test_a_class_listed_twice_does_not_shift_which_class_the_policy_flies_in():
    # with B listed twice the classes are (B, B, D) but their probabilities (B, D): the most
    # probable class's index among the distinct ones had been read in the list, B for D
    from fluxpilot.config import SURVEY

    s = SURVEY.replace(weather=replace(SURVEY.weather, stability=["B", "B", "D"]))
    d = SURVEY.replace(weather=replace(SURVEY.weather, stability="D"))
    _, log = _survey_log(d, "infotaxis", seed=3)
    obs = fieldlog.group_readings(_first(log, 14 * s.sensor.samples_per_observation), s)
    classes, p = plans.stability_probabilities(obs, s)
    assert classes == (2, 4) and p[1] > 0.7            # D, the log's own class, most probable
    view = plans.flight_observation(obs, s, np.random.default_rng(0))
    assert view.weather.stability.tolist() == [4]


def test_a_log_flown_a_few_metres_off_the_altitude_is_warned_of():
    # 3 m above a 10 m altitude moves the flux well outside its interval (2 m had moved it
    # 11 %): the warning starts past max(2 m, 20 % of the altitude), not only past half of it
    log = simulate.simulate_log(HOTSPOT, PAPER, build_footprint(PAPER), flux=250.0,
                                rng=np.random.default_rng(1))

    def warnings_at(z):
        flown = replace(log, z_m=np.full(len(log), z))
        parsed = fieldlog.parse_log(fieldlog.format_log(flown), PAPER, name="sim.csv")
        return infer.log_warnings(fieldlog.group_readings(parsed, PAPER), PAPER)

    said = [w for w in warnings_at(13.0) if "altitude" in w]
    assert len(said) == 1 and "about 3 m away from the scenario's flight altitude of 10 m" \
        in said[0], said
    assert not any("altitude" in w for w in warnings_at(11.5))


def test_next_warns_of_a_stability_class_that_is_only_70_percent_sure(tmp_path, capsys):
    # the class doubt is any most probable class under CLASS_DOUBT (0.9) whose rival gives
    # another waypoint: C at 0.70 against D at 0.24 steers the drone by a coin weighted 3:1
    from fluxpilot.cli.main import main
    from fluxpilot.config import SURVEY

    _, log = _survey_log(SURVEY, "infotaxis", seed=0)
    head = _first(log, 9 * SURVEY.sensor.samples_per_observation)
    path = tmp_path / "s.csv"
    path.write_text(fieldlog.format_log(head))
    classes, p = plans.stability_probabilities(
        fieldlog.group_readings(fieldlog.read_log(path, SURVEY), SURVEY), SURVEY)
    assert classes == (2, 3, 4) and 0.65 < p.max() < 0.85 < plans.CLASS_DOUBT
    capsys.readouterr()
    assert main(["next", "infotaxis", "--scenario", "survey", "--log", str(path)]) == 0
    err = capsys.readouterr().err
    assert "the next waypoint hangs on the stability class, which the log cannot tell" in err, \
        err


def test_infer_flux_refuses_observations_of_a_source_at_an_unknown_cell():
    # it had used the first candidate's footprint: the prior for a plume seen 12 times at
    # another candidate, and a false "never crossed the plume"
    from fluxpilot.config import scenario_from_mapping
    from fluxpilot.errors import FluxpilotError
    from fluxpilot.survey.infer import infer_flux, infer_location
    from fluxpilot.survey.logs import group_readings, parse_log

    s = scenario_from_mapping({"source": {"location": "unknown",
                                          "candidates": [[6, 3], [1, 8]]}})
    obs = group_readings(parse_log("x_m,y_m,z_m,co2_ppm\n" + "250,750,10,600\n" * 12, s), s)
    with pytest.raises(FluxpilotError, match="unknown cell: use infer_location"):
        infer_flux(obs, s, rng=0)
    assert infer_location(obs, s).top(1)[0][0] == (1, 8)


def _continuous(waypoints, hover=30, speed=5.0):
    """A 1 Hz log that reads through the transits: ``hover`` readings at each waypoint's
    centre, then the straight way to the next at ``speed`` m/s (100 m cells)."""
    pts, prev = [], None
    for cx, cy in waypoints:
        c = np.array([100.0 * cx + 50, 100.0 * cy + 50])
        if prev is not None:
            k = int(round(np.hypot(*(c - prev)) / speed))
            pts += [prev + (c - prev) * j / k for j in range(1, k)]
        pts += [c] * hover
        prev = c
    p = np.array(pts)
    return fieldlog.FlightLog(p[:, 0], p[:, 1], np.full(len(p), 10.0), np.full(len(p), 400.0),
                              time_s=np.arange(len(p), dtype=float))


def _head_log(log, n):
    return fieldlog.FlightLog(log.x_m[:n], log.y_m[:n], log.z_m[:n], log.co2_ppm[:n],
                              time_s=log.time_s[:n])


def test_a_log_read_through_three_cell_hops_counts_its_hovers_and_no_pass():
    # pins the counting by hover readings (within 10 m of a visit's hover point): counted
    # by all its readings, every cell a hop crosses (20 readings of 30) had been an
    # observation, and next had sent the drone home halfway
    s = PAPER.replace(sensor=replace(PAPER.sensor, sample_interval_s=1.0,
                                     samples_per_observation=30))
    log = _continuous([(0, 9), (3, 9), (3, 6)])
    obs = fieldlog.group_readings(log, s)
    assert obs.cell.tolist() == [[0, 9], [0, 9], [1, 9], [2, 9], [3, 9], [3, 9], [3, 8], [3, 7],
                                 [3, 6], [3, 6]]
    # the way out within 10 m (2 readings at 5 m/s) is the hover's; the way in joins it
    assert obs.readings.tolist() == [30, 9, 20, 20, 38, 12, 20, 20, 37, 2]
    assert obs.held.tolist() == [30, 2, 4, 4, 30, 4, 4, 4, 30, 2]
    assert int(obs.full().sum()) == 3
    # 10 s into the second hover: 2 readings of the way in and 10 of the hover are held
    policy = QTablePolicy(new_q_table(10, 10, 16))
    for scenario, extra in ((s, 0), (s.replace(sensor=replace(s.sensor, inlet_lag_s=5.0)), 5)):
        st = plans.next_step(policy, fieldlog.group_readings(_head_log(log, 99 + extra),
                                                             scenario),
                             scenario, rng=np.random.default_rng(0))
        assert (st.observations, st.readings_missing) == (2, 18)


def test_a_hover_whose_fix_jumped_halfway_is_still_a_hover():
    # 6 readings at x = 230 m and 6 at 262 m have their median at 246 m, 16 m from each: the
    # hover had been counted as a pass and next sent the drone back to cell (2, 7)
    mid = "230,750,10,400\n" * 6 + "262,750,10,400\n" * 6
    text = "x_m,y_m,z_m,co2_ppm\n" + "150,750,10,400\n" * 12 + mid + "350,750,10,400\n" * 12
    obs = fieldlog.group_readings(fieldlog.parse_log(text, PAPER), PAPER)
    assert obs.held.tolist() == [12, 6, 12] and obs.full().all()
    # a fast pass's readings tens of metres apart stay a pass
    text = ("x_m,y_m,z_m,co2_ppm\n" + "150,750,10,400\n" * 12 + "210,750,10,400\n"
            "260,750,10,400\n" + "350,750,10,400\n" * 12)
    obs = fieldlog.group_readings(fieldlog.parse_log(text, PAPER), PAPER)
    assert obs.held.tolist() == [12, 0, 12] and obs.full().tolist() == [True, False, True]
