"""Closed-loop evaluation of a policy: many flights with a known true flux, scored by CRPS.

Every flight is flown through the one way into the dynamics: the policy sees each flight's
:class:`~fluxpilot.env.dynamics.Observation`, acts, and
:meth:`~fluxpilot.env.dynamics.SamplingDynamics.step` moves, observes and assimilates
(Stable-Baselines3's ``evaluate_policy`` pattern, batched). All flights of a batch step
together, each with its own prior draw and observation noise, exactly as in training.
"""

from __future__ import annotations

import copy
from collections import Counter
from dataclasses import dataclass, field, replace

import numpy as np

from fluxpilot.agents.base import Policy, first_cells, refuse_forbidden
from fluxpilot.config.scenario import Scenario
from fluxpilot.env.dynamics import Flights, SamplingDynamics, start_cell
from fluxpilot.errors import ContractError, check_count
from fluxpilot.inference.esmda import MAX_STEPS, TAIL_SDS
from fluxpilot.inference.exact import crps_exact
from fluxpilot.inference.location import PRIOR_CONFLICT_SDS
from fluxpilot.inference.marginal import crps_flux
from fluxpilot.inference.scores import crps_ensemble_from_log

__all__ = ["EvaluationResult", "SimulatedFlight", "evaluate", "fly_one", "fly_paths", "rollout"]


