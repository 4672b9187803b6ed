"""The policy protocol: every flight policy acts through it, and a registry finds them by name.

A policy drives a batch of flights in closed loop, one step at a time (pysteps-style
interface, documented once here)::

    starts = policy.reset(starts)                    # (flights, 2) -> first observation cells
    while flights go on:
        actions = policy.act(observation, action_mask, rng)      # (flights,) int64
        dynamics.step(state, actions, rng)

``reset(starts, mask=None)``
    Flights ``mask`` (all when ``None``) begin at ``starts`` (flights, 2). Returns the cells
    of their first observation, shape (flights, 2): normally the starts themselves; a survey
    pattern flies to its first waypoint before it observes. Stateful policies forget the
    flights being reset; ``next`` (:func:`fluxpilot.survey.plans.next_step`) asks a policy
    at a log's state without replaying the flight, so it needs one that reads its step and
    cell from the observation.
``act(observation, action_mask, rng) -> actions``
    ``observation`` is the :class:`~fluxpilot.env.dynamics.Observation` of the batch (cell,
    observation index, belief; never the truth), ``action_mask`` (flights, 5) bool the
    available moves, ``rng`` the one generator of the run. Returns one action per flight
    (flights,) int64: a move 0-4 (:mod:`fluxpilot.model.grid`) that the mask allows, or a
    transit to a cell (``N_MOVES + i ny + j``).

``deterministic`` tells whether a policy's actions depend on ``rng`` (False for ``random``):
evaluation and plans print a path only for deterministic ones. ``cell_and_time_only`` (an
optional attribute, False when absent) tells that ``act`` reads nothing of the observation but
the cell and the observation index (a Q-table, a fixed path, the paper world's dynamic
program): every flight from one start then flies the same path, whatever its readings or
the world it drew.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Protocol, runtime_checkable

import numpy as np

from fluxpilot.config.scenario import Scenario
from fluxpilot.config.validation import (check_registry_name, check_replace,
                                         registered_by_fluxpilot)
from fluxpilot.env.dynamics import Observation
from fluxpilot.errors import ContractError, FluxpilotError, PolicyTypeError
from fluxpilot.model.footprint import Footprint
from fluxpilot.model.grid import ACTIONS, off_grid

__all__ = ["POLICIES", "RESERVED_NAMES", "BasePolicy", "Policy", "PolicyEntry",
           "check_in_table", "check_policy_world", "first_cells", "get_policy",
           "register_policy", "whole"]


@runtime_checkable
class Policy(Protocol):
    """What every flight policy implements (module notes)."""

    name: str
    deterministic: bool

    def reset(self, starts: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray: ...

    def act(self, observation: Observation, action_mask: np.ndarray,
            rng: np.random.Generator) -> np.ndarray: ...


class BasePolicy:
    """Defaults for policies whose action depends only on the observation: ``reset`` starts
    where told and keeps no state."""

    name = "policy"
    deterministic = True
    cell_and_time_only = False

    def reset(self, starts: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
        return np.asarray(starts, dtype=np.int64).reshape(-1, 2)

    def act(self, observation: Observation, action_mask: np.ndarray,
            rng: np.random.Generator) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError


def first_cells(policy: Policy, starts: np.ndarray, grid: tuple[int, int] | None = None
                ) -> np.ndarray:
    """``policy.reset(starts)`` for flights beginning at ``starts`` (flights, 2), checked:
    the cells of their first observation, (flights, 2) int64, within ``grid`` ``(nx, ny)``
    where given.

    Raises
    ------
    FluxpilotError
        The policy returned anything else (a user's ``reset`` that returns nothing would
        otherwise have its flights begin at cells drawn over the grid's edge), or a cell off
        ``grid``.
    """
    starts = np.asarray(starts, dtype=np.int64).reshape(-1, 2)
    first = policy.reset(starts)
    arr = None if first is None else np.asarray(first)
    if (arr is None or arr.shape != starts.shape or arr.dtype.kind not in "iu"
            and not (arr.dtype.kind == "f" and np.all(arr == np.round(arr)))):
        got = "None" if arr is None else f"{arr.dtype} shaped {arr.shape}"
        raise FluxpilotError(
            f"policy {getattr(policy, 'name', type(policy).__name__)!r}: reset(starts) "
            f"returned {got}; it must return the cells of the flights' first observation, "
            f"integers shaped {starts.shape} (BasePolicy.reset returns the starts)")
    arr = arr.astype(np.int64)
    off = np.flatnonzero(off_grid(arr, *grid)) if grid is not None else ()
    if len(off):
        i = int(off[0])
        raise FluxpilotError(
            f"policy {getattr(policy, 'name', type(policy).__name__)!r}: reset(starts) "
            f"returned the cell {tuple(int(v) for v in arr[i])} for the flight starting at "
            f"{tuple(int(v) for v in starts[i])}, off the {grid[0]} x {grid[1]} grid")
    return arr


def refuse_forbidden(actions, mask: np.ndarray) -> None:
    """Refuse a batch of actions (flights,) that holds a move (0-4) its flight's ``mask``
    ((flights, 5) bool, :meth:`SamplingDynamics.action_mask`) forbids: the dynamics fly an
    unavailable move as a hover (for Gymnasium's random actions), which would score a
    policy for a choice it did not make. A batch of another shape or type is left to the
    dynamics' own checks.

    Raises
    ------
    ContractError
        A forbidden move, naming the first flight that chose one (``of="actions"``).
    """
    a = np.asarray(actions)
    if a.shape != (mask.shape[0],) or not np.issubdtype(a.dtype, np.integer):
        return
    move = (a >= 0) & (a < mask.shape[1])
    bad = np.flatnonzero(move & ~mask[np.arange(a.size), np.where(move, a, 0)])
    if bad.size:
        i = int(bad[0])
        raise ContractError(f"flight {i} chose {ACTIONS[int(a[i])]}, which its action mask "
                            "forbids (it leads off the grid): act() must return a move the "
                            "mask allows (the dynamics would fly it as a hover)",
                            of="actions")


@dataclass(frozen=True)
class PolicyEntry:
    """A registered policy: its name, a line for listings, and how to build it."""

    name: str
    description: str
    build: Callable[[Scenario, Footprint], Policy]
    holds_table: bool = False
    """Whether the policy keeps a (time, cell) table (as ``optimal`` does): memory checks
    charge it for one."""
    world: Callable[[str, Scenario], None] | None = None
    """``world(name, scenario)`` raises :class:`FluxpilotError` where the scenario's world is
    one the policy cannot fly (:func:`check_policy_world`), without building it."""

    @property
    def builtin(self) -> bool:
        """Whether its factory is fluxpilot's code (a name of the user's for one of
        fluxpilot's factories too): what a sweep's cell id does not cover is a plug-in's
        code."""
        module = getattr(self.build, "__module__", None) or ""
        return module == "fluxpilot" or module.startswith("fluxpilot.")


POLICIES: dict[str, PolicyEntry] = {}
"""Policies by name."""
_OWN: set[str] = set()          # the names fluxpilot registered


RESERVED_NAMES = ("qlearning", "ppo", "dqn", "clairvoyant")
"""Names no policy may be registered under: the trainable agents (``train --agent``, a
sweep's ``agent`` axis, where they would hide a policy of that name) and the clairvoyant
teacher (``--teacher clairvoyant``)."""
TRAINED_LABELS = ("rl-", "ppo-", "dqn-")
"""How a trained agent's label begins (``rl-crps``, ``ppo-kl``): no policy name may."""


def register_policy(name: str, description: str, *, holds_table: bool = False,
                    world: Callable[[str, Scenario], None] | None = None,
                    replace: bool = False):
    """Decorator adding a factory ``f(scenario, footprint) -> Policy`` to :data:`POLICIES`
    (``holds_table``, ``world``: see :class:`PolicyEntry`) under ``name`` (lower-case
    letters, digits, ``-`` and ``_``, as ``--policy`` takes it). ``footprint`` is the
    paper world's shared :class:`~fluxpilot.model.footprint.Footprint`, and None outside it
    (:attr:`Scenario.paper_world`), where each flight carries its own plume kernel: a
    factory there must not need one (or refuse the world with ``world``). A registration
    lives in the process that made it (:mod:`fluxpilot.env.rewards` notes): the
    ``fluxpilot`` commands know only the policies registered when fluxpilot is imported, a
    sweep's workers those its script registers at its top level. A name already registered
    is refused unless ``replace`` (a notebook cell run again); fluxpilot's own are never
    replaced, and none is taken under a trained agent's label (``rl-``, ``ppo-``, ``dqn-``
    and a reward), which a sweep's tables and plot would merge with the agent's."""
    check_registry_name("policy", name)
    if name in RESERVED_NAMES:
        raise ValueError(f"policy name {name!r} is taken: {', '.join(RESERVED_NAMES)} name "
                         "fluxpilot's trainable agents (train --agent, a sweep's agent axis) "
                         "and its privileged teacher; register yours under another name")
    if name.startswith(TRAINED_LABELS):
        raise ValueError(f"policy name {name!r} begins as a trained agent's label "
                         f"({', '.join(p + '<reward>' for p in TRAINED_LABELS)}): a sweep's "
                         "tables and plot would merge the two; register yours under another "
                         "name")
    own = registered_by_fluxpilot()

    def deco(build):
        if not callable(build):
            raise TypeError(f"policy {name!r}: register a factory f(scenario, footprint) -> "
                            f"Policy, got {build!r}")
        if not _takes_two(build):       # a one-argument factory had failed as a traceback
            raise TypeError(f"policy {name!r}: its factory {build!r} does not take "
                            "(scenario, footprint): register a factory f(scenario, footprint) "
                            "-> Policy")
        if name in POLICIES:
            check_replace("policy", name, name in _OWN, replace)
        POLICIES[name] = PolicyEntry(name, description, build, holds_table, world)
        if own:
            _OWN.add(name)
        return build
    return deco


def whole(v) -> int | None:
    """``v`` as a Python int where it is an integer (an ``int`` or a numpy integer, not a
    bool), else None: a count taken from numpy (``np.arange``, a sweep's grid) is accepted and
    stored as the int a run.json holds."""
    return None if isinstance(v, bool) or not isinstance(v, (int, np.integer)) else int(v)


def check_in_table(name: str, shape: tuple[int, ...], x, y, t=None) -> None:
    """Refuse (ValueError) flights outside the world a table was built for: ``shape`` is
    (nx, ny) or (nx, ny, observations), ``x, y, t`` (flights,) the flights' cells and
    steps. A table indexed there reads another cell's entries (numpy wraps negative
    indices, a compiled kernel reads past the end: paths that change from run to run, or a
    crash), so a policy of one scenario flown in a larger world, or a longer flight, is
    an error."""
    nx, ny = shape[:2]
    x, y = np.atleast_1d(x), np.atleast_1d(y)
    bad = off_grid(np.column_stack((x, y)), nx, ny)
    if len(shape) > 2 and t is not None:
        t = np.atleast_1d(t)
        bad = bad | (t < 0) | (t >= shape[2])
    if np.any(bad):
        i = int(np.argmax(bad))
        at = f"cell ({int(x[i])}, {int(y[i])})"
        if t is not None:
            at += f" at step {int(t[i])}"
        steps = f" of {shape[2]} observations" if len(shape) > 2 else ""
        raise ValueError(f"{name} was built for a {nx} x {ny} grid{steps}, and a flight is at "
                         f"{at}: a policy flies the world it was built for (build it on "
                         "this scenario; a run, with its own scenario)")


def check_policy_world(name: str, scenario: Scenario) -> None:
    """Refuse (:class:`FluxpilotError`) the registered policy ``name`` in a world it cannot
    fly (``optimal`` where the weather varies, the infotaxis planners where the source is
    known), as building it would, but without building its tables: a sweep checks every
    point's planners before anything runs."""
    entry = POLICIES.get(name)
    if entry is not None and entry.world is not None:
        entry.world(entry.name, scenario)


def get_policy(name: str, scenario: Scenario, footprint: Footprint) -> Policy:
    """The registered policy ``name`` for a scenario and its footprint.

    Raises
    ------
    FluxpilotError
        Unknown name (the message lists the registered ones), or a world the policy cannot
        fly (:func:`check_policy_world`).
    """
    try:
        entry = POLICIES[name]
    except KeyError:
        raise FluxpilotError(f"unknown policy {name!r}; choose one of: "
                             + ", ".join(POLICIES)) from None
    check_policy_world(name, scenario)
    policy = entry.build(scenario, footprint)
    if isinstance(policy, type) or not isinstance(policy, Policy):
        # a class passes the protocol's check (it has the methods), then failed in reset
        got = (f"the class {policy.__name__}, not an instance of it"
               if isinstance(policy, type) else f"{type(policy).__name__}, not a Policy")
        raise PolicyTypeError(f"policy {name!r}: its factory returned {got} (name, "
                              "deterministic, reset(starts, mask) and act(observation, "
                              "action_mask, rng))")
    return policy


def _takes_two(build: Callable) -> bool:
    """Whether ``build`` can be called with two positional arguments (scenario,
    footprint); True where Python cannot tell (a builtin's signature)."""
    import inspect

    try:
        inspect.signature(build).bind(None, None)
    except TypeError:
        return False
    except ValueError:      # no signature to read
        return True
    return True
