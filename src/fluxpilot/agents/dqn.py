"""Double deep Q-learning (DQN) of the flight path, on the batched dynamics.

The algorithm is DQN (Mnih et al. 2015) laid out as CleanRL writes it (``dqn.py``), with the
double-Q target of van Hasselt, Guez & Silver (2016): an online network of action values, a
target network copied from it every ``target_every`` gradient steps, a replay buffer,
epsilon-greedy exploration decaying linearly, and the target
``y = r + gamma * Q_target(s', argmax_{a' available} Q_online(s', a'))`` (0 after the last
move). Unavailable moves are masked in every argmax (the exploration draws among the
available ones only). Three departures from CleanRL's ``dqn.py``: the double-Q target
(CleanRL's is the target network's own max), the TD loss is Huber's (``smooth_l1_loss``, the
error clipping of Mnih et al.; CleanRL takes the squared error), and the gradient's norm is
clipped at ``max_grad_norm``.

Batches. Every iteration resets ``flights`` new flights and flies them start to end
together, epsilon-greedy on the online network, then stores the episodes in the buffer and
takes ``replay_ratio * flights * 15 / batch_size`` gradient steps on minibatches drawn from
it. The buffer holds whole episodes, ``(episodes, observations, features)``, so that a
transition's next observation is the row after it (half the memory of storing both).

Rewards are those of :mod:`fluxpilot.agents.ppo` (``reward_form``, ``reward_scale``); the
returns reported are the unscaled sums. One numpy generator drives the dynamics, the
exploration, the minibatches and the seed of the weights' initialisation.
"""

from __future__ import annotations

import copy
import math
import time
from dataclasses import asdict, dataclass, replace
from typing import Callable, Literal

import numpy as np

from fluxpilot.agents.encoders import Encoder, require_torch
from fluxpilot.agents.networks import (NetworkPolicy, NeuralTrainingState, build_network,
                                       check_coefficients, check_counts, check_hidden,
                                       load_module_arrays, load_optimizer_arrays, masked,
                                       module_arrays, optimizer_arrays, set_threads, threads_kept,
                                       torch_generator)
from fluxpilot.agents.ppo import (TrainingInterrupted, default_encoder, draw_starts,
                                  check_nonfinite, finite_rewards, reward_dynamics)
from fluxpilot.config.scenario import Scenario
from fluxpilot.env.rewards import get_reward
from fluxpilot.errors import FluxpilotError
from fluxpilot.model.grid import pick_available

torch = require_torch("the dqn agent")

__all__ = ["DQNConfig", "DQNPolicy", "TrainingInterrupted", "build_networks", "dqn_policy",
           "epsilon_at", "new_training", "restore", "train"]


MAX_REPLAY_RATIO = 100.0
"""Most transitions learned from per transition flown that a new training may ask for
(:func:`~fluxpilot.experiments.neural.check_neural_config`): a stop (Ctrl-C) is honoured
between iterations, so an iteration's gradient steps must end; DQN's usual ratios are
0.25-8."""


