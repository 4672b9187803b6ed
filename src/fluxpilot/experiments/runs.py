"""Training run folders: everything needed to reproduce, resume and use a training.

A run folder holds::

    scenario.toml        the fully resolved scenario (its first lines name the run's id)
    run.json             agent kind, reward, seed, hyperparameters, versions, timings, status,
                         the run's id and the SHA-256 of the folder's other files
    q_table.npz          q: (nx, ny, T, 5) float64, NaN for moves off the grid (qlearning)
    learning_curve.npz   returns: (episodes,) float64, the sum of rewards of every episode
    checkpoint.npz       the latest resumable state (table, returns, RNG state) while training

``run.json`` names the agent kind (``"agent": "qlearning"``); :func:`load_run` dispatches on
it through :data:`AGENT_KINDS`, so a new kind of agent is one more entry. A folder written
before the field existed (fluxpilot 0.1, ``format`` 1) is a Q-learning run.

Integrity. Every file is written atomically (a killed process leaves the previous version
or a stray ``.NAME.*`` temporary file, never half a file); arrays are read with
``allow_pickle=False``. ``run.json`` records the SHA-256 of ``scenario.toml`` and, once
complete, of the two array files, and the checkpoint names the run's id and the SHA-256 of
its ``scenario.toml``: loading refuses a folder whose files do not belong together (edited
by hand, or mixed from two trainings). Every array read from a folder is checked for shape,
dtype and finite values against the run's own scenario before any compiled kernel sees it
(:func:`~fluxpilot.agents.qlearning.q_table_problem`); a table with a non-finite value is
never written.

Life cycle. ``status`` in run.json is ``running`` while training (also after a SIGKILL),
``interrupted`` after SIGINT/SIGTERM (with a checkpoint), ``failed`` after an error, and
``complete``. A folder that is not complete can always be continued with ``--resume`` (from
its checkpoint, or from episode 0 with its recorded settings when it has none) or taken over
by a plain rerun (:meth:`RunFolder.inspect`, :meth:`RunFolder.prepare`). While a process
trains into a folder it holds the folder's lock (:func:`fluxpilot.files.folder_lock`), so two
runs never mix their files.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib
import json
import math
import platform
import re
import resource
import sys
import uuid
import warnings
from dataclasses import asdict, dataclass, field, replace
from datetime import datetime, timezone
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from statistics import NormalDist
from typing import Iterator, Mapping, Sequence

import numpy as np

from fluxpilot.agents.base import Policy
from fluxpilot.agents.qlearning import (QLearningConfig, QTablePolicy, TrainingDiverged,
                                        TrainingInterrupted, TrainingState, greedy_path,
                                        q_table_problem, train)
from fluxpilot.config.scenario import Scenario
from fluxpilot.config.toml import load_scenario, scenario_to_toml
from fluxpilot.errors import FluxpilotError, InputFileError, ScenarioError, out_of_memory, quote
from fluxpilot.experiments.progress import Progress
from fluxpilot.experiments.signals import StopRequest, stop_on_signals
from fluxpilot.files import (OutputExistsError, begins_with, folder_lock, folder_locked,
                             load_npz, os_error, read_json, refuse_links,
                             refuse_unexpanded_home, sha256_file, temporary_of, write_json,
                             write_npz, write_text)
from fluxpilot.model.footprint import Footprint

__all__ = ["AGENT_KINDS", "REWARD_TITLES", "AgentKind", "FolderContents", "Run", "RunFolder",
           "TrainingStart", "load_run", "open_training", "peak_rss_mb", "prepare_report_folder",
           "run_training", "settings_differences", "utc_now", "versions"]

RUN_FORMAT = 3
"""3: run.json holds the run's id and its files' SHA-256. 2: run.json names its agent kind.
1 (fluxpilot 0.1): Q-learning runs without the field."""
_BIT_GENERATORS = ("PCG64", "PCG64DXSM", "Philox", "SFC64", "MT19937")
_FILES = ("scenario.toml", "run.json", "q_table.npz", "learning_curve.npz", "checkpoint.npz",
          "weights.npz")
_STRAY = re.compile(r"^\.(?:" + "|".join(re.escape(f) for f in _FILES) +
                    r"|fluxpilot-probe)\..*$")
"""Temporary files of an atomic write that a killed process can leave behind."""
REWARD_TITLES = {"crps": "r = -CRPS", "kl": "r = D_KL", "entropy": "r = -H",
                 "kl-step": "r = D_KL per step"}
"""The paper's names of the rewards, for legends and titles."""


def versions() -> dict[str, str | int]:
    """Versions of fluxpilot, Python and the numerical libraries, the platform, and the
    compiled kernels' thread count (``numba_threads``: the timings depend on it, the numbers
    do not)."""
    import numba

    out: dict[str, str | int] = {"python": sys.version.split()[0],
                                 "platform": platform.platform()}
    for pkg in ("fluxpilot", "numpy", "scipy", "numba", "gymnasium", "matplotlib"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:  # pragma: no cover
            out[pkg] = "not installed"
    out["numba_threads"] = int(numba.get_num_threads())
    return out


def peak_rss_mb() -> float:
    """Peak resident memory of this process since :func:`reset_peak_rss` (else since it
    started), MiB; Linux reports KiB."""
    kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return kb / 1024.0 if sys.platform != "darwin" else kb / 2**20


def reset_peak_rss() -> None:
    """Count the peak resident memory again from now (Linux, ``/proc/self/clear_refs``), so
    that a training's run.json records its own peak: a study trains several in one process,
    and each had recorded the highest of all before it (the survey study's generalisation
    PPO repeated the DQN's 874 MiB). Where the system cannot, the count goes on."""
    with contextlib.suppress(OSError):
        with open("/proc/self/clear_refs", "w", encoding="ascii") as fh:
            fh.write("5")


def prepare_report_folder(out: Path, force: bool, ours: frozenset[str], what: str, *,
                          trainings: Sequence[str] = (),
                          expected: Mapping[str, str] | None = None) -> str:
    """Make a study's report folder ready (``fluxpilot reproduce``); returns a note when an
    unfinished study in it is continued.

    A folder that holds a finished study (``report.md``) or files that are not a study's
    is refused unless ``force``. A study's files are named in ``ours``, and an unfinished
    study's come with its ``runs/`` (its trainings come first), and hold what ``expected``
    says (``{"scenario.toml": its text}``: the study writes it again word for word): a
    user's scenario, table or figure kept under one of those names in a folder without
    ``runs/``, or a scenario of their own beside it (``fluxpilot scenario``'s, whose header
    is the study's), is not overwritten. With ``force`` the old report files
    go first, those named in ``ours`` and no other, and fluxpilot's files of the study's
    own ``trainings`` (``runs/<name>``; anything else under ``runs/`` stays), so that a
    forced study stopped half-way leaves an unfinished folder, which the plain command
    continues, not a finished report beside new runs, nor the old trainings it had not
    reached yet beside the new ones. Either way the temporary files that a killed study's
    atomic writes left (``.table.csv.*``) go; other dot files stay.

    Raises
    ------
    InputFileError
        ``out`` is a file.
    OutputExistsError
        As above.
    """
    if out.exists() and not out.is_dir():
        raise InputFileError(f"{out}: exists and is not a folder")
    refuse_links([out / "runs"] + [out / "runs" / name for name in trainings],
                 f"the {what}'s trainings")
    names = sorted(e.name for e in out.iterdir()) if out.is_dir() else []
    note = ""
    strays = [n for n in names if temporary_of(n, ours) and (out / n).is_file()]
    names = [n for n in names if n not in strays]
    if force:
        for n in names:
            if n != "runs" and n in ours and (out / n).is_file():
                (out / n).unlink()
        for name in trainings:
            folder = RunFolder(out / "runs" / name)
            if folder.path.is_dir():
                with folder.lock():
                    folder.prepare(force=True)
    elif names:
        foreign = [n for n in names if n not in ours and not n.startswith(".")]
        if "report.md" in names:
            raise OutputExistsError(f"{out}: folder exists and is not empty; pass --force to "
                                    f"overwrite the {what} in it")
        if foreign:
            # --force keeps such files, and overwrites those of the study's names beside
            # them: say both
            shown = ", ".join(foreign[:3]) + (f" and {len(foreign) - 3} more"
                                              if len(foreign) > 3 else "")
            named = [n for n in names if n in ours and n != "runs"]
            lost = ([f"{' and '.join(named)} {'are' if len(named) > 1 else 'is'} overwritten"]
                    if named else []) + (
                [f"the {what}'s trainings in runs/ start over"] if "runs" in names else [])
            raise OutputExistsError(f"{out}: folder holds files that are not a {what}'s "
                                    f"({shown}): give another --out, or pass --force to "
                                    f"write the {what} beside them (they are kept"
                                    + "".join(f"; {x}" for x in lost) + ")")
        kept = [n for n in names if n in ours and n != "runs"]
        if "runs" not in names and kept:
            why = f"{', '.join(kept)} without the runs/ folder of its trainings"
        else:
            differ = [n for n in kept if n in (expected or {})
                      and _text_of(out / n) not in (None, expected[n])]
            why = (f"{', '.join(differ)} unlike the {what}'s own (a file of yours?)"
                   if differ else "")
        if why:
            raise OutputExistsError(
                f"{out}: holds {why}, not an unfinished {what}: give another --out, or pass "
                f"--force to overwrite those files with the {what}'s")
        note = (f"{out}: continuing the unfinished {what} in it (finished trainings are kept; "
                "--force starts over)")
    for n in strays:
        with contextlib.suppress(OSError):
            (out / n).unlink()
    out.mkdir(parents=True, exist_ok=True)
    return note


def _text_of(path: Path) -> str | None:
    """The text of a small file, None if it cannot be read (the study's write says why)."""
    try:
        if path.stat().st_size > 16 * 2**20:
            return ""
        return path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError):
        return None


