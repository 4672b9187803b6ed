"""Agents: the policy protocol, baselines and planners, and the learners.

Holds :mod:`~fluxpilot.agents.base` (the protocol every policy acts through, and the registry
by name), :mod:`~fluxpilot.agents.planners` (the information-optimal dynamic program, shortest
paths, the survey lattice), :mod:`~fluxpilot.agents.baselines` (``grid``, ``tomax``,
``random``, ``optimal``, a user's path), :mod:`~fluxpilot.agents.infotaxis` (planners on a
survey's belief: ``infotaxis``, ``infotaxis-hop``, ``infotaxis-path``, ``infotaxis-global``
and the plume follower on the posterior), :mod:`~fluxpilot.agents.qlearning` (tabular
Q-learning on the batched dynamics), and the neural agents: :mod:`~fluxpilot.agents.encoders`
(observations as network inputs, by name), :mod:`~fluxpilot.agents.networks` (small torch
networks, weights as plain arrays), :mod:`~fluxpilot.agents.ppo` and
:mod:`~fluxpilot.agents.dqn`. The last three import PyTorch (optional): nothing here imports
them unless asked. :mod:`~fluxpilot.agents.clairvoyant` is PPO's privileged teacher, which
knows each flight's truth (not a policy: nothing in the field could fly it).

May import: :mod:`fluxpilot.env`, :mod:`fluxpilot.inference`, :mod:`fluxpilot.model`,
:mod:`fluxpilot.config`, :mod:`fluxpilot.kernels`, :mod:`fluxpilot.errors`. Knows nothing of
run folders, files or plots.
"""

from fluxpilot.agents import baselines as _baselines  # noqa: F401 - registers the baselines
from fluxpilot.agents.base import POLICIES, BasePolicy, Policy, get_policy, register_policy

__all__ = ["POLICIES", "BasePolicy", "Policy", "get_policy", "register_policy"]
