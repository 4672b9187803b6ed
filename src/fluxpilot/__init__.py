"""fluxpilot: drone-based greenhouse-gas flux inference and flight planning.

The package is layered; each subpackage imports only those below it (its ``__init__`` says
which), so the drawn house has no circle:

==============  ===================================================================
``cli``         the ``fluxpilot`` command line (top)
``experiments`` run folders, closed-loop evaluation, the paper's reproduction, progress
``viz``         figures (PNG, units on every axis)
``survey``      field use: flight logs, inference from a log, flight plans
``agents``      the policy protocol, baselines and planners, Q-learning
``env``         the batched sampling dynamics, rewards, Gymnasium views
``inference``   ES-MDA, the exact posterior, scores
``model``       dispersion, the plume, footprints, the grid and moves, sensing
``config``      the scenario tree, TOML files, validation
``kernels``     compiled random streams and elementary functions
``errors``,     the foundation: domain errors; atomic, never-overwriting file output
``files``
==============  ===================================================================

``import fluxpilot`` loads nothing else: the names below are imported on first use (PEP 562),
so that the command line's first instructions run at once (an interrupt during start-up then
meets its handler, not a traceback). The Gymnasium environments are registered when
:mod:`fluxpilot.env` is imported.
"""

__all__ = ["PAPER", "FluxpilotError", "FluxpilotWarning", "Scenario", "ScenarioError",
           "__version__", "load_scenario"]

import os as _os


def _numba_cache_dir() -> str | None:
    """Where numba must cache the kernels, or None where it can itself: every kernel is
    compiled with ``cache=True``, and numba raises at import when neither the install (a
    read-only image) nor the user's cache folder (a home that cannot be written, as when
    an image is run as another user) takes the cache. Then a folder of the temporary
    directory does, unless ``NUMBA_CACHE_DIR`` says where: this user's own
    ``fluxpilot-numba-UID`` (mode 0700), or where another user holds that name (numba's
    index files are pickles, which must not come from them) a fresh private one, removed
    at exit. A ``NUMBA_CACHE_DIR`` that cannot be written (numba raises at import for it
    too, even where the install could take the cache) is replaced by that folder, with a
    warning (:data:`_cache_note`)."""
    global _cache_note
    asked = _os.environ.get("NUMBA_CACHE_DIR")
    if asked:
        if _writable(asked):
            return None
        _cache_note = (f"NUMBA_CACHE_DIR={asked} cannot be written, which numba needs of its "
                       "kernel cache: fluxpilot caches its kernels in the temporary directory "
                       "instead")
    elif _os.access(_os.path.dirname(__file__), _os.W_OK):
        return None
    else:
        # numba's own user folder; an empty XDG_CACHE_HOME it reads as the relative path
        # "numba", in whatever folder the command runs in
        xdg = _os.environ.get("XDG_CACHE_HOME")
        base = (_os.path.join(_os.path.expanduser("~"), ".cache") if xdg is None else xdg)
        if _os.path.isabs(base) and _writable(_os.path.join(base, "numba")):
            return None
    import atexit
    import shutil
    import stat
    import tempfile

    uid = getattr(_os, "getuid", int)()
    path = _os.path.join(tempfile.gettempdir(), f"fluxpilot-numba-{uid}")
    try:
        _os.makedirs(path, mode=0o700, exist_ok=True)
        st = _os.lstat(path)
        if stat.S_ISDIR(st.st_mode) and st.st_uid == uid and not st.st_mode & 0o077:
            return path
    except OSError:
        pass
    private = tempfile.mkdtemp(prefix="fluxpilot-numba-")
    # nothing of it can serve a later run: a folder left per run would pile up
    atexit.register(shutil.rmtree, private, ignore_errors=True)
    return private


def _writable(path: str) -> bool:
    """Whether the folder ``path`` exists, or can be made, and can be written."""
    try:
        _os.makedirs(path, exist_ok=True)
    except OSError:
        return False
    return _os.access(path, _os.W_OK)


_cache_note: str | None = None
"""Why the kernel cache is not where ``NUMBA_CACHE_DIR`` asked: a warning at import, which
the ``fluxpilot`` command says as its own (``--strict``, ``--json``)."""
_cache = _numba_cache_dir()
if _cache_note is not None:
    import sys as _sys

    # run as the command (the script, or python -m fluxpilot while it is found): the
    # command says it in its own words; from Python, at the importer's line
    if not (_os.path.basename(_sys.argv[0] if _sys.argv else "") == "fluxpilot"
            or _sys.argv[:1] == ["-m"]):
        import warnings as _warnings

        _warnings.warn(_cache_note, RuntimeWarning, stacklevel=2)
if _cache is not None:
    _os.environ["NUMBA_CACHE_DIR"] = _cache    # read when numba is imported
    import sys as _sys

    if "numba" in _sys.modules:                 # imported before fluxpilot: tell it now
        _sys.modules["numba"].config.CACHE_DIR = _cache

_LAZY = {"PAPER": "fluxpilot.config", "Scenario": "fluxpilot.config",
         "load_scenario": "fluxpilot.config", "FluxpilotError": "fluxpilot.errors",
         "ScenarioError": "fluxpilot.errors", "FluxpilotWarning": "fluxpilot.errors"}


def __getattr__(name: str):
    if name == "__version__":
        from importlib.metadata import PackageNotFoundError, version
        try:
            value = version("fluxpilot")
        except PackageNotFoundError:  # pragma: no cover - running from a source tree
            value = "0.0.0+unknown"
    elif name in _LAZY:
        import importlib
        value = getattr(importlib.import_module(_LAZY[name]), name)
    else:
        raise AttributeError(f"module 'fluxpilot' has no attribute {name!r}")
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))