@dataclass(frozen=True)
class EvaluationResult:
    """Scores of ``flights`` flights of one policy from one start.

    ``crps`` is in mg m^-2 s^-1; ``crps_by_step[t]`` is the mean CRPS after observation t+1.
    ``path`` is the cells of the observations when every flight flew the same path (a
    deterministic policy), else ``None``; ``commonest_path`` the path most flights flew
    (where several tie, the first met: of the earliest batch, in sorted order within it),
    by ``commonest_flights`` of them. ``restricted`` and ``capped`` are the shares of
    flights whose ES-MDA restricted its steps (the data far in the prior's tail) or used
    all its steps for an observation; ``exact_crps`` (when asked for) the CRPS of each
    flight's exact posterior, the referee of the ensemble's. ``truth_sds`` is how many prior
    sds of ln flux the true flux lies from the prior median (``None`` where the truth is
    drawn from the prior or the belief is exact).
    """

    policy: str
    start: tuple[int, int]
    start_name: str | None
    flights: int
    flux: float
    final_crps: np.ndarray            # (flights,)
    crps_by_step: np.ndarray          # (observations,)
    final_rmse: np.ndarray            # (flights,) RMSE of the final ensemble members
    final_log_mean: np.ndarray        # (flights,) normal fit of the final ln(flux) ensemble
    final_log_sd: np.ndarray
    path: list[tuple[int, int]] | None
    commonest_path: list[tuple[int, int]] | None = None
    commonest_flights: int = 0
    restricted: float = 0.0
    capped: float = 0.0
    exact_crps: np.ndarray | None = None  # (flights,)
    truth_sds: float | None = None
    step_limit: float = 0.0           # the scenario's assimilation.step_limit
    # a source at an unknown cell: the true flux's prior sds from the prior median
    location_truth_sds: float | None = None
    # truths drawn from the prior (ES-MDA's belief): each flight's prior sds from the median
    truths_sds: np.ndarray | None = None
    # the cell most flights began in: a fixed path's own first cell (grid, path:FILE fly
    # theirs whatever the start); None: the start
    start_cell: tuple[int, int] | None = None
    scenario: str = ""
    final: dict = field(default_factory=dict)      # metric -> (flights,), after the last obs
    by_step: dict = field(default_factory=dict)    # metric -> (observations,) mean over flights
    extra: dict = field(default_factory=dict)

    @property
    def crps_summary(self) -> dict[str, float]:
        return _summary(self.final_crps)

    def summary(self, metric: str) -> dict[str, float]:
        """Mean, std and sem over the flights of ``crps``, ``exact_crps`` or a final metric
        (:data:`METRICS`); std and sem 0 for one flight."""
        v = {"crps": self.final_crps, "exact_crps": self.exact_crps}.get(metric)
        return _summary(self.final[metric] if v is None else v)

    @property
    def trusted(self) -> bool:
        """Whether the ES-MDA posteriors can be taken at face value: every final CRPS is
        finite, no flight used up its steps, and their mean CRPS is within 10 % of the exact
        posteriors' when those were computed, else the truth lies within
        :data:`~fluxpilot.inference.esmda.TAIL_SDS` prior sds of the prior median (beyond,
        the linear updates may fail unseen), or, for truths drawn from the prior, none of
        them lies beyond."""
        if (self.capped > 0 or not np.isfinite(self.final_crps).all() or self._unrefereed_tail
                or self._drawn_tail):
            return False
        return bool(self.exact_crps is None
                    or self.final_crps.mean() <= 1.1 * self.exact_crps.mean())

    @property
    def _unrefereed_tail(self) -> bool:
        return (self.exact_crps is None and self.truth_sds is not None
                and abs(self.truth_sds) > TAIL_SDS)

    @property
    def _drawn_tail(self) -> int:
        """The flights whose truth, drawn from the prior, lies over
        :data:`~fluxpilot.inference.esmda.TAIL_SDS` prior sds from the median, unrefereed
        (0 where the truths are not drawn or the exact posterior referees the ensemble's),
        as a fixed truth there is not trusted: 13 flights of 1,000 had raised a mean CRPS of
        1.9 to 18.5, which was called trusted. Their CRPS cannot tell a failed update from a
        wide posterior (it is in flux units, large for a large truth either way): only the
        exact posterior can, so each such flight counts."""
        if self.truths_sds is None or self.exact_crps is not None:
            return 0
        return int(np.count_nonzero(np.abs(self.truths_sds) > TAIL_SDS))

    def warnings(self) -> list[str]:
        """Sentences on what the numbers cannot be trusted for (empty when all is well)."""
        out = []
        lost = float(np.mean(~np.isfinite(self.final_crps)))
        if lost > 0:
            out.append(f"ES-MDA's ensemble overflowed floating point in {lost:.1%} of flights "
                       "(their scores are nan or inf): the update overshoots for a truth this "
                       "far above the prior; "
                       + ("" if self.step_limit > 0 else "assimilation.step_limit = 3 in the "
                          "scenario file restricts its steps, and ")
                       + "evaluate --exact scores the exact posterior")
        if self.capped > 0:
            out.append(f"ES-MDA used all its {MAX_STEPS} steps on an observation in "
                       f"{self.capped:.1%} of flights: the truth lies too far from the prior for "
                       "the ensemble; its CRPS is not to be trusted")
        elif self.restricted > 0 and self.exact_crps is None:
            # far in the tail the plain update overshoots; nearer, the limit itself (tight,
            # or a wide prior's large ordinary steps) is what holds the steps back
            far = self.truth_sds is not None and abs(self.truth_sds) > TAIL_SDS
            why = ("the truth lies far in the prior's tail" if far else
                   f"the scenario's assimilation.step_limit = {self.step_limit:g} holds back "
                   "any step of more than that in mean ln flux"
                   + ("" if self.truth_sds is None else
                      f", here for a truth {abs(self.truth_sds):.1f} prior sds from the "
                      "prior median"))
            out.append(f"ES-MDA restricted its steps in {self.restricted:.1%} of flights "
                       f"({why}); compare with the exact posterior (evaluate --exact)")
        elif self._unrefereed_tail and lost == 0:
            side = "above" if self.truth_sds > 0 else "below"
            out.append(f"the true flux lies {abs(self.truth_sds):.1f} prior sds {side} the "
                       "prior median, where ES-MDA's linear updates can fail unnoticed "
                       "(their intervals miss the truth"
                       + ("" if side == "below" else ": an overshoot" if self.step_limit > 0
                          else ": an overshoot, which assimilation.step_limit = 3 restricts")
                       + (", too high and too narrow" if side == "below" else "") +
                       "); compare with the exact posterior (evaluate --exact)")
        if self._drawn_tail and lost == 0:
            tail = np.abs(self.truths_sds) > TAIL_SDS
            every, bulk = float(self.final_crps.mean()), float(self.final_crps[~tail].mean())
            out.append(f"{int(tail.sum())} of {tail.size} flights drew a true flux over "
                       f"{TAIL_SDS:g} prior sds from the prior median, where ES-MDA's linear "
                       "updates can fail unnoticed (the mean CRPS is "
                       f"{every:.4g} with them, {bulk:.4g} without): compare with the exact "
                       "posterior (evaluate --exact)")
        z = self.location_truth_sds
        if z is not None and abs(z) > PRIOR_CONFLICT_SDS:
            out.append(f"the true flux lies {abs(z):.1f} prior sds {'above' if z > 0 else 'below'}"
                       " the prior median: where the readings leave the location open, the "
                       "flux prior picks the cell (the candidate that explains them with a flux "
                       "nearest the prior's), and a planner may never leave its start (at 8.4 "
                       "sds, infotaxis-hop hovered there for the whole flight)")
        if self.exact_crps is not None and not self.trusted and self.capped == 0:
            out.append(f"the ensemble's mean CRPS {self.final_crps.mean():.4g} is more than 10% "
                       f"above the exact posterior's {self.exact_crps.mean():.4g}")
        return out

    def to_dict(self) -> dict:
        """The JSON form of ``fluxpilot evaluate --json``."""
        d = {"policy": self.policy, "start": list(self.start), "start_name": self.start_name,
             "start_cell": list(self.start if self.start_cell is None else self.start_cell),
             "flights": self.flights, "flux": self.flux,
             "final_crps": self.crps_summary,
             "final_rmse": float(self.final_rmse.mean()),
             "crps_by_step": [float(v) for v in self.crps_by_step],
             "path": None if self.path is None else [list(c) for c in self.path],
             "commonest_path": (None if self.commonest_path is None
                                else [list(c) for c in self.commonest_path]),
             "commonest_path_flights": self.commonest_flights,
             "assimilation": {"restricted_flights": self.restricted,
                              "capped_flights": self.capped, "truth_prior_sds": self.truth_sds,
                              "trusted": self.trusted},
             "warnings": self.warnings()}
        if self.exact_crps is not None:
            d["exact_crps"] = _summary(self.exact_crps)
        d["scenario"] = self.scenario
        for m in self.final:
            d[m] = {k: v for k, v in self.summary(m).items() if k != "std"}
        d["by_step"] = {m: [float(x) for x in v] for m, v in self.by_step.items()}
        return d


