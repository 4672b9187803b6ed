"""Memory budgets: refuse, before any work, what this machine cannot hold.

A count from the command line or a scenario (``--episodes 10**12``, ``--flights 10**19``, a
1000 x 1000 grid with 10,000 observations per flight) can ask for more memory than any
machine has. numpy would then fail deep inside the work with a ``MemoryError`` (or the
kernel would kill the process), after minutes of it and with files half made. The
estimates here are upper bounds of the large arrays each piece of work holds at once; a
command compares them with the memory available now and refuses with the size it would
need.

==================  =================================================================
work                what grows
==================  =================================================================
training            learning curve and its checkpoint copy (8 + 8 bytes per episode);
                    Q-table and its copies (4 x nx ny T 5 x 8 bytes); one batch's
                    ensembles (batch x members x 8 bytes, a few arrays)
evaluation          per flight: scores and fits (10 x 8 bytes, twice while the batches are
                    joined); one batch's ensembles and cells, and in a survey world its
                    flights' plume kernels and location beliefs; a planner's (cell, time)
                    tables
survey world        per flight of a batch: its plume offset kernel ((2 nx - 1)(2 ny - 1) x 8
                    bytes, twice) and, for a source at an unknown cell, 24 x 8 bytes per
                    candidate (its sums and posterior: 22 measured at a step's peak); and
                    per thread of the flux scoring (:mod:`fluxpilot.inference.marginal`)
                    at most one table per candidate (3 x 259 x 8 bytes)
a survey log        per reading: its footprint at every (stability class, candidate) (8
                    bytes each, three times: the footprints, their sums, a temporary)
a simulated log     per reading: position, time and value (5 x 8 bytes) and ~60 bytes of
                    CSV text
==================  =================================================================
"""

from __future__ import annotations

import os

from fluxpilot.config.scenario import Scenario
from fluxpilot.errors import FluxpilotError

__all__ = ["MemoryBudgetError", "available_bytes", "ensemble_members", "evaluation_batch",
           "evaluation_bytes", "format_bytes", "location_log_bytes", "log_bytes",
           "require_memory", "require_policy_memory", "scoring_bytes", "survey_flight_bytes",
           "table_bytes",
           "training_bytes"]

_ENSEMBLE_ARRAYS = 8
"""(flights, members) float64 arrays alive at once in a step of the dynamics (an upper bound)."""
_EVALUATION_ENSEMBLE_VALUES = 2**22
"""flights x members of one evaluation batch at most (32 MiB per array)."""
_EVALUATION_SURVEY_BYTES = 2**28
"""The survey world's per-flight arrays of one evaluation batch at most (256 MiB)."""


class MemoryBudgetError(FluxpilotError, MemoryError):
    """The work would need more memory than is available."""


def available_bytes() -> int:
    """Memory available to this process now (bytes): Linux's MemAvailable, else the
    physical memory."""
    try:
        with open("/proc/meminfo", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):  # pragma: no cover - no sysconf
        return 2**34


def format_bytes(n: float) -> str:
    """Bytes in binary units.

    Examples
    --------
    >>> format_bytes(1536), format_bytes(8e12), format_bytes(3.2e20)
    ('1.5 KiB', '7.3 TiB', '277.6 EiB')
    """
    n = float(n)
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB"):
        if n < 1024:
            return f"{n:,.0f} {unit}" if unit == "B" else f"{n:,.1f} {unit}"
        n /= 1024
    return f"{n:,.1f} EiB" if n < 1e6 else f"{n:.2e} EiB"


def require_memory(needed: int, what: str) -> None:
    """Refuse ``what`` when it needs more than the available memory.

    Raises
    ------
    MemoryBudgetError
        With the size it would need and the size available.
    """
    have = available_bytes()
    if needed > have:
        raise MemoryBudgetError(f"{what} would need about {format_bytes(needed)} of memory; "
                                f"{format_bytes(have)} is available")


def require_policy_memory(name: str, scenario: Scenario) -> None:
    """Refuse (:class:`MemoryBudgetError`) the registered policy ``name`` where it holds
    tables (a planner's values, ``holds_table``) and two of them would not fit in memory:
    ``evaluate`` and a sweep's points are refused before any work, not failed by numpy."""
    from fluxpilot.agents import POLICIES

    entry = POLICIES.get(name)
    if entry is not None and entry.holds_table:
        g = scenario.grid
        require_memory(2 * table_bytes(scenario), f"policy {name} on a {g.nx} x {g.ny} grid "
                       f"with {scenario.flight.observations} observations per flight")


