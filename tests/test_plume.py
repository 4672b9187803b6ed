"""Gaussian plume: textbook values, an independent evaluation, and physical invariances."""

import math

import numpy as np
import pytest

from fluxpilot.config.scenario import PAPER, Scenario, Weather
from fluxpilot.model import plume
from fluxpilot.model.dispersion import STABILITY_CLASSES, dispersion_sigmas
from fluxpilot.model.footprint import build_footprint, concentration_field, plume_parameters
from fluxpilot.model.grid import cell_centres

# --- an independent scalar evaluation of the paper's conventions (the authors' implementation:
# README, Conventions and choices), written without the module's code ---
_TABLE = {
    1: ([0, 100, 150, 200, 250, 300, 400, 500],
        [122.800, 158.080, 170.220, 179.520, 217.410, 258.89, 346.75, 453.85],
        [0.94470, 1.05420, 1.09320, 1.12620, 1.26440, 1.40940, 1.7283, 2.1166], 24.1670, 2.5334),
    2: ([0, 200, 400], [90.673, 98.483, 109.3], [0.93198, 0.98332, 1.09710], 18.3330, 1.8096),
    3: ([0], [61.141], [0.91465], 12.5, 1.0857),
    4: ([0, 300, 1000, 3000, 10000, 30000], [34.459, 32.093, 32.093, 33.504, 36.650, 44.053],
        [0.86974, 0.81066, 0.64403, 0.60486, 0.56589, 0.51179], 8.3330, 0.72382),
    5: ([0, 100, 300, 1000, 2000, 4000, 10000, 20000, 40000],
        [24.26, 23.331, 21.628, 21.628, 22.534, 24.703, 26.970, 35.420, 47.618],
        [0.83660, 0.81956, 0.75660, 0.63077, 0.57154, 0.50527, 0.46713, 0.37615, 0.29592],
        6.25, 0.54287),
    6: ([0, 200, 700, 1000, 2000, 3000, 7000, 15000, 30000, 60000],
        [15.209, 14.457, 13.953, 13.953, 14.823, 16.187, 17.836, 22.651, 27.074, 34.219],
        [0.81558, 0.78407, 0.68465, 0.63227, 0.54503, 0.46490, 0.41507, 0.32681, 0.27436,
         0.21716], 4.1667, 0.36191),
}


def _sigma_ref(x, cls):
    edges, a, b, c, d = _TABLE[cls]
    k = max(i for i, e in enumerate(edges) if e < x)
    sz = a[k] * (x / 1000) ** b[k]
    if cls <= 3:
        sz = min(sz, 5000.0)
    theta = 0.017453293 * (c - d * math.log(x / 1000))
    return 465.11628 * x / 1000 * math.tan(theta), sz


def _conc_ref(q, xr, yr, zr, xs, ys, zs, u, wd, cls, bg, T, p, M):
    # angle-based geometry, as in the authors' implementation
    x, y = xr - xs, yr - ys
    dist = math.hypot(x, y)
    wx = u * math.sin(math.radians(wd - 180))
    wy = u * math.cos(math.radians(wd - 180))
    if dist == 0:
        return bg
    cosang = max(-1.0, min(1.0, (wx * x + wy * y) / (u * dist)))
    down = cosang * dist
    cross = math.sqrt(max(0.0, 1 - cosang**2)) * dist
    if down <= 0:
        return bg
    sy, sz = _sigma_ref(down, cls)
    c = (q / (2 * math.pi * u * sy * sz) * math.exp(-cross**2 / (2 * sy**2))
         * (math.exp(-(zr - zs) ** 2 / (2 * sz**2)) + math.exp(-(zr + zs) ** 2 / (2 * sz**2))))
    return bg + c * 8.314510 * T / p / M * 1e6


def test_textbook_sigmas_class_d_at_500m():
    sy, sz = dispersion_sigmas(500.0, 4)
    assert sy == pytest.approx(36.1, abs=0.05)
    assert sz == pytest.approx(18.3, abs=0.05)


def test_textbook_concentration():
    ppm = plume.concentration_ppm(10.0, 500.0, 0.0, 0.0, source=(0.0, 0.0, 50.0), wind_speed=6.0,
                                  wind_direction=270.0, stability=4, background_ppm=0.0,
                                  temperature=273.15, pressure=1e5)
    g_m3 = ppm / plume.gm3_to_ppm(1.0, temperature=273.15, pressure=1e5)
    assert g_m3 == pytest.approx(1.92e-5, abs=5e-8)