def utc_now() -> str:
    """The time now in UTC, ISO 8601 to the second (``2026-12-15T14:40:59+00:00``)."""
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def check_registered_reward(data: dict, where: str) -> None:
    """Refuse, naming the cause, a run configuration whose reward is a name no registry
    entry of this process holds: one registered in Python by the program that trained it
    (:func:`fluxpilot.env.rewards.register_reward`) is not registered in another process."""
    from fluxpilot.env.rewards import REWARDS

    name = data.get("reward")
    if isinstance(name, str) and name not in REWARDS:
        raise InputFileError(
            f"{where}: the run was trained with the reward {name!r}, which is not registered "
            "in this process: a reward registered in Python (fluxpilot.env.rewards."
            "register_reward) must be registered again, by the same code, before the run is "
            "loaded; the commands know " + ", ".join(REWARDS))


def check_config_keys(data: dict, agent: str, where: str) -> None:
    """Refuse a run.json ``config`` with keys the ``agent``'s configuration has not, naming
    the agent whose configuration they are, if one's is: a PPO run whose ``agent`` was
    edited to dqn (or removed, read as fluxpilot 0.1's Q-learning) had been told only
    "DQNConfig.__init__() got an unexpected keyword argument 'anneal_lr'". The neural
    agents' configurations are looked at only then, and only where torch (an optional
    extra, which their modules import) is installed."""
    from dataclasses import fields

    def names(kind: str) -> set:
        if kind == "qlearning":
            return {f.name for f in fields(QLearningConfig)}
        module = importlib.import_module(f"fluxpilot.agents.{kind}")
        return {f.name for f in fields(module.PPOConfig if kind == "ppo" else module.DQNConfig)}

    unknown = sorted(str(k) for k in set(data) - names(agent))
    if not unknown:
        return
    from fluxpilot.agents.encoders import TorchMissing

    fits = []
    for kind in ("qlearning", "ppo", "dqn"):
        if kind != agent:
            try:
                if set(data) <= names(kind):
                    fits.append(kind)
            except TorchMissing:     # no torch: no neural run is named
                pass
    shown = ", ".join(map(quote, unknown[:3])) + (", ..." if len(unknown) > 3 else "")
    raise InputFileError(
        f"{where}: its config holds {shown}, which a {agent} training's has not"
        + (f", and is a {fits[0]} training's: the run.json's agent (read as {agent!r}) does "
           f"not match it; set \"agent\" to {fits[0]!r}" if fits else
           "; the file was edited: restore it, or train the run again"))


def _config_from(data, where: str) -> QLearningConfig:
    if not isinstance(data, dict):
        raise InputFileError(f"{where}: invalid training configuration (expected a table, "
                             f"got {quote(data)})")
    check_registered_reward(data, where)
    check_config_keys(data, "qlearning", where)
    try:
        config = QLearningConfig(**data)
        _check_config(config)
        return config
    except (TypeError, ValueError, OverflowError, FluxpilotError) as exc:
        raise InputFileError(f"{where}: invalid training configuration ({str(exc)[:200]})"
                             ) from None


def _check_config(c: QLearningConfig) -> None:
    """Types and ranges of a configuration read from a file (the dataclass trusts code)."""
    for name in ("episodes", "batch", "seed"):
        v = getattr(c, name)
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            raise ValueError(f"`{name}` must be a non-negative integer, got {quote(v)}")
    for name in ("learning_rate", "gamma", "epsilon_start", "epsilon_min", "epsilon_decay"):
        v = getattr(c, name)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ValueError(f"`{name}` must be a finite number, got {quote(v)}")
    if not 0 <= c.gamma <= 1:
        raise ValueError(f"`gamma` must be in [0, 1], got {c.gamma}")


def _expected_q_shape(scenario: Scenario) -> tuple[int, int, int, int]:
    g = scenario.grid
    return (g.nx, g.ny, scenario.flight.observations, 5)


def _run_scenario(path: Path) -> bool:
    """Whether ``path`` is a run's scenario.toml (its first line names the run), not a
    user's scenario file that happens to be kept in the folder."""
    try:
        return begins_with(path, b"# run ")
    except OSError:
        return True             # unreadable: inspect the rest; loading it will say why


@dataclass(frozen=True)
class FolderContents:
    """What a run folder holds, as far as it can be read (:meth:`RunFolder.inspect`).

    Attributes
    ----------
    exists : bool
    foreign : list of str
        Names of entries fluxpilot did not write.
    info : dict or None
        run.json, when it is readable.
    problem : str
        Why run.json could not be read ("" when it could or is absent).
    has_checkpoint, has_table : bool
        checkpoint.npz, q_table.npz present.
    """

    exists: bool
    foreign: list = field(default_factory=list)
    info: dict | None = None
    problem: str = ""
    has_checkpoint: bool = False
    has_table: bool = False
    ours: list = field(default_factory=list)

    @property
    def empty(self) -> bool:
        return not self.foreign and not self.ours

    @property
    def status(self) -> str:
        """``complete``, ``running``, ``interrupted``, ``failed``, ``unreadable`` or ``none``."""
        if self.info is None:
            return "unreadable" if self.problem else "none"
        s = self.info.get("status", "complete")
        return s if s in ("complete", "running", "interrupted", "failed") else "unreadable"

    @property
    def complete(self) -> bool:
        return self.status == "complete" and self.has_table

    @property
    def unfinished(self) -> bool:
        """Holds only fluxpilot's files, and not a complete training."""
        return not self.foreign and bool(self.ours) and not self.complete

    @property
    def untold(self) -> bool:
        """Holds a training's final table or weights beside a run.json that is missing or
        unreadable: whether the training finished cannot be told, so it may be a complete
        run."""
        return self.has_table and self.status in ("unreadable", "none")

    def describe(self) -> str:
        """E.g. ``an interrupted training (12,000 episodes, a checkpoint)``."""
        if not self.ours:
            shown = ", ".join(self.foreign[:3]) + (", ..." if len(self.foreign) > 3 else "")
            return f"only files that are not a run's: {shown}"
        st = self.status
        what = {"running": "a training that was stopped without a word (status running: "
                           "killed, or its machine went down)",
                "interrupted": "an interrupted training", "failed": "a failed training",
                "unreadable": f"an unreadable run.json ({self.problem})",
                "none": "the start of a training, no run.json yet",
                # a neural run's table is its weights (a PPO folder had been told q_table.npz)
                "complete": "a training without its "
                            + ("q_table.npz" if (self.info or {}).get("agent", "qlearning")
                               == "qlearning" else "weights.npz")}[st]
        done = (self.info or {}).get("episodes_done")
        parts = []
        if isinstance(done, int) and not isinstance(done, bool):
            parts.append(f"{done:,} episode{'' if done == 1 else 's'}")
        parts.append("a checkpoint" if self.has_checkpoint else "no checkpoint")
        return f"{what} ({', '.join(parts)})"


def rate_value(per_s: float | None) -> float | None:
    """A rate (per second) as run.json keeps it: 0.1 per s from 10, three significant digits
    below (a first run's training, its kernels compiling, had been kept as 0.0 episodes/s).

    >>> rate_value(8328.44), rate_value(5.678), rate_value(0.01934), rate_value(None)
    (8328.4, 5.68, 0.0193, None)
    """
    if per_s is None:
        return None
    return round(per_s, 1) if per_s >= 10 else float(f"{per_s:.3g}")


