"""Rewards of the drone-sampling task, chosen by name from a registry.

A reward is one function of the batch's :class:`Belief` after an observation, returning one
value per flight (fluxes in mg m^-2 s^-1, so CRPS is in mg m^-2 s^-1 and KL, entropy in nats).
Adding a reward is adding one decorated function here::

    @register_reward("my-reward", "what it rewards", needs_truth=False)
    def my_reward(b: Belief) -> np.ndarray:
        return ...

The scale of a reward does not change the greedy policy it teaches.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from fluxpilot.errors import FluxpilotError
from fluxpilot.inference.scores import crps_ensemble_from_log, entropy_lognormal, kl_normal

__all__ = ["REWARDS", "Belief", "Reward", "get_reward", "register_reward"]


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
    """

    log_flux: np.ndarray
    mean: np.ndarray
    sd: np.ndarray
    previous_mean: np.ndarray
    previous_sd: np.ndarray
    prior_mean: np.ndarray
    prior_sd: np.ndarray
    true_flux: np.ndarray


@dataclass(frozen=True)
class Reward:
    """A registered reward."""

    name: str
    description: str
    needs_truth: bool
    fn: Callable[[Belief], np.ndarray]

    def __call__(self, belief: Belief) -> np.ndarray:
        return self.fn(belief)


REWARDS: dict[str, Reward] = {}


def register_reward(name: str, description: str, *, needs_truth: bool):
    """Decorator adding a reward function to :data:`REWARDS` under ``name``."""
    def deco(fn: Callable[[Belief], np.ndarray]):
        if name in REWARDS:
            raise ValueError(f"reward {name!r} is already registered")
        REWARDS[name] = Reward(name, description, needs_truth, fn)
        return fn
    return deco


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
