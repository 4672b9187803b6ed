"""Observation encoders: what a neural policy sees of a flight, as one float32 row.

Design note. An encoder turns the :class:`~fluxpilot.env.dynamics.Observation` of a batch into
an array of shape (flights, features): a flat part (position, time, weather, the flux belief's
moments) followed by zero or more maps of the grid (the location posterior, the expected
concentration), each flattened row-major, so that the learners store one array per step and
the network splits it again (:attr:`Encoder.vector_size`, :attr:`Encoder.map_shape`). An
encoder is named by its parts joined with ``+``, e.g. ``cell+time+flux`` (the paper world's
default) or ``cell+time+weather+flux+map`` (the survey's); :data:`PARTS` lists them and
:data:`ENCODERS` names a few combinations. Nothing here needs PyTorch.

Every value is scaled to about [-1, 1]: positions and times one-hot or in [-1, 1]; the wind
direction as its sine and cosine; ln(flux) moments relative to the prior's (``(m - mu0) / s0``,
``s / s0``); maps of probabilities as they are, and of concentrations in units of the noise sd.

A map may be re-centred on the drone (``map-centred``): the square (2 R + 1, 2 R + 1) window
of offsets from the drone's cell, R = max(nx, ny) - 1 (the whole grid from any cell), with
zeros outside the grid, so that "the source is two cells upwind of me" is the same input
wherever the drone is.

A network must never see a non-finite value: where the belief is not finite (a posterior the
inference could not resolve, e.g. a candidate whose footprint underflowed) the value reads 0,
and every value is clipped to [-1000, 1000]; :meth:`Encoder.encode` says which flights had one.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from fluxpilot.config.distributions import Distribution
from fluxpilot.config.scenario import Scenario
from fluxpilot.env.dynamics import Observation
from fluxpilot.errors import FluxpilotError

__all__ = ["ENCODERS", "PARTS", "Encoder", "EncoderPart", "TorchMissing", "get_encoder",
           "require_torch"]


class TorchMissing(FluxpilotError):
    """The neural agents need PyTorch, which is not installed."""


def require_torch(what: str = "the neural agents (ppo, dqn)"):
    """Import and return :mod:`torch`, or raise :class:`TorchMissing` saying how to install it.

    PyTorch is an optional dependency (the ``deep`` extra); only the neural agents import it,
    and only when they are used.
    """
    try:
        import torch
    except ImportError:
        raise TorchMissing(f"{what} need PyTorch, which is not installed: pip install "
                           "'fluxpilot[deep]' (or pip install torch; on Linux `pip install "
                           "torch --index-url https://download.pytorch.org/whl/cpu` takes the "
                           "small CPU build)") from None
    return torch


@dataclass(frozen=True)
class EncoderPart:
    """One part of an encoding: its width (a flat part) or its map shape, and how to fill it.

    ``fill(observation, out)`` writes (flights, width) float32 values into ``out``.
    """

    name: str
    description: str
    width: int
    fill: Callable[[Observation, np.ndarray], None]
    map_shape: tuple[int, int] | None = None


def _one_hot(values: np.ndarray, n: int, out: np.ndarray) -> None:
    out[:] = 0.0
    out[np.arange(values.shape[0]), np.clip(values, 0, n - 1)] = 1.0


def _scaled(values: np.ndarray, n: int) -> np.ndarray:
    return 2.0 * values / max(n - 1, 1) - 1.0


def _steady_weather(scenario: Scenario) -> tuple[float, float, int]:
    w = scenario.weather
    if isinstance(w.wind_speed_m_s, Distribution) or isinstance(w.wind_direction_deg,
                                                                 Distribution) \
            or isinstance(w.stability, Distribution):
        raise ValueError("the scenario's weather varies, but the observation carries none")
    return float(w.wind_speed_m_s), float(w.wind_direction_deg), int(w.stability)


def _parts(scenario: Scenario) -> dict[str, EncoderPart]:
    """The parts of an encoding for one scenario (their widths depend on its grid)."""
    g = scenario.grid
    nx, ny, T = g.nx, g.ny, scenario.flight.observations
    mu0, s0 = scenario.prior.log_mean, scenario.prior.log_sd
    cand = np.array(scenario.candidate_cells, dtype=np.int64).reshape(-1, 2)
    sd = scenario.sensor.observation_sd_ppm
    steady = None if scenario.weather.varies else _steady_weather(scenario)
    from fluxpilot.agents.baselines import grid_survey_reach
    from fluxpilot.agents.infotaxis import reach_offsets

    reach = grid_survey_reach(scenario)
    hops = reach_offsets(reach)
    moves = reach_offsets(1)                   # the five one-cell moves, in action order

    def cell(o, out):
        _one_hot(o.x, nx, out[:, :nx])
        _one_hot(o.y, ny, out[:, nx:])

    def cell_scaled(o, out):
        out[:, 0] = _scaled(o.x, nx)
        out[:, 1] = _scaled(o.y, ny)

    def time(o, out):
        _one_hot(o.t, T, out)

    def time_scaled(o, out):
        out[:, 0] = _scaled(o.t, T)

    def weather(o, out):
        if o.weather is None:
            speed, direction, cls = (np.full(o.size, v) for v in steady)
        else:
            w = o.weather
            speed, direction, cls = w.wind_speed_m_s, w.wind_direction_deg, w.stability
        rad = np.deg2rad(direction)
        out[:, 0] = np.sin(rad)
        out[:, 1] = np.cos(rad)
        out[:, 2] = np.asarray(speed) / 10.0
        _one_hot(np.asarray(cls, dtype=np.int64) - 1, 6, out[:, 3:9])

    def flux(o, out):
        out[:, 0] = (o.mean - mu0) / s0
        out[:, 1] = o.sd / s0

    def location(o):
        """Each flight's location posterior on the grid, (flights, nx, ny)."""
        m = np.zeros((o.size, nx, ny), dtype=np.float32)
        if o.posterior is None:               # a known source: all of it at its cell
            m[:, cand[0, 0], cand[0, 1]] = 1.0
        else:
            m[:, cand[:, 0], cand[:, 1]] = o.posterior.p
        return m

    def concentration(o):
        """Expected concentration above background at every cell, in noise sd."""
        from fluxpilot.agents.infotaxis import expected_concentration

        if o.posterior is None:
            raise ValueError("the concentration map needs a posterior over candidate cells")
        return expected_concentration(o) / sd

    def infogain(o, out):
        """Expected information (nats) of each move's next observation, as infotaxis has it."""
        from fluxpilot.agents.infotaxis import expected_information_gain

        if o.posterior is None:
            raise ValueError("the information gain needs a posterior over candidate cells")
        g = expected_information_gain(o, sd * sd)
        out[:] = np.where(np.isfinite(g), g, 0.0)        # unavailable moves: masked anyway

    def infogain_hops(o, out):
        """Expected information of an observation at every cell a hop reaches."""
        from fluxpilot.agents.infotaxis import expected_information_hops

        if o.posterior is None:
            raise ValueError("the information gain needs a posterior over candidate cells")
        g = expected_information_hops(o, sd * sd, hops)
        out[:] = np.where(np.isfinite(g), g, 0.0)        # cells off the grid: masked anyway

    def infogain_path(o, out):
        """The most expected information along a path of two moves from each move."""
        from fluxpilot.agents.infotaxis import expected_information_paths, hop_mask

        if o.posterior is None:
            raise ValueError("the information gain needs a posterior over candidate cells")
        on_grid = hop_mask(o.x, o.y, moves, nx, ny)         # the five moves' mask
        g = expected_information_paths(o, sd * sd, 2, on_grid)
        out[:] = np.where(np.isfinite(g), g, 0.0)        # unavailable moves: masked anyway

    def flat_map(make):
        def fill(o, out):
            out[:] = make(o).reshape(o.size, -1)
        return fill

    def centred(m, o, r):
        """The (2r + 1, 2r + 1) window of map ``m`` around each flight's cell, 0 off the grid."""
        n = o.size
        pad = np.zeros((n, nx + 2 * r, ny + 2 * r), dtype=np.float32)
        pad[:, r:r + nx, r:r + ny] = m
        a = o.x[:, None] + np.arange(2 * r + 1)[None, :]                 # (flights, 2r+1)
        b = o.y[:, None] + np.arange(2 * r + 1)[None, :]
        return pad[np.arange(n)[:, None, None], a[:, :, None], b[:, None, :]]

    def centred_map(make, r=None):
        def fill(o, out):
            # window index (a, b) holds the cell (x - r + a, y - r + b)
            out[:] = centred(make(o), o, r or max(nx, ny) - 1).reshape(o.size, -1)
        return fill

    R = max(nx, ny) - 1                        # the centred window's radius: the whole grid
    full, win = (nx, ny), (2 * R + 1, 2 * R + 1)
    local = 2                                  # the local window's radius (5 x 5 cells)
    parts = [
        EncoderPart("cell", "the drone's cell, one-hot in x and in y", nx + ny, cell),
        EncoderPart("cell-scaled", "the drone's cell, x and y scaled to [-1, 1]", 2,
                    cell_scaled),
        EncoderPart("time", "observations taken so far, one-hot", T, time),
        EncoderPart("time-scaled", "observations taken so far, scaled to [-1, 1]", 1,
                    time_scaled),
        EncoderPart("weather", "the flight's wind (sine, cosine of the direction it blows "
                    "from; speed / 10 m/s) and stability class (one-hot A-F)", 9, weather),
        EncoderPart("flux", "mean and sd of ln(flux) of the belief (the ensemble's fit, or the "
                    "flux marginal of the exact posterior), relative to the prior's", 2, flux),
        EncoderPart("map", "the location posterior on the grid", nx * ny,
                    flat_map(location), full),
        EncoderPart("map-centred", "the location posterior re-centred on the drone",
                    win[0] * win[1], centred_map(location), win),
        EncoderPart("concentration", "the expected concentration above background at every "
                    "cell under the flight's posterior and weather, in noise sd", nx * ny,
                    flat_map(concentration), full),
        EncoderPart("concentration-centred", "the expected concentration, re-centred on the "
                    "drone", win[0] * win[1], centred_map(concentration), win),
        EncoderPart("concentration-local", "the expected concentration in the 5 x 5 cells "
                    "around the drone", (2 * local + 1) ** 2,
                    centred_map(concentration, local)),
        EncoderPart("infogain", "the expected information (nats) about (location, flux) of "
                    "each move's next observation (infotaxis's criterion; 0 for moves off the "
                    "grid)", 5, infogain),
        EncoderPart("infogain-path", "the most expected information of the observations "
                    "along a path of two moves starting with each move (infotaxis-path's "
                    "criterion; 0 for moves off the grid)", 5, infogain_path),
        EncoderPart("infogain-hops", "the expected information of an observation at every "
                    f"cell within the grid survey's hop ({reach} cells; infotaxis-hop's "
                    "criterion, the actions of a PPO with that reach; 0 off the grid)",
                    len(hops), infogain_hops),
    ]
    return {p.name: p for p in parts}