def _nothing_to_resume(folder: "RunFolder", contents: FolderContents) -> str:
    """The refusal of a --resume where the folder holds no run's scenario.toml."""
    held = (f", and it holds {contents.describe()}" if contents.exists and not contents.empty
            else "")
    return (f"{folder.path}: nothing to resume: it needs a run's scenario.toml and a readable "
            f"run.json or checkpoint.npz{held}; run the same command without --resume to "
            "start the training")


class RunFolder:
    """Writer of one run folder."""

    def __init__(self, path: str | Path):
        self.path = Path(path)

    def file(self, name: str) -> Path:
        return self.path / name

    @contextlib.contextmanager
    def lock(self) -> Iterator[Path]:
        """Hold the folder's lock (:func:`fluxpilot.files.folder_lock`) inside the block.

        A folder that the lock had to create and that is still empty at the end is removed
        again, with the parents it had to create, so that a refused command leaves nothing
        behind.
        """
        # the folder and each missing parent the lock creates, deepest first
        created = [q for q in (self.path, *self.path.parents) if not q.exists()]
        try:
            with folder_lock(self.path):
                yield self.path
        finally:
            for q in created:
                try:
                    q.rmdir()  # only when empty; a parent of a kept folder stays
                except OSError:
                    break

    def inspect(self) -> FolderContents:
        """What the folder holds, without changing it."""
        p = self.path
        if not p.exists():
            return FolderContents(exists=False)
        if not p.is_dir():
            raise InputFileError(f"{p}: exists and is not a folder")
        try:
            names = sorted(e.name for e in p.iterdir())
        except OSError as exc:
            raise InputFileError(f"{p}: cannot be read ({exc.strerror})") from None
        ours = [n for n in names if n in _FILES or _STRAY.match(n)]
        if ("scenario.toml" in ours and "run.json" not in names
                and not _run_scenario(p / "scenario.toml")):
            ours.remove("scenario.toml")        # a user's scenario kept here, not a run's
        foreign = [n for n in names if n not in ours]
        info, problem = None, ""
        if "run.json" in names:
            try:
                info = read_json(p / "run.json")
                if not isinstance(info, dict):
                    info, problem = None, "not a JSON object"
            except InputFileError as exc:
                problem = str(exc).split(": ", 1)[-1]
        return FolderContents(True, foreign, info, problem, "checkpoint.npz" in names,
                              "q_table.npz" in names or "weights.npz" in names, ours)

    def prepare(self, *, force: bool) -> FolderContents:
        """Create the folder, or make an existing one ready for a new training.

        An empty folder is used as it is. A folder of fluxpilot's files whose training did
        not finish is taken over (the caller says so; :meth:`inspect` tells what it held).
        A complete run, or a folder with other files, is refused unless ``force``; then
        fluxpilot's files are removed and anything else is left.

        Returns
        -------
        FolderContents
            What the folder held before.
        """
        p = self.path
        contents = self.inspect()
        if contents.exists and not contents.empty:
            if not force and not contents.unfinished:
                if not contents.ours:    # nothing of a run's: nothing to overwrite or resume
                    shown = ", ".join(contents.foreign[:3]) + (
                        ", ..." if len(contents.foreign) > 3 else "")
                    kept = ("they are kept, but for scenario.toml, which the run's replaces"
                            if "scenario.toml" in contents.foreign else "they are kept")
                    raise OutputExistsError(
                        f"{p}: folder holds files that are not a run's ({shown}); give "
                        f"another --out, or pass --force to write the run beside them ({kept})")
                if contents.complete:            # nothing left to resume
                    kept = " (the files that are not the run's are kept)" if contents.foreign \
                        else ""
                    raise OutputExistsError(f"{p}: holds a complete run; pass --force to "
                                            f"overwrite it{kept}, or give another --out")
                raise OutputExistsError(f"{p}: folder exists and is not empty; pass --force to "
                                        "overwrite it or --resume to continue its training")
            self.clear()
        refuse_unexpanded_home(p)
        try:
            p.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise InputFileError(f"{p}: cannot create the folder ({exc.strerror})") from None
        return contents

    def clear(self, *, keep_checkpoint: bool = False) -> None:
        """Remove fluxpilot's files (and stray temporary files) from the folder."""
        if not self.path.is_dir():
            return
        for entry in self.path.iterdir():
            if entry.name in _FILES or _STRAY.match(entry.name):
                if keep_checkpoint and entry.name == "checkpoint.npz":
                    continue
                try:
                    entry.unlink()
                except OSError as exc:
                    raise InputFileError(f"{entry}: cannot be removed ({exc.strerror})") from None

    def clear_strays(self) -> None:
        """Remove temporary files that a killed process left behind."""
        if self.path.is_dir():
            for entry in self.path.iterdir():
                if _STRAY.match(entry.name):
                    entry.unlink(missing_ok=True)

    def write_scenario(self, scenario: Scenario, run_id: str) -> None:
        """Write the run's scenario.toml, unless the folder's own already holds this run's
        ``scenario``: a resumed run keeps the text its checkpoint's SHA-256 names (another
        version may write the same scenario otherwise, e.g. a stability class by its number),
        so that a run killed before its next checkpoint still resumes."""
        f = self.file("scenario.toml")
        header = (f"# run {run_id}: the scenario this run was trained on; run.json holds its "
                  "SHA-256, and a run whose file was edited does not load\n")
        if f.is_file():
            try:
                with warnings.catch_warnings():
                    # the scenario's own warnings were given where it was made; read back
                    # here, a sweep's local worker had printed them again, raw, mid-progress
                    warnings.simplefilter("ignore", UserWarning)
                    same = (f.read_text(encoding="utf-8").startswith(header)
                            and load_scenario(str(f)) == scenario)
            except (OSError, UnicodeDecodeError, FluxpilotError):
                same = False
            if same:
                return
        write_text(f, header + scenario_to_toml(scenario), force=True)

    def write_header(self, scenario: Scenario, config: QLearningConfig, *, status: str,
                     run_id: str, extra: dict | None = None,
                     arrays: dict[str, str] | None = None) -> dict:
        """Write scenario.toml and run.json (overwriting the run's own files).

        ``arrays`` maps the names of array files written so far to their SHA-256.
        """
        self.write_scenario(scenario, run_id)
        info = {
            "format": RUN_FORMAT,
            "agent": "qlearning",
            "run_id": run_id,
            "status": status,
            "reward": config.reward,
            "seed": config.seed,
            "batch": config.batch,
            "episodes": config.episodes,
            "learning_rate": config.learning_rate,
            "gamma": config.gamma,
            "epsilon": {"start": config.epsilon_start, "min": config.epsilon_min,
                        "decay": config.epsilon_decay,
                        "schedule": "max(min, start * decay**episode), episode from 0"},
            "config": asdict(config),
            "scenario": "scenario.toml",
            "sha256": {"scenario.toml": sha256_file(self.file("scenario.toml")),
                       **(arrays or {})},
            "versions": versions(),
        }
        info.update(extra or {})
        write_json(self.file("run.json"), info, force=True)
        return info

    def write_checkpoint(self, state: TrainingState, config: QLearningConfig,
                         run_id: str, scenario_sha256: str | None = None) -> None:
        """Write the resumable state; a table with a non-finite value is refused.

        ``scenario_sha256`` is that of the scenario.toml the run wrote (default: the file's
        now): a file edited by hand while the run trains is written back with the next
        header, and the checkpoint must name the run's text to be resumed."""
        problem = q_table_problem(state.q, *state.q.shape[:3])
        if problem is not None:
            raise TrainingDiverged(f"{self.path}: the Q-table is {problem}; not saved", state)
        meta = {"episodes_done": state.episodes_done, "wall_time_s": state.wall_time_s,
                "rng_state": state.rng.bit_generator.state, "config": asdict(config),
                "run_id": run_id,
                "scenario_sha256": scenario_sha256 or sha256_file(self.file("scenario.toml")),
                "written": utc_now()}
        meta["digest"] = checkpoint_digest(meta, {"q": state.q, "returns": state.returns})
        write_npz(self.file("checkpoint.npz"), force=True, q=state.q, returns=state.returns,
                  meta=np.array(json.dumps(meta)))

    def read_checkpoint(self, scenario: Scenario, *, run_id: str | None = None
                        ) -> tuple[TrainingState, QLearningConfig, str]:
        """The checkpoint's state, configuration and run id, checked against ``scenario``.

        Raises
        ------
        InputFileError
            Missing or unreadable, not a fluxpilot checkpoint, an array of the wrong shape,
            dtype or with non-finite values, an RNG state that numpy refuses, or a
            checkpoint of another run (``run_id``) or scenario.
        """
        p = self.file("checkpoint.npz")
        if not p.exists():
            raise InputFileError(f"{self.path}: no checkpoint.npz to resume from")
        shape = _expected_q_shape(scenario)
        z = load_npz(p, max_bytes=max(8 * math.prod(shape), 2**31) + 4096)
        bad = f"{p}: not a fluxpilot checkpoint"
        missing = [k for k in ("q", "returns", "meta") if k not in z]
        if missing:
            raise InputFileError(f"{bad} (no {', '.join(repr(k) for k in missing)} array)")
        m = z["meta"]
        if m.shape != () or m.dtype.kind != "U":
            raise InputFileError(f"{bad} ('meta' is {m.dtype} shaped {m.shape}, expected a "
                                 "JSON string)")
        try:
            meta = json.loads(str(m))
        except RecursionError:
            raise InputFileError(f"{bad} ('meta' is nested too deeply)") from None
        except ValueError as exc:
            raise InputFileError(f"{bad} ('meta' is not JSON: {str(exc)[:100]})") from None
        if not isinstance(meta, dict):
            raise InputFileError(f"{bad} ('meta' is not a JSON object)")
        config = _config_from(meta.get("config"), f"{p} ('meta')")
        done = meta.get("episodes_done")
        if isinstance(done, bool) or not isinstance(done, int) or not 0 <= done <= config.episodes:
            raise InputFileError(f"{bad} (episodes_done = {quote(done)}, expected an integer "
                                 f"from 0 to the run's {config.episodes:,} episodes)")
        wall = meta.get("wall_time_s", 0.0)
        if isinstance(wall, bool) or not isinstance(wall, (int, float)) or \
                not 0 <= wall < 1e10:
            raise InputFileError(f"{bad} (wall_time_s = {quote(wall)}, expected seconds >= 0)")
        q, returns = z["q"], z["returns"]
        problem = q_table_problem(q, *shape[:3])
        if problem is not None:
            raise InputFileError(f"{p}: its table 'q' is {problem}")
        if returns.dtype != np.float64 or returns.shape != (done,) or \
                not np.isfinite(returns).all():
            raise InputFileError(f"{p}: 'returns' is {returns.dtype} shaped {returns.shape}, "
                                 f"expected {done:,} finite float64 values (episodes_done)")
        rng = _rng_from(meta.get("rng_state"), bad)
        ck_id = meta.get("run_id")
        if run_id is not None and ck_id is not None and ck_id != run_id:
            raise InputFileError(f"{p}: belongs to run {quote(ck_id)}, not to the run "
                                 f"{quote(run_id)} of the run.json beside it; the folder mixes "
                                 "two trainings: start it over with --force")
        sha = meta.get("scenario_sha256")
        if sha is not None and sha != sha256_file(self.file("scenario.toml")):
            raise InputFileError(f"{p}: was written for another scenario.toml than the one "
                                 "in its folder (SHA-256 differs); start over with --force")
        # last, as a neural checkpoint's: the checks above name what they find
        check_checkpoint_digest(p, meta, z)
        state = TrainingState(q=np.array(q, dtype=np.float64), returns=np.array(returns),
                              episodes_done=done, rng=rng, wall_time_s=float(wall))
        return state, config, ck_id if isinstance(ck_id, str) else (run_id or _new_run_id())

    def write_final(self, state: TrainingState) -> dict[str, str]:
        """Write q_table.npz and learning_curve.npz; returns the files' SHA-256. A table with a
        non-finite value is refused, and nothing written. The caller removes the checkpoint
        once run.json says "complete", so that a kill in between leaves a resumable folder."""
        problem = q_table_problem(state.q, *state.q.shape[:3])
        if problem is not None or not np.isfinite(state.returns).all():
            raise TrainingDiverged(f"{self.path}: the trained Q-table is "
                                   f"{problem or 'fed by non-finite returns'}; not saved", state)
        write_npz(self.file("q_table.npz"), force=True, q=state.q)
        write_npz(self.file("learning_curve.npz"), force=True, returns=state.returns)
        return {name: sha256_file(self.file(name)) for name in ("q_table.npz",
                                                                 "learning_curve.npz")}