@dataclass(frozen=True)
class DQNConfig:
    """Hyperparameters of one double-DQN training."""

    reward: str = "crps"
    """Reward name (:data:`fluxpilot.env.rewards.REWARDS`)."""
    episodes: int = 300_000
    """Training episodes (flights)."""
    flights: int = 1024
    """Flights flown together per iteration."""
    encoder: str | None = None
    """Observation encoder; None: the scenario's default (:func:`~fluxpilot.agents.ppo.default_encoder`)."""
    network: str = "mlp"
    """Network body: mlp or cnn."""
    hidden: tuple[int, ...] = (64, 64)
    """Widths of the hidden layers."""
    learning_rate: float = 1e-3
    """Adam step size."""
    gamma: float = 1.0
    """Discount factor."""
    buffer_episodes: int = 8192
    """Replay buffer size in episodes (x 15 transitions)."""
    batch_size: int = 1024
    """Transitions per gradient step."""
    replay_ratio: float = 2.0
    """Transitions learned from per transition flown (sets the gradient steps per iteration)."""
    target_every: int = 100
    """Gradient steps between copies of the online network into the target network."""
    epsilon_start: float = 1.0
    """Exploration rate of the first episode."""
    epsilon_end: float = 0.05
    """Exploration rate once the decay is over."""
    exploration_fraction: float = 0.5
    """Share of the episodes over which epsilon decays linearly."""
    learning_starts: int = 8192
    """Episodes flown before the first gradient step."""
    max_grad_norm: float = 10.0
    """Gradients are clipped to this global norm."""
    reward_form: Literal["sum", "final"] = "sum"
    """'sum': every observation's reward counts (the paper); 'final': only the last belief's
    score (:mod:`fluxpilot.agents.ppo`)."""
    reward_scale: float | None = None
    """Factor on the rewards for learning; None: 1 / std of the first batch's returns."""
    starts: Literal["edges", "named"] = "edges"
    """Training starts: uniform over the grid's edge cells, or over the scenario's named ones."""
    seed: int = 0
    """Seed of the run's one generator."""
    threads: int = 1
    """torch CPU threads (while it trains or its policy acts; torch's own count is set back
    afterwards)."""

    def __post_init__(self):
        object.__setattr__(self, "hidden", check_hidden(self.hidden))
        get_reward(self.reward)
        check_counts(self, dict.fromkeys(("episodes", "flights", "buffer_episodes",
                                          "batch_size", "target_every", "threads"), 1)
                     | {"seed": 0, "learning_starts": 0})
        check_coefficients(self, {"learning_rate": "(0, 1)", "gamma": "[0, 1]",
                                  "epsilon_start": "[0, 1]", "epsilon_end": "[0, 1]",
                                  "exploration_fraction": "(0, 1]"})
        if not self.epsilon_end <= self.epsilon_start:
            raise ValueError("need 0 <= epsilon_end <= epsilon_start <= 1")
        if self.reward_form not in ("sum", "final"):
            raise ValueError(f"`reward_form` must be 'sum' or 'final', got {self.reward_form!r}")
        check_coefficients(self, {"max_grad_norm": "(0, inf)", "replay_ratio": "(0, inf)"})
        if self.reward_scale is not None:
            check_coefficients(self, {"reward_scale": "(0, inf)"})
        ls = self.learning_starts
        if ls >= self.episodes:   # the run would end untrained yet be written as complete
            raise ValueError(f"`learning_starts` ({ls:,} episodes flown before the first "
                             f"gradient step) must be below `episodes` ({self.episodes:,}): "
                             "no step would be taken; give more episodes")
        if self.starts not in ("edges", "named"):
            raise ValueError(f"`starts` must be 'edges' or 'named', got {self.starts!r}")

    def resolved(self, scenario: Scenario) -> "DQNConfig":
        """The configuration with the scenario's default encoder filled in."""
        return self if self.encoder else replace(self, encoder=default_encoder(scenario))

    def to_dict(self) -> dict:
        d = asdict(self)
        d["hidden"] = list(self.hidden)
        return d


def epsilon_at(episode, config: DQNConfig):
    """Exploration rate at (0-based) episode(s): linear from start to end over the first
    ``exploration_fraction`` of the episodes, then constant.

    Examples
    --------
    >>> cfg = DQNConfig(episodes=1000, learning_starts=100)
    >>> [round(float(epsilon_at(e, cfg)), 3) for e in (0, 250, 500, 999)]
    [1.0, 0.525, 0.05, 0.05]
    """
    span = config.exploration_fraction * config.episodes
    frac = np.minimum(np.asarray(episode, dtype=float) / span, 1.0)
    return config.epsilon_start + frac * (config.epsilon_end - config.epsilon_start)


def build_networks(scenario: Scenario, config: DQNConfig, generator):
    """Encoder, online and target networks (rows -> 5 action values) of a configuration."""
    config = config.resolved(scenario)
    enc = Encoder(config.encoder, scenario)
    q = build_network(config.network, enc, 5, config.hidden, activation="relu",
                      out_gain=1.0, generator=generator)
    target = copy.deepcopy(q)
    return enc, q, target


class DQNPolicy(NetworkPolicy):
    """The trained DQN policy: the available move of the highest action value."""


def dqn_policy(scenario: Scenario, config: DQNConfig, arrays: dict, name: str = "dqn",
               threads: int | None = None) -> DQNPolicy:
    """The greedy policy of trained weights (``q.*`` arrays), shapes checked."""
    enc, q, _ = build_networks(scenario, config, torch.Generator().manual_seed(0))
    load_module_arrays(q, arrays, "q.", where=f"{name} weights")
    return DQNPolicy(q, enc, name, threads=config.threads if threads is None else threads)


def _buffer_shapes(scenario: Scenario, config: DQNConfig) -> dict[str, tuple]:
    E, T = config.buffer_episodes, scenario.flight.observations
    D = Encoder(config.resolved(scenario).encoder, scenario).size
    return {"replay.obs": ((E, T, D), np.float32), "replay.mask": ((E, T, 5), np.bool_),
            "replay.action": ((E, T - 1), np.int64), "replay.reward": ((E, T - 1), np.float32)}