PARTS = tuple(_parts(Scenario()).keys())
"""Names of the parts an encoder may join with ``+``."""

ENCODERS = {
    "paper": "cell+time+flux",
    "paper-scaled": "cell-scaled+time-scaled+flux",
    "survey": "cell+time+weather+flux+map",
    "survey-centred": "cell+time+weather+flux+map-centred",
    "survey-plume": "cell+time+weather+flux+map+concentration",
    "survey-info": "cell+time+weather+flux+infogain+concentration-local+map",
    "survey-hops": "cell+time+weather+flux+infogain-hops+concentration-local+map",
    "survey-path": "cell+time+weather+flux+infogain-path+concentration-local+map",
}
"""Named encoders (each a ``+``-joined list of :data:`PARTS`)."""


class Encoder:
    """Encode observations of one scenario as float32 rows (module notes).

    Parameters
    ----------
    name : str
        A key of :data:`ENCODERS` or parts joined with ``+`` (:data:`PARTS`).
    scenario : Scenario

    Attributes
    ----------
    spec : str
        The parts, ``+``-joined (a named encoder resolved).
    size : int
        Features per flight: ``vector_size + channels * prod(map_shape)``.
    vector_size : int
        Width of the flat part (first in a row).
    map_shape : tuple of int or None
        Shape of the maps that follow it, each flattened row-major; ``None`` without maps.
    channels : int
        Number of maps.

    Examples
    --------
    >>> from fluxpilot.config import PAPER
    >>> enc = Encoder("paper", PAPER)
    >>> enc.spec, enc.size, enc.map_shape
    ('cell+time+flux', 38, None)
    """

    def __init__(self, name: str, scenario: Scenario):
        spec = ENCODERS.get(name, name)
        names = [p.strip() for p in str(spec).split("+")]
        available = _parts(scenario)
        unknown = [p for p in names if p not in available]
        if unknown or not names or len(set(names)) != len(names):
            raise FluxpilotError(
                f"encoder {name!r}: " + (f"unknown part {unknown[0]!r}" if unknown else
                                         "each part once, at least one") +
                "; name one of " + ", ".join(ENCODERS) + " or join parts with '+' from: "
                + ", ".join(available))
        parts = [available[p] for p in names]
        flat = [p for p in parts if p.map_shape is None]
        maps = [p for p in parts if p.map_shape is not None]
        if len({p.map_shape for p in maps}) > 1:
            raise FluxpilotError(f"encoder {name!r}: its maps must share one shape (all "
                                 "centred on the drone, or none)")
        if scenario.source.known and any(p.name.startswith(("concentration", "infogain"))
                                         for p in parts):
            raise FluxpilotError(f"encoder {name!r}: the concentration map needs a source at "
                                 "an unknown cell (a posterior over candidates)")
        self.name = name
        self.spec = "+".join(p.name for p in flat + maps)
        self.parts = flat + maps                       # flat first, then the maps
        self.vector_size = sum(p.width for p in flat)
        self.map_shape = maps[0].map_shape if maps else None
        self.channels = len(maps)
        self.size = sum(p.width for p in self.parts)
        self._nx, self._ny = scenario.grid.nx, scenario.grid.ny
        self.world = (scenario.grid.nx, scenario.grid.ny, scenario.flight.observations)
        """(nx, ny, observations) of the scenario it encodes: a one-hot cell or step clips
        outside them (a network flies the world it was trained in)."""

    def __call__(self, observation: Observation) -> np.ndarray:
        """The rows of a batch, shape (flights, size) float32 (module notes)."""
        return self.encode(observation)[0]

    def encode(self, observation: Observation) -> tuple[np.ndarray, np.ndarray]:
        """The rows of a batch (flights, size) float32, and which flights had a non-finite
        value before it was replaced (flights,) bool (module notes)."""
        out = np.empty((observation.size, self.size), dtype=np.float32)
        i = 0
        with np.errstate(over="ignore", invalid="ignore"):
            for p in self.parts:
                p.fill(observation, out[:, i:i + p.width])
                i += p.width
        bad = ~np.isfinite(out).all(axis=1)
        if bad.any():
            np.nan_to_num(out, copy=False, nan=0.0, posinf=0.0, neginf=0.0)
        np.clip(out, -1000.0, 1000.0, out=out)
        return out, bad

    def describe(self) -> list[str]:
        """One line per part: its name, width and meaning."""
        return [f"{p.name} ({p.width}): {p.description}" for p in self.parts]


def get_encoder(name: str, scenario: Scenario) -> Encoder:
    """The encoder ``name`` (:data:`ENCODERS` or ``+``-joined :data:`PARTS`) for a scenario."""
    return Encoder(name, scenario)