def _new_run_id() -> str:
    return uuid.uuid4().hex


def checkpoint_digest(meta: dict, arrays: Mapping[str, np.ndarray]) -> str:
    """SHA-256 of a checkpoint's content: its ``meta`` (but its ``digest``; keys sorted, as
    JSON) and every array's name, dtype, shape and bytes, by name. A checkpoint records it,
    so that one edited by hand (a weight, the RNG state, a setting in ``meta``) is refused
    on resume as the finished run's files are, not continued as if it were the run's."""
    rest = {k: v for k, v in meta.items() if k != "digest"}
    h = hashlib.sha256(json.dumps(rest, sort_keys=True, separators=(",", ":")).encode())
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"\0{name}\0{a.dtype.str}\0{a.shape}\0".encode())
        h.update(a.data)                  # the buffer itself: no copy of a large replay
    return h.hexdigest()


def check_checkpoint_digest(p: Path, meta: dict, z: Mapping[str, np.ndarray]) -> None:
    """Refuse the checkpoint ``p`` (``z``: every array of the file, its ``meta`` read as
    ``meta``) whose content is not the :func:`checkpoint_digest` it was written with; one
    without a digest (written before checkpoints recorded one) is taken as it is.

    Raises
    ------
    InputFileError
        Naming the file.
    """
    digest = meta.get("digest")
    arrays = {k: v for k, v in z.items() if k != "meta"}
    if digest is not None and digest != checkpoint_digest(meta, arrays):
        raise InputFileError(f"{p}: its content is not what it was written with (its SHA-256 "
                             "differs from the one it records: edited or damaged); resume "
                             "from a copy of the folder, or start over with --force")


def _rng_from(state, bad: str) -> np.random.Generator:
    """A generator in the saved state; anything numpy refuses is an InputFileError."""
    if not isinstance(state, dict):
        raise InputFileError(f"{bad} (rng_state = {quote(state)}, expected a table)")
    name = state.get("bit_generator")
    if name not in _BIT_GENERATORS:
        raise InputFileError(f"{bad} (unknown bit generator {quote(name)}; allowed: "
                             f"{', '.join(_BIT_GENERATORS)})")
    try:
        rng = np.random.Generator(getattr(np.random, name)(0))
        rng.bit_generator.state = state
        rng.bit_generator.state  # noqa: B018 - reading it back checks it is whole
    except (TypeError, ValueError, KeyError, OverflowError, IndexError, AttributeError) as exc:
        raise InputFileError(f"{bad} (its {name} RNG state is not valid: "
                             f"{str(exc)[:120] or type(exc).__name__})") from None
    return rng


@dataclass(frozen=True)
class Run:
    """A completed training, loaded from its folder.

    Attributes
    ----------
    path : Path
    scenario : Scenario
    agent : str
        The agent kind (a key of :data:`AGENT_KINDS`).
    config : object
        The agent's typed configuration (e.g. :class:`QLearningConfig`).
    arrays : dict of str to ndarray
        The trained parameters (``{"q": ...}`` for Q-learning), checked against the scenario.
    info : dict
        The content of run.json.
    """

    path: Path
    scenario: Scenario
    agent: str
    config: object
    arrays: dict
    info: dict

    @property
    def name(self) -> str:
        return self.path.name

    @property
    def label(self) -> str:
        """Short name for tables and JSON: the agent and its reward, e.g. ``rl-kl``."""
        return AGENT_KINDS[self.agent].label(self)

    @property
    def title(self) -> str:
        """The paper's name for legends and titles, e.g. ``r = D_KL``."""
        return REWARD_TITLES.get(getattr(self.config, "reward", ""), self.label)

    def policy(self, footprint: Footprint | None = None) -> Policy:
        """The trained policy (greedy, for a Q-table)."""
        return AGENT_KINDS[self.agent].policy(self, footprint)

    def learning_curve(self) -> np.ndarray:
        """Sum of rewards of every episode, shape (episodes,), checked like the table."""
        p = self.path / "learning_curve.npz"
        _check_sha(self.path, self.info, "learning_curve.npz")
        episodes = self.info.get("episodes_done", getattr(self.config, "episodes", None))
        z = load_npz(p, max_bytes=8 * int(episodes) + 4096 if isinstance(episodes, int)
                     else 2**31)
        r = z.get("returns")
        if r is None or r.dtype != np.float64 or r.ndim != 1 or not np.isfinite(r).all() or \
                (isinstance(episodes, int) and r.shape != (episodes,)):
            got = "none" if r is None else f"{r.dtype} shaped {r.shape}"
            raise InputFileError(f"{p}: expected 'returns', {episodes} finite float64 values "
                                 f"(one per episode), got {got}")
        return r


