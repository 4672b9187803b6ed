"""Rewards of the drone-sampling task, chosen by name from a registry.

A reward is one function of the batch's :class:`Belief` after an observation, returning one
value per flight (fluxes in mg m^-2 s^-1, so CRPS is in mg m^-2 s^-1 and KL, entropy in nats).
Adding a reward is adding one decorated function, here or in a module of your own::

    @register_reward("my-reward", "what it rewards", needs_truth=False, needs="ensemble")
    def my_reward(b: Belief) -> np.ndarray:
        return -b.sd                         # one number per flight, shape (flights,)

A reward registered with ``needs_truth=False`` is given no truth (``b.true_flux`` and
``b.source`` are None): it is then one a drone could compute in the field. A registration
lives in the process that made it: Python that trains and evaluates in that process takes
the name, and so do a sweep's workers where the script registers it at its top level (they
import the script again: README, "Sweeps"); the ``fluxpilot`` commands and a later process
loading a run trained with it know only the rewards registered when fluxpilot is
imported.

The scale of a reward does not change the greedy policy it teaches.

Two families, by the belief they score. The paper's (``crps``, ``kl``, ``entropy``,
``kl-step``) score the ES-MDA ensemble of one source's ln(flux), exactly as the paper does.
Those of a survey with the source at an unknown cell score the exact posterior over
(location, flux): ``crps-flux`` (-CRPS of the flux marginal), ``crps-flux-gain`` (what the
flight's data took off the prior's CRPS: the same best policy), ``kl-joint`` (KL of the joint
posterior from the flight's prior), ``entropy-joint`` (-its entropy, the flux in mg units),
``location`` (ln of the posterior probability of the true cell) and ``location-entropy``
(-the entropy of the location posterior). For one source at a known cell the joint ones are
the paper's quantities computed exactly instead of from the ensemble's lognormal fit.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Callable

import numpy as np

from fluxpilot.config.validation import (check_registry_name, check_replace,
                                         registered_by_fluxpilot)
from fluxpilot.errors import ContractError, FluxpilotError
from fluxpilot.inference.scores import (crps_ensemble_from_log, crps_lognormal, entropy_lognormal,
                                       kl_normal)

__all__ = ["REWARDS", "STEP_REWARDS", "Belief", "Reward", "get_reward", "register_reward", "rewards_for"]


@dataclass(frozen=True)
class Belief:
    """What a reward may look at, for a batch of flights after one observation.

    Attributes
    ----------
    log_flux : ndarray, shape (flights, members)
        Posterior ensemble of ln(flux).
    mean, sd : ndarray, shape (flights,)
        Normal fit (ddof 0) of ``log_flux``.
    previous_mean, previous_sd : ndarray, shape (flights,)
        The same before this observation.
    prior_mean, prior_sd : ndarray, shape (flights,)
        The same for the prior ensemble drawn at the start of the episode.
    true_flux : ndarray, shape (flights,)
        True flux (mg m^-2 s^-1); only rewards with ``needs_truth`` may use it.
    posterior : object or None
        The exact (location, flux) posterior (:mod:`fluxpilot.inference.location`), for a
        source at an unknown cell.
    source : ndarray (flights,) int or None
        Index of the true source among the candidates; only rewards with ``needs_truth``.
    """

    log_flux: np.ndarray
    mean: np.ndarray
    sd: np.ndarray
    previous_mean: np.ndarray
    previous_sd: np.ndarray
    prior_mean: np.ndarray
    prior_sd: np.ndarray
    true_flux: np.ndarray
    posterior: object | None = None
    source: np.ndarray | None = None
    info: np.ndarray | None = None
    """(flights, candidates) running sums the posterior was computed from (exact belief)."""
    score: np.ndarray | None = None
    prior_log: tuple[float, float] | None = None
    """The flux prior's (mean, sd) of ln(flux)."""
    rng: np.random.Generator | None = None
    """For rewards estimated by sampling (``crps-flux``)."""


