"""Small PyTorch networks over encoded observations, and the policy that acts with one.

Design note. A network maps encoded rows (flights, features) (:mod:`~fluxpilot.agents.encoders`)
to one value per move: logits for the actor of PPO, action values for DQN, one value for a
critic. Two bodies, chosen by name: ``mlp`` (the whole row through fully connected layers;
the default, small enough for the paper world's 38 features and the survey's 10 x 10 map) and
``cnn`` (the maps through two small convolutions, then joined with the flat part).

Randomness. Weights are initialised from a :class:`torch.Generator` seeded from the run's one
numpy generator; nothing here draws from torch's global generator, so a run is reproduced by
its seed alone. On the CPU with a fixed thread count torch's kernels are deterministic, so the
same seed gives the same weights bit for bit (a test checks it).

Files. Weights and optimiser moments go to ``.npz`` files as plain arrays, named by the
``state_dict`` keys (:func:`module_arrays`), never by pickle; :func:`load_module_arrays` checks
every name and shape against the network the run's configuration builds before loading.

PyTorch is imported by this module: import it only where a neural agent is used
(:func:`~fluxpilot.agents.encoders.require_torch` says how to install it).
"""

from __future__ import annotations

import copy
import functools
import math
import os
from dataclasses import dataclass, field

import numpy as np

from fluxpilot.agents.base import BasePolicy, check_in_table, whole
from fluxpilot.agents.encoders import Encoder, require_torch
from fluxpilot.env.dynamics import Observation
from fluxpilot.errors import FluxpilotError

# torch and numba both run OpenMP; by default an idle OpenMP thread spins for a while after
# each parallel region, taking the core the other library needs next. Waiting passively
# measured 1.6x less CPU per PPO iteration on 2 cores (it must be set before OpenMP starts;
# a user's own setting wins).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
torch = require_torch()
nn = torch.nn


def _start_numba_pool() -> None:
    """Start numba's thread pool now and keep torch's thread count as it was: the pool sets
    the process's OpenMP count (torch's too) when it starts, on the first parallel kernel,
    which the dynamics reach after a policy was built; a user's torch.set_num_threads(3)
    had become numba's count after the first simulated flight, and stayed so."""
    import numba

    before = torch.get_num_threads()
    numba.get_num_threads()             # launches the pool
    if torch.get_num_threads() != before:
        torch.set_num_threads(before)


_start_numba_pool()

__all__ = ["ADAM_STATE", "MAX_LAYERS", "MAX_WIDTH", "NETWORKS", "NetworkPolicy",
           "NeuralTrainingState", "build_network", "check_counts", "check_hidden", "check_network",
           "load_module_arrays", "load_optimizer_arrays", "masked", "module_arrays",
           "optimizer_arrays", "set_threads", "threads_kept", "torch_generator", "torch_info"]

NETWORKS = {"mlp": "fully connected layers over the whole encoded row",
            "cnn": "two 3x3 convolutions over the maps (8 and 16 channels, the second of "
                   "stride 2), joined with the flat part, then fully connected layers"}
"""Network bodies by name."""

NEG = -1e9
"""The logit / value given to an unavailable move (never chosen, exp() is exactly 0)."""
MAX_WIDTH, MAX_LAYERS = 4096, 8
"""The widest hidden layer and the most hidden layers a configuration may ask for."""


def check_hidden(hidden) -> tuple[int, ...]:
    """Hidden-layer widths as a tuple of ints: 1 to :data:`MAX_LAYERS` integers of 1 to
    :data:`MAX_WIDTH` (a run.json or sweep file is checked as the ``--hidden`` flag is).

    Raises
    ------
    ValueError
        Naming what is allowed.
    """
    try:
        widths = tuple(hidden)
    except TypeError:
        widths = ()
    if not 1 <= len(widths) <= MAX_LAYERS or any(
            isinstance(h, bool) or not isinstance(h, (int, np.integer))
            or not 1 <= h <= MAX_WIDTH for h in widths):
        raise ValueError(f"`hidden` must be 1-{MAX_LAYERS} integer widths of 1-{MAX_WIDTH}, "
                         f"got {hidden!r}"[:200])
    return tuple(int(h) for h in widths)