@dataclass(frozen=True)
class AgentKind:
    """How to load one kind of trained agent from its run folder.

    ``load(path, info, scenario) -> (config, arrays)`` reads and checks its files;
    ``policy(run, footprint)`` builds the acting policy; ``label(run)`` names it.
    """

    name: str
    load: object
    policy: object
    label: object


def _check_sha(p: Path, info: dict, name: str) -> None:
    """Refuse ``name`` when run.json records another SHA-256 for it, or none where a
    complete run of format 3 and later records one."""
    recorded = info.get("sha256")
    if not isinstance(recorded, dict) or name not in recorded:
        fmt = info.get("format", 1)
        if isinstance(fmt, int) and fmt >= 3 and info.get("status", "complete") == "complete":
            raise InputFileError(f"{p / 'run.json'}: records no SHA-256 for {name} (a complete "
                                 "run of format 3 records one for each of its files); train "
                                 "again with --force")
        return
    if sha256_file(p / name) != recorded[name]:
        raise InputFileError(f"{p / name}: does not match the run.json beside it (its SHA-256 "
                             "differs): the file was changed after the training, or the folder "
                             "mixes files of two trainings; train again with --force")


def _load_qlearning(p: Path, info: dict, scenario: Scenario):
    config = _config_from(info["config"], str(p / "run.json"))
    _check_sha(p, info, "q_table.npz")
    shape = _expected_q_shape(scenario)
    z = load_npz(p / "q_table.npz", max_bytes=8 * math.prod(shape) + 4096)
    q = z.get("q")
    if q is None:
        raise InputFileError(f"{p / 'q_table.npz'}: no array 'q' (it holds "
                             f"{', '.join(map(repr, z)) or 'no arrays'})")
    problem = q_table_problem(q, *shape[:3])
    if problem is not None:
        raise InputFileError(f"{p / 'q_table.npz'}: its table 'q' is {problem}")
    return config, {"q": q}


AGENT_KINDS: dict[str, AgentKind] = {
    "qlearning": AgentKind(
        "qlearning", _load_qlearning,
        policy=lambda run, footprint: QTablePolicy(run.arrays["q"], name=run.label),
        label=lambda run: f"rl-{run.config.reward}"),
    **{kind: AgentKind(  # the neural agents (experiments.neural; their modules import torch)
        kind, lambda p, info, s, kind=kind: _neural().load_neural(kind, p, info, s),
        policy=lambda run, footprint: _neural().neural_policy(run, footprint),
        label=lambda run, kind=kind: f"{kind}-{run.config.reward}") for kind in ("ppo", "dqn")},
}
"""Agent kinds by the name run.json gives them."""


def _neural():
    from fluxpilot.experiments import neural  # imports this module: loaded on first use
    return neural


def check_complete_outputs(folder: RunFolder, info: dict, scenario: Scenario, agent: str
                           ) -> None:
    """Load a complete run's outputs as :func:`load_run` does (every array by name, shape
    and dtype, every file by its SHA-256), so that ``train --resume`` does not call a
    folder whose weights or Q-table no longer load complete (it had, with exit status 0,
    for a truncated ``weights.npz`` that ``policy`` then refused).

    Raises
    ------
    InputFileError
        An output missing, unreadable, edited or of the wrong shape; the message names the
        file and says how to train the run again.
    """
    try:
        AGENT_KINDS[agent].load(folder.path, info, scenario)
    except (FileNotFoundError, InputFileError) as exc:
        # the command it was trained by, which a bare `train --force --out` is not (it
        # needs the reward, and the run's other flags)
        command = info.get("command")
        raise InputFileError(
            f"{exc if isinstance(exc, InputFileError) else f'{folder.path}: {exc}'} (the "
            "run.json records the training complete, but its outputs do not load"
            + (f"; it was trained by `{command}`, which with --force, and without --resume, "
               "trains it again" if isinstance(command, str) and command else "") + ")"
            ) from None


def load_run(path: str | Path) -> Run:
    """Load a completed run folder of any agent kind; anything that is not one raises
    :class:`InputFileError`."""
    p = Path(path)
    try:
        is_dir = p.is_dir()
    except OSError as exc:
        raise InputFileError(f"{quote(str(p))[1:-1]}: not a run folder ({exc.strerror})") from None
    if not is_dir:
        if p.exists():
            held = p.parent if (p.parent / "run.json").is_file() else None
            raise InputFileError(f"{p}: is a file, not a run folder"
                                 + (f": give the folder that holds it, {held}" if held else ""))
        raise InputFileError(f"{p}: not a run folder (no such folder)")
    missing = [n for n in ("run.json", "scenario.toml") if not (p / n).exists()]
    if missing and folder_locked(p):   # a training replacing the folder has not written them
        raise InputFileError(f"{p}: another fluxpilot process is writing it now (its "
                             f"{', '.join(missing)} not yet written); wait for it to finish")
    if missing:
        raise InputFileError(f"{p}: not a complete fluxpilot run folder (missing "
                             f"{', '.join(missing)})")
    info = read_json(p / "run.json")
    if not isinstance(info, dict) or "config" not in info:
        raise InputFileError(f"{p / 'run.json'}: not a fluxpilot run.json (no 'config')")
    agent = info.get("agent", "qlearning")   # format 1 runs predate the field
    if not isinstance(agent, str) or agent not in AGENT_KINDS:
        raise InputFileError(f"{p / 'run.json'}: agent = {quote(agent)} is not a known "
                             f"agent kind (known: {', '.join(AGENT_KINDS)})")
    check_format(p / "run.json", info)        # before the status: a newer run's may be new
    if info.get("status", "complete") != "complete":
        if folder_locked(p):
            raise InputFileError(f"{p}: another fluxpilot process is training it now (status "
                                 f"{quote(info.get('status'))}); wait for it to finish")
        flag = "" if agent == "qlearning" else f"--agent {agent} "
        raise InputFileError(f"{p}: its training did not finish (status "
                             f"{quote(info.get('status'))}); continue it with `fluxpilot train "
                             f"{flag}--resume --out {p}`")
    scenario = _folder_scenario(RunFolder(p), info)
    try:
        config, arrays = AGENT_KINDS[agent].load(p, info, scenario)
    except FileNotFoundError as exc:
        if folder_locked(p):
            raise InputFileError(f"{p}: another fluxpilot process is writing it now ({exc}); "
                                 "wait for it to finish") from None
        raise InputFileError(f"{p}: not a complete run folder ({exc})") from None
    return Run(p, scenario, agent, config, arrays, info)


@dataclass(frozen=True)
class TrainingStart:
    """How a training into a folder begins (:func:`open_training`).

    Attributes
    ----------
    scenario : Scenario
    config : QLearningConfig
    state : TrainingState or None
        The checkpoint to continue from; ``None``: from episode 0.
    run_id : str or None
        The run's id to keep (``None``: a new run).
    note : str
        What was found and what is done about it, for the user ("" when nothing to say).
    complete : bool
        The folder already holds this very training, complete (nothing to do).
    """

    scenario: Scenario
    config: QLearningConfig
    state: TrainingState | None = None
    run_id: str | None = None
    note: str = ""
    complete: bool = False


def _folder_scenario(folder: RunFolder, info: dict | None) -> Scenario:
    """A run folder's scenario.toml, checked against ``info``'s SHA-256 where it has one. One
    that is a link or not a regular file is refused: a link out of a handed-over folder had
    its target read and its lines shown, a FIFO blocked."""
    f = folder.file("scenario.toml")
    if f.is_symlink():
        raise InputFileError(f"{folder.path}: its scenario.toml is a link; a run folder's "
                             "files are its own: copy the scenario in")
    if f.exists() and not f.is_file():
        raise InputFileError(f"{f}: is not a regular file")
    if info is not None:
        _check_sha(folder.path, info, "scenario.toml")
    try:
        with warnings.catch_warnings():
            # the scenario's own warnings (an inflation that does not spend the update) were
            # given when it was trained; a run accepts no other, so policy and plan of it had
            # failed --strict on advice no one could follow
            warnings.simplefilter("ignore", UserWarning)
            return load_scenario(f)
    except ScenarioError as exc:
        recorded = (info or {}).get("versions")
        written = recorded.get("fluxpilot") if isinstance(recorded, dict) else None
        try:
            now = version("fluxpilot")
        except PackageNotFoundError:  # pragma: no cover
            now = None
        fmt = info.get("format") if info is not None else None
        w, v = _version_key(written), _version_key(now)
        newer = w is not None and v is not None and w > v
        older = info is not None and not newer and (
            (isinstance(fmt, int) and fmt < RUN_FORMAT) or (w is not None and v is not None
                                                            and w < v))
        # 0.1 took values this version's bounds refuse (iterations up to 1000, winds under
        # 0.1 m/s): such a run cannot be used here, and the message must say what can
        why = (f"; the run was written by an older fluxpilot (run.json format {fmt!r}, "
               f"version {written or 'not recorded'}), whose bounds were wider: this version "
               "cannot evaluate, plan with or resume it; train it again with a value allowed "
               "now, or use it with the version that wrote it" if older else
               f"; the run was written by fluxpilot {written}, newer than this {now}: use it "
               "with that version" if newer else "")
        raise InputFileError(f"{folder.path}: its scenario.toml is invalid: {exc}{why}") from None