def table_bytes(scenario: Scenario) -> int:
    """One (nx, ny, observations, 5) float64 table: a Q-table or a planner's values."""
    g = scenario.grid
    return int(g.nx) * int(g.ny) * int(scenario.flight.observations) * 5 * 8


def survey_flight_bytes(scenario: Scenario) -> int:
    """Bytes per flight that a survey world (weather that varies, or a source at an unknown
    cell) holds beside the ensemble (module notes); 0 in the paper's world, whose one
    footprint every flight shares."""
    if scenario.paper_world:
        return 0
    g = scenario.grid
    kernel = (2 * int(g.nx) - 1) * (2 * int(g.ny) - 1) * 8
    candidates = 1 if scenario.source.known else len(scenario.candidate_cells)
    return 2 * kernel + 24 * 8 * candidates


def scoring_bytes(scenario: Scenario) -> int:
    """Upper bound of the scratch the flux marginal's scoring holds for a source at an
    unknown cell: one table per candidate in each of numba's threads (a flight each), 0
    for a known source (module notes)."""
    if scenario.source.known:
        return 0
    import numba

    from fluxpilot.inference.marginal import TABLE_BYTES
    return int(numba.get_num_threads()) * TABLE_BYTES * len(scenario.candidate_cells)


def training_bytes(scenario: Scenario, episodes: int, batch: int) -> int:
    """Upper bound of the memory a Q-learning training holds (module notes)."""
    flights = min(int(batch), int(episodes))
    ensembles = flights * (ensemble_members(scenario) * 8 * _ENSEMBLE_ARRAYS
                           + survey_flight_bytes(scenario))
    return 16 * int(episodes) + 4 * table_bytes(scenario) + ensembles + scoring_bytes(scenario)


def ensemble_members(scenario: Scenario) -> int:
    """Members of each flight's ES-MDA ensemble: ``assimilation.members`` where the source is
    known, 0 where it is at an unknown cell (the exact posterior, no ensemble)."""
    return int(scenario.assimilation.members) if scenario.source.known else 0


def evaluation_batch(scenario: Scenario) -> int:
    """Flights that step together in an evaluation: 8192, fewer for large ensembles so that
    one batch's (flights, members) arrays stay at 32 MiB each, and for a large survey world
    so that its flights' kernels and beliefs stay at 256 MiB. An unused key
    (``assimilation.members`` over a source at an unknown cell) changes nothing: the batch
    sets the random streams, so the numbers."""
    members = ensemble_members(scenario)
    n = min(8192, _EVALUATION_ENSEMBLE_VALUES // members) if members else 8192
    per_flight = survey_flight_bytes(scenario)
    if per_flight:
        n = min(n, _EVALUATION_SURVEY_BYTES // per_flight)
    return max(1, n)


def evaluation_bytes(scenario: Scenario, flights: int, *, table_values: int = 0,
                     batch: int | None = None) -> int:
    """Upper bound of the memory an evaluation of ``flights`` flights holds (module notes),
    ``batch`` at a time (default :func:`evaluation_batch`); ``table_values`` counts the
    float64 entries of a table policy (a Q-table's nx ny T 5, ``optimal``'s nx ny T), held
    twice while it is built."""
    n = min(int(flights), evaluation_batch(scenario) if batch is None else int(batch))
    T = int(scenario.flight.observations)
    per_batch = n * (ensemble_members(scenario) * 8 * _ENSEMBLE_ARRAYS + T * 16
                     + survey_flight_bytes(scenario))
    # 10 arrays of 8 bytes per flight (5 metrics, RMSE, 2 log moments, steps, exact CRPS),
    # each held twice while the batches' pieces are concatenated (measured: 125 MiB for
    # 1e6 flights of 2 members, where 32 bytes a flight had said 34)
    return (160 * int(flights) + 8 * T + per_batch + 16 * int(table_values)
            + scoring_bytes(scenario))


def location_log_bytes(scenario: Scenario, readings: int, classes: int) -> int:
    """Upper bound of the memory the location posterior of a survey log of ``readings``
    readings holds under ``classes`` stability classes (module notes)."""
    return 3 * 8 * int(readings) * int(classes) * len(scenario.candidate_cells)


def log_bytes(scenario: Scenario, locations: int) -> int:
    """Upper bound of the memory a simulated flight log of ``locations`` waypoints holds."""
    return int(locations) * int(scenario.sensor.samples_per_observation) * (5 * 8 + 60)
