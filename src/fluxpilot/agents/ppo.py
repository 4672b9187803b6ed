"""Proximal policy optimisation (PPO) of the flight path, on the batched dynamics.

The algorithm is the clipped-objective PPO of Schulman et al. (2017) as CleanRL writes it
(``ppo.py``): an actor giving a categorical distribution over the five moves, a separate
critic, generalised advantage estimation (GAE), several epochs of minibatch Adam steps on the
clipped surrogate, the value loss and an entropy bonus, the learning rate annealed to zero.
The mask of the available moves is applied to the logits (an unavailable move gets logit
-1e9: probability exactly 0, never sampled, never in the entropy).

Batches. Every iteration resets ``flights`` new flights (a start uniform over the grid's edge
cells, or over the scenario's named starts with ``starts = "named"``; weather, source and
flux as the scenario's training says) and flies them start to end together: the
``observations - 1`` moves of every flight are one rollout of ``flights`` x 15 transitions,
so an episode never spans two policies and there is no bootstrapping at a cut. The dynamics
step all flights as arrays (:class:`~fluxpilot.env.dynamics.SamplingDynamics`); the networks
see them as one (flights, features) batch (:mod:`~fluxpilot.agents.encoders`).

Rewards. The registry's reward after every observation (the paper's choice; ``reward_form =
"sum"``), or only the final belief's score (``"final"``: 0 after every move but the last,
whose reward scores the last belief), which is what the evaluation reports and costs one
reward per flight instead of 15 (the flux marginal's CRPS of a survey is the expensive one).
Rewards are multiplied by ``reward_scale`` for learning (default: one over the standard
deviation of the first batch's returns); the returns reported are the unscaled sums.

A teacher. With ``teacher = "infotaxis"`` and ``teacher_episodes = N`` the first N episodes
are flown by that policy instead of the actor: the actor learns its moves by cross-entropy
(behaviour cloning on the teacher's own flights), the critic the returns they earned; then
PPO goes on from the cloned actor. This starts the search at a planner's level instead of a
random walk's, which the survey world's sparse final reward otherwise takes most of the
budget to leave. The teacher must start where the flight starts and stay within the actor's
reach: one-cell moves for the default actor (not the ``grid`` survey's transits), hops of up
to ``reach`` cells for an actor with that reach (``reach = 3``, ``teacher =
"infotaxis-hop"``, the ``survey-hops`` encoder: infotaxis-hop's criterion at every cell a hop
reaches). ``teacher = "clairvoyant"`` (survey worlds with the source at an unknown cell) is
not a policy but a privileged teacher that knows each flight's source and flux
(:mod:`~fluxpilot.agents.clairvoyant`: the first move of the two-move path that makes the
true cell most probable); the actor still sees only its observation, so it learns the move
the clairvoyant makes on average over the worlds its belief allows.

An asymmetric critic. With ``critic_truth = True`` (survey worlds with the source at an
unknown cell) the critic's rows carry four more columns, the flight's truth
(:func:`truth_features`): ln P(true cell) under the current belief, the source's offset from
the drone, the true flux. The actor sees only the observation, so the trained policy is flown
as any other; only the baseline of its advantages changes. A critic of the history and the
state together does not bias the policy gradient (Baisero & Amato 2022; Pinto et al. 2018
for the asymmetric actor-critic), and this one sees the belief, the history's summary,
beside the truth; a location reward's return depends mostly on where the source is, which
the belief early in a flight says little of.

Randomness. One numpy generator (``default_rng(seed)``) drives everything: the dynamics,
the actions (inverse-CDF sampling from the softmax), the minibatch order, and the seed of the
torch generator that initialises the weights. With the same seed and thread count a training
gives the same weights bit for bit, also when stopped and resumed.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, replace
from typing import Callable, Literal

import numpy as np

from fluxpilot.agents.base import refuse_forbidden, whole
from fluxpilot.agents.clairvoyant import CLAIRVOYANT, ClairvoyantTeacher
from fluxpilot.agents.encoders import Encoder, require_torch
from fluxpilot.agents.infotaxis import hop_actions, hop_index, hop_mask, reach_offsets
from fluxpilot.agents.networks import (NetworkPolicy, NeuralTrainingState, build_network,
                                       check_coefficients, check_counts, check_hidden,
                                       load_module_arrays, load_optimizer_arrays, masked,
                                       module_arrays, optimizer_arrays, set_threads, threads_kept,
                                       torch_generator)
from fluxpilot.config.scenario import Scenario
from fluxpilot.env.dynamics import Flights, SamplingDynamics
from fluxpilot.env.rewards import Reward, get_reward
from fluxpilot.errors import ContractError, FluxpilotError, reduce_exception
from fluxpilot.model.grid import edge_cells

torch = require_torch("the ppo agent")

__all__ = ["PPOConfig", "PPOPolicy", "TrainingInterrupted", "build_networks",
           "check_nonfinite", "check_teacher_name", "default_encoder", "draw_starts",
           "finite_rewards", "gae", "new_training", "ppo_policy", "restore",
           "reward_dynamics", "train"]


def default_encoder(scenario: Scenario) -> str:
    """The encoder a run uses unless told: position, time and the flux belief in the paper's
    world; with the flight's weather and the location posterior map in a survey."""
    if scenario.paper_world:
        return "paper"
    return "survey" if not scenario.source.known else "cell+time+weather+flux"


