"""Engines that run independent tasks: local worker processes, or an existing Dask cluster.

An engine runs one function over many tasks and reports each result as it completes::

    engine.connect()                       # errors before anything is written
    engine.start()                         # check and initialise the workers
    for event in engine.run(fn, tasks, stop=stop):  # a Completed, or None (a tick)
        ...
    engine.close()

Both engines promise the same things, so that what a task computes cannot depend on where it
ran: a task is a plain picklable value, ``fn(task)`` runs in a worker process, and its return
value (or exception) comes back as :class:`Completed`. A worker process that dies mid-task
(killed, out of memory, a crash) loses only that task, reported as :class:`WorkerDied`; the
other tasks go on. Once ``stop()`` is true, a local worker that dies (a SIGINT or SIGTERM to
the whole process group also reaches the workers and the forkserver) gives its task back as
interrupted (a ``KeyboardInterrupt``), still to do.

* :class:`LocalEngine` runs ``jobs`` processes of this machine, each a one-process
  :class:`concurrent.futures.ProcessPoolExecutor`, so that one dead process breaks only its
  own executor (a shared pool would fail every pending task) and the count of running tasks
  is exact. Processes start by ``forkserver`` where the platform has it (``spawn`` otherwise),
  never by ``fork`` from a process that has threads.
* :class:`DaskEngine` submits the tasks to an existing ``dask.distributed`` scheduler (``dask
  scheduler`` / ``dask worker``, or a cluster that dask-jobqueue starts on SLURM or PBS); it is
  an optional extra (``pip install 'fluxpilot[dask]'``). The scheduler itself reruns a task
  whose worker died on another worker, up to its ``distributed.scheduler.allowed-failures``
  (3 by default), and then reports ``KilledWorker``.

Neither engine retries a task that raised.
"""

from __future__ import annotations

import concurrent.futures as cf
import logging
import multiprocessing
import os
import re
import signal
import sys
import time
import uuid
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

from fluxpilot.errors import FluxpilotError

__all__ = ["Completed", "DaskEngine", "LocalEngine", "WorkerDied", "available_cpus",
           "dask_install_hint"]

TICK_S = 0.5
"""Longest wait for a result before :meth:`run` yields a tick (``None``) for progress."""
_ADDRESS = re.compile(r"^(?:[a-z][a-z0-9+.-]*://)?[^\s/]+:\d+$")
"""A scheduler address: ``tcp://host:8786``, ``tls://[::1]:8786`` or ``host:8786``."""
_HOST = re.compile(r"^(?:\[[0-9a-fA-F:]+\]|[A-Za-z0-9.-]+)$")
"""A host without a port, after a scheme (``tcp://node01``)."""
_BARE_HOST = re.compile(r"^(?:\d{1,3}(?:\.\d{1,3}){3}|localhost|\[[0-9a-fA-F:]+\])$")
"""A host that cannot be a file's name even without a scheme (``127.0.0.1``, ``[::1]``)."""