def check_counts(config, minimum: dict[str, int]) -> None:
    """Check a frozen configuration's integer fields, each at least its ``minimum``, and store
    each as a Python int (:func:`whole`); a ``seed`` >= 0 is what
    :func:`numpy.random.default_rng` takes (``None`` would mean unseeded draws).

    Raises
    ------
    ValueError
        Naming the field, its value and the minimum.
    """
    for name, lo in minimum.items():
        v = whole(getattr(config, name))
        if v is None or v < lo:
            raise ValueError(f"`{name}` must be an integer >= {lo}, got "
                             f"{getattr(config, name)!r}"[:200])
        object.__setattr__(config, name, v)


def check_coefficients(config, rules: dict[str, str]) -> None:
    """Check a frozen configuration's float fields (a numpy float stored as a float): each
    finite and in its range, given as
    ``"(0, 1)"``, ``"[0, inf)"``, ``"(0, inf)"`` (brackets: closed ends; a TOML ``nan`` or
    ``inf`` in a sweep file is refused here, not in a JSON writer later).

    Raises
    ------
    ValueError
        Naming the field, its value and the range.
    """
    for name, rule in rules.items():
        v = getattr(config, name)
        lo, hi = (float(b) for b in rule[1:-1].split(","))
        ok = (not isinstance(v, bool) and isinstance(v, (int, float, np.floating))
              and np.isfinite(v) and (lo <= v if rule[0] == "[" else lo < v)
              and (v <= hi if rule[-1] == "]" else v < hi))
        if not ok:
            raise ValueError(f"`{name}` must be a finite number in {rule}, got {v!r}"[:200])
        if isinstance(v, np.floating):      # as a run.json holds it (np.float32 is no float)
            object.__setattr__(config, name, float(v))


def set_threads(threads: int) -> None:
    """Use ``threads`` CPU threads for torch's kernels (process-wide; 1 is fastest for these
    small networks on a 2-core machine)."""
    threads = int(threads)
    if threads < 1:
        raise ValueError(f"`threads` must be >= 1, got {threads}")
    # numba's pool, which sets the process's OpenMP count (torch's too) when it starts, was
    # started at this module's import (_start_numba_pool): it cannot undo the count below
    # (torch had trained on all cores while run.json said 1)
    if torch.get_num_threads() != threads:
        torch.set_num_threads(threads)


def threads_kept(fn):
    """``fn`` with torch's thread count put back afterwards as it was before: :func:`set_threads`
    is process-wide, and a user's own torch work in the same process had gone on with one
    thread after a training or an evaluation of a neural policy (setting it back costs
    ~15 us, against ~250 us for one forward pass of a batch)."""
    @functools.wraps(fn)
    def kept(*args, **kwargs):
        before = torch.get_num_threads()
        try:
            return fn(*args, **kwargs)
        finally:
            if torch.get_num_threads() != before:
                torch.set_num_threads(before)
    return kept


def torch_info(threads: int) -> dict:
    """The torch version and the ``threads`` a training ran on, for run.json."""
    return {"torch": torch.__version__, "torch_threads": int(threads)}


def torch_generator(rng: np.random.Generator) -> "torch.Generator":
    """A torch generator seeded from the run's numpy generator (one draw)."""
    g = torch.Generator()
    g.manual_seed(int(rng.integers(0, 2**63 - 1)))
    return g


class _MLPBody(nn.Module):
    def __init__(self, inputs: int, hidden: tuple[int, ...], activation):
        super().__init__()
        layers, n = [], inputs
        for h in hidden:
            layers += [nn.Linear(n, h), activation()]
            n = h
        self.net = nn.Sequential(*layers)
        self.out_features = n

    def forward(self, x):
        return self.net(x)


class _CNNBody(nn.Module):
    """Convolutions over the maps of an encoded row, joined with its flat part."""

    def __init__(self, encoder: Encoder, hidden: tuple[int, ...], activation):
        super().__init__()
        self.v = encoder.vector_size
        self.c = encoder.channels
        self.hw = encoder.map_shape
        self.conv = nn.Sequential(nn.Conv2d(self.c, 8, 3, padding=1), nn.ReLU(),
                                  nn.Conv2d(8, 16, 3, stride=2, padding=1), nn.ReLU(),
                                  nn.Flatten())
        h2, w2 = (self.hw[0] + 1) // 2, (self.hw[1] + 1) // 2
        self.mlp = _MLPBody(self.v + 16 * h2 * w2, hidden, activation)
        self.out_features = self.mlp.out_features

    def forward(self, x):
        maps = x[:, self.v:].reshape(-1, self.c, *self.hw)
        return self.mlp(torch.cat([x[:, :self.v], self.conv(maps)], dim=1))


