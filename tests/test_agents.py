"""Policies: the protocol, the DP planner against brute force, the baselines' paths, closed-loop
evaluation with the same numbers as the open-loop evaluation of fluxpilot 0.1."""

import itertools
import re

import numpy as np
import pytest

from fluxpilot.agents import POLICIES, Policy, get_policy
from fluxpilot.agents.baselines import PathPolicy
from fluxpilot.agents.planners import (grid_survey_cells, plan_information_path,
                                       shortest_path_to)
from fluxpilot.config.scenario import PAPER
from fluxpilot.env.dynamics import SamplingDynamics
from fluxpilot.errors import FluxpilotError
from fluxpilot.experiments.evaluation import evaluate, rollout
from fluxpilot.experiments.policies import resolve_policy
from fluxpilot.model.footprint import build_footprint
from fluxpilot.model.grid import DX, DY, available_actions

K = build_footprint(PAPER)
DYN = SamplingDynamics(PAPER, reward=None, footprint=K)
LEGACY_RUN = "tests/data/run-v0.1.0-kl"   # written by fluxpilot 0.1.0 (run.json format 1)


def _path(name, start):
    return rollout(get_policy(name, PAPER, K), DYN, start, flux=250.0,
                   rng=np.random.default_rng(0))


def _all_paths(nx, ny, start, T):
    """Every one-cell-move path of T observations from start (brute force)."""
    paths = [[tuple(start)]]
    for _ in range(T - 1):
        grown = []
        for p in paths:
            x, y = p[-1]
            avail = available_actions(x, y, nx, ny)
            for a in range(5):
                if avail[a]:
                    grown.append(p + [(x + int(DX[a]), y + int(DY[a]))])
        paths = grown
    return paths


def _value(w, path):
    return sum(w[c] for c in path)


@pytest.mark.parametrize("seed", range(5))
def test_dp_matches_brute_force_on_random_footprints(seed):
    rng = np.random.default_rng(seed)
    w = rng.uniform(0, 1, size=(3, 4))
    start = (int(rng.integers(3)), int(rng.integers(4)))
    best = max(_value(w, p) for p in _all_paths(3, 4, start, 6))
    path = plan_information_path(w, start, 6)
    assert path[0] == start and len(path) == 6
    assert all(abs(a[0] - b[0]) + abs(a[1] - b[1]) <= 1 for a, b in itertools.pairwise(path))
    assert _value(w, path) == pytest.approx(best, rel=1e-12)


def test_dp_known_answers():
    # one bright cell: go there by a shortest path and stay
    w = np.zeros((5, 5))
    w[4, 4] = 1.0
    path = plan_information_path(w, (0, 0), 10)
    assert path[8:] == [(4, 4), (4, 4)] and path.count((4, 4)) == 2
    # a bright cell out of reach is ignored for a reachable dimmer one
    w = np.zeros((1, 9))
    w[0, 8], w[0, 1] = 10.0, 1.0
    assert plan_information_path(w, (0, 0), 4) == [(0, 0), (0, 1), (0, 1), (0, 1)]
    # two cells worth staying at: the DP weighs the walk between them
    w = np.zeros((1, 5))
    w[0, 0], w[0, 4] = 1.0, 1.5
    assert plan_information_path(w, (0, 0), 6) == [(0, 0)] * 6          # 6 x 1 > 1 + 1 x 1.5
    assert plan_information_path(w, (0, 0), 12).count((0, 4)) == 8       # 1 + 8 x 1.5 > 12 x 1
    # ties go to the lowest action index (+x before +y before hover)
    assert plan_information_path(np.ones((2, 2)), (0, 0), 2) == [(0, 0), (1, 0)]