def available_cpus() -> int:
    """CPUs this process may run on (its affinity where the platform reports it)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - macOS, Windows
        return os.cpu_count() or 1


def dask_install_hint() -> str:
    """The line that says how to install Dask, for a refusal of ``--dask`` without it."""
    return ("--dask needs the optional dependency dask[distributed]: pip install "
            "'fluxpilot[dask]' (or pip install 'dask[distributed]')")


class WorkerDied(Exception):
    """The worker process running a task ended before the task did."""


@dataclass(frozen=True)
class Completed:
    """One finished task: ``result`` if ``fn`` returned, else ``error``.

    ``worker`` names where it ran when the engine knows (``"local-2"``, a Dask address).
    """

    task: Any
    result: Any = None
    error: BaseException | None = None
    worker: str | None = None


def _watch_parent(parent: int, initializer: str | Callable | None, initargs: tuple) -> None:
    """A local worker's initializer: exit when the sweep process ``parent`` is gone (killed
    by SIGKILL or the OOM killer, it cannot stop its workers; under forkserver they are not
    its children, and one would otherwise live on, blocked on its queue), then run the
    sweep's own initializer, ``initializer`` ("module:function", or a callable).

    A module-level function comes by name and is imported only once the signal handlers are
    in place: as a function it was unpickled, importing its module (numba and the kernels,
    seconds), before this ran, and a Ctrl-C then printed a worker's traceback. Any other
    callable (a partial, an object) comes pickled, as before."""
    import importlib
    import threading

    # a SIGINT or SIGTERM to the sweep's whole process group (Ctrl-C, timeout, kill --
    # -PGID, a batch scheduler) reaches the workers too: a task stops as Ctrl-C stops it (a
    # training inside takes the signal as its own stop request), an idle worker exits
    # without a traceback
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, _on_signal)

    def watch():
        while _alive(parent):
            time.sleep(1.0)
        os._exit(1)

    threading.Thread(target=watch, name="fluxpilot-parent-watch", daemon=True).start()
    if isinstance(initializer, str):
        module, _, name = initializer.partition(":")
        fn = importlib.import_module(module)
        for part in name.split("."):
            fn = getattr(fn, part)
        fn(*initargs)
    elif initializer is not None:
        initializer(*initargs)


_BUSY = [False]
"""Whether this worker process is running a task now (:func:`_call`)."""


def _on_signal(signum, frame):
    if _BUSY[0]:
        raise KeyboardInterrupt
    os._exit(128 + signum)


def _call(fn: Callable, task):
    """Run ``fn(task)`` in a local worker, marked busy for :func:`_on_signal`."""
    _BUSY[0] = True
    try:
        return fn(task)
    finally:
        _BUSY[0] = False


def _alive(pid: int) -> bool:
    """Whether process ``pid`` runs: not gone, not another user's (a reused pid), and not a
    zombie that its own parent has yet to reap (killed, but still answering signals)."""
    try:
        os.kill(pid, 0)
    except (ProcessLookupError, PermissionError):
        return False
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii", errors="replace") as fh:
            return fh.read().rsplit(")", 1)[-1].split()[0] != "Z"
    except (OSError, IndexError):       # no /proc (macOS): the signal test alone
        return True


def _start_method() -> str:
    return "forkserver" if "forkserver" in multiprocessing.get_all_start_methods() else "spawn"


MAX_JOBS = 1024
"""Most local worker processes: one a CPU is the default, and far more only share them."""


def check_jobs(jobs: int) -> int:
    """``jobs`` local worker processes as an int, from 1 to :data:`MAX_JOBS`.

    Raises
    ------
    FluxpilotError
        Out of that range.
    """
    if not 1 <= int(jobs) <= MAX_JOBS:
        raise FluxpilotError(f"--jobs must be from 1 to {MAX_JOBS} (worker processes; "
                             f"this machine has {available_cpus()} CPUs), got {jobs}")
    return int(jobs)


def check_address(address: str) -> str:
    """The scheduler address ``--dask`` names, checked as far as it can be without
    connecting: Dask is installed, and ``address`` is an address or a scheduler file with
    one (what a sweep's dry run refuses before the run would).

    Raises
    ------
    FluxpilotError
        Dask missing, or no address.
    """
    _require_distributed()
    return _scheduler_address(str(address))


def _require_distributed() -> None:
    """Refuse, with how to install it, where Dask's ``distributed`` is missing."""
    try:
        import distributed  # noqa: F401
    except ImportError:
        raise FluxpilotError(dask_install_hint()) from None


class LocalEngine:
    """``jobs`` worker processes on this machine.

    Parameters
    ----------
    jobs : int
        Worker processes (>= 1).
    initializer : callable, optional
        Run once in every worker process before its first task, with ``initargs`` (e.g. to
        load compiled kernels, so that every task's own time excludes that start-up).
    initargs : tuple
    """

    kind = "local"

    def __init__(self, jobs: int, *, initializer: Callable | None = None,
                 initargs: tuple = ()):
        self.jobs = check_jobs(jobs)
        self.initializer = initializer
        self.initargs = tuple(initargs)
        self._executors: list[cf.ProcessPoolExecutor | None] = [None] * self.jobs
        self._context = multiprocessing.get_context(_start_method())
        self.running = 0
        """Tasks being computed right now (exact: one per busy worker)."""

    @property
    def slots(self) -> int:
        """Tasks that run at once."""
        return self.jobs

    def describe(self) -> dict:
        return {"kind": self.kind, "jobs": self.jobs, "start_method": _start_method(),
                "cpus": available_cpus()}

    def connect(self) -> None:
        """Nothing to connect to; refuses a main script the workers cannot import again.

        A worker process (``forkserver`` or ``spawn``) runs the main script's top level
        again to find what it registered; a script piped on standard input (``python -``,
        ``__file__ == "<stdin>"``) is no file, and every cell had failed as a dead worker.
        """
        main = sys.modules.get("__main__")
        path = getattr(main, "__file__", None)
        if isinstance(path, str) and not os.path.isfile(path):
            raise FluxpilotError(f"the sweep's worker processes import the main script again, "
                                 f"{path}, which is not a file (a script piped on standard "
                                 "input?): save the script to a file and run that")

    def start(self) -> None:
        """Nothing to start: a worker process starts with its first task."""

    def _executor(self, slot: int) -> cf.ProcessPoolExecutor:
        ex = self._executors[slot]
        if ex is None:
            ex = cf.ProcessPoolExecutor(max_workers=1, mp_context=self._context,
                                        initializer=_watch_parent,
                                        initargs=self.worker_initargs())
            self._executors[slot] = ex
        return ex

    def worker_initargs(self) -> tuple:
        """What a worker process unpickles before its signal handlers are in place: this
        process's pid, the initializer (by name, "module:function", where it is a
        module-level function; else itself) and its arguments."""
        import inspect

        init = self.initializer
        by_name = (inspect.isfunction(init) and "<" not in init.__qualname__
                   and "." not in init.__qualname__)
        ref = f"{init.__module__}:{init.__qualname__}" if by_name else init
        return os.getpid(), ref, self.initargs

    def _submit(self, slot: int, fn: Callable, task) -> cf.Future:
        try:
            return self._executor(slot).submit(_call, fn, task)
        except cf.process.BrokenProcessPool:   # its process died between two tasks
            self._executors[slot].shutdown(wait=False, cancel_futures=True)
            self._executors[slot] = None
            return self._executor(slot).submit(_call, fn, task)

    def run(self, fn: Callable, tasks: Sequence, *,
            stop: Callable[[], bool] | None = None) -> Iterator[Completed | None]:
        """Run ``fn(task)`` for every task, ``jobs`` at a time; yield each :class:`Completed`
        as it finishes (a dead worker's task with :class:`WorkerDied`), and ``None`` when
        nothing finished for :data:`TICK_S` seconds. Once ``stop()`` is true no task
        starts; the running ones are waited for."""
        queue = deque(tasks)
        busy: dict[cf.Future, tuple[int, Any]] = {}
        free = list(range(self.jobs))
        try:
            while busy or (queue and not (stop is not None and stop())):
                while queue and free and not (stop is not None and stop()):
                    slot = free.pop(0)
                    task = queue.popleft()
                    busy[self._submit(slot, fn, task)] = (slot, task)
                self.running = len(busy)
                finished, _ = cf.wait(list(busy), timeout=TICK_S,
                                      return_when=cf.FIRST_COMPLETED)
                if not finished:
                    yield None
                    continue
                for fut in finished:
                    slot, task = busy.pop(fut)
                    free.append(slot)
                    free.sort()
                    try:
                        done = Completed(task, result=fut.result(), worker=f"local-{slot}")
                    except cf.process.BrokenProcessPool:
                        # only this slot's executor is broken: replace it, the others go on
                        stopping = stop is not None and stop()
                        self._executors[slot].shutdown(wait=False, cancel_futures=True)
                        self._executors[slot] = None
                        if stopping:
                            # the signal that stopped us reached the process group: the
                            # forkserver (whose pipes the executor reads) or a worker that
                            # was starting died of it; the task is still to do
                            done = Completed(task, error=KeyboardInterrupt(),
                                             worker=f"local-{slot}")
                        else:
                            done = Completed(task, error=WorkerDied(
                                "the worker process died while computing it (killed, out "
                                "of memory or crashed)"), worker=f"local-{slot}")
                    except BaseException as exc:  # raised in the worker (or unpicklable)
                        done = Completed(task, error=exc, worker=f"local-{slot}")
                    self.running = len(busy)
                    yield done
        finally:
            self.running = 0
            if busy:  # interrupted: drop what has not started; running tasks may finish
                for ex in self._executors:
                    if ex is not None:
                        ex.shutdown(wait=False, cancel_futures=True)
                self._executors = [None] * self.jobs

    def close(self) -> None:
        """Stop the worker processes (after their current task)."""
        for ex in self._executors:
            if ex is not None:
                ex.shutdown(wait=True, cancel_futures=True)
        self._executors = [None] * self.jobs


class DaskEngine:
    """The workers of an existing Dask distributed cluster.

    Parameters
    ----------
    address : str
        The scheduler's address (``tcp://host:8786``) or the path of its scheduler file
        (``dask scheduler --scheduler-file FILE``, as on SLURM or PBS clusters).
    initializer : callable, optional
        Run once on every worker present at :meth:`start`, with ``initargs``; its results
        are kept in :attr:`initialized` (worker address -> value).
    check : callable, optional
        Run on every worker at :meth:`start` with ``check_args``; a worker for which it
        returns a string (a problem in words) stops the start with that message.
    timeout_s : float
        Seconds to wait for the scheduler.
    """

    kind = "dask"

    def __init__(self, address: str, *, initializer: Callable | None = None,
                 initargs: tuple = (), check: Callable | None = None, check_args: tuple = (),
                 timeout_s: float = 10.0):
        _require_distributed()
        self.address = str(address)
        self.initializer = initializer
        self.initargs = tuple(initargs)
        self.check = check
        self.check_args = tuple(check_args)
        self.timeout_s = timeout_s
        self.client = None
        self.initialized: dict[str, Any] = {}
        self._threads = 1
        self._pending = 0
        # task keys are this engine's own: a second sweep on the same cluster submitting
        # the same cell would otherwise be handed the first one's task (and its folder)
        self._session = uuid.uuid4().hex[:8]

    @property
    def slots(self) -> int:
        """Worker threads of the cluster (as of the last look; 0 where it has lost them
        all)."""
        return self._threads

    @property
    def running(self) -> int:
        """Tasks submitted and not finished, at most one per worker thread (the scheduler
        does not tell the client which ones have started)."""
        return min(self._pending, self._threads)

    def describe(self) -> dict:
        import distributed

        info = {"kind": self.kind, "address": self.address,
                "distributed": distributed.__version__}
        if self.client is not None:
            nthreads = self.client.nthreads()
            info.update(workers=len(nthreads), threads=sum(nthreads.values()))
        return info

    def connect(self) -> None:
        """Connect to the scheduler; a bad address or an unreachable or empty cluster raises
        :class:`FluxpilotError`."""
        if self.client is not None:
            return
        from distributed import Client

        address = _scheduler_address(self.address)
        problem = _probe_scheduler(address, self.timeout_s)
        if problem is not None:
            raise FluxpilotError(f"--dask {self.address}: no Dask scheduler at {address}: "
                                 f"{problem}")
        try:
            self.client = Client(address, timeout=self.timeout_s, set_as_default=False)
        except BaseException as exc:   # OSError, TimeoutError, AssertionError...; Ctrl-C
            _abandon(exc)
            if not isinstance(exc, Exception):
                # interrupted while connecting: abandoned, not left to a __del__ that had
                # waited 20 s and printed a traceback
                raise
            raise FluxpilotError(f"--dask {self.address}: cannot connect to a Dask scheduler "
                                 f"at {address} ({type(exc).__name__}: {str(exc)[:200]})"
                                 ) from None
        nthreads = self.client.nthreads()
        if not nthreads:
            self.close()
            raise FluxpilotError(f"--dask {self.address}: the scheduler has no workers; start "
                                 "some with `dask worker ADDRESS`")
        self._threads = sum(nthreads.values())

    def start(self) -> None:
        """Connect (if not yet), then check and initialise every worker; a problem raises
        :class:`FluxpilotError`."""
        self.connect()
        if self.check is not None:
            self._refuse(self.client.run(self.check, *self.check_args, on_error="return"))
        if self.initializer is not None:
            self.initialized = self._refuse(
                self.client.run(self.initializer, *self.initargs, on_error="return"),
                texts=False)

    def _refuse(self, answers: dict, texts: bool = True) -> dict:
        """``answers`` (worker -> what :meth:`check` or the initializer returned there);
        the first worker's problem, an exception or (``texts``: the check's) a text, raises
        :class:`FluxpilotError`.

        A worker without fluxpilot, or with one that fails to import, cannot even load the
        check: it answers with that exception, not with the check's words.
        """
        bad = {w: p for w, p in answers.items()
               if isinstance(p, BaseException) or texts and isinstance(p, str)}
        if not bad:
            return answers
        worker = min(bad)
        problem = bad[worker]
        if isinstance(problem, BaseException):
            problem = (f"{type(problem).__name__}: {str(problem)[:200]} (every worker needs "
                       "the sweep's fluxpilot installed, importable from its Python)")
        self.close()
        raise FluxpilotError(f"--dask {self.address}: worker {worker}: {problem}")

    def run(self, fn: Callable, tasks: Sequence, *,
            stop: Callable[[], bool] | None = None) -> Iterator[Completed | None]:
        """Submit ``fn(task)`` for every task; yield each :class:`Completed` as it finishes
        (``KilledWorker`` and the like as its error), ``None`` on a quiet :data:`TICK_S`.
        Once ``stop()`` is true no task begins (those the scheduler still holds are
        cancelled; one a worker holds returns without calling ``fn``, and is not yielded)
        and the running ones are waited for, as the local engine does: a task that went on
        running would write its cell after the sweep had let go of the folder.

        Tasks are keyed ``fluxpilot-<key>-<session>`` when a task has a ``key`` attribute,
        so the scheduler's dashboard names them and two sweeps' tasks never merge.

        Raises
        ------
        FluxpilotError
            The connection to the scheduler is lost (it stopped, or its machine went away):
            the tasks its workers were running may still finish and write what they write.
        """
        from concurrent.futures import CancelledError

        from distributed import Event, wait

        if self.client is None:
            self.start()
        # the scheduler hands a worker more tasks than it has threads (its
        # worker-saturation): those queued there cannot be told from the running ones, and
        # a cancel does not stop a task that has begun, so every task first looks at this
        # flag, and one that begins after the stop returns at once, computing nothing
        flag = f"fluxpilot-stop-{self._session}"
        futures = {}
        for task in tasks:
            key = getattr(task, "key", None)
            fut = self.client.submit(
                _unless_stopped, fn, flag, task, self.check, self.check_args,
                key=None if key is None else f"fluxpilot-{key}-{self._session}",
                pure=False, retries=0)
            futures[fut] = task
        pending = set(futures)
        self._pending = len(pending)
        last_look = time.monotonic()
        draining = False
        try:
            while pending:
                if not draining and stop is not None and stop():
                    draining = True
                    Event(flag, client=self.client).set()
                    taken = {k for keys in self.client.processing().values() for k in keys}
                    # done since the last wait: yielded below, not cancelled
                    queued = [f for f in pending if not f.done() and f.key not in taken]
                    self.client.cancel(queued)
                    pending.difference_update(queued)
                    self._pending = len(pending)
                    continue
                try:
                    with self.client.as_current():
                        finished = wait(list(pending), timeout=TICK_S,
                                        return_when="FIRST_COMPLETED").done
                except TimeoutError:
                    finished = set()
                if time.monotonic() - last_look > 10:  # workers come and go
                    # none: the cluster lost them all (a batch job's walltime); the tasks
                    # wait for new ones, and none is running (it had said 1 for ever)
                    self._threads = sum(self.client.nthreads().values())
                    last_look = time.monotonic()
                if not finished:
                    yield None
                    continue
                for fut in finished:
                    pending.discard(fut)
                    self._pending = len(pending)
                    task = futures.pop(fut)
                    done = None
                    if fut.status == "finished":
                        result = fut.result()
                        if not (isinstance(result, str) and result == _NOT_STARTED):
                            done = Completed(task, result=result)
                    else:
                        try:
                            exc = fut.exception()
                        except BaseException as e:  # cancelled futures raise here
                            exc = e
                        done = Completed(task, error=exc if exc is not None else WorkerDied(
                            f"the task ended with status {fut.status!r}"))
                    # let go of a finished task's result: held, a worker lost later takes it
                    # with it and the scheduler computes the cell again, writing it after
                    # the sweep has let go of the folder
                    fut.release()
                    if done is not None:
                        yield done
        except (CancelledError, OSError) as exc:
            if self.client.status == "running" and not _connection_lost(exc):
                raise
            raise FluxpilotError(
                f"--dask {self.address}: lost the connection to the Dask scheduler; the cells "
                "its workers were running may still finish and be written after this exit "
                "(run the sweep again to compute the rest: cells written are kept)") from None
        finally:
            self._pending = 0
            if pending and self.client.status == "running":
                Event(flag, client=self.client).set()      # a second Ctrl-C, an error
                self.client.cancel(list(pending))

    def close(self) -> None:
        if self.client is None:
            return
        if self.client.status == "running":
            self.client.close()
        else:
            # the scheduler is gone: closing cancels the client's attempts to reconnect,
            # which distributed logs as an error with two tracebacks
            log = logging.getLogger("distributed.client")
            level = log.level
            log.setLevel(logging.CRITICAL)
            try:
                self.client.close(timeout=self.timeout_s)
            except Exception:   # best effort: the sweep has already said what happened
                pass
            finally:
                log.setLevel(level)
        self.client = None


_NOT_STARTED = "fluxpilot: not started, the sweep had stopped"
"""What :func:`_unless_stopped` returns for a task that began after the sweep stopped."""


def _unless_stopped(fn: Callable, flag: str, task, check: Callable | None = None,
                    check_args: tuple = ()):
    """A Dask task: ``fn(task)``, or :data:`_NOT_STARTED` if the sweep has set its stop
    ``flag`` (a ``distributed.Event``) before the task began. The engine's ``check`` runs
    first on the worker, which may have joined after the sweep checked the others (an
    adaptive cluster's): a problem it names fails the task, naming the worker."""
    from distributed import Event, get_worker

    if Event(flag).is_set():
        return _NOT_STARTED
    problem = None if check is None else check(*check_args)
    if problem:
        raise FluxpilotError(f"worker {get_worker().address}: {problem}")
    return fn(task)


def _connection_lost(exc: BaseException) -> bool:
    """Whether ``exc`` (from waiting on the sweep's futures) says the scheduler went away."""
    groups = getattr(exc, "error_groups", None) or []
    reasons = {getattr(g, "reason", None) for g in groups} | {getattr(exc, "reason", None)}
    return "scheduler-connection-lost" in reasons


def _abandon(exc: BaseException) -> None:
    """Mark closed a ``distributed.Client`` whose constructor raised ``exc`` before it had
    connected (an unknown scheme, TLS without its configuration, ucx without its library):
    left as it is, its ``__del__`` waits twice the timeout for a loop that never ran, then
    prints a traceback."""
    from distributed import Client

    tb = exc.__traceback__
    while tb is not None:
        obj = tb.tb_frame.f_locals.get("self")
        if isinstance(obj, Client) and obj.status != "closed":
            obj.status = "closed"
            runner = getattr(obj, "_loop_runner", None)
            if runner is not None:
                try:
                    runner.stop()
                except Exception:   # best effort: the process goes on without it
                    pass
            return
        tb = tb.tb_next


def _probe_scheduler(address: str, timeout_s: float) -> str | None:
    """None where a Dask scheduler answers at ``address`` (the TCP connect within
    ``timeout_s``, it and the answers within twice that), else what answered, in words.

    distributed's own connect bounds the TCP connect only: a port that accepts and never
    answers (a silent listener) or answers otherwise (the dashboard's, an HTTP server) had
    left ``Client`` waiting for ever without a word. A worker's address answers as a worker.
    The probe runs in a thread of its own with its own event loop, so it also works where
    the caller's thread runs one (a notebook). It speaks TCP and websockets, and TLS where
    dask's configuration gives it a context; any other address (an unknown scheme, TLS
    without its configuration, ucx) is left for ``Client``'s own message (None).
    """
    import asyncio
    import threading

    from distributed.comm import connect, parse_address
    from distributed.security import Security

    try:
        scheme = parse_address(address)[0]
    except ValueError:
        return None
    args = Security().get_connection_args("client")
    secure = scheme in ("tls", "wss")
    # an unencrypted address under require_encryption is refused by distributed before it
    # connects: its own message says so
    if not (secure and args.get("ssl_context")
            or not secure and scheme in ("tcp", "ws") and not args.get("require_encryption")):
        return None
    answer: list = []

    async def probe() -> str | None:
        comm = await connect(address, timeout=timeout_s, **args)
        try:
            await comm.write({"op": "identity", "reply": True})
            reply = await comm.read()
        finally:
            comm.abort()
        kind = reply.get("type") if isinstance(reply, dict) else None
        if kind == "Scheduler":
            return None
        return (f"a Dask {kind.lower()} answered: give the scheduler's address (its "
                "scheduler file, or the address `dask scheduler` prints)"
                if isinstance(kind, str) else "something other than a Dask scheduler answered")

    # the TCP connect has timeout_s (connect's own, retried within it), the answers as long
    wait = 2.0 * timeout_s

    def run() -> None:
        try:
            answer.append(asyncio.run(asyncio.wait_for(probe(), wait)))
        except (asyncio.TimeoutError, TimeoutError):
            answer.append(f"nothing answered as a Dask scheduler within {wait:g} s (is it "
                          "the scheduler's port, 8786 by default, not its dashboard's?)")
        except OSError as exc:     # refused, unreachable, closed (CommClosedError)
            root = exc
            while root.__cause__ is not None:      # "Connection refused", not the connector
                root = root.__cause__
            cause = (f" ({getattr(root, 'strerror', None) or root})" if root is not exc
                     else "")
            answer.append(f"{type(exc).__name__}: {str(exc)[:200]}{cause}"[:300])
        except Exception as exc:   # bytes no Dask comm reads (a web server's answer read as
            # a frame's length had asked for 3 EiB: MemoryError)
            answer.append(f"something other than a Dask scheduler answered (its reply read "
                          f"as Dask's: {type(exc).__name__}: {str(exc)[:100]}); is it the "
                          "scheduler's port, 8786 by default, not its dashboard's?")

    thread = threading.Thread(target=run, name="fluxpilot-dask-probe", daemon=True)
    thread.start()
    thread.join(wait + 5.0)
    return answer[0] if answer else f"nothing answered within {wait:g} s"


def _scheduler_address(given: str) -> str:
    """The scheduler address ``--dask`` names: itself, or the ``address`` of the scheduler
    file it names (read here: distributed fails on a file still being written with an
    assertion, after a 20 s wait).

    Raises
    ------
    FluxpilotError
        Neither an address nor a readable scheduler file with one.
    """
    import json

    path = Path(given)
    if not path.is_file():
        if _ADDRESS.match(given):
            return given
        scheme, _, host = given.rpartition("://")
        why = ("a folder" if path.is_dir()
               else f"no port: {scheme or 'tcp'}://{host}:8786 if the scheduler has the "
               "default one"
               if _HOST.match(host) and ("://" in given or _BARE_HOST.match(host))
               else "not an address of that form" if "://" in given or ":" in given
               else "no such file")
        raise FluxpilotError(f"--dask {given}: give the scheduler's address (tcp://host:8786) "
                             f"or the path of its scheduler file ({why})")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise FluxpilotError(f"--dask {given}: not a Dask scheduler file ({type(exc).__name__}: "
                             f"{str(exc)[:120]}); is the scheduler still starting?") from None
    address = data.get("address") if isinstance(data, dict) else None
    if not isinstance(address, str) or not _ADDRESS.match(address):
        raise FluxpilotError(f"--dask {given}: a Dask scheduler file holds the scheduler's "
                             f"\"address\" (tcp://host:8786); this one has "
                             f"{str(address)[:80] if address is not None else 'none'}")
    return address