def new_training(scenario: Scenario, config: DQNConfig) -> NeuralTrainingState:
    """A fresh state: weights drawn from ``default_rng(seed)``, an empty buffer."""
    rng = np.random.default_rng(config.seed)
    _, q, target = build_networks(scenario, config, torch_generator(rng))
    buffers = {k: np.zeros(shape, dtype) for k, (shape, dtype) in
               _buffer_shapes(scenario, config).items()}
    return NeuralTrainingState(arrays={**module_arrays(q, "q."), **module_arrays(target, "target."),
                                       **buffers},
                               returns=np.empty(0), episodes_done=0, rng=rng,
                               extra={"updates": 0, "stored": 0})


def restore(scenario: Scenario, config: DQNConfig, state: NeuralTrainingState,
            where: str = "dqn state"):
    """The encoder, the online and target networks, the Adam optimiser and the replay
    buffer (copies) with ``state``'s arrays loaded, each checked as
    :func:`fluxpilot.agents.ppo.restore` does; the buffer's floats finite, its actions moves.

    Raises
    ------
    FluxpilotError
        Naming ``where`` and the array.
    """
    config = config.resolved(scenario)
    enc, q, target = build_networks(scenario, config, torch.Generator().manual_seed(0))
    load_module_arrays(q, state.arrays, "q.", where=where)
    load_module_arrays(target, state.arrays, "target.", where=where)
    opt = torch.optim.Adam(q.parameters(), lr=config.learning_rate)
    load_optimizer_arrays(opt, state.arrays, where=where,
                          stepped=state.extra.get("updates", 0) > 0)
    buf = {}
    for k, (shape, dtype) in _buffer_shapes(scenario, config).items():
        a = state.arrays.get(k)
        if a is None or a.shape != shape or a.dtype != dtype:
            raise FluxpilotError(f"{where}: {k} is missing or not {np.dtype(dtype)} shaped "
                                 f"{shape}")
        if a.dtype.kind == "f" and not np.isfinite(a).all():
            raise FluxpilotError(f"{where}: {k} holds non-finite values")
        if k == "replay.action" and ((a < 0) | (a >= 5)).any():
            raise FluxpilotError(f"{where}: {k} holds actions outside 0-4 (the five moves)")
        buf[k[len("replay."):]] = a.copy()
    return enc, q, target, opt, buf