MAX_EPOCHS = 100
"""Most passes over one iteration's flights a new training may ask for
(:func:`~fluxpilot.experiments.neural.check_neural_config`): a stop (Ctrl-C) is honoured
between iterations, so an iteration must end; PPO's usual 3-10 passes are far below it."""


@dataclass(frozen=True)
class PPOConfig:
    """Hyperparameters of one PPO training."""

    reward: str = "crps"
    """Reward name (:data:`fluxpilot.env.rewards.REWARDS`)."""
    episodes: int = 1_000_000
    """Training episodes (flights)."""
    flights: int = 4096
    """Flights flown together per iteration (each iteration: flights x 15 transitions)."""
    encoder: str | None = None
    """Observation encoder (:data:`fluxpilot.agents.encoders.ENCODERS` or parts joined with
    '+'); None: :func:`default_encoder` of the scenario."""
    network: str = "mlp"
    """Network body (:data:`fluxpilot.agents.networks.NETWORKS`): mlp or cnn."""
    hidden: tuple[int, ...] = (64, 64)
    """Widths of the hidden layers of the actor and of the critic."""
    learning_rate: float = 3e-3
    """Adam step size at the first iteration."""
    anneal_lr: bool = True
    """Decay the step size linearly to 0 at the last episode."""
    gamma: float = 1.0
    """Discount factor (1: the episode's sum of rewards, as the paper)."""
    gae_lambda: float = 0.95
    """GAE's lambda: 1 is the Monte Carlo return, 0 the one-step TD target."""
    epochs: int = 2
    """Passes over each rollout."""
    minibatches: int = 2
    """Minibatches per pass."""
    clip_coef: float = 0.2
    """Clipping range of the probability ratio."""
    ent_coef: float = 0.003
    """Weight of the entropy bonus."""
    vf_coef: float = 0.5
    """Weight of the value loss."""
    max_grad_norm: float = 0.5
    """Gradients are clipped to this global norm."""
    reward_form: Literal["sum", "final"] = "sum"
    """'sum': the reward after every observation counts (the paper); 'final': only the last
    belief's score (module notes)."""
    reward_scale: float | None = None
    """Factor on the rewards for learning; None: 1 / std of the first batch's returns."""
    starts: Literal["edges", "named"] = "edges"
    """Training starts: uniform over the grid's edge cells (the paper's), or over the
    scenario's named starts (where the flights will be launched)."""
    teacher: str | None = None
    """A registered policy (e.g. ``infotaxis``) whose moves the actor imitates first, or
    ``"clairvoyant"`` (a teacher that knows the truth; survey worlds with an unknown source);
    None: none (module notes)."""
    teacher_episodes: int = 0
    """Episodes flown by the teacher at the start of the training, its moves learnt by the
    actor (cross-entropy) and its returns by the critic; PPO from then on."""
    critic_truth: bool = False
    """The critic also sees the flight's truth (an asymmetric actor-critic; module notes):
    ln P(true cell), the source's offset from the drone and the standardised ln true flux.
    The actor does not, so the trained policy is flown as any other. Survey worlds with an
    unknown source and the mlp network only."""
    reach: int = 1
    """The actor's actions: 1, the five one-cell moves (the paper's); r > 1, every cell within
    r cells (Manhattan) of the drone, flown to by transit (as ``infotaxis-hop``, whose reach
    on the survey grid is 3; :func:`~fluxpilot.agents.infotaxis.reach_offsets` orders them)."""
    seed: int = 0
    """Seed of the run's one generator."""
    threads: int = 1
    """torch CPU threads while it trains or its policy acts, torch's own count set back
    afterwards (1 measured fastest for these small networks on 2 cores)."""

    def __post_init__(self):
        object.__setattr__(self, "hidden", check_hidden(self.hidden))
        get_reward(self.reward)
        check_counts(self, dict.fromkeys(("episodes", "flights", "epochs", "minibatches",
                                          "threads", "reach"), 1) | {"seed": 0})
        check_coefficients(self, {"learning_rate": "(0, 1)", "gamma": "[0, 1]",
                                  "gae_lambda": "[0, 1]"})
        if self.reward_form not in ("sum", "final"):
            raise ValueError(f"`reward_form` must be 'sum' or 'final', got {self.reward_form!r}")
        check_coefficients(self, {"clip_coef": "(0, 1)", "ent_coef": "[0, inf)",
                                  "vf_coef": "(0, inf)", "max_grad_norm": "(0, inf)"})
        if self.reward_scale is not None:
            check_coefficients(self, {"reward_scale": "(0, inf)"})
        if self.starts not in ("edges", "named"):
            raise ValueError(f"`starts` must be 'edges' or 'named', got {self.starts!r}")
        if not isinstance(self.critic_truth, bool):
            raise ValueError(f"`critic_truth` must be true or false, got {self.critic_truth!r}")
        if self.critic_truth and self.network != "mlp":
            raise ValueError(f"`critic_truth` needs the mlp network, not {self.network!r}")
        if self.flights < self.minibatches:
            raise ValueError(f"`minibatches` ({self.minibatches:,}) must not exceed `flights` "
                             f"({self.flights:,})")
        t = whole(self.teacher_episodes)
        if t is None or not 0 <= t <= self.episodes:
            raise ValueError(f"`teacher_episodes` must be an integer from 0 to `episodes`, "
                             f"got {self.teacher_episodes!r}")
        object.__setattr__(self, "teacher_episodes", t)
        if (self.teacher is None) != (t == 0):
            raise ValueError("`teacher` and `teacher_episodes` go together: name a policy and "
                             "give it episodes, or neither")
        # whether the name is registered is checked where the teacher flies (a training or
        # a resume, check_teacher_name): a finished run whose teacher was registered in Python loads
        # without it, for its weights never need the teacher again
        if self.teacher is not None and not (isinstance(self.teacher, str) and self.teacher):
            raise ValueError(f"`teacher` must be a policy's name or {CLAIRVOYANT!r}, got "
                             f"{self.teacher!r}")

    def resolved(self, scenario: Scenario) -> "PPOConfig":
        """The configuration with the scenario's default encoder filled in.

        Raises
        ------
        FluxpilotError
            ``critic_truth`` or the clairvoyant teacher in a world whose source is at a known
            cell.
        """
        known = scenario.paper_world or scenario.source.known
        if self.critic_truth and known:
            raise FluxpilotError("critic_truth (train --critic-truth) needs a survey scenario with "
                                 "the source at an unknown cell; the truth it shows is the "
                                 "source's cell")
        if self.teacher == CLAIRVOYANT and known:
            raise FluxpilotError(f"the {CLAIRVOYANT!r} teacher needs a survey scenario with "
                                 "the source at an unknown cell: it flies to tell the true "
                                 "cell from the others")
        return self if self.encoder else replace(self, encoder=default_encoder(scenario))

    def to_dict(self) -> dict:
        d = asdict(self)
        d["hidden"] = list(self.hidden)
        return d