def check_network(kind: str, encoder: Encoder) -> None:
    """Refuse a network that cannot read the encoder's rows (before anything is written).

    Raises
    ------
    FluxpilotError
        An unknown network, or ``cnn`` over an encoder without a map.
    """
    if kind not in NETWORKS:
        raise FluxpilotError(f"unknown network {kind!r}; choose one of: " + ", ".join(NETWORKS))
    if kind == "cnn" and encoder.map_shape is None:
        raise FluxpilotError(f"network 'cnn' needs an encoder with a map; "
                             f"{encoder.spec!r} has none (use 'mlp')")


def build_network(kind: str, encoder: Encoder, outputs: int, hidden: tuple[int, ...], *,
                  activation: str = "tanh", out_gain: float = 1.0, extra_inputs: int = 0,
                  generator: "torch.Generator") -> "nn.Module":
    """A network from encoded rows (B, encoder.size) to (B, outputs), initialised from
    ``generator``: orthogonal weights of gain sqrt(2) in the body and ``out_gain`` in the last
    layer, zero biases (the initialisation of CleanRL's PPO). ``extra_inputs`` columns after
    the encoded ones (an mlp only): rows are then (B, encoder.size + extra_inputs)."""
    check_network(kind, encoder)
    if extra_inputs and kind != "mlp":
        raise FluxpilotError(f"extra inputs need the mlp network, not {kind!r}")
    act = {"tanh": nn.Tanh, "relu": nn.ReLU}[activation]
    hidden = tuple(int(h) for h in hidden)
    body = (_MLPBody(encoder.size + int(extra_inputs), hidden, act) if kind == "mlp"
            else _CNNBody(encoder, hidden, act))
    net = nn.Sequential(body, nn.Linear(body.out_features, int(outputs)))
    last = net[-1]
    with torch.no_grad():
        for m in net.modules():
            if isinstance(m, (nn.Linear, nn.Conv2d)):
                gain = out_gain if m is last else math.sqrt(2.0)
                nn.init.orthogonal_(m.weight, gain, generator=generator)
                nn.init.zeros_(m.bias)
    return net


def masked(values: "torch.Tensor", mask: "torch.Tensor") -> "torch.Tensor":
    """``values`` where the move is available, :data:`NEG` where not."""
    return torch.where(mask, values, torch.full_like(values, NEG))


# -- arrays in and out -------------------------------------------------------------------------

def module_arrays(module: "nn.Module", prefix: str = "") -> dict[str, np.ndarray]:
    """The module's ``state_dict`` as numpy arrays (copies), keys prefixed."""
    return {prefix + k: v.detach().cpu().numpy().copy() for k, v in module.state_dict().items()}


def load_module_arrays(module: "nn.Module", arrays: dict[str, np.ndarray], prefix: str = "",
                       where: str = "weights") -> None:
    """Load ``arrays`` (as :func:`module_arrays` wrote them) into ``module``, checking that
    the names, shapes and dtypes are exactly those of the module and the values finite.

    Raises
    ------
    FluxpilotError
        A missing or extra array, a shape or dtype that differs, a non-finite value.
    """
    expected = module.state_dict()
    given = {k[len(prefix):]: v for k, v in arrays.items() if k.startswith(prefix)}
    missing = [k for k in expected if k not in given]
    extra = [k for k in given if k not in expected]
    if missing or extra:
        raise FluxpilotError(f"{where}: the arrays do not match the network of the run's "
                             f"configuration (missing {missing[:3] or 'none'}, unexpected "
                             f"{extra[:3] or 'none'})")
    state = {}
    for k, ref in expected.items():
        a = given[k]
        want = tuple(ref.shape)
        dtype = str(ref.dtype).replace("torch.", "")
        if not isinstance(a, np.ndarray) or a.shape != want or str(a.dtype) != dtype:
            got = (f"{a.dtype} shaped {a.shape}" if isinstance(a, np.ndarray)
                   else type(a).__name__)
            raise FluxpilotError(f"{where}: {prefix + k} is {got}, expected {dtype} shaped "
                                 f"{want}")
        if a.dtype.kind == "f" and not np.isfinite(a).all():
            raise FluxpilotError(f"{where}: {prefix + k} holds non-finite values")
        state[k] = torch.from_numpy(np.array(a))
    module.load_state_dict(state)