def test_every_registered_policy_implements_the_protocol():
    assert set(POLICIES) >= {"grid", "tomax", "random", "optimal", "infotaxis"}
    built = set()
    for name in POLICIES:
        try:
            p = get_policy(name, PAPER, K)
        except FluxpilotError as exc:       # a survey's planner: it says what to use instead
            assert "optimal" in str(exc)
            continue
        built.add(name)
        assert isinstance(p, Policy) and p.name == name
        starts = np.array([[0, 9], [9, 0], [0, 0]])
        first = p.reset(starts)
        assert first.shape == (3, 2)
        st = DYN.reset(3, np.random.default_rng(1), start=first, flux=250.0)
        a = p.act(DYN.observation(st), DYN.action_mask(st), np.random.default_rng(2))
        assert a.shape == (3,) and np.issubdtype(a.dtype, np.integer)
    assert built == {"grid", "tomax", "random", "optimal"}


def test_closed_loop_optimal_follows_the_dp_path():
    for name, moves in (("upwind", 4), ("crosswind", 9), ("downwind", 14)):
        start = PAPER.starts[name]
        path = _path("optimal", start)
        w = K.of(0) ** 2 / PAPER.sensor.observation_sd_ppm ** 2
        assert path == plan_information_path(w, start, 16)
        assert path[moves] == (2, 7) and path[moves:] == [(2, 7)] * (16 - moves)


def test_tomax_follows_the_plume_then_hovers():
    k = K.of(0)
    for name, moves in (("upwind", 4), ("crosswind", 9), ("downwind", 14)):
        path = _path("tomax", PAPER.starts[name])
        assert path[moves:] == [(2, 7)] * (16 - moves)          # a shortest path, then hover
        for a, b in itertools.pairwise(path[:moves + 1]):
            x, y = a
            options = [(x + (1 if 2 > x else -1), y)] if x != 2 else []
            options += [(x, y + (1 if 7 > y else -1))] if y != 7 else []
            assert b == max(options, key=lambda c: k[c])        # the brighter shortening move
    # from downwind it flies through the plume, not along the grid's south edge
    down = _path("tomax", PAPER.starts["downwind"])
    assert down != shortest_path_to((9, 0), (2, 7), 16)
    assert sum(k[c] for c in down) > sum(k[c] for c in shortest_path_to((9, 0), (2, 7), 16))


def test_grid_survey_is_spread_over_the_domain():
    cells = grid_survey_cells(10, 10, 16)
    assert len(set(cells)) == 16
    assert {c[0] for c in cells} == {1, 3, 6, 8} == {c[1] for c in cells}
    assert cells[:4] == [(1, 1), (3, 1), (6, 1), (8, 1)] and cells[4] == (8, 3)
    assert _path("grid", (0, 9)) == _path("grid", (9, 0)) == cells    # the start is ignored
    assert len(grid_survey_cells(7, 12, 9)) == 9


def test_random_walks_only_take_available_moves():
    p = get_policy("random", PAPER, K)
    assert not p.deterministic
    rng = np.random.default_rng(0)
    st = DYN.reset(3000, rng, start=(0, 0), flux=250.0)
    cells = [np.stack([st.x, st.y], 1)]
    for _ in range(15):
        DYN.step(st, p.act(DYN.observation(st), DYN.action_mask(st), rng), rng)
        cells.append(np.stack([st.x, st.y], 1))
    walks = np.stack(cells, 1)
    assert np.all(np.abs(np.diff(walks, axis=1)).sum(axis=2) <= 1)
    assert walks.min() >= 0 and walks.max() <= 9
    # uniform over the 3 available actions at the corner (0, 0): +x, +y, hover
    first = walks[:, 1] - walks[:, 0]
    counts = [np.sum((first == d).all(axis=1)) for d in ([1, 0], [0, 1], [0, 0])]
    assert sum(counts) == 3000 and min(counts) > 880


def test_unknown_policy_lists_the_names():
    with pytest.raises(FluxpilotError, match="grid, tomax, random, optimal"):
        get_policy("zigzag", PAPER, K)
    with pytest.raises(FluxpilotError, match="path:FILE"):
        resolve_policy("zigzag")