def test_ppm_conversion():
    assert plume.gm3_to_ppm(1.0, temperature=273.15, pressure=1e5) == pytest.approx(516.0, abs=0.1)
    # the paper's conditions: 298.15 K and 1 atm
    expected = 8.314510 * 298.15 / 101325.0 / 44.01 * 1e6
    assert plume.gm3_to_ppm(1.0) == pytest.approx(expected, rel=1e-14)


@pytest.mark.parametrize("cls", range(1, 7))
def test_matches_independent_evaluation(cls):
    rng = np.random.default_rng(cls)
    n = 400
    wd = 37.0 * cls
    xs, ys, zs = 10.0, -20.0, 5.0
    # receptors in plume coordinates, most of them inside the plume, some upwind
    down = np.concatenate([rng.uniform(1, 3000, 300), rng.uniform(-2000, 0, 100)])
    sy = np.array([_sigma_ref(max(d, 1.0), cls)[0] for d in down])
    cross = rng.normal(0, 1.5, n) * sy
    to = math.radians(wd - 180)
    xr = xs + down * math.sin(to) + cross * math.cos(to)
    yr = ys + down * math.cos(to) - cross * math.sin(to)
    zr = rng.uniform(0, 50, n)
    q = rng.uniform(1, 5000, n)
    got = plume.concentration_ppm(q, xr, yr, zr, source=(xs, ys, zs), wind_speed=3.3,
                                  wind_direction=wd, stability=cls, background_ppm=0.0)
    ref = np.array([_conc_ref(q[i], xr[i], yr[i], zr[i], xs, ys, zs, 3.3, wd, cls, 0.0,
                              298.15, 101325.0, 44.01) for i in range(n)])
    inside = ref > 1e-250
    assert np.count_nonzero(inside) > 250  # the test really compares plume values
    assert np.all(np.abs(got[inside] - ref[inside]) <= 1e-9 * ref[inside])
    assert np.all(got[~inside] < 1e-250)
    np.testing.assert_array_equal(got[300:], 0.0)  # upwind
    with_bg = plume.concentration_ppm(q, xr, yr, zr, source=(xs, ys, zs), wind_speed=3.3,
                                      wind_direction=wd, stability=cls, background_ppm=410.0)
    np.testing.assert_allclose(with_bg, 410.0 + got, rtol=1e-15)


@pytest.mark.parametrize("cls", range(1, 7))
def test_each_class_sigma_table(cls):
    for x in (50.0, 120.0, 350.0, 999.0, 2500.0, 45000.0):
        sy, sz = dispersion_sigmas(x, cls)
        ry, rz = _sigma_ref(x, cls)
        assert sy == pytest.approx(ry, rel=1e-12)
        assert sz == pytest.approx(rz, rel=1e-12)


def test_bin_edge_is_strict():
    # at exactly 200 m, class B still uses the first bin (lower edge 0 < 200)
    _, sz = dispersion_sigmas(200.0, 2)
    assert sz == pytest.approx(90.673 * 0.2**0.93198, rel=1e-14)
    _, sz = dispersion_sigmas(200.0 + 1e-9, 2)
    assert sz == pytest.approx(98.483 * 0.2**0.98332, rel=1e-9)


def test_sz_capped_for_unstable_classes():
    for cls in (1, 2, 3):
        assert dispersion_sigmas(1e6, cls)[1] == 5000.0
    assert dispersion_sigmas(1e8, 4)[1] > 5000.0  # class D is not capped


def test_stability_orders_the_spread():
    sy = [float(dispersion_sigmas(800.0, c)[0]) for c in range(1, 7)]
    sz = [float(dispersion_sigmas(800.0, c)[1]) for c in range(1, 7)]
    assert sy == sorted(sy, reverse=True)
    assert sz == sorted(sz, reverse=True)


def _paper_kwargs():
    return plume_parameters(PAPER)