def _version_key(text) -> tuple[int, ...] | None:
    """``"0.2.0"`` -> ``(0, 2, 0)``, to order versions; None for what names none."""
    parts = re.findall(r"\d+", text) if isinstance(text, str) else []
    return tuple(int(p) for p in parts[:3]) if parts else None


def check_agent(folder: RunFolder, info: dict, agent: str) -> None:
    """Refuse to resume another agent's training (run.json's ``agent``; Q-learning when
    absent, as fluxpilot 0.1 wrote it) as ``agent``'s, naming the flag that resumes it."""
    theirs = info.get("agent", "qlearning")
    if theirs != agent:
        raise InputFileError(f"{folder.path}: holds a training of the {quote(str(theirs))[:40]} "
                             f"agent, not {agent}: resume it with --agent {theirs}"[:300])


def other_checkpoint(folder: RunFolder, contents, *, differences: str = "",
                     theirs: str | None = None, agent: str | None = None) -> OutputExistsError:
    """The refusal to discard an unfinished training's checkpoint of other settings (what
    differs in words, :func:`settings_differences`), or of another agent kind (``theirs``,
    when a training of ``agent`` is asked for)."""
    if theirs is not None and theirs != agent:
        shown = quote(str(theirs))[:40]
        return OutputExistsError(f"{folder.path}: holds {contents.describe()} of the {shown} "
                                 f"agent; fluxpilot train --agent {shown} --resume continues "
                                 f"it, --force starts over with a {agent} training")
    return OutputExistsError(f"{folder.path}: holds {contents.describe()} of other settings "
                             f"than those given ({differences or 'its files differ'}); "
                             "--resume continues it with its own, --force starts over with "
                             "those given")


def settings_differences(scenario: Scenario, config, asked_scenario: Scenario, asked_config,
                         limit: int = 3) -> str:
    """What differs between a training's ``scenario`` and ``config`` and those asked for,
    in words (``seed 0, not 1; weather.wind_speed_m_s 4.0, not 6.0``): at most ``limit``
    items, then how many more."""
    from dataclasses import fields, is_dataclass

    from fluxpilot.config.toml import scenario_differences

    diffs = scenario_differences(scenario, asked_scenario)
    items = [f"{k} {a!r}, not {b!r}" for k, a, b in diffs]
    # a 0.1 run of a file without [starts] kept the paper's cells, which this version puts
    # by the wind: the same file reads as other settings, and the message must say why
    from fluxpilot.config.scenario import PAPER_STARTS, site_starts

    g, src, w = asked_scenario.grid, asked_scenario.source, asked_scenario.weather
    starts_only = (bool(diffs) and all(k.startswith("starts.") for k, _, _ in diffs)
                   and dict(scenario.starts) == PAPER_STARTS
                   and dict(asked_scenario.starts) == site_starts(g, src, w))
    if type(config) is not type(asked_config):
        items.append(f"a {type(config).__name__}, not a {type(asked_config).__name__}")
    elif is_dataclass(config):
        items += [f"{f.name} {getattr(config, f.name)!r}, not {getattr(asked_config, f.name)!r}"
                  for f in fields(config)
                  if getattr(config, f.name) != getattr(asked_config, f.name)]
    more = f"; {len(items) - limit} more" if len(items) > limit else ""
    why = (" (where a scenario file names no [starts], the named starts are placed by the "
           "wind since fluxpilot 0.2, and 0.1 kept the paper's cells: name them in [starts] "
           "to match the run)" if starts_only and len(items) == len(diffs) else "")
    return "; ".join(items[:limit]) + more + why


def other_study_training(folder: RunFolder, held: str, differences: str) -> OutputExistsError:
    """The refusal to discard a study's own training (``held``: "a complete training", "an
    interrupted training ...") of other settings than those the study now asks for."""
    return OutputExistsError(
        f"{folder.path}: holds {held} of other settings than those given "
        f"({differences or 'its files differ'}); run the study with the settings it was "
        "begun with to continue it, or pass --force to start it over")


def refuse_unreadable(path: Path) -> None:
    """Refuse (:class:`InputFileError`, naming the file and what the system said) a run
    folder's file that is there and cannot be opened now (no permission, an I/O error). A
    training whose files cannot be read as a training's is replaced as damaged; one that
    cannot be read at all may be sound (a complete training had been deleted, a checkpoint
    started over)."""
    for name in _FILES:
        f = path / name
        try:
            if not f.is_file():     # missing, a folder, a FIFO: the readers say so
                continue
            with open(f, "rb") as fh:
                fh.read(1)
        except FileNotFoundError:
            continue
        except OSError as exc:
            raise os_error(f, exc, "cannot be read") from None


def readable_complete_run(folder: RunFolder) -> Run | None:
    """A complete folder's run for a study's rerun to reuse, or None where its files do not
    read as one (a damaged training, which the study trains again); a file that cannot be
    read now is refused (:func:`refuse_unreadable`), not taken for damaged."""
    refuse_unreadable(folder.path)
    try:
        return load_run(folder.path)
    except FluxpilotError:
        return None


def take_over(folder: RunFolder, contents, scenario: Scenario, config, read, *,
              own: bool = False) -> tuple | None:
    """An unfinished folder's checkpoint when a training of ``scenario`` and ``config`` is
    asked for: ``(state, run_id, note)`` to continue it when it is of the same scenario and
    settings, None when it cannot be read (nothing there to keep); any other checkpoint is
    refused (:func:`other_checkpoint`; in a study's own folder, ``own``,
    :func:`other_study_training`: a rerun with other settings, a mistyped ``--seed``, must
    not discard its work unasked). ``read(folder_scenario)`` gives ``(state, config,
    run_id)``."""
    refuse_unreadable(folder.path)
    try:
        scen = _folder_scenario(folder, contents.info)
        state, base, run_id = read(scen)
    except OutputExistsError:
        if own:
            return None
        raise
    except (FluxpilotError, TypeError, ValueError):
        return None                                       # a broken checkpoint
    if scen != scenario or base != config:
        if own:
            raise other_study_training(folder, contents.describe(),
                                       settings_differences(scen, base, scenario, config))
        raise other_checkpoint(folder, contents,
                               differences=settings_differences(scen, base, scenario, config))
    folder.clear_strays()
    return state, run_id, (f"{folder.path}: holds {contents.describe()} of the same scenario "
                           f"and settings; continuing it from episode "
                           f"{state.episodes_done:,} (--force starts over)")


def check_complete_episodes(folder: RunFolder, trained: int, asked: int | None) -> None:
    """Refuse ``--resume --episodes`` that would extend (or cut) a complete training: it
    keeps its result, not the checkpoint a longer training would continue from."""
    if asked is not None and asked != trained:
        raise InputFileError(f"{folder.path}: training is already complete at {trained:,} "
                             f"episodes, and a complete run keeps no checkpoint to continue "
                             f"from, so --episodes {asked:,} cannot extend it: train a new run "
                             "folder with those episodes")


def check_format(where: Path, info: dict) -> None:
    """Refuse (InputFileError) a run.json whose ``format`` this fluxpilot does not read: a
    newer fluxpilot's run, which loading would misread and a resume or takeover would
    train over."""
    fmt = info.get("format", 1)
    if isinstance(fmt, bool) or not isinstance(fmt, int) or not 1 <= fmt <= RUN_FORMAT:
        raise InputFileError(f"{where}: format = {quote(fmt)[:40]} is not one this fluxpilot "
                             f"reads (1 to {RUN_FORMAT}); a newer fluxpilot wrote it, or the "
                             "file was edited: use that version (train --force here replaces "
                             "the run)")