def test_path_policy_checks_the_grid_and_the_budget():
    with pytest.raises(FluxpilotError, match="leaves the grid"):
        PathPolicy([(0, 9), (0, 10)] + [(0, 9)] * 14, PAPER)
    with pytest.raises(FluxpilotError, match="16"):
        PathPolicy([(0, 9)] * 15, PAPER)
    p = PathPolicy([(0, 9), (5, 5)] + [(5, 5)] * 14, PAPER)
    assert p.transits == 1 and _flown(p, (3, 3)) == [(0, 9), (5, 5)] + [(5, 5)] * 14


def _flown(policy, start):
    return rollout(policy, DYN, start, flux=250.0, rng=np.random.default_rng(0))


# Evaluations of fluxpilot 0.1.0 (open loop: the path first, then observe_at), 300 flights,
# seed 5. Closed loop consumes the random streams the same way for deterministic policies, so
# the CRPS must agree to the last digit; the random walk draws its moves between the
# observations instead of before them, so it agrees within 2 combined standard errors.
V010 = {
    ("grid", "upwind"): 19.66280892781677, ("grid", "downwind"): 19.66280892781677,
    ("optimal", "upwind"): 1.7503045626713913, ("optimal", "downwind"): 3.9865467993720345,
    ("optimal", "crosswind"): 2.2712982012149343,
    (LEGACY_RUN, "upwind"): 2.548217558634414, (LEGACY_RUN, "downwind"): 72.43214777928713,
    (LEGACY_RUN, "crosswind"): 53.32426067734225,
    # the 0.1.0 tomax path (x first along the grid's edge), flown as a user's path
    ("path:9,0;8,0;7,0;6,0;5,0;4,0;3,0;2,0;2,1;2,2;2,3;2,4;2,5;2,6;2,7;2,7", "downwind"):
        4.32990002677812,
}
V010_RANDOM = {"upwind": (58.20930794172171, 2.153956447350962),
               "crosswind": (79.92783136589469, 1.0034292941511576)}


@pytest.mark.parametrize("spec, start", list(V010))
def test_closed_loop_gives_the_numbers_of_the_open_loop_release(spec, start):
    r = resolve_policy(spec, None)
    dyn = SamplingDynamics(r.scenario, reward=None, footprint=r.footprint)
    res = evaluate(r.policy, dyn, r.scenario.starts[start], flights=300,
                   rng=np.random.default_rng(5))
    # to the last ulps: numpy's and numba's vectorised sums differ in the last bit between
    # CPUs (an AMD EPYC without AVX-512 gave 53.32426067734226 for the release's ...225)
    assert float(res.final_crps.mean()) == pytest.approx(V010[(spec, start)], rel=1e-14, abs=0)
    assert res.path is not None and len(res.path) == 16


@pytest.mark.parametrize("start", list(V010_RANDOM))
def test_closed_loop_random_walk_agrees_within_two_standard_errors(start):
    res = evaluate(get_policy("random", PAPER, K), DYN, PAPER.starts[start], flights=300,
                   rng=np.random.default_rng(5))
    old, old_sem = V010_RANDOM[start]
    c = res.crps_summary
    assert abs(c["mean"] - old) <= 2 * np.hypot(c["sem"], old_sem)
    assert res.path is None