def test_symmetric_about_the_plume_axis():
    kw = _paper_kwargs()
    xs, ys, _ = kw["source"]
    to = math.radians(320 - 180)
    ax_, ay_ = math.sin(to), math.cos(to)
    px, py = ay_, -ax_  # perpendicular
    d = np.linspace(20, 900, 30)
    c = np.array([5.0, 30.0, 80.0])[:, None]
    kw["background_ppm"] = 0.0
    left = plume.concentration_ppm(2500.0, xs + d * ax_ + c * px, ys + d * ay_ + c * py, 10.0, **kw)
    right = plume.concentration_ppm(2500.0, xs + d * ax_ - c * px, ys + d * ay_ - c * py, 10.0, **kw)
    np.testing.assert_allclose(left, right, rtol=1e-10)
    assert np.all(left > 0.0)


def test_zero_upwind_and_at_the_source():
    kw = _paper_kwargs()
    xs, ys, _ = kw["source"]
    # straight upwind (toward the north-west), crosswind exactly, and the source itself
    to = math.radians(320 - 180)
    pts_x = [xs - 300 * math.sin(to), xs + 200 * math.cos(to), xs]
    pts_y = [ys - 300 * math.cos(to), ys - 200 * math.sin(to), ys]
    c = plume.concentration_ppm(2500.0, np.array(pts_x), np.array(pts_y), 10.0, **kw)
    np.testing.assert_allclose(c, 400.0, atol=1e-9)


def test_never_nan_near_the_source():
    kw = _paper_kwargs()
    xs, ys, _ = kw["source"]
    tiny = np.array([0.0, 1e-300, 1e-12, 1e-9, 1e-6, 1e-3, 1.0])
    to = math.radians(140)
    for z in (0.0, 10.0):
        c = plume.concentration_ppm(2500.0, xs + tiny * math.sin(to), ys + tiny * math.cos(to),
                                    z, **kw)
        assert np.all(np.isfinite(c)) and np.all(c >= 400.0)


@pytest.mark.parametrize("bad", [dict(y=math.nan), dict(z=math.inf), dict(temperature=-5.0),
                                 dict(pressure=0.0), dict(background_ppm=math.nan),
                                 dict(source=(0.0, math.nan, 0.0))])
def test_invalid_receptors_and_air_are_refused_not_read_as_background(bad):
    # a NaN position failed every comparison and read 400 ppm; a temperature below 0 K gave
    # a negative excess
    kw = dict(x=100.0, y=0.0, z=0.0, source=(0.0, 0.0, 0.0), wind_speed=3.0,
              wind_direction=270.0, stability=4)
    assert plume.concentration_ppm(10.0, **kw) > 400.0
    with pytest.raises(ValueError, match=next(iter(bad)).replace("_ppm", "")):
        plume.concentration_ppm(10.0, **{**kw, **bad})


def test_monotone_decay_along_the_axis_beyond_the_peak():
    kw = _paper_kwargs()
    xs, ys, _ = kw["source"]
    to = math.radians(140)
    d = np.linspace(1, 5000, 5000)
    c = plume.concentration_ppm(2500.0, xs + d * math.sin(to), ys + d * math.cos(to), 10.0, **kw)
    peak = int(np.argmax(c))
    assert 0 < peak < d.size - 1
    assert np.all(np.diff(c[peak:]) < 0)


def test_linear_in_emission_and_broadcasts():
    kw = _paper_kwargs()
    q = np.array([1.0, 10.0, 100.0])[:, None]
    x = np.array([250.0, 350.0, 450.0, 550.0])
    y = np.array([750.0, 650.0, 550.0, 450.0])
    c = plume.concentration_ppm(q, x, y, 10.0, **kw, background_ppm=0.0)
    assert c.shape == (3, 4)
    np.testing.assert_allclose(c[1], 10 * c[0], rtol=1e-12)
    np.testing.assert_allclose(c[2], 100 * c[0], rtol=1e-12)


def test_paper_field_peak_and_footprint():
    field = concentration_field(PAPER, 250.0)
    assert np.unravel_index(field.argmax(), field.shape) == (2, 7)
    assert field.max() == pytest.approx(604.0, abs=0.5)
    assert field[1, 8] == 400.0  # the hotspot cell itself reads background
    assert field[0, 9] == 400.0  # upwind start
    k = build_footprint(PAPER).of(0)
    np.testing.assert_allclose(400.0 + 250.0 * k, field, rtol=1e-14)
    # the field agrees with a direct evaluation at 2500 g/s
    xc, yc = cell_centres(10, 10, 100.0)
    direct = plume.concentration_ppm(2500.0, xc, yc, 10.0, **_paper_kwargs())
    np.testing.assert_allclose(field, direct, rtol=1e-13)