def _summary(c: np.ndarray) -> dict[str, float]:
    # scores that overflowed are said by the result's warnings: not numpy's as well
    with np.errstate(invalid="ignore", over="ignore"):
        return {"mean": float(c.mean()), "std": float(c.std(ddof=1)) if c.size > 1 else 0.0,
                "sem": float(c.std(ddof=1) / np.sqrt(c.size)) if c.size > 1 else 0.0}


def _fly(policy: Policy, dyn: SamplingDynamics, starts: np.ndarray, flux, rng,
         on_step=None, source=None) -> tuple[Flights, np.ndarray]:
    """Fly one batch closed loop; ``on_step(state)`` after every observation. Returns the
    final state and the cells of every observation, shape (flights, T, 2). The true source
    is ``source``, else the scenario's ``evaluation.source_cells``, else drawn per flight."""
    if dyn.reward is not None:
        # nothing here reads the reward, and one that draws from rng (crps-flux) would shift
        # every later flight: the same seed flies the same flights whatever the dynamics pay
        dyn = copy.copy(dyn)
        dyn.reward = None
    fixed = dyn.scenario.evaluation.source_cells
    if source is None and fixed is not None and dyn.exact_belief:
        source = fixed[0]     # every evaluation's truth, not only evaluate's
    n = len(starts)
    first = first_cells(policy, starts, (dyn.nx, dyn.ny))
    state = dyn.reset(n, rng, start=first, flux=flux, source=source)
    cells = np.empty((n, dyn.horizon, 2), dtype=np.int64)
    cells[:, 0, 0], cells[:, 0, 1] = state.x, state.y
    if on_step is not None:
        on_step(state)
    for t in range(1, dyn.horizon):
        mask = dyn.action_mask(state)
        actions = policy.act(dyn.observation(state), mask.copy(), rng)   # its own to change
        try:
            refuse_forbidden(actions, mask)
            dyn.step(state, actions, rng)
        except ContractError as exc:
            if exc.of != "actions":
                raise
            name = getattr(policy, "name", type(policy).__name__)
            raise ContractError(f"policy {name!r}: its act() before observation {t}: {exc}",
                                of="actions") from None
        cells[:, t, 0], cells[:, t, 1] = state.x, state.y
        if on_step is not None:
            on_step(state)
    return state, cells