def test_the_policy_registry_checks_names_factories_and_what_they_build():
    from fluxpilot.agents.base import POLICIES, get_policy, register_policy
    from fluxpilot.model.footprint import build_footprint

    for bad in ("", "has space", 7):
        with pytest.raises(ValueError, match="policy name"):
            register_policy(bad, "x")
    with pytest.raises(TypeError, match="register a factory"):
        register_policy("test-int", "x")(42)
    register_policy("test-none", "x")(lambda scenario, footprint: None)
    try:
        with pytest.raises(TypeError, match="its factory returned NoneType, not a Policy"):
            get_policy("test-none", PAPER, build_footprint(PAPER))
        # a notebook cell run again: refused unless replace=True; fluxpilot's own never
        with pytest.raises(ValueError, match="already registered: pass replace=True"):
            register_policy("test-none", "x")(lambda scenario, footprint: None)
        register_policy("test-none", "y", replace=True)(lambda scenario, footprint: None)
        assert POLICIES["test-none"].description == "y"
        with pytest.raises(ValueError, match="one of fluxpilot's own"):
            register_policy("tomax", "x", replace=True)(lambda scenario, footprint: None)
        # the trainable agents' names: a policy "qlearning" had been flown by evaluate and
        # hidden by the sweep's agent of that name (which trained Q-learning)
        from fluxpilot.agents.base import RESERVED_NAMES
        from fluxpilot.agents.clairvoyant import CLAIRVOYANT
        from fluxpilot.experiments.sweep import AGENTS

        assert set(AGENTS) | {CLAIRVOYANT} == set(RESERVED_NAMES)
        for name in RESERVED_NAMES:
            with pytest.raises(ValueError, match=f"policy name '{name}' is taken"):
                register_policy(name, "x", replace=True)
            assert name not in POLICIES
        # a name of the user's wrapping fluxpilot's factory is the user's to replace
        for _ in range(2):
            register_policy("test-grid", "alias", replace=True)(POLICIES["grid"].build)
        # a trained agent's label: a sweep's table and plot had merged the two policies
        for name in ("rl-crps", "ppo-kl", "dqn-x"):
            with pytest.raises(ValueError, match="begins as a trained agent's label"):
                register_policy(name, "x")
        # a factory of one argument, or one returning the class: tracebacks from the insides
        with pytest.raises(TypeError, match="does not take .scenario, footprint."):
            register_policy("test-one", "x")(lambda scenario: None)
        assert "test-one" not in POLICIES
        from fluxpilot.agents.base import BasePolicy

        class Hover(BasePolicy):
            name, deterministic = "test-class", True

            def act(self, observation, action_mask, rng):
                return np.full(len(action_mask), 4)

        register_policy("test-class", "x")(lambda scenario, footprint: Hover)
        with pytest.raises(TypeError, match="its factory returned the class Hover, not an "
                           "instance of it"):
            get_policy("test-class", PAPER, build_footprint(PAPER))
    finally:
        POLICIES.pop("test-none")
        POLICIES.pop("test-grid", None)
        POLICIES.pop("test-class", None)


def test_a_policy_or_reward_cannot_change_the_flights_state_it_is_shown():
    # a policy's `x = obs.x; x += 2` (a missing copy) had moved the drones onto the hotspot
    # (a CRPS of 1.6 for a hover's 85), a reward's in-place centring the belief itself
    from fluxpilot.agents.base import BasePolicy
    from fluxpilot.env.dynamics import SamplingDynamics
    from fluxpilot.env.rewards import REWARDS, register_reward
    from fluxpilot.experiments.evaluation import evaluate
    from fluxpilot.model.footprint import build_footprint

    class Jumps(BasePolicy):
        name, deterministic = "test-jumps", True

        def act(self, observation, action_mask, rng):
            x = observation.x
            x += 2
            return np.full(len(action_mask), 4)

    k = build_footprint(PAPER)
    with pytest.raises(ValueError, match="read-only"):
        evaluate(Jumps(), SamplingDynamics(PAPER, reward=None, footprint=k), (0, 7),
                 flights=5, rng=np.random.default_rng(0))

    def centres(b):
        z = b.log_flux
        z -= b.mean[:, None]
        return -b.sd

    register_reward("test-centres", "x", needs_truth=False)(centres)
    try:
        dyn = SamplingDynamics(PAPER, reward="test-centres", footprint=k)
        state = dyn.reset(4, np.random.default_rng(0), start=(0, 7))
        with pytest.raises(ValueError, match="read-only"):
            dyn.step(state, np.full(4, 4), np.random.default_rng(1))
    finally:
        REWARDS.pop("test-centres")
    # a reward of the right shape and the wrong number type is told the type
    from fluxpilot.errors import ContractError

    register_reward("test-bool", "x", needs_truth=False)(lambda b: b.sd > 0)
    try:
        dyn = SamplingDynamics(PAPER, reward="test-bool", footprint=k)
        state = dyn.reset(4, np.random.default_rng(0), start=(0, 7))
        with pytest.raises(ContractError, match=r"an array of real numbers \(floats or "
                           r"integers\) shaped \(4,\)"):
            dyn.step(state, np.full(4, 4), np.random.default_rng(1))
    finally:
        REWARDS.pop("test-bool")