def test_wind_direction_convention():
    # D = 0: from the north, blows toward -y; a receptor south of the source sees the plume
    kw = dict(source=(0.0, 0.0, 0.0), wind_speed=4.0, stability=4)
    south = plume.concentration_ppm(100.0, 0.0, -300.0, 2.0, wind_direction=0.0, **kw)
    north = plume.concentration_ppm(100.0, 0.0, 300.0, 2.0, wind_direction=0.0, **kw)
    assert south > 400.0 and north == 400.0
    east = plume.concentration_ppm(100.0, 300.0, 0.0, 2.0, wind_direction=270.0, **kw)
    assert east > 400.0


@pytest.mark.parametrize("bad, match", [
    (dict(stability=7), "stability"), (dict(stability=2.0), "stability"),
    (dict(wind_speed=0.0), "wind_speed"), (dict(wind_speed=-1.0), "wind_speed"),
    (dict(source=(1.0, 2.0)), "source"),
    # a temperature in degrees C and a pressure in hPa had passed (> 0): ppm 12 times too low
    # and 100 times too high
    (dict(temperature=25.0), r"`temperature` must be the air's temperature in K, 150 to 350, "
                             r"got 25.0 \(in degrees C\? add 273.15\)"),
    (dict(pressure=1013.0), r"`pressure` must be .* in Pa, 10000 to 120000, got 1013.0 "
                            r"\(in hPa\? multiply by 100\)"),
    (dict(temperature=1000.0), r"150 to 350, got 1000.0$"),
    (dict(source=(0.0, 0.0, -5.0)), r"release height `source\[2\]` must be >= 0 m"),
    (dict(z=-10.0), r"receptor height `z` must be >= 0 m \(above ground\), got -10"),
    (dict(wind_direction=np.array([270.0, 280.0])), "`wind_direction` must be one number"),
    (dict(background_ppm="four hundred"), "`background_ppm` must be a number"),
    # a word had raised numpy's TypeError ("ufunc 'isfinite' not supported")
    (dict(pressure="sea level"), r"`pressure` must be a number or an array of numbers \(Pa\)"),
    (dict(molar_mass="CO2"), r"`molar_mass` must be a number or an array of numbers"),
])
def test_bad_arguments(bad, match):
    kw = dict(source=(0.0, 0.0, 0.0), wind_speed=4.0, wind_direction=0.0, stability=4)
    kw.update(bad)
    z = kw.pop("z", 0.0)
    with pytest.raises(ValueError, match=match):
        plume.concentration_ppm(10.0, 0.0, -100.0, z, **kw)


def test_the_air_may_be_given_as_numbers_in_text_as_the_wind_may():
    # "101325" passed the range check, then failed in the formula: "unsupported operand
    # type(s) for /: 'float' and 'str'"
    kw = dict(source=(0.0, 0.0, 0.0), wind_speed=4.0, wind_direction=0.0, stability=4)
    want = plume.concentration_ppm(10.0, 0.0, -100.0, 0.0, **kw, temperature=290.0,
                                   pressure=95000.0, molar_mass=16.04)
    got = plume.concentration_ppm(10.0, 0.0, -100.0, 0.0, **kw, temperature="290",
                                  pressure="95000", molar_mass="16.04")
    assert got == want and want > 400.0
    assert plume.concentration_ppm(10.0, 0.0, -100.0, 0.0, **(kw | {"wind_speed": "4"})) == (
        plume.concentration_ppm(10.0, 0.0, -100.0, 0.0, **kw))
    # numbers keep their own precision in the formula, as before text was read: float32
    # air gives the float32 factor, not a float64 one
    t, p = np.float32(290.1), np.float32(95123.4)
    want = np.asarray(1.0) * (plume.GAS_CONSTANT * t / p / 44.01 * 1e6)
    got = plume.gm3_to_ppm(1.0, temperature=t, pressure=p)
    assert got.tobytes() == want.tobytes() and got.dtype == want.dtype