@dataclass(frozen=True)
class Reward:
    """A registered reward."""

    name: str
    description: str
    needs_truth: bool
    fn: Callable[[Belief], np.ndarray]
    needs: str = "ensemble"
    """The belief it scores: ``"ensemble"`` (ES-MDA) or ``"posterior"`` (exact)."""

    @property
    def needs_text(self) -> str:
        return ("an ES-MDA ensemble of one known source's flux" if self.needs == "ensemble"
                else "the exact (location, flux) posterior of a source at an unknown cell")

    @property
    def builtin(self) -> bool:
        """Whether fluxpilot registers it (a non-finite value is then the inference's, not
        the function's)."""
        return getattr(self.fn, "__module__", None) == __name__

    def at_fault(self, mean: np.ndarray, sd: np.ndarray) -> bool:
        """Whether its non-finite values for beliefs of these ln-flux means and sds
        (flights,) are the function's own: one registered outside fluxpilot, for beliefs
        that are finite (fluxpilot's rewards overflow only where the ensemble diverged)."""
        return not self.builtin and bool(np.isfinite(mean).all() and np.isfinite(sd).all())

    def __call__(self, belief: Belief) -> np.ndarray:
        """The reward of each flight, shape (flights,) float64. A reward registered with
        ``needs_truth=False`` sees no truth (``true_flux`` and ``source`` are None), so that
        it is what a drone in the field could compute; a result of another shape is a
        :class:`~fluxpilot.errors.ContractError` (a ``ValueError``) naming the reward."""
        if not self.needs_truth:
            belief = replace(belief, true_flux=None, source=None)
            try:
                r = self.fn(belief)
            except (TypeError, AttributeError) as exc:
                if "NoneType" not in str(exc):
                    raise               # the function's own bug, not the truth withheld
                # it read the truth it was registered without
                raise ContractError(
                    f"reward {self.name!r} raised {type(exc).__name__}: {exc}; it was "
                    "registered with needs_truth=False, so its belief's true_flux and "
                    "source are None") from exc
        else:
            r = self.fn(belief)
        n = next((len(v) for v in (belief.mean, belief.sd, belief.true_flux, belief.source,
                                   belief.log_flux) if v is not None), None)
        a = None if r is None else np.asarray(r)
        if n is None:                   # a belief of no arrays (a test's): nothing to count
            return a
        if a is None or a.shape != (n,) or not (np.issubdtype(a.dtype, np.floating)
                                               or np.issubdtype(a.dtype, np.integer)):
            got = ("None" if a is None else f"an array of {a.dtype} shaped {a.shape}"
                   if a.ndim else f"one {type(r).__name__}")
            # the number type named where the shape was right (bool, complex, object)
            kind = (" of real numbers (floats or integers)" if a is not None and a.shape == (n,)
                    else "")
            raise ContractError(f"reward {self.name!r} returned {got}: a reward returns one "
                                f"number per flight, an array{kind} shaped ({n},)")
        return a.astype(np.float64, copy=False)


REWARDS: dict[str, Reward] = {}
_OWN: set[str] = set()          # the names fluxpilot registered

STEP_REWARDS = ("kl-step",)
"""Rewards that score an observation's increment of the belief, not the belief itself: their
last value is not the flight's score (a neural agent's ``reward_form = "final"`` refuses
them)."""


def register_reward(name: str, description: str, *, needs_truth: bool,
                    needs: str = "ensemble", replace: bool = False):
    """Decorator adding a reward function to :data:`REWARDS` under ``name`` (lower-case
    letters, digits, ``-`` and ``_``, as ``--reward`` takes it). The function takes a
    :class:`Belief` and returns a finite number per flight, an array shaped (flights,) (a
    nan or inf stops a training); one registered with ``needs_truth=False`` is given no
    truth (module notes). A name already registered is refused unless ``replace`` (a
    notebook cell run again); fluxpilot's own are never replaced."""
    check_registry_name("reward", name)
    if needs not in ("ensemble", "posterior"):
        raise ValueError(f"`needs` must be 'ensemble' or 'posterior', got {needs!r}")
    if not isinstance(needs_truth, bool):
        raise ValueError(f"`needs_truth` must be True or False, got {needs_truth!r}")
    own = registered_by_fluxpilot()

    def deco(fn: Callable[[Belief], np.ndarray]):
        if not callable(fn):
            raise TypeError(f"reward {name!r}: register a function of a Belief, got {fn!r}")
        if name in REWARDS:
            check_replace("reward", name, name in _OWN, replace)
        REWARDS[name] = Reward(name, description, needs_truth, fn, needs)
        if own:
            _OWN.add(name)
        return fn
    return deco