def test_a_policy_whose_reset_returns_no_cells_is_named_not_flown_from_the_edge(capsys):
    # the README had listed `reset(starts, mask)` without saying it returns the first cells:
    # such a policy's flights began at cells drawn over the grid's edge in `evaluate` from
    # Python, and `main` raised numpy's IndexError
    from fluxpilot.agents.base import POLICIES, BasePolicy, register_policy
    from fluxpilot.cli.main import main
    from fluxpilot.errors import FluxpilotError
    from fluxpilot.experiments.evaluation import evaluate
    from fluxpilot.env.dynamics import SamplingDynamics

    class Hover(BasePolicy):
        name = "test-hover"

        def __init__(self, returns):
            self.returns = returns

        def reset(self, starts, mask=None):
            return self.returns(starts)

        def act(self, observation, action_mask, rng):
            return np.full(action_mask.shape[0], 4, dtype=np.int64)

    dyn = SamplingDynamics(PAPER)
    for returns, words in ((lambda s: None, "None"),
                           (lambda s: s[:, :1], "int64 shaped (1, 1)"),
                           (lambda s: s + 0.5, "float64 shaped (1, 2)")):
        with pytest.raises(FluxpilotError, match=re.escape(f"'test-hover': reset(starts) "
                                                            f"returned {words}")):
            evaluate(Hover(returns), dyn, (0, 9), flights=1, rng=np.random.default_rng(0))
    res = evaluate(Hover(lambda s: s * 1.0), dyn, (0, 9), flights=3,
                   rng=np.random.default_rng(0))
    assert res.path[0] == (0, 9)               # integral floats are cells
    # a first cell off the grid names the policy (it had been the dynamics' bare "start
    # cells must lie in the 10 x 10 grid", of a start that was on it)
    with pytest.raises(FluxpilotError, match=re.escape("'test-hover': reset(starts) returned "
                                                       "the cell (-1, 9) for the flight "
                                                       "starting at (0, 9), off the 10 x 10")):
        evaluate(Hover(lambda s: s - [1, 0]), dyn, (0, 9), flights=2,
                 rng=np.random.default_rng(0))

    register_policy("test-hover", "x")(lambda scenario, footprint: Hover(lambda s: None))
    try:
        capsys.readouterr()
        assert main(["evaluate", "test-hover", "--start", "upwind", "--flights", "10"]) == 2
        err = capsys.readouterr().err
        assert len(err.strip().splitlines()) == 1 and "returned None" in err, err
    finally:
        POLICIES.pop("test-hover")

    class StartsOnly(Hover):            # a reset without the optional mask
        def reset(self, starts):
            return np.asarray(starts, dtype=np.int64)

    register_policy("test-starts-only", "x")(lambda scenario, footprint: StartsOnly(None))
    try:
        assert main(["evaluate", "test-starts-only", "--start", "upwind", "--flights", "10",
                     "--json"]) == 0
    finally:
        POLICIES.pop("test-starts-only")


def test_toward_a_map_broadcast_to_every_flight_copies_no_flights_by_cells_array():
    # tomax in the paper's world broadcasts its one footprint to every flight; the argmax
    # had reshaped the view into a (flights, cells) copy (37 GiB at 5,000 flights over
    # 1000 x 1000 cells: a MemoryError traceback from evaluate)
    import tracemalloc

    from fluxpilot.agents.baselines import toward

    rng = np.random.default_rng(3)
    one = rng.random((300, 200))
    F = 2000
    x, y = rng.integers(0, 300, F), rng.integers(0, 200, F)
    view = np.broadcast_to(one, (F,) + one.shape)
    tracemalloc.start()
    got = toward(view, x, y)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert peak < 0.01 * F * one.size * 8
    np.testing.assert_array_equal(got, toward(np.ascontiguousarray(view), x, y))