METRICS = ("crps", "p_true_cell", "map_correct", "location_error_m", "coverage_90")
"""Scores of every flight after every observation (module notes of :func:`step_scores`)."""


def step_scores(dyn: SamplingDynamics, state: Flights, rng: np.random.Generator
                ) -> dict[str, np.ndarray]:
    """Each flight's scores of its belief now, each shape (flights,).

    ``crps`` (mg m^-2 s^-1) of the flux belief against the truth: the ensemble's (ES-MDA) or
    the exact flux marginal's (by 256 draws from it, :func:`~fluxpilot.inference.marginal.crps_flux`,
    which use ``rng``); ``p_true_cell`` the posterior probability of the true source
    cell and ``map_correct`` whether it is the most probable one; ``location_error_m`` the
    distance from the posterior-mean position (cell centres weighted by probability) to the
    true source's cell centre (m); ``coverage_90`` whether the 90 % interval of the flux
    holds the truth: for the exact posterior its CDF at the truth lies in [0.05, 0.95], for an ensemble the
    share of members below the truth lying in [0.05, 0.95]. A known source's location scores
    are 1, 1, 0.
    """
    truth = state.true_flux
    n = state.size
    post = state.posterior
    if post is None:
        crps = crps_ensemble_from_log(state.log_flux, truth)
        below = np.mean(state.log_flux < np.log(truth)[:, None], axis=1)
        cover = ((below >= 0.05) & (below <= 0.95)).astype(float)
        # an ensemble with members that are not finite in ln flux has no interval: its
        # coverage is unknown, as its CRPS is (it had counted as a miss, beside a null CRPS).
        # One finite in ln flux but past exp's range has one, wholly above the truth: a miss
        cover[~np.isfinite(state.log_flux).all(axis=1)] = np.nan
        ones = np.ones(n)
        return {"crps": crps, "p_true_cell": ones, "map_correct": ones,
                "location_error_m": np.zeros(n), "coverage_90": cover}
    p = post.p
    c = dyn.candidates
    cell = dyn.scenario.grid.cell_size_m
    centre = (c + 0.5) * cell                                        # (candidates, 2) m
    mean_pos = p @ centre                                            # (flights, 2)
    err = np.hypot(*(mean_pos - centre[state.source]).T)
    pr = dyn.scenario.prior
    kw = dict(prior_log_mean=pr.log_mean, prior_log_sd=pr.log_sd)
    crps, level = crps_flux(post, state.info, state.score, truth, rng=rng, with_cdf=True, **kw)
    return {"crps": crps,
            "p_true_cell": p[np.arange(n), state.source],
            "map_correct": (np.argmax(p, axis=1) == state.source).astype(float),
            "location_error_m": err,
            "coverage_90": np.where(np.isfinite(level),
                                    (level >= 0.05) & (level <= 0.95), np.nan)}