def open_training(folder: RunFolder, *, scenario: Scenario | None = None,
                  config: QLearningConfig | None = None, resume: bool = False,
                  force: bool = False, merge=None, reuse_complete: bool = False
                  ) -> TrainingStart:
    """Decide, and prepare the folder for, how a training into ``folder`` begins.

    The caller holds the folder's lock. With ``resume`` the folder's own scenario and
    settings are used (``merge(base_config)`` may change the episodes): from its checkpoint,
    or from episode 0 when none was written yet. Otherwise ``scenario`` and ``config`` are
    trained: a folder whose training did not finish is taken over, continued from its
    checkpoint when that is of the same scenario and settings, started over when it has no
    (readable) checkpoint; one whose checkpoint is of other settings, or a complete one, is
    refused unless ``force`` (``reuse_complete``, a study's own folder: a complete one is
    kept when it is the same training; one of other settings, complete or checkpointed, is
    refused unless ``force``, and a broken one trained again).

    Raises
    ------
    InputFileError, OutputExistsError
        Nothing to resume, a folder of other files, a complete run or a checkpoint of other
        settings without ``force``.
    """
    contents = folder.inspect()
    info = contents.info
    if info is not None and (resume or not force):
        check_format(folder.file("run.json"), info)
    if resume:
        if info is not None:
            check_agent(folder, info, "qlearning")
        if contents.complete:
            cfg = _config_from(info["config"], str(folder.file("run.json")))
            if merge is not None:         # refuses a flag that differs from the run's
                check_complete_episodes(folder, cfg.episodes, merge(cfg).episodes)
            scen = _folder_scenario(folder, info)
            check_complete_outputs(folder, info, scen, "qlearning")
            return TrainingStart(scen, cfg, complete=True,
                                 note=f"{folder.path}: training is already complete; nothing "
                                      "to resume")
        if not contents.exists or contents.empty or "scenario.toml" not in contents.ours:
            raise InputFileError(_nothing_to_resume(folder, contents))
        scen = _folder_scenario(folder, info)
        run_id = info.get("run_id") if info else None
        if contents.has_checkpoint:
            state, base, run_id = folder.read_checkpoint(scen, run_id=run_id)
            note = ""
        elif info is not None and "config" in info:
            state, base = None, _config_from(info["config"], str(folder.file("run.json")))
            note = (f"{folder.path}: {contents.describe()}; no checkpoint was written yet, so "
                    "it trains again from episode 0 with its recorded settings")
        else:
            raise InputFileError(f"{folder.path}: nothing to resume ({contents.describe()}); "
                                 "run the same command without --resume to start it again")
        cfg = merge(base) if merge is not None else base
        if state is not None and cfg.episodes < state.episodes_done:
            raise InputFileError(f"--episodes {cfg.episodes:,} is below the "
                                 f"{state.episodes_done:,} episodes already trained")
        if cfg.episodes != base.episodes and base.budget_schedule:
            if state is not None:
                # the default epsilon decays over the budget: resumed under another, it had
                # kept the old one's decay (epsilon 0.93 at the end of a budget cut to 20,000)
                raise InputFileError(
                    f"--episodes {cfg.episodes:,} differs from the run's budget of "
                    f"{base.episodes:,}: its epsilon decays over that budget (the default "
                    f"--epsilon-decay {base.epsilon_decay:.10g}), so a training resumed from "
                    "its checkpoint keeps it (leave --episodes out); train another run for "
                    "another budget")
            cfg = replace(cfg, epsilon_decay=None)     # from episode 0: the new budget's own
        folder.clear_strays()
        return TrainingStart(scen, cfg, state, run_id or _new_run_id(), note)

    if scenario is None or config is None:
        raise TypeError("open_training needs scenario and config unless resume is true")
    if reuse_complete and contents.complete and not force:
        run = readable_complete_run(folder)
        if run is not None and run.scenario == scenario and run.config == config:
            return TrainingStart(scenario, config, run_id=info.get("run_id"), complete=True,
                                 note=f"{folder.path}: complete training reused")
        if run is not None:
            raise other_study_training(folder, "a complete training", settings_differences(
                run.scenario, run.config, scenario, config))
        force = True  # a broken training in our own folder is no result: redo it
    if not force and not reuse_complete:
        refuse_untold(folder, contents)
    if contents.unfinished and not force:
        theirs = info.get("agent", "qlearning") if isinstance(info, dict) else "qlearning"
        if contents.has_checkpoint and theirs != "qlearning" and not reuse_complete:
            # its checkpoint is no Q-table: read as one it would fail and be wiped
            raise other_checkpoint(folder, contents, theirs=theirs, agent="qlearning")
        if contents.has_checkpoint:
            kept = take_over(folder, contents, scenario, config, lambda scen: (
                folder.read_checkpoint(scen, run_id=info.get("run_id") if info else None)),
                own=reuse_complete)
            if kept is not None:
                return TrainingStart(scenario, config, *kept)
        folder.prepare(force=True)
        # a checkpoint that take_over could not read (damaged, or another run's) is nothing
        # --resume could continue either
        why = ("; starting it over with the settings given" if reuse_complete else
               "; its checkpoint cannot be continued (unreadable, or another run's), so "
               "starting it over with the settings given" if contents.has_checkpoint else
               "; starting it over with the settings given (--resume would continue it with "
               "its own)")
        return TrainingStart(scenario, config, None, None,
                             f"{folder.path}: holds {contents.describe()}{why}")
    folder.prepare(force=force)
    return TrainingStart(scenario, config)


def refuse_untold(folder: RunFolder, contents: FolderContents) -> None:
    """Refuse (:class:`OutputExistsError`) to take over a folder whose table or weights may
    be a complete run's (:attr:`FolderContents.untold`): a damaged or deleted run.json had
    let a plain ``train`` replace a finished training without ``--force``."""
    if contents.untold:
        table = "q_table.npz" if folder.file("q_table.npz").exists() else "weights.npz"
        why = (f"its run.json is unreadable ({contents.problem})" if contents.problem
               else "it has no run.json" if contents.info is None
               else f"its run.json's status {quote(contents.info.get('status'))} is none "
                    "fluxpilot writes")
        raise OutputExistsError(f"{folder.path}: holds a training's {table}, and {why}, so "
                                "whether that training finished cannot be told: pass --force "
                                "to overwrite it, or give another --out")


def session_header(folder: RunFolder, command: str, state, run_id: str) -> dict:
    """run.json's record of this session: its start and command; a resumed run (``state``
    with episodes done) also the episodes it resumed from; a run that continues one in
    ``folder`` (``run_id`` the run.json's there: a resume, a takeover, a restart from
    episode 0) also ``sessions``, every session of the run in order (the first's command is
    the one that set the run up: the last alone, ``--resume``, could not rebuild it in a new
    folder)."""
    header = dict(started=utc_now(), command=command)
    done = state.episodes_done if state is not None else 0
    if done:
        header["resumed_from"] = done
    try:
        prev = read_json(folder.file("run.json")) if folder.file("run.json").is_file() else None
    except InputFileError:
        prev = None
    # the same run (its id is kept across resumes and takeovers, also one that restarts from
    # episode 0 when it was killed before its first checkpoint); a new run has a new id
    if isinstance(prev, dict) and prev.get("run_id") == run_id:
        before = prev.get("sessions")
        if not isinstance(before, list):     # written before sessions were kept: its last
            before = [{k: prev[k] for k in ("started", "command", "resumed_from")
                       if prev.get(k) is not None}]
        header["sessions"] = [*before, {"started": header["started"], "command": command,
                                        "resumed_from": done}]
    return header


def training_tail_warning(scenario: Scenario) -> str | None:
    """The warning for training fluxes far in the prior's tail, where the ensemble's linear
    updates fail and the rewards stop meaning anything (as evaluate and the environments
    warn of such a truth); None where they lie within
    :data:`~fluxpilot.inference.esmda.TAIL_SDS` prior sds, are drawn from the prior, the
    belief is exact (a source at an unknown cell) or the steps are restricted."""
    from fluxpilot.inference.esmda import TAIL_SDS

    tr, p = scenario.training, scenario.prior
    if (tr.source_flux != "uniform" or not scenario.source.known
            or scenario.assimilation.step_limit > 0):
        return None
    ends = {"min": tr.flux_min, "max": tr.flux_max}
    end = max(ends, key=lambda k: abs(p.sds(ends[k])))
    flux, far = ends[end], float(p.sds(ends[end]))
    if abs(far) <= TAIL_SDS:
        return None
    return (f"training.flux_{end} = {flux:g} lies "
            f"{abs(far):.1f} prior sds {'above' if far > 0 else 'below'} the prior median "
            f"({p.median:g}), where ES-MDA's linear updates fail: the rewards the agent "
            "learns from stop meaning anything"
            + ("; assimilation.step_limit = 3 in the scenario restricts the steps, or widen "
               "the prior" if far > 0 else "; widen the prior"))