def test_the_air_ranges_are_the_scenarios():
    # the plume's own check and the scenario's keys take the same air
    from fluxpilot.config import scenario_from_mapping
    from fluxpilot.config.scenario import AIR_PRESSURE_PA, AIR_TEMPERATURE_K
    from fluxpilot.errors import ScenarioError

    kw = dict(source=(0.0, 0.0, 0.0), wind_speed=4.0, wind_direction=0.0, stability=4)
    for t, p, out in zip(AIR_TEMPERATURE_K, AIR_PRESSURE_PA, (0.99, 1.01)):
        scenario_from_mapping({"weather": {"temperature_k": t, "pressure_pa": p}})
        plume.concentration_ppm(10.0, 0.0, -100.0, 0.0, temperature=t, pressure=p, **kw)
        for key, air in (("temperature", dict(temperature=t * out)),
                         ("pressure", dict(pressure=p * out))):
            with pytest.raises(ScenarioError, match=f"weather.{key}"):
                scenario_from_mapping({"weather": {f"{key}_{'k' if key[0] == 't' else 'pa'}":
                                                   air[key]}})
            with pytest.raises(ValueError, match=f"`{key}` must be the air's"):
                plume.concentration_ppm(10.0, 0.0, -100.0, 0.0, **air, **kw)


def test_sensing_refuses_what_it_would_turn_into_wrong_readings():
    # a (flights, 1) footprint against (flights,) fluxes had broadcast to (flights, flights)
    # mismatched pairs; negative footprints, NaN fluxes and noise had passed
    from fluxpilot.model.sensing import observe, raw_readings

    g = np.random.default_rng(0)
    kw = dict(background_ppm=400.0, sd_ppm=1.0, rng=g)
    with pytest.raises(ValueError, match=r"`true_flux` must be shaped like `footprint` \(3, 1\)"):
        observe(np.full(3, 250.0), np.full((3, 1), 0.1), **kw)
    assert observe(250.0, np.full(3, 0.1), **kw).shape == (3,)      # one flux for all
    for flux, k, key in ((250.0, -0.1, "footprint"), (np.nan, 0.1, "true_flux"),
                         (-1.0, 0.1, "true_flux")):
        with pytest.raises(ValueError, match=f"`{key}` must be finite and >= 0"):
            observe(flux, k, **kw)
    with pytest.raises(ValueError, match="`sd_ppm` must be finite and >= 0, got nan"):
        observe(250.0, 0.1, background_ppm=400.0, sd_ppm=np.nan, rng=g)
    rw = dict(background_ppm=400.0, noise_sd_ppm=1.0, rng=g)
    assert raw_readings(250.0, [0.1, 0.2], samples=3, **rw).shape == (2, 3)
    for args, err, match in (
            ((250.0, 0.1), ValueError, r"`footprint` must be shaped \(locations,\)"),
            (([250.0], [0.1]), ValueError, "`true_flux` must be one number"),
            ((250.0, [-0.1]), ValueError, "`footprint` must be finite and >= 0")):
        with pytest.raises(err, match=match):
            raw_readings(*args, samples=3, **rw)
    with pytest.raises(ValueError, match="`samples` must be an integer >= 1, got 2.9"):
        raw_readings(250.0, [0.1], samples=2.9, **rw)      # had given 2 readings
    with pytest.raises(TypeError, match="`rng` must be a numpy.random.Generator"):
        raw_readings(250.0, [0.1], samples=3, background_ppm=400.0, noise_sd_ppm=1.0,
                     rng=np.random.RandomState(0))


def test_other_scenario_footprint_moves_with_the_wind():
    s = Scenario(weather=Weather(wind_direction_deg=270.0, stability="D"))
    k = build_footprint(s).of(0)
    i, j = np.unravel_index(k.argmax(), k.shape)
    assert j == 8 and i > 1   # west wind: plume along +x in the source's row


def test_a_plume_beyond_floating_point_is_inf_not_background():
    # stability F, 1 cm downwind at the ground: 1e300 g/s is 5e307 ppm; 1e305 g/s overflows,
    # and read as the background (400 ppm) before
    kw = dict(source=(0.0, 0.0, 0.0), wind_speed=4.0, wind_direction=270.0, stability=6)
    c = plume.concentration_ppm(np.array([1e300, 1e305]), 0.01, 0.0, 0.0, **kw)
    assert 1e307 < c[0] < np.inf and c[1] == np.inf
    for q in (np.inf, np.nan, -1.0):
        with pytest.raises(ValueError, match="emission_g_s"):
            plume.concentration_ppm(q, 100.0, 0.0, 0.0, **kw)