def test_a_table_policy_flown_outside_its_world_is_refused():
    # from Python a Q-table of the paper world flown on a 20 x 20 grid, or 30 observations,
    # read past its table in a compiled kernel: paths that changed from run to run, then a
    # segfault; the planners clipped the cells into their 10 x 10 tables
    from fluxpilot.agents.qlearning import QTablePolicy, greedy_path, new_q_table
    from fluxpilot.config.scenario import Flight, Grid

    q = new_q_table(10, 10, 16)
    k = build_footprint(PAPER)
    rng = np.random.default_rng(0)
    big = SamplingDynamics(PAPER.replace(grid=Grid(nx=20, ny=20)), None)
    longer = SamplingDynamics(PAPER.replace(flight=Flight(observations=30)), None)
    for policy, dyn, start, said in [
            (QTablePolicy(q), big, (15, 15), r"the Q-table was built for a 10 x 10 grid of "
                                              r"16 observations, and a flight is at cell "
                                              r"\(15, 15\) at step 0"),
            (QTablePolicy(q), longer, (0, 9), r"at step 16"),
            (get_policy("optimal", PAPER, k), big, (0, 19), r"optimal was built for a 10 x 10"),
            (get_policy("tomax", PAPER, k), big, (15, 15), r"tomax was built for a 10 x 10 grid,")]:
        with pytest.raises(ValueError, match=said):
            evaluate(policy, dyn, start, flights=4, rng=rng)
    with pytest.raises(ValueError, match=r"cell \(100000, 0\)"):
        greedy_path(q, (100000, 0))
    with pytest.raises(ValueError, match=r"cell \(-1, 0\)"):
        greedy_path(q, (-1, 0))
    # inside its world nothing changes
    assert len(greedy_path(q, (0, 9))[0]) == 16
    assert evaluate(QTablePolicy(q), SamplingDynamics(PAPER, None), (0, 9), flights=4,
                    rng=rng).final_crps.shape == (4,)


def test_planners_on_several_sources_name_the_source_count():
    # optimal had said the (steady) weather varies, and the infotaxis planners suggested
    # tomax, grid or a path, each of which is refused for the source count too
    from dataclasses import replace

    two = PAPER.replace(name="two", source=replace(PAPER.source, cells=((1, 8), (5, 5))))
    for name in ("optimal", "infotaxis", "infotaxis-hop"):
        with pytest.raises(FluxpilotError, match=r"source.cells = \[\[1, 8\], \[5, 5\]\] \(2 "
                                                  r"known sources\).*take one source"):
            get_policy(name, two, None)


def test_a_policy_or_reward_that_breaks_its_contract_is_one_line_and_fails_the_run(
        tmp_path, capsys, monkeypatch):
    # a reward shaped (n, 1), an act() returning None or floats: tracebacks through the
    # command line, and the training's run.json left "running" (then "continue it with
    # --resume", which cannot work)
    import json

    from fluxpilot.agents.base import POLICIES, BasePolicy, register_policy
    from fluxpilot.cli.main import main
    from fluxpilot.env.rewards import REWARDS, register_reward

    class Returns(BasePolicy):
        def __init__(self, name, value):
            self.name, self.value = name, value

        def act(self, observation, action_mask, rng):
            return self.value if self.value is None else np.full(len(action_mask), self.value)

    register_reward("test-2d", "x", needs_truth=True)(lambda b: np.zeros((len(b.mean), 1)))
    for name, value in (("test-none", None), ("test-float", 4.0)):
        register_policy(name, "x")(lambda s, k, n=name, v=value: Returns(n, v))
    monkeypatch.chdir(tmp_path)
    try:
        assert main(["train", "--reward", "test-2d", "--episodes", "600", "--batch", "300",
                     "--out", "r", "--quiet"]) == 2
        assert "reward 'test-2d' returned an array of float64 shaped (300, 1)" in \
            capsys.readouterr().err
        assert json.loads((tmp_path / "r" / "run.json").read_text())["status"] == "failed"
        for name, got in (("test-none", "None"), ("test-float", "float64 (5,)")):
            assert main(["evaluate", name, "--start", "upwind", "--flights", "5"]) == 2
            err = capsys.readouterr().err
            assert (f"policy '{name}': its act() before observation 1: `actions` must be "
                    f"integers shaped (5,), got {got}") in err and err.count("\n") == 1
    finally:
        REWARDS.pop("test-2d")
        POLICIES.pop("test-none")
        POLICIES.pop("test-float")