def optimizer_arrays(opt: "torch.optim.Optimizer", prefix: str = "opt.") -> dict[str, np.ndarray]:
    """Adam's per-parameter state (step, first and second moments) as arrays."""
    out = {}
    for i, st in opt.state_dict()["state"].items():
        for k, v in st.items():
            out[f"{prefix}{i}.{k}"] = (v.detach().cpu().numpy().copy() if torch.is_tensor(v)
                                       else np.asarray(v))
    return out


ADAM_STATE = ("step", "exp_avg", "exp_avg_sq")
"""What Adam keeps per parameter once it has stepped (torch's names)."""


def load_optimizer_arrays(opt: "torch.optim.Optimizer", arrays: dict[str, np.ndarray],
                          prefix: str = "opt.", where: str = "checkpoint",
                          stepped: bool | None = None) -> None:
    """Restore what :func:`optimizer_arrays` saved into a freshly built optimiser (Adam),
    checking every parameter's entry: all of :data:`ADAM_STATE` or none (never stepped),
    ``step`` a whole number >= 1, the moments finite, of their parameter's shape and dtype,
    the second one >= 0.

    ``stepped``: whether the training has taken an optimiser step (its checkpoint counts
    them); then every parameter must hold its state, for every step updates all of them (a
    checkpoint stripped of its optimiser had resumed as a fresh Adam, 0.175 off the
    uninterrupted weights, without a word); ``False``: none may. ``None``: either.

    Raises
    ------
    FluxpilotError
        Naming ``where`` and the array.
    """
    sd = opt.state_dict()
    params = [p for g in opt.param_groups for p in g["params"]]
    known = {f"{prefix}{i}.{k}" for i in range(len(params)) for k in ADAM_STATE}
    extra = sorted(k for k in arrays if k.startswith(prefix) and k not in known)
    if extra:
        raise FluxpilotError(f"{where}: unexpected optimiser state {', '.join(extra)[:120]} "
                             f"(the network has {len(params)} parameters, each with "
                             f"{', '.join(ADAM_STATE)})")
    state = {}
    for i, p in enumerate(params):
        names = {k: f"{prefix}{i}.{k}" for k in ADAM_STATE}
        have = [k for k, n in names.items() if n in arrays]
        if stepped is not None and bool(have) != stepped:
            raise FluxpilotError(
                f"{where}: " + (f"optimiser state {names['step']} and the rest of parameter "
                                f"{i}'s are missing, though the training has stepped"
                                if stepped else f"optimiser state {names['step']} is there, "
                                "though the training has taken no step")
                + ": the checkpoint is damaged (delete it, or train again with --force)")
        if not have:
            continue                                        # never stepped
        if len(have) < len(ADAM_STATE):
            missing = [names[k] for k in ADAM_STATE if k not in have]
            raise FluxpilotError(f"{where}: optimiser state {', '.join(missing)} is missing")
        step = arrays[names["step"]]
        if (step.shape != () or step.dtype.kind not in "fiu" or not np.isfinite(step)
                or step < 1 or step != np.floor(step)):
            raise FluxpilotError(f"{where}: optimiser state {names['step']} must be one whole "
                                 f"number >= 1 (the steps taken), got {step.dtype} shaped "
                                 f"{step.shape}" + (f" = {step.item()!r}" if step.size == 1
                                                    else ""))
        entry = {"step": torch.from_numpy(np.array(step, dtype=np.float32))}
        dtype = str(p.dtype).replace("torch.", "")
        for k in ("exp_avg", "exp_avg_sq"):
            v = arrays[names[k]]
            if tuple(v.shape) != tuple(p.shape) or str(v.dtype) != dtype:
                raise FluxpilotError(f"{where}: optimiser state {names[k]} is {v.dtype} shaped "
                                     f"{v.shape}, its parameter {dtype} {tuple(p.shape)}")
            if not np.isfinite(v).all():
                raise FluxpilotError(f"{where}: optimiser state {names[k]} is not finite")
            entry[k] = torch.from_numpy(np.array(v))
        if (arrays[names["exp_avg_sq"]] < 0).any():
            raise FluxpilotError(f"{where}: optimiser state {names['exp_avg_sq']} (a mean "
                                 "square) is negative")
        state[i] = entry
    sd["state"] = state
    opt.load_state_dict(sd)