class TrainingInterrupted(Exception):
    """Raised by :func:`train` on Ctrl-C or a stop request, with the state at the last
    completed iteration."""

    __reduce__ = reduce_exception      # pickled whole: its __init__ takes no message

    def __init__(self, state: NeuralTrainingState):
        super().__init__(f"interrupted after {state.episodes_done} episodes")
        self.state = state


def check_teacher_name(name: str) -> None:
    """Refuse (:class:`FluxpilotError`) a teacher that is neither a policy registered in this
    process nor the clairvoyant one, before it flies."""
    from fluxpilot.agents import POLICIES

    if name not in POLICIES and name != CLAIRVOYANT:
        raise FluxpilotError(f"`teacher` must be a registered policy ({', '.join(POLICIES)}) "
                             f"or {CLAIRVOYANT!r}, got {name!r} (a policy registered in "
                             "Python must be registered again, by the same code, before a "
                             "training it teaches starts or resumes)")


def restore(scenario: Scenario, config: PPOConfig, state: NeuralTrainingState,
            where: str = "ppo state"):
    """The encoder, actor, critic and Adam optimiser with ``state``'s arrays loaded.

    Every array is checked against what the configuration builds (names, shapes, dtypes,
    finite values; the optimiser's as :func:`~fluxpilot.agents.networks.load_optimizer_arrays`
    says), so a checkpoint's reader calls this first, with ``where`` its file.

    Raises
    ------
    FluxpilotError
        Naming ``where`` and the array.
    """
    config = config.resolved(scenario)
    enc, actor, critic = build_networks(scenario, config, torch.Generator().manual_seed(0))
    load_module_arrays(actor, state.arrays, "actor.", where=where)
    load_module_arrays(critic, state.arrays, "critic.", where=where)
    opt = torch.optim.Adam(list(actor.parameters()) + list(critic.parameters()),
                           lr=config.learning_rate, eps=1e-5)
    load_optimizer_arrays(opt, state.arrays, where=where,
                          stepped=state.extra.get("iterations", 0) > 0)
    return enc, actor, critic, opt