def test_a_policy_named_like_a_run_folder_here_is_refused_as_ambiguous(tmp_path, monkeypatch):
    # `fluxpilot train --out grid` then `evaluate grid` flew the built-in grid path
    from fluxpilot.errors import FluxpilotError
    from fluxpilot.experiments.policies import resolve_policy

    monkeypatch.chdir(tmp_path)
    (tmp_path / "grid").mkdir()
    assert resolve_policy("grid").policy.name == "grid"       # a folder, not a run: fine
    (tmp_path / "grid" / "run.json").write_text("{}")
    with pytest.raises(FluxpilotError, match="names both the policy grid and the run folder "
                                             "grid/ here: write ./grid"):
        resolve_policy("grid")


def test_a_move_the_mask_forbids_is_refused_naming_the_policy():
    # the dynamics fly a forbidden move as a hover (Gymnasium's random actions): evaluate had
    # scored an always -x policy from (0, 0) as a hovering one (CRPS 83.7), without a word
    from fluxpilot.agents.base import BasePolicy
    from fluxpilot.env.dynamics import SamplingDynamics
    from fluxpilot.errors import ContractError
    from fluxpilot.experiments.evaluation import evaluate

    class West(BasePolicy):
        name = "test-west"

        def act(self, observation, action_mask, rng):
            action_mask[:] = True           # its own copy: the check reads the dynamics'
            return np.ones(action_mask.shape[0], dtype=np.int64)

    dyn = SamplingDynamics(PAPER, None)
    with pytest.raises(ContractError, match=re.escape(
            "policy 'test-west': its act() before observation 1: flight 0 chose -x, which its "
            "action mask forbids")):
        evaluate(West(), dyn, (0, 0), flights=3, rng=np.random.default_rng(0))
    # from the east edge -x is a move: it flies to x = 0, then is refused there
    with pytest.raises(ContractError, match="before observation 10: flight 0 chose -x"):
        evaluate(West(), dyn, (9, 0), flights=3, rng=np.random.default_rng(0))


def test_a_batch_with_a_single_forbidden_move_is_refused_naming_that_flight():
    # one flight's forbidden move is as much a fault as several: a check that waited for two
    # had let the lone one be flown (and scored) as a hover
    from fluxpilot.agents.base import refuse_forbidden
    from fluxpilot.errors import ContractError

    mask = np.stack([available_actions(x, 0, 10, 10) for x in (0, 5, 5)])
    assert not mask[0, 1] and mask[1:, 1].all()           # -x is forbidden at x = 0 only
    with pytest.raises(ContractError, match=re.escape("flight 0 chose -x, which its action "
                                                      "mask forbids")):
        refuse_forbidden(np.array([1, 1, 1]), mask)
    refuse_forbidden(np.array([0, 1, 1]), mask)           # all legal: nothing said


def test_builtin_is_fluxpilots_package_not_a_name_that_starts_like_it():
    # a plug-in package "fluxpilot_contrib" is not fluxpilot's code: a prefix test had taken
    # its policies for built-ins, left out of what a sweep's cell id must cover
    from fluxpilot.agents.base import PolicyEntry

    def entry(module):
        def f(scenario, footprint):
            return None
        f.__module__ = module
        return PolicyEntry("test-x", "x", f)

    assert not entry("fluxpilot_contrib").builtin
    assert not entry("fluxpilotx.agents").builtin
    assert entry("fluxpilot.agents.x").builtin and entry("fluxpilot").builtin
    assert POLICIES["grid"].builtin


