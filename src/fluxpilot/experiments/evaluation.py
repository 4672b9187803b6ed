"""Evaluation of a policy: many flights with a known true flux, scored by CRPS.

Flights are batched exactly like training (:class:`~fluxpilot.env.dynamics.SamplingDynamics`): all
flights of an evaluation step together, each with its own prior draw and observation noise.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from fluxpilot.env.dynamics import SamplingDynamics
from fluxpilot.agents.baselines import Policy
from fluxpilot.inference.scores import crps_ensemble_from_log

__all__ = ["EvaluationResult", "evaluate"]


@dataclass(frozen=True)
class EvaluationResult:
    """Scores of ``flights`` flights of one policy from one start.

    ``crps`` is in mg m^-2 s^-1; ``crps_by_step[t]`` is the mean CRPS after observation t+1.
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
    extra: dict = field(default_factory=dict)

    @property
    def crps_summary(self) -> dict[str, float]:
        c = self.final_crps
        return {"mean": float(c.mean()), "std": float(c.std(ddof=1)) if c.size > 1 else 0.0,
                "sem": float(c.std(ddof=1) / np.sqrt(c.size)) if c.size > 1 else 0.0}

    def to_dict(self) -> dict:
        """The JSON form of ``fluxpilot evaluate --json``."""
        return {"policy": self.policy, "start": list(self.start), "start_name": self.start_name,
                "flights": self.flights, "flux": self.flux, "final_crps": self.crps_summary,
                "final_rmse": float(self.final_rmse.mean()),
                "crps_by_step": [float(v) for v in self.crps_by_step],
                "path": None if self.path is None else [list(c) for c in self.path]}


def evaluate(policy: Policy, start, *, flights: int = 5000, flux: float = 250.0,
             rng: np.random.Generator, start_name: str | None = None,
             batch: int = 8192) -> EvaluationResult:
    """Fly ``flights`` flights of ``policy`` from ``start`` with true flux ``flux``.

    Parameters
    ----------
    policy : Policy
    start : (int, int)
        Start cell.
    flights : int
        Number of flights (each with its own prior ensemble and noise).
    flux : float
        True flux (mg m^-2 s^-1).
    rng : numpy.random.Generator
    batch : int
        Flights stepping together (memory bound only; results do not depend on it beyond
        the random streams).
    """
    scenario = policy.scenario
    dyn = SamplingDynamics(scenario, reward=None)
    T = dyn.horizon
    start = (int(start[0]), int(start[1]))
    path = policy.path(start)
    crps_sum = np.zeros(T)
    final, rmse, lm, ls = [], [], [], []
    done = 0
    while done < flights:
        n = min(batch, flights - done)
        cells = (np.broadcast_to(np.asarray(path, dtype=np.int64), (n, T, 2)) if path is not None
                 else policy.random_paths(start, n, rng))
        state = dyn.reset(n, rng, start=cells[:, 0], flux=flux)
        c = crps_ensemble_from_log(state.log_flux, flux)
        crps_sum[0] += c.sum()
        for t in range(1, T):
            dyn.observe_at(state, cells[:, t, 0], cells[:, t, 1], rng)
            c = crps_ensemble_from_log(state.log_flux, flux)
            crps_sum[t] += c.sum()
        final.append(c)
        rmse.append(np.sqrt(np.mean((np.exp(state.log_flux) - flux) ** 2, axis=1)))
        lm.append(state.mean.copy())
        ls.append(state.sd.copy())
        done += n
    return EvaluationResult(policy=policy.name, start=start, start_name=start_name,
                            flights=int(flights), flux=float(flux),
                            final_crps=np.concatenate(final), crps_by_step=crps_sum / flights,
                            final_rmse=np.concatenate(rmse), final_log_mean=np.concatenate(lm),
                            final_log_sd=np.concatenate(ls), path=path)
