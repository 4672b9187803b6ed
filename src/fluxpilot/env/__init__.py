"""The drone-sampling environment: batched dynamics, rewards by name, Gymnasium views.

Holds :mod:`~fluxpilot.env.dynamics` (the dynamics written once for a batch of flights; the
one way in is ``step``), :mod:`~fluxpilot.env.rewards` (the reward registry) and
:mod:`~fluxpilot.env.gym` (``fluxpilot/DroneFlux-v0`` and its native vector env, registered
with Gymnasium when this package is imported) and :mod:`~fluxpilot.env.sb3` (a
Stable-Baselines3 ``VecEnv`` over the native vector env; it imports SB3, so only on request).

May import: :mod:`fluxpilot.config`, :mod:`fluxpilot.model`, :mod:`fluxpilot.inference`,
:mod:`fluxpilot.kernels`, :mod:`fluxpilot.errors`.
"""

from fluxpilot.env.gym import register_envs

register_envs()