def test_a_path_of_fractional_or_misshapen_cells_is_refused_not_cut_or_repaired():
    # a cast had cut 2.7 to 2, a reshape paired an (8, 4) array's columns across rows
    with pytest.raises(FluxpilotError, match="must be integer cell indices"):
        PathPolicy(np.column_stack([np.full(16, 2.7), np.full(16, 7.0)]), PAPER)
    with pytest.raises(FluxpilotError, match=r"shaped \(observations, 2\).*got shape \(8, 4\)"):
        PathPolicy(np.zeros((8, 4), dtype=int), PAPER)
    with pytest.raises(FluxpilotError, match=r"cell \(1e\+20, 0\), leaves the grid"):
        PathPolicy([(1e20, 0)] * 16, PAPER)
    whole = PathPolicy(np.column_stack([np.full(16, 2.0), np.full(16, 7.0)]), PAPER)
    assert whole.cells.dtype == np.int64 and whole.cells[0].tolist() == [2, 7]


def test_tomax_without_a_footprint_builds_the_paper_worlds_as_optimal_does():
    # it had built, then failed on its first act with 'NoneType' has no attribute 'shape'
    from fluxpilot.model.footprint import build_footprint

    dyn = SamplingDynamics(PAPER, reward="crps")
    state = dyn.reset(3, np.random.default_rng(0), start=(0, 9), flux=250.0)
    mask = available_actions(state.x, state.y, PAPER.grid.nx, PAPER.grid.ny)
    own = get_policy("tomax", PAPER, None).act(dyn.observation(state), mask, None)
    given = get_policy("tomax", PAPER, build_footprint(PAPER)).act(dyn.observation(state), mask,
                                                                  None)
    assert np.array_equal(own, given)


@pytest.mark.parametrize("world", ["paper", "survey"])
def test_every_array_a_policy_or_reward_is_shown_is_read_only(world):
    # the views had covered the arrays a first test wrote to; a reward's `b.mean -= 1` moved
    # the flights' belief (off by a factor of e), `b.info -= 1` set the exact posterior's
    # information, a policy's `obs.candidates += 1` shifted the dynamics' candidate cells
    from dataclasses import fields

    from fluxpilot.agents.base import BasePolicy
    from fluxpilot.config.scenario import SURVEY
    from fluxpilot.env.rewards import REWARDS, register_reward

    s = PAPER if world == "paper" else SURVEY
    seen = {}

    class Looks(BasePolicy):
        name = "test-looks"

        def act(self, observation, action_mask, rng):
            seen["observation"] = observation
            return np.full(len(action_mask), 4)

    def looks(b):
        seen["belief"] = b
        return -np.asarray(b.sd)

    register_reward("test-looks", "x", needs_truth=False,
                    needs="ensemble" if world == "paper" else "posterior")(looks)
    try:
        dyn = SamplingDynamics(s, reward="test-looks")
        rng = np.random.default_rng(0)
        state = dyn.reset(3, rng, start=(0, 0))
        policy = Looks()
        dyn.step(state, policy.act(dyn.observation(state), dyn.action_mask(state), rng), rng)
    finally:
        REWARDS.pop("test-looks")
    for what in ("observation", "belief"):
        shown = {f.name: getattr(seen[what], f.name) for f in fields(seen[what])}
        arrays = {k: v for k, v in shown.items() if isinstance(v, np.ndarray)}
        assert len(arrays) >= 6, sorted(arrays)
        writeable = sorted(k for k, v in arrays.items() if v.flags.writeable)
        assert not writeable, f"{what}: {writeable} can be written to"
    assert world == "paper" or isinstance(seen["observation"].candidates, np.ndarray)