def build_networks(scenario: Scenario, config: PPOConfig, generator):
    """Encoder, actor (rows -> one logit per action of its reach) and critic (rows, with
    :data:`TRUTH_FEATURES` more columns if ``critic_truth`` -> 1 value) of a configuration."""
    config = config.resolved(scenario)
    enc = Encoder(config.encoder, scenario)
    actor = build_network(config.network, enc, len(reach_offsets(config.reach)), config.hidden,
                          out_gain=0.01, generator=generator)
    critic = build_network(config.network, enc, 1, config.hidden, out_gain=1.0,
                           extra_inputs=TRUTH_FEATURES if config.critic_truth else 0,
                           generator=generator)
    return enc, actor, critic


TRUTH_FEATURES = 4
"""Columns of :func:`truth_features`."""


def truth_features(dyn: SamplingDynamics, flights: Flights) -> np.ndarray:
    """What the asymmetric critic sees beside the observation, shape (flights, 4) float32:
    ln P(true cell) / ln(candidates) (0 when the belief is sure of it; clipped at P = 1e-12),
    the source's offset from the drone in grid widths (x, y), and ln(true flux) in standard
    deviations of the flight's prior from its mean."""
    n = flights.size
    p = flights.posterior.p[np.arange(n), flights.source]
    lp = np.log(np.maximum(p, 1e-12)) / np.log(len(dyn.candidates))
    src = dyn.candidates[flights.source]
    z = (np.log(flights.true_flux) - flights.prior_mean) / flights.prior_sd
    return np.stack([lp, (src[:, 0] - flights.x) / dyn.nx, (src[:, 1] - flights.y) / dyn.ny, z],
                    axis=1).astype(np.float32)


class PPOPolicy(NetworkPolicy):
    """The trained PPO policy: the most probable available move of its actor."""


def ppo_policy(scenario: Scenario, config: PPOConfig, arrays: dict, name: str = "ppo",
               threads: int | None = None) -> PPOPolicy:
    """The greedy policy of trained weights (``actor.*`` arrays), shapes checked."""
    enc, actor, _ = build_networks(scenario, config, torch.Generator().manual_seed(0))
    load_module_arrays(actor, arrays, "actor.", where=f"{name} weights")
    return PPOPolicy(actor, enc, name, threads=config.threads if threads is None else threads,
                     offsets=reach_offsets(config.reach) if config.reach > 1 else None,
                     grid=(scenario.grid.nx, scenario.grid.ny))