@dataclass
class NeuralTrainingState:
    """Everything needed to continue a neural training exactly where it stopped.

    Attributes
    ----------
    arrays : dict of str to ndarray
        The networks' weights (``actor.*``, ``critic.*``, ``q.*``, ``target.*``), the
        optimiser's moments (``opt.*``) and the agent's buffers (``replay.*``).
    returns : ndarray (episodes_done,) float64
        Sum of rewards of every episode so far (the registry's rewards, unscaled).
    episodes_done : int
    rng : numpy.random.Generator
        The run's one generator, in its state after the last completed batch.
    wall_time_s : float
        Training time so far, summed over resumed sessions (s).
    extra : dict
        JSON-able scalars of the algorithm (reward scale, update count, ...).
    """

    arrays: dict
    returns: np.ndarray
    episodes_done: int
    rng: np.random.Generator
    wall_time_s: float = 0.0
    extra: dict = field(default_factory=dict)

    def copy(self) -> "NeuralTrainingState":
        return NeuralTrainingState({k: v.copy() for k, v in self.arrays.items()},
                                   self.returns.copy(), self.episodes_done,
                                   copy.deepcopy(self.rng), self.wall_time_s, dict(self.extra))


class NetworkPolicy(BasePolicy):
    """Greedy on a network's outputs over the available moves (ties to the lowest index).

    Parameters
    ----------
    network : torch.nn.Module
        Encoded rows (B, encoder.size) -> (B, 5): logits (PPO's actor) or action values (DQN);
        (B, len(offsets)) with ``offsets``.
    encoder : Encoder
    name : str
    batch : int
        Rows per forward pass (memory bound only).
    threads : int or None
        torch CPU threads while acting (default: leave torch's setting).
    offsets : ndarray (n, 2) or None
        The network's actions as cell offsets (:func:`~fluxpilot.agents.infotaxis.reach_offsets`
        of a PPO with ``reach > 1``, flown to by transit); None: the five moves.
    grid : (nx, ny), required with ``offsets``
    """

    deterministic = True   # argmax: the same observation gives the same move

    def __init__(self, network, encoder: Encoder, name: str = "neural", *, batch: int = 16384,
                 threads: int | None = 1, offsets: np.ndarray | None = None,
                 grid: tuple[int, int] | None = None):
        self.network = network.eval()
        self.encoder = encoder
        self.name = name
        self.batch = int(batch)
        self.threads = threads
        if offsets is not None and grid is None:
            raise ValueError("a network over hops needs the grid's (nx, ny)")
        self.offsets = offsets
        self.grid = grid

    @threads_kept
    def act(self, observation: Observation, action_mask, rng):
        # another grid's cells, or a longer flight's steps, would be encoded as this one's
        # edge (a one-hot clips): refused, as for a Q-table
        check_in_table(self.name, self.encoder.world, observation.x, observation.y,
                       observation.t)
        if self.threads is not None:
            set_threads(self.threads)
        x = self.encoder(observation)
        if self.offsets is None:
            mask = np.asarray(action_mask, dtype=bool)
        else:                       # hops: every cell within reach that is on the grid
            from fluxpilot.agents.infotaxis import hop_mask

            nx, ny = self.grid
            mask = hop_mask(observation.x, observation.y, self.offsets, nx, ny)
        out = np.empty(x.shape[0], dtype=np.int64)
        with torch.no_grad():
            for i in range(0, x.shape[0], self.batch):
                v = self.network(torch.from_numpy(x[i:i + self.batch]))
                v = masked(v, torch.from_numpy(mask[i:i + self.batch]))
                out[i:i + self.batch] = torch.argmax(v, dim=1).numpy()
        if self.offsets is None:
            return out
        from fluxpilot.agents.infotaxis import hop_actions

        return hop_actions(observation.x, observation.y, out, self.offsets, ny)