def strongest_signal(scenario: Scenario, footprint, observations: int | None = None,
                     flux: float | None = None) -> float:
    """What a whole flight at the grid's strongest cell would see of the plume at ``flux``
    (mg m^-2 s^-1; the prior median unless given): its observations' expected signals (ppm)
    over the observation noise sd, added in quadrature (``sqrt(observations)`` times one
    observation's).

    ``footprint``: :class:`~fluxpilot.model.footprint.Footprint` of one source, shape
    (1, nx, ny), ppm per mg m^-2 s^-1; ``observations``: the flight's
    (``flight.observations`` unless given).

    >>> from fluxpilot.config.scenario import PAPER
    >>> from fluxpilot.model.footprint import build_footprint
    >>> round(strongest_signal(PAPER, build_footprint(PAPER)), 1)
    37.7
    """
    s = scenario
    n = s.flight.observations if observations is None else observations
    q = s.prior.median if flux is None else flux
    return float(np.max(footprint.values)) * q / s.sensor.observation_sd_ppm * math.sqrt(n)


UNSEEN_PRIOR_QUANTILE = 0.9
"""The prior quantile of the flux at which :func:`unseen_plume_warning` asks whether any
flight could see the plume. At the prior median it had warned of 10 m cells (0.81 of the
noise sd there), whose flights bring the CRPS from 84.6 to 72.1; at the 99.9th percentile
it missed a 300 m altitude (0.045 at the median, 0.18 at this quantile), whose flights end
at the prior's CRPS."""


def unseen_plume_warning(scenario: Scenario, footprint, fluxes=()) -> str | None:
    """The warning for a scenario whose plume no flight can see: a whole flight at the
    grid's strongest cell sees under the noise sd (:func:`strongest_signal`) even at the
    prior's :data:`UNSEEN_PRIOR_QUANTILE` flux, or at the largest of ``fluxes`` (the true
    fluxes of the flights, mg m^-2 s^-1) where that is higher (a plume far above or below
    the flight altitude, blown off the grid), where training and evaluation score the prior
    alone; None where a cell sees it, or the world draws a plume per flight (``footprint``
    None)."""
    if footprint is None:
        return None
    p = scenario.prior
    high = math.exp(p.log_mean + NormalDist().inv_cdf(UNSEEN_PRIOR_QUANTILE) * p.log_sd)
    truth = max((float(f) for f in fluxes), default=0.0)
    flux = max(high, truth)
    best = strongest_signal(scenario, footprint, flux=flux)
    if best >= 1.0:
        return None
    s = scenario
    which = (f"the prior's {100 * UNSEEN_PRIOR_QUANTILE:g}th percentile flux" if flux == high
             else "the flights' true flux")
    return (f"no flight can see the plume: even at {which} ({flux:.4g} mg m^-2 s^-1) all "
            f"{s.flight.observations} observations at the grid's strongest cell would see "
            f"{min(f'{best:.2g}', '0.99', key=float)} of the noise sd "
            f"({s.sensor.observation_sd_ppm:.3g} ppm), added in quadrature: the flights learn "
            "next to nothing of the flux, their beliefs stay near the prior (check "
            "grid.altitude_m, the source's position and height against the wind, and "
            "grid.cell_size_m)")


def scenario_truths(scenario: Scenario) -> tuple[float, ...]:
    """The true fluxes a scenario's own training and evaluation fly (mg m^-2 s^-1): its
    uniform training range's top and a fixed evaluation flux; none where they are drawn from
    the prior."""
    tr, ev = scenario.training, scenario.evaluation
    return tuple(f for f in (tr.flux_max if tr.source_flux == "uniform" else None,
                             None if ev.flux == "prior" else ev.flux) if f is not None)


def training_warnings(scenario: Scenario, footprint=None) -> list[str]:
    """What a training on ``scenario`` should warn of before it begins, in words
    (:func:`training_tail_warning`, :func:`unseen_plume_warning`): a run that learns from
    rewards that mean nothing is hours lost. ``footprint``: the scenario's, where the caller
    has built it (built here otherwise, in the paper's world)."""
    from fluxpilot.model.footprint import build_footprint

    if footprint is None and scenario.paper_world:
        footprint = build_footprint(scenario)
    said = (training_tail_warning(scenario),
            unseen_plume_warning(scenario, footprint, scenario_truths(scenario)))
    return [w for w in said if w]


def refuse_complete(folder: RunFolder) -> None:
    """Refuse to train into a folder that holds a complete run: from Python a training
    begun without :meth:`RunFolder.prepare` had overwritten it without a word."""
    if folder.inspect().complete:
        raise OutputExistsError(f"{folder.path}: holds a complete run; prepare the folder "
                                "first (RunFolder.prepare(force=True) replaces it)")


def run_training(folder: RunFolder, scenario: Scenario, config: QLearningConfig,
                 state: TrainingState | None = None, *, progress: Progress | None = None,
                 checkpoint_every: int = 100_000, command: str = "",
                 run_id: str | None = None, stop: StopRequest | None = None
                 ) -> tuple[TrainingState, dict]:
    """Train into a prepared run folder, writing its header, checkpoints and final files.

    While it runs, SIGINT and SIGTERM only set ``stop`` (:func:`stop_on_signals`); the
    training stops after its current batch, saves that state as the checkpoint, marks
    run.json "interrupted" and raises :class:`TrainingInterrupted`. An error (a diverging
    table, memory) marks run.json "failed" with the message, keeps the last good checkpoint
    and propagates. The previous signal handlers are back when it returns. The process's
    peak-memory count starts again with the training (:func:`reset_peak_rss`), so that
    run.json's ``peak_rss_mb`` is the training's.

    Parameters
    ----------
    folder : RunFolder
        Prepared (:meth:`RunFolder.prepare`) and locked by the caller.
    state : TrainingState, optional
        Resume from this state (a checkpoint); default a fresh training.
    progress : Progress, optional
        Updated after every batch with the episodes done, epsilon and the recent reward;
        default silent.
    checkpoint_every : int
        Episodes between checkpoints, each at the first batch's end past a multiple of it;
        the finished training writes its final files instead of a last checkpoint.
    command : str
        The command line to record in run.json (``""`` from Python).
    run_id : str, optional
        The run's id (kept across resumes); default a new one.
    stop : StopRequest, optional
        The caller's stop flag, when its own :func:`stop_on_signals` block is active.

    Returns
    -------
    (TrainingState, dict)
        The final state and the run.json content.
    """
    refuse_complete(folder)
    run_id = run_id or _new_run_id()
    header = session_header(folder, command, state, run_id)

    def on_progress(done, eps, recent):
        if progress is not None:
            progress.update(done, eps=f"{eps:.3f}", reward=f"{recent:.4g}")

    with stop_on_signals(stop) as stop:
        folder.clear_strays()
        reset_peak_rss()
        folder.write_header(scenario, config, status="running", run_id=run_id, extra=header)
        sha = sha256_file(folder.file("scenario.toml"))   # the text this run wrote

        def checkpoint(st):
            folder.write_checkpoint(st, config, run_id, scenario_sha256=sha)

        try:
            state = train(scenario, config, state, progress=on_progress, checkpoint=checkpoint,
                          checkpoint_every=checkpoint_every, stop=stop)
            if progress is not None:
                progress.close()
            arrays = folder.write_final(state)
        except TrainingInterrupted as exc:
            if progress is not None:
                progress.close()
            checkpoint(exc.state)
            folder.write_header(scenario, config, status="interrupted", run_id=run_id,
                                extra=dict(header, episodes_done=exc.state.episodes_done,
                                           interrupted=utc_now(),
                                           signal=stop.name or "KeyboardInterrupt"))
            raise
        except Exception as exc:     # also out of memory, or a bug: not "running" for ever
            if progress is not None:
                progress.close()
            done = exc.state.episodes_done if isinstance(exc, TrainingDiverged) else None
            error = str(out_of_memory(exc) or exc)[:500]    # a kernel's, not numba's words
            # the folder that refused a checkpoint may refuse run.json too: the first error
            # is the one to report
            with contextlib.suppress(FluxpilotError):
                folder.write_header(scenario, config, status="failed", run_id=run_id,
                                    extra=dict(header, failed=utc_now(), error=error,
                                               episodes_done=done))
            raise
        paths = {name: [list(c) for c in greedy_path(state.q, cell)[0]]
                 for name, cell in scenario.starts.items()}
        eps_s = state.episodes_done / state.wall_time_s if state.wall_time_s > 0 else None
        info = folder.write_header(scenario, config, status="complete", run_id=run_id,
                                   arrays=arrays, extra=dict(
            header, finished=utc_now(), episodes_done=state.episodes_done,
            wall_time_s=round(state.wall_time_s, 3),
            episodes_per_s=rate_value(eps_s),
            peak_rss_mb=round(peak_rss_mb(), 1), greedy_paths=paths))
        folder.file("checkpoint.npz").unlink(missing_ok=True)
    return state, info