def rewards_for(needs: str) -> list[Reward]:
    """The registered rewards that score a belief of this kind."""
    return [r for r in REWARDS.values() if r.needs == needs]


def get_reward(name: str) -> Reward:
    """The reward called ``name``; an unknown name lists the valid ones."""
    try:
        return REWARDS[name]
    except KeyError:
        raise FluxpilotError(f"unknown reward {name!r}; choose one of: "
                             + ", ".join(REWARDS)) from None


@register_reward("crps", "-CRPS of the posterior ensemble against the true flux (mg m^-2 s^-1)",
                 needs_truth=True)
def crps_reward(b: Belief) -> np.ndarray:
    return -crps_ensemble_from_log(b.log_flux, b.true_flux)


@register_reward("kl", "KL(posterior || the episode's initial prior) of the lognormal fits (nats)",
                 needs_truth=False)
def kl_reward(b: Belief) -> np.ndarray:
    return kl_normal(b.mean, b.sd, b.prior_mean, b.prior_sd)


@register_reward("entropy", "-differential entropy of the posterior's lognormal fit (nats)",
                 needs_truth=False)
def entropy_reward(b: Belief) -> np.ndarray:
    return -entropy_lognormal(b.mean, b.sd)


@register_reward("kl-step", "KL(posterior || the belief before this observation) (nats)",
                 needs_truth=False)
def kl_step_reward(b: Belief) -> np.ndarray:
    return kl_normal(b.mean, b.sd, b.previous_mean, b.previous_sd)


# -- the exact (location, flux) posterior of a source at an unknown cell ------------------------

@register_reward("crps-flux", "-CRPS of the flux marginal of the exact (location, flux) posterior "
                 "against the true flux (mg m^-2 s^-1), estimated from 256 draws of the marginal "
                 "(unbiased; sd about 7% of the value)", needs_truth=True, needs="posterior")
def crps_flux_reward(b: Belief) -> np.ndarray:
    from fluxpilot.inference.marginal import crps_flux

    return -crps_flux(b.posterior, b.info, b.score, b.true_flux, prior_log_mean=b.prior_log[0],
                      prior_log_sd=b.prior_log[1], rng=b.rng)


@register_reward("crps-flux-gain", "CRPS of the flight's flux prior minus that of the flux "
                 "marginal, both against the true flux (mg m^-2 s^-1): crps-flux plus a term of "
                 "the truth alone (as noisy as crps-flux, a 256-draw estimate)",
                 needs_truth=True, needs="posterior")
def crps_flux_gain_reward(b: Belief) -> np.ndarray:
    # the prior's CRPS depends on the true flux only, not on where the drone flew: the same
    # best policy as crps-flux, a baseline meant to take the size of the true flux out of the
    # returns. Measured, it takes little: on 2,000 infotaxis flights from downwind the final
    # reward's sd is 180 against crps-flux's 191 (the large fluxes dominate both)
    return crps_lognormal(b.prior_log[0], b.prior_log[1], b.true_flux) + crps_flux_reward(b)


@register_reward("kl-joint", "KL(joint posterior || the flight's prior) over (location, flux) "
                 "(nats)", needs_truth=False, needs="posterior")
def kl_joint_reward(b: Belief) -> np.ndarray:
    return b.posterior.kl


@register_reward("entropy-joint", "-entropy of the joint posterior over (location, flux), the "
                 "flux in mg m^-2 s^-1 (nats)", needs_truth=False, needs="posterior")
def entropy_joint_reward(b: Belief) -> np.ndarray:
    return -b.posterior.entropy


@register_reward("location", "ln of the posterior probability of the true source cell",
                 needs_truth=True, needs="posterior")
def location_reward(b: Belief) -> np.ndarray:
    p = b.posterior.p[np.arange(b.source.size), b.source]
    return np.log(np.maximum(p, 1e-300))


@register_reward("location-entropy", "-entropy of the location posterior (nats)",
                 needs_truth=False, needs="posterior")
def location_entropy_reward(b: Belief) -> np.ndarray:
    return -b.posterior.location_entropy