def evaluate(policy: Policy, dynamics: SamplingDynamics, start, *, flights: int = 5000,
             flux: float | str = 250.0, rng: np.random.Generator,
             start_name: str | None = None, batch: int = 8192, exact: bool = False,
             source=None) -> EvaluationResult:
    """Fly ``flights`` flights of ``policy`` from ``start`` with true flux ``flux``.

    Parameters
    ----------
    policy : Policy
    dynamics : SamplingDynamics
        The scenario's dynamics (its reward is neither paid nor drawn for: the numbers are
        the same whatever reward it carries).
    start : (int, int) or str
        Start cell, or a start's name (:func:`~fluxpilot.env.dynamics.start_cell`).
    start_name : str, optional
        The start's name (``upwind``), kept in the result for its tables.
    flights : int
        Number of flights (each with its own prior, noise and, in a survey, weather and
        source cell).
    flux : float or "prior"
        True flux (mg m^-2 s^-1), or ``"prior"``: drawn from the prior for every flight.
    rng : numpy.random.Generator
        One stream for the flights and their scores: in a survey world the CRPS of the
        flux marginal after every observation draws from it (:func:`step_scores`), so a
        loop of ``reset``/``step`` flies the same flights only if it calls
        :func:`step_scores` after the reset and after every step, as evaluate does.
    batch : int
        Flights stepping together (memory bound only; results do not depend on it beyond
        the random streams).
    exact : bool
        Also score every flight's exact posterior (:func:`~fluxpilot.inference.exact.crps_exact`;
        a known source only: for an unknown one the exact posterior is the belief).
    source : (int, int), optional
        The true source cell of an unknown-location scenario (default: the scenario's
        ``evaluation.source_cells``, else drawn per flight).

    Raises
    ------
    ValueError
        ``flights`` or ``batch`` is not an integer >= 1, ``start`` no cell of the grid or
        start's name, ``flux`` neither a number nor ``"prior"``.
    """
    for name, n in (("flights", flights), ("batch", batch)):
        check_count(n, name)
    flux = _flux_arg(flux)
    T = dynamics.horizon
    start = start_cell(dynamics.scenario, start)
    sums = {m: np.zeros(T) for m in METRICS}
    finals = {m: [] for m in METRICS}
    rmse, lm, ls, steps, exact_c, drawn = [], [], [], [], [], []
    flown = Counter()                  # each path (observations x 2 cells, flattened): flights
    step = [0]
    last = {}

    def score(state):
        s = step_scores(dynamics, state, rng)
        for m in METRICS:
            sums[m][step[0]] += s[m].sum()
        step[0] += 1
        last.update(s)

    prior = dynamics.scenario.prior
    done = 0
    while done < flights:
        n = min(batch, flights - done)
        step[0] = 0
        if flux == "prior":
            z = rng.standard_normal(n)
            drawn.append(z)
            truth = np.exp(prior.log_mean + prior.log_sd * z)
        else:
            truth = flux
        state, cells = _fly(policy, dynamics, np.tile(start, (n, 1)), truth, rng, score,
                            source)
        for m in METRICS:
            finals[m].append(last[m])
        if state.posterior is None:
            with np.errstate(over="ignore", invalid="ignore"):   # an ensemble that overflowed
                rmse.append(np.sqrt(np.mean((np.exp(state.log_flux)
                                             - state.true_flux[:, None]) ** 2, axis=1)))
        else:
            post, y = state.posterior, state.true_flux
            with np.errstate(over="ignore"):   # a candidate of negligible p may hold inf
                second = np.sum(np.where(post.p > 0, post.p * (post.var_flux
                                                              + post.mean_flux ** 2), 0.0),
                                axis=1)
            rmse.append(np.sqrt(np.maximum(second - 2 * post.marginal_mean_flux * y + y * y,
                                           0.0)))
        lm.append(state.mean.copy())
        ls.append(state.sd.copy())
        steps.append(state.steps.copy())
        if exact and state.posterior is None:
            exact_c.append(crps_exact(state.info, state.score, state.true_flux,
                                      prior_log_mean=prior.log_mean,
                                      prior_log_sd=prior.log_sd))
        rows, counts = np.unique(cells.reshape(n, -1), axis=0, return_counts=True)
        for row, k in zip(rows, counts):
            flown[tuple(int(v) for v in row)] += int(k)
        done += n
    top, top_flights = max(flown.items(), key=lambda kv: kv[1])   # the first of the ties
    began: Counter = Counter()
    for p, k in flown.items():          # a path's own ties may begin in a cell few others do
        began[(int(p[0]), int(p[1]))] += k
    began_in = max(began.items(), key=lambda kv: kv[1])[0]
    commonest = list(zip(top[0::2], top[1::2]))
    # one path for every flight; a policy that draws its moves has none, even where its
    # flights happened to agree (one flight, say)
    same = len(flown) == 1 and getattr(policy, "deterministic", True)
    path = commonest if same else None
    steps = np.concatenate(steps)
    final = {m: np.concatenate(v) for m, v in finals.items()}
    return EvaluationResult(policy=policy.name, start=start, start_name=start_name,
                            flights=int(flights), flux=flux if flux == "prior" else float(flux),
                            final_crps=final["crps"], crps_by_step=sums["crps"] / flights,
                            final_rmse=np.concatenate(rmse), final_log_mean=np.concatenate(lm),
                            final_log_sd=np.concatenate(ls), path=path,
                            commonest_path=commonest, commonest_flights=top_flights,
                            start_cell=began_in,
                            restricted=float(np.mean(steps > dynamics.iterations)),
                            # all the steps, and more than the plain iterations: 100
                            # iterations of 100 steps are the plain update, not a cap
                            capped=float(np.mean((steps >= MAX_STEPS)
                                                 & (steps > dynamics.iterations))),
                            exact_crps=np.concatenate(exact_c) if exact_c else None,
                            truth_sds=None if flux == "prior" or dynamics.exact_belief else
                            float(prior.sds(flux)),
                            step_limit=float(dynamics.scenario.assimilation.step_limit),
                            truths_sds=(np.concatenate(drawn) if drawn
                                        and not dynamics.exact_belief else None),
                            location_truth_sds=(float(prior.sds(flux)) if flux != "prior"
                                                and not dynamics.scenario.source.known
                                                else None),
                            scenario=dynamics.scenario.name,
                            final={m: final[m] for m in METRICS[1:]},
                            by_step={m: sums[m] / flights for m in METRICS[1:]})