def new_training(scenario: Scenario, config: PPOConfig) -> NeuralTrainingState:
    """A fresh state: weights drawn from ``default_rng(seed)``, no episodes."""
    rng = np.random.default_rng(config.seed)
    _, actor, critic = build_networks(scenario, config, torch_generator(rng))
    return NeuralTrainingState(arrays={**module_arrays(actor, "actor."),
                                       **module_arrays(critic, "critic.")},
                               returns=np.empty(0), episodes_done=0, rng=rng,
                               extra={"iterations": 0})


def reward_dynamics(scenario: Scenario, reward: str, form: str
                    ) -> tuple[SamplingDynamics, SamplingDynamics]:
    """The dynamics that step a flight's moves but its last, and the one that steps its last:
    both with the reward (``form = "sum"``), or the first without one (``"final"``). They
    share the scenario's footprint; the flights' state is the caller's."""
    last = SamplingDynamics(scenario, reward)
    if form == "sum":
        return last, last
    return SamplingDynamics(scenario, None, footprint=last.footprint), last


def start_cells(scenario: Scenario, how: str) -> np.ndarray:
    """The cells training flights start from, shape (cells, 2): every edge cell
    (``"edges"``) or the scenario's named starts (``"named"``)."""
    if how == "edges":
        return np.asarray(edge_cells(scenario.grid.nx, scenario.grid.ny), dtype=np.int64)
    if not scenario.starts:    # a scenario built in code may have none (a file always has)
        raise ValueError(f"training starts 'named': scenario {scenario.name!r} has no named "
                         "starts; give it [starts] or train from the edges")
    return np.array(list(scenario.starts.values()), dtype=np.int64).reshape(-1, 2)


def draw_starts(scenario: Scenario, how: str, n: int, rng: np.random.Generator):
    """Start cells of ``n`` training flights: ``None`` (the dynamics draw them uniformly over
    the edge cells) or uniform over the scenario's named starts, shape (n, 2)."""
    if how == "edges":
        return None
    named = start_cells(scenario, how)
    return named[rng.integers(0, len(named), n)]