@threads_kept
def train(scenario: Scenario, config: DQNConfig, state: NeuralTrainingState | None = None, *,
          progress: Callable[[int, dict], None] | None = None,
          checkpoint: Callable[[NeuralTrainingState], None] | None = None,
          checkpoint_every: int = 100_000,
          stop: Callable[[], bool] | None = None) -> NeuralTrainingState:
    """Train an action-value network by double DQN; returns the final state.

    Parameters and exceptions as :func:`fluxpilot.agents.ppo.train`.
    """
    config = config.resolved(scenario)
    set_threads(config.threads)
    if state is None:
        state = new_training(scenario, config)
    dyn, dyn_last = reward_dynamics(scenario, config.reward, config.reward_form)
    T = dyn.horizon - 1
    rng = state.rng
    enc, q, target, opt, buf = restore(scenario, config, state)
    E = config.buffer_episodes
    returns = np.empty(config.episodes)
    returns[:state.episodes_done] = state.returns
    done = state.episodes_done
    extra = dict(state.extra)
    next_checkpoint = (done // checkpoint_every + 1) * checkpoint_every
    started = time.perf_counter() - state.wall_time_s

    def snapshot() -> NeuralTrainingState:
        return NeuralTrainingState(
            arrays={**module_arrays(q, "q."), **module_arrays(target, "target."),
                    **optimizer_arrays(opt), **{"replay." + k: v.copy() for k, v in buf.items()}},
            returns=returns[:done].copy(), episodes_done=done, rng=copy.deepcopy(rng),
            wall_time_s=time.perf_counter() - started, extra=dict(extra))

    while done < config.episodes:
        if stop is not None and stop():
            raise TrainingInterrupted(snapshot())
        # what an interrupt inside the iteration must restore
        rng_before, done_before, extra_before = copy.deepcopy(rng), done, dict(extra)
        q_before, target_before = module_arrays(q), module_arrays(target)
        opt_before = optimizer_arrays(opt)
        slots = (extra["stored"] + np.arange(min(config.flights, config.episodes - done))) % E
        rows_before = {k: v[slots].copy() for k, v in buf.items()}
        try:
            n = len(slots)
            eps = epsilon_at(np.arange(done, done + n), config)
            # -- rollout: fly n new flights, epsilon-greedy on the online network
            flights = dyn.reset(n, rng, start=draw_starts(scenario, config.starts, n, rng))
            obs = np.empty((n, T + 1, enc.size), dtype=np.float32)
            masks = np.empty((n, T + 1, 5), dtype=bool)
            actions = np.empty((n, T), dtype=np.int64)
            rewards = np.empty((n, T), dtype=np.float64)
            skip = np.zeros(n, dtype=bool)      # flights with a non-finite belief or reward
            for t in range(T + 1):
                obs[:, t], bad = enc.encode(dyn.observation(flights))
                skip |= bad
                masks[:, t] = dyn.action_mask(flights)
                if t == T:
                    break
                with torch.no_grad():
                    values = masked(q(torch.from_numpy(obs[:, t])), torch.from_numpy(masks[:, t]))
                    greedy = torch.argmax(values, dim=1).numpy()
                u = rng.random((2, n))
                explore = pick_available(masks[:, t], u[1])
                actions[:, t] = np.where(u[0] < eps, explore, greedy)
                r = (dyn_last if t == T - 1 else dyn).step(flights, actions[:, t], rng)
                rewards[:, t] = 0.0 if r is None else r
            belief_bad = skip.copy()
            rewards, bad = finite_rewards(rewards.T)
            rewards = rewards.T
            skip |= bad
            check_nonfinite(skip, belief_bad, get_reward(config.reward), done)
            if skip.any():        # left out of the buffer: they take no slot (ppo notes)
                extra["nonfinite_flights"] = extra.get("nonfinite_flights", 0) + int(skip.sum())
            total = rewards.sum(axis=1)
            if "reward_scale" not in extra:
                sd = float(rewards.sum(axis=1)[~skip].std())
                extra["reward_scale"] = (config.reward_scale if config.reward_scale is not None
                                         else 1.0 / sd if sd > 0 else 1.0)
            # -- store the episodes
            good = ~skip
            used = slots[:int(good.sum())]
            buf["obs"][used], buf["mask"][used] = obs[good], masks[good]
            buf["action"][used] = actions[good]
            buf["reward"][used] = (rewards[good] * extra["reward_scale"]).astype(np.float32)
            extra["stored"] += len(used)
            returns[done:done + n] = total
            done += n
            # -- learn: double-DQN steps on minibatches from the buffer
            losses = []
            if done >= config.learning_starts:
                size = min(extra["stored"], E)
                steps = math.ceil(config.replay_ratio * n * T / config.batch_size)
                for _ in range(steps):
                    e = rng.integers(0, size, config.batch_size)
                    t = rng.integers(0, T, config.batch_size)
                    s = torch.from_numpy(buf["obs"][e, t])
                    s2 = torch.from_numpy(buf["obs"][e, t + 1])
                    m2 = torch.from_numpy(buf["mask"][e, t + 1])
                    a = torch.from_numpy(buf["action"][e, t])
                    r = torch.from_numpy(buf["reward"][e, t])
                    last = torch.from_numpy(t == T - 1)
                    with torch.no_grad():
                        a2 = torch.argmax(masked(q(s2), m2), dim=1, keepdim=True)
                        v2 = target(s2).gather(1, a2)[:, 0]
                        y = r + config.gamma * torch.where(last, torch.zeros_like(v2), v2)
                    pred = q(s).gather(1, a[:, None])[:, 0]
                    loss = torch.nn.functional.smooth_l1_loss(pred, y)
                    opt.zero_grad()
                    loss.backward()
                    if not torch.isfinite(torch.nn.utils.clip_grad_norm_(q.parameters(),
                                                                        config.max_grad_norm)):
                        raise FluxpilotError(f"the dqn loss's gradient is not finite after "
                                             f"{done:,} episodes; the weights were not changed "
                                             "(try a smaller --learning-rate)")
                    opt.step()
                    losses.append(float(loss.detach()))
                    extra["updates"] += 1
                    if extra["updates"] % config.target_every == 0:
                        target.load_state_dict(q.state_dict())
            if progress is not None:
                progress(done, {"return": float(total.mean()), "epsilon": float(eps[-1]),
                                "loss": float(np.mean(losses)) if losses else float("nan")})
            if checkpoint is not None and done >= next_checkpoint and done < config.episodes:
                checkpoint(snapshot())
                next_checkpoint = (done // checkpoint_every + 1) * checkpoint_every
        except KeyboardInterrupt:
            if done != done_before:              # the episodes were stored: roll them back
                done, extra = done_before, extra_before
                for k, v in rows_before.items():
                    buf[k][slots] = v
            load_module_arrays(q, q_before)
            load_module_arrays(target, target_before)
            load_optimizer_arrays(opt, opt_before)
            rng.bit_generator.state = rng_before.bit_generator.state
            raise TrainingInterrupted(snapshot()) from None
    final = snapshot()
    if not np.isfinite(final.returns).all() or not all(
            np.isfinite(v).all() for k, v in final.arrays.items()
            if v.dtype.kind == "f" and not k.startswith("replay.")):
        raise FluxpilotError("the dqn training produced non-finite weights or returns")
    return final