def _flux_arg(flux, *, per_flight: bool = False):
    """``flux`` checked: ``"prior"`` (drawn per flight), a number (mg m^-2 s^-1; an array of
    one as its number), or with ``per_flight`` an array of one per flight; a ValueError
    otherwise."""
    if isinstance(flux, str):
        if flux != "prior":
            raise ValueError(f"`flux` must be a number (mg m^-2 s^-1) or 'prior', got {flux!r}")
        return flux
    if np.ndim(flux) and np.size(flux) == 1:
        return float(np.asarray(flux).reshape(()))
    if np.ndim(flux) and not per_flight:
        raise ValueError(f"`flux` must be one number (mg m^-2 s^-1) or 'prior', got an array "
                         f"of shape {np.shape(flux)}")
    return flux


def rollout(policy: Policy, dynamics: SamplingDynamics, start, *, flux,
            rng: np.random.Generator) -> list[tuple[int, int]]:
    """The observation cells of one simulated flight of ``policy`` from ``start``.

    For a policy that acts on the cell and time only (every baseline but ``random``, a
    Q-table) this is its path whatever the noise; otherwise one sample of it.
    """
    flux = _flux_arg(flux)
    if flux == "prior":
        p = dynamics.scenario.prior
        flux = float(np.exp(p.log_mean + p.log_sd * rng.standard_normal()))
    _, cells = _fly(policy, dynamics, np.array([start_cell(dynamics.scenario, start)]), flux,
                    rng)
    return [(int(x), int(y)) for x, y in cells[0]]