def finite_rewards(rewards: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rewards with the non-finite ones set to 0, and which flights had one (flights,).

    A non-finite reward comes from a belief the inference could not resolve (rare: about
    one flight in 10^5 of the survey, a candidate whose footprint underflowed); such a
    flight is left out of the update, and its reported return is the sum of its finite
    rewards (the count is kept in the state's ``extra["nonfinite_flights"]``).
    """
    bad = ~np.isfinite(rewards)
    return np.where(bad, 0.0, rewards), bad.any(axis=0)


def check_nonfinite(skip: np.ndarray, belief_bad: np.ndarray, reward: Reward,
                    done: int) -> None:
    """Refuse a batch in which a reward registered outside fluxpilot (not
    ``reward.builtin``) was not finite for a finite belief, or more than 1% of the flights
    (and more than one) had a non-finite belief or reward: ``skip`` (flights,) all of them,
    ``belief_bad`` those whose belief itself was not finite. The rare flight the inference
    cannot resolve is left out of the update (:func:`finite_rewards`); so many are a fault
    to report, not to train around (a batch of them all had left the update empty).

    Raises
    ------
    FluxpilotError
        Naming the reward where a registered one gave any for finite beliefs, else the
        inference.
    """
    n, k = skip.size, int(skip.sum())
    own = int((skip & ~belief_bad).sum())
    # a registered reward's own nan stops the training at once, as in Q-learning: taken as a
    # return of 0 it had been a perfect episode of a reward that is <= 0
    if not reward.builtin and own > 0:
        raise FluxpilotError(
            f"the reward {reward.name!r} was not finite (nan or inf) for {own:,} of {n:,} "
            f"flights in the batch after {done:,} episodes, whose beliefs were finite: a reward "
            "must return finite numbers; nothing was learned from this batch")
    if k <= max(1, n // 100):
        return
    raise FluxpilotError(
        f"{k:,} of {n:,} flights in the batch after {done:,} episodes had a belief or a "
        f"reward ({reward.name!r}) that is not finite: the inference cannot follow their "
        "true fluxes (training.flux_min, training.flux_max or training.source_flux against the "
        "prior); nothing was learned from this batch")


def gae(rewards: np.ndarray, values: np.ndarray, gamma: float, lam: float) -> np.ndarray:
    """Generalised advantages of fixed-length episodes that end after the last step.

    ``rewards``, ``values``: (steps, flights); the value after the last step is 0.

    Examples
    --------
    >>> r = np.array([[1.0], [2.0]]); v = np.zeros((2, 1))
    >>> gae(r, v, 1.0, 1.0)[:, 0]            # lambda = 1: the returns to go
    array([3., 2.])
    """
    adv = np.zeros_like(rewards)
    last = np.zeros(rewards.shape[1:])
    for t in range(rewards.shape[0] - 1, -1, -1):
        nxt = values[t + 1] if t + 1 < rewards.shape[0] else 0.0
        delta = rewards[t] + gamma * nxt - values[t]
        last = delta + gamma * lam * last
        adv[t] = last
    return adv


@threads_kept
def train(scenario: Scenario, config: PPOConfig, state: NeuralTrainingState | None = None, *,
          progress: Callable[[int, dict], None] | None = None,
          checkpoint: Callable[[NeuralTrainingState], None] | None = None,
          checkpoint_every: int = 100_000,
          stop: Callable[[], bool] | None = None) -> NeuralTrainingState:
    """Train an actor-critic by PPO; returns the final :class:`NeuralTrainingState`.

    Parameters
    ----------
    scenario, config
        The world and the hyperparameters (``config.resolved(scenario)`` is trained).
    state : NeuralTrainingState, optional
        Continue from this state (a checkpoint); default :func:`new_training`.
    progress : callable(episodes_done, fields), optional
        Called after every iteration with ``{"return": mean recent return, ...}``.
    checkpoint : callable(NeuralTrainingState), optional
        Called with a consistent state about every ``checkpoint_every`` episodes.
    checkpoint_every : int
        Episodes between checkpoints (100,000 by default).
    stop : callable() -> bool, optional
        Asked before every iteration; true stops the training there.

    Raises
    ------
    TrainingInterrupted
        On a stop request or a KeyboardInterrupt, with the state after the last completed
        iteration.
    ContractError
        A teacher's action the mask forbids or outside the actions (a ``FluxpilotError``).
    FluxpilotError
        A batch that cannot be learned from: a registered reward not finite, too many
        beliefs the inference could not follow (:func:`check_nonfinite`), a loss or
        gradient not finite, a teacher beyond the actor's reach. No state comes with it:
        the last checkpoint (``checkpoint``) is the state to resume from.
    """
    config = config.resolved(scenario)
    set_threads(config.threads)
    if state is None:
        state = new_training(scenario, config)
    dyn, dyn_last = reward_dynamics(scenario, config.reward, config.reward_form)
    T = dyn.horizon - 1                                   # moves per flight
    offsets = reach_offsets(config.reach)
    A = len(offsets)                                      # the actor's actions
    rng = state.rng
    enc, actor, critic, opt = restore(scenario, config, state)
    teacher = None
    if config.teacher is not None and state.episodes_done < config.teacher_episodes:
        if config.teacher == CLAIRVOYANT:
            teacher = ClairvoyantTeacher(scenario)
        else:
            from fluxpilot.agents import get_policy

            check_teacher_name(config.teacher)
            teacher = get_policy(config.teacher, scenario, dyn.footprint)
    privileged = isinstance(teacher, ClairvoyantTeacher)
    params = list(actor.parameters()) + list(critic.parameters())
    returns = np.empty(config.episodes)
    returns[:state.episodes_done] = state.returns
    done = state.episodes_done
    extra = dict(state.extra)
    next_checkpoint = (done // checkpoint_every + 1) * checkpoint_every
    started = time.perf_counter() - state.wall_time_s

    def snapshot() -> NeuralTrainingState:
        return NeuralTrainingState(
            arrays={**module_arrays(actor, "actor."), **module_arrays(critic, "critic."),
                    **optimizer_arrays(opt)},
            returns=returns[:done].copy(), episodes_done=done, rng=copy_rng(rng),
            wall_time_s=time.perf_counter() - started, extra=dict(extra))

    while done < config.episodes:
        if stop is not None and stop():
            raise TrainingInterrupted(snapshot())
        before = snapshot()                       # Ctrl-C inside an iteration rolls back to it
        try:
            n = min(config.flights, config.episodes - done)
            if config.anneal_lr:
                for g in opt.param_groups:
                    g["lr"] = config.learning_rate * (1.0 - done / config.episodes)
            imitate = teacher is not None and done < config.teacher_episodes
            if imitate:                       # the teacher's batches end at teacher_episodes
                n = min(n, config.teacher_episodes - done)
            # -- rollout: fly n new flights start to end with the current policy (or teacher)
            flights = dyn.reset(n, rng, start=draw_starts(scenario, config.starts, n, rng))
            if imitate and not privileged:
                here = np.stack([flights.x, flights.y], axis=1)
                if not np.array_equal(teacher.reset(here), here):
                    raise FluxpilotError(f"teacher {config.teacher!r} does not start where the "
                                         "flight starts; name one that flies one-cell moves")
            obs = np.empty((T, n, enc.size), dtype=np.float32)
            truth = np.empty((T, n, TRUTH_FEATURES if config.critic_truth else 0),
                             dtype=np.float32)
            masks = np.empty((T, n, A), dtype=bool)
            actions = np.empty((T, n), dtype=np.int64)
            logps = np.empty((T, n), dtype=np.float32)
            rewards = np.empty((T, n), dtype=np.float64)
            skip = np.zeros(n, dtype=bool)      # flights with a non-finite belief or reward
            for t in range(T):
                o = dyn.observation(flights)
                obs[t], bad = enc.encode(o)
                skip |= bad
                if config.critic_truth:
                    truth[t] = truth_features(dyn, flights)
                masks[t] = hop_mask(flights.x, flights.y, offsets, dyn.nx, dyn.ny)
                if imitate:
                    mask = dyn.action_mask(flights)
                    flown = (teacher.moves(flights) if privileged
                             else teacher.act(o, mask.copy(), rng))
                    try:        # an invalid action is the teacher's fault, not the reach's
                        refuse_forbidden(flown, mask)
                        dyn.destinations(flights, flown)
                    except ContractError as exc:
                        raise ContractError(f"teacher {config.teacher!r}: its act() before "
                                            f"observation {t + 1}: {exc}",
                                            of="actions") from None
                    actions[t] = hop_index(flights.x, flights.y, flown, offsets, dyn.ny)
                    if (actions[t] < 0).any():
                        raise FluxpilotError(f"teacher {config.teacher!r} flew further than the "
                                             f"actor's reach ({config.reach} cells); name one "
                                             "that stays within it, or raise the reach")
                    logps[t] = 0.0
                    r = (dyn_last if t == T - 1 else dyn).step(flights, flown, rng)
                    rewards[t] = 0.0 if r is None else r
                    continue
                with torch.no_grad():
                    logits = masked(actor(torch.from_numpy(obs[t])), torch.from_numpy(masks[t]))
                    logp_all = torch.log_softmax(logits, dim=1).numpy()
                # a ~ softmax(logits) by the inverse CDF: the first move whose cumulative
                # probability exceeds u (an unavailable move has probability exactly 0)
                cdf = np.cumsum(np.exp(logp_all, dtype=np.float64), axis=1)
                u = rng.random(n) * cdf[:, -1]
                actions[t] = np.minimum((cdf <= u[:, None]).sum(axis=1), A - 1)
                logps[t] = logp_all[np.arange(n), actions[t]]
                flown = hop_actions(flights.x, flights.y, actions[t], offsets, dyn.ny)
                r = (dyn_last if t == T - 1 else dyn).step(flights, flown, rng)
                rewards[t] = 0.0 if r is None else r
            belief_bad = skip.copy()
            rewards, bad = finite_rewards(rewards)
            skip |= bad
            check_nonfinite(skip, belief_bad, get_reward(config.reward), done)
            if skip.any():
                extra["nonfinite_flights"] = extra.get("nonfinite_flights", 0) + int(skip.sum())
            total = rewards.sum(axis=0)
            if "reward_scale" not in extra:
                sd = float(rewards.sum(axis=0)[~skip].std())
                extra["reward_scale"] = (config.reward_scale if config.reward_scale is not None
                                         else 1.0 / sd if sd > 0 else 1.0)
            scale = extra["reward_scale"]
            # -- advantages and value targets (the critic learns the scaled returns)
            b_obs = torch.from_numpy(obs.reshape(T * n, -1))
            # the critic's rows: the observation, and the truth if it sees it
            b_cin = (torch.from_numpy(np.concatenate([obs, truth], axis=2).reshape(T * n, -1))
                     if config.critic_truth else b_obs)
            with torch.no_grad():
                values = critic(b_cin)[:, 0].numpy().reshape(T, n).astype(np.float64)
            adv = gae(rewards * scale, values, config.gamma, config.gae_lambda)
            targets = adv + values
            keep = np.flatnonzero(np.broadcast_to(~skip, (T, n)).reshape(-1))
            if skip.any():
                b_obs, b_cin = b_obs[keep], b_cin[keep]
            b_mask = torch.from_numpy(masks.reshape(T * n, A)[keep])
            b_act = torch.from_numpy(actions.reshape(-1)[keep])
            b_logp = torch.from_numpy(logps.reshape(-1)[keep])
            b_adv = torch.from_numpy(adv.reshape(-1)[keep].astype(np.float32))
            b_ret = torch.from_numpy(targets.reshape(-1)[keep].astype(np.float32))
            # -- learn: epochs of minibatch steps on the clipped objective
            # every row in one minibatch, none empty: a last iteration of few flights may
            # have fewer rows than --minibatches (equal parts where N divides, as CleanRL)
            N = len(keep)
            parts = min(config.minibatches, N)
            bounds = np.arange(parts + 1) * N // parts
            clipped = []
            for _ in range(config.epochs):
                order = torch.from_numpy(rng.permutation(N))
                for k in range(parts):
                    mb = order[bounds[k]:bounds[k + 1]]
                    logits = masked(actor(b_obs[mb]), b_mask[mb])
                    logp_all = torch.log_softmax(logits, dim=1)
                    new_logp = logp_all.gather(1, b_act[mb, None])[:, 0]
                    entropy = -(logp_all.exp() * logp_all).sum(dim=1).mean()
                    v_loss = 0.5 * ((critic(b_cin[mb])[:, 0] - b_ret[mb]) ** 2).mean()
                    if imitate:                   # behaviour cloning: the teacher's moves
                        ratio = torch.ones_like(new_logp)
                        loss = -new_logp.mean() + config.vf_coef * v_loss
                    else:
                        ratio = (new_logp - b_logp[mb]).exp()
                        a = b_adv[mb]
                        if len(a) > 1:            # one row has no spread to divide by
                            a = (a - a.mean()) / (a.std() + 1e-8)
                        pg_loss = torch.max(-a * ratio, -a * ratio.clamp(
                            1 - config.clip_coef, 1 + config.clip_coef)).mean()
                        loss = pg_loss - config.ent_coef * entropy + config.vf_coef * v_loss
                    opt.zero_grad()
                    loss.backward()
                    if not torch.isfinite(torch.nn.utils.clip_grad_norm_(params,
                                                                        config.max_grad_norm)):
                        raise FluxpilotError(f"the ppo loss's gradient is not finite after "
                                             f"{done:,} episodes; the weights were not changed "
                                             "(try a smaller --learning-rate)")
                    opt.step()
                    clipped.append(float(((ratio - 1).abs() > config.clip_coef).float().mean()))
            returns[done:done + n] = total
            done += n
            extra["iterations"] = extra.get("iterations", 0) + 1
            if progress is not None:
                progress(done, {"return": float(total.mean()),
                                "entropy": float(entropy.detach()), "clipped": float(np.mean(clipped))})
            if checkpoint is not None and done >= next_checkpoint and done < config.episodes:
                checkpoint(snapshot())
                next_checkpoint = (done // checkpoint_every + 1) * checkpoint_every
        except KeyboardInterrupt:
            raise TrainingInterrupted(before if done == before.episodes_done
                                      else snapshot()) from None
    final = snapshot()
    if not np.isfinite(final.returns).all() or not all(
            np.isfinite(v).all() for v in final.arrays.values() if v.dtype.kind == "f"):
        raise FluxpilotError("the ppo training produced non-finite weights or returns")
    return final


def copy_rng(rng: np.random.Generator) -> np.random.Generator:
    """An independent generator in the same state."""
    import copy

    return copy.deepcopy(rng)