@dataclass(frozen=True)
class SimulatedFlight:
    """One flight of a policy with what a log of it needs: the cells, the true source's
    footprint at each (under the flight's weather), the observations the policy saw, the
    weather of each observation, the source's cell and the true flux."""

    cells: list[tuple[int, int]]
    footprint: np.ndarray                   # (observations,) ppm per mg m^-2 s^-1
    observed: np.ndarray                    # (observations,) ppm, as the belief took them
    wind_speed_m_s: np.ndarray               # (observations,)
    wind_direction_deg: np.ndarray           # (observations,)
    source: tuple[int, int]
    flux: float
    stability: int | None = None
    """The flight's Pasquill-Gifford class (1-6)."""

    def world(self, scenario: Scenario) -> Scenario:
        """``scenario`` narrowed to this flight's own world, the one every flight of the
        result shares: the wind of its first observation, its stability class, and (for a
        source at an unknown cell) a known source at the centre of its cell. A figure draws
        the field of that world under the flight's path."""
        w = replace(scenario.weather, wind_speed_m_s=float(self.wind_speed_m_s[0]),
                    wind_direction_deg=float(self.wind_direction_deg[0]),
                    direction_drift_deg=0.0,
                    stability=scenario.weather.stability if self.stability is None
                    else int(self.stability))
        src = scenario.source
        if not src.known:
            c = scenario.grid.cell_size_m
            src = replace(src, location="known", x_m=(self.source[0] + 0.5) * c,
                          y_m=(self.source[1] + 0.5) * c, count=1, candidates=None,
                          candidate_mask=None)
        return replace(scenario, weather=w, source=src)


def fly_paths(policy: Policy, dynamics: SamplingDynamics, start, flights: int, *, flux,
              rng: np.random.Generator) -> np.ndarray:
    """The cells that ``flights`` flights from ``start`` observe, flown closed loop as one
    batch: shape (flights, T, 2). ``flux`` (mg m^-2 s^-1) is every flight's true flux, one
    per flight (shape (flights,)), or ``"prior"``: one draw from the prior per flight."""
    check_count(flights, "flights")
    flux = _flux_arg(flux, per_flight=True)
    if isinstance(flux, str):
        p = dynamics.scenario.prior
        flux = np.exp(p.log_mean + p.log_sd * rng.standard_normal(flights))
    starts = np.tile(np.array([start_cell(dynamics.scenario, start)]), (flights, 1))
    return _fly(policy, dynamics, starts, flux, rng)[1]


def fly_one(policy: Policy, dynamics: SamplingDynamics, start, *, flux,
            rng: np.random.Generator) -> SimulatedFlight:
    """Fly one flight closed loop and record what its log needs (:class:`SimulatedFlight`).

    In the paper's world the weather is the scenario's and the footprint its one footprint's;
    in a survey both are the flight's own draw. ``flux="prior"`` draws the flux from a
    generator spawned from ``rng``, which leaves ``rng``'s own stream as it was: the flight
    is then the one that flux given as a number flies with the same ``rng`` (the world that
    ``plan`` names with seed S is ``simulate --seed S --flux F``'s).
    """
    flux = _flux_arg(flux)
    if flux == "prior":
        p = dynamics.scenario.prior
        flux = float(np.exp(p.log_mean + p.log_sd * rng.spawn(1)[0].standard_normal()))
    k, observed, speed, direction, stability = [], [], [], [], []
    w = dynamics.scenario.weather

    def record(state):
        k.append(float(dynamics.footprints(state)[0, state.source[0]]))
        observed.append(float(state.last_ppm[0]))
        if state.weather is None:
            speed.append(float(w.wind_speed_m_s))
            direction.append(float(w.wind_direction_deg))
        else:
            speed.append(float(state.weather.wind_speed_m_s[0]))
            direction.append(float(state.weather.wind_direction_deg[0]))
            stability.append(int(state.weather.stability[0]))

    state, cells = _fly(policy, dynamics, np.array([start_cell(dynamics.scenario, start)]),
                        flux, rng, record)
    src = dynamics.candidates[state.source[0]] if dynamics.exact_belief else \
        dynamics.candidates[0]
    return SimulatedFlight([(int(x), int(y)) for x, y in cells[0]], np.array(k),
                           np.array(observed),
                           np.array(speed), np.array(direction), (int(src[0]), int(src[1])),
                           float(flux), stability[0] if stability else None)
