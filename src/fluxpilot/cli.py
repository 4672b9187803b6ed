"""Command line: ``fluxpilot <command> ...``.

Bad input (a file, a flag, a value) ends with a one-line message on stderr and exit status 2,
never a traceback; outputs are written atomically and never overwritten without ``--force``.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Callable

import numpy as np

from fluxpilot.errors import FluxpilotError

__all__ = ["main"]

COMMANDS: dict[str, Callable[[argparse.Namespace], int]] = {}


def command(name: str):
    def deco(fn):
        COMMANDS[name] = fn
        return fn
    return deco


class _Parser(argparse.ArgumentParser):
    """argparse with exit status 2 and a one-line error (argparse's own behaviour, kept)."""


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}") from None
    if not (np.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}")
    return v


def _positive_int(text: str) -> int:
    try:
        v = int(text.replace("_", ""))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}")
    return v


def _seed(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {text!r}") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {text!r}")
    return v


def _add_scenario(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", metavar="FILE.toml", default=None,
                   help="scenario file overriding the built-in paper scenario (default: paper)")


def _format_table(field: np.ndarray, scenario) -> str:
    """Field as text: rows are y (north at the top), columns x, values in ppm."""
    nx, ny = field.shape
    width = max(7, len(f"{field.max():.1f}") + 1)
    head = "y\\x " + "".join(f"{i:>{width}d}" for i in range(nx))
    lines = [head]
    for j in range(ny - 1, -1, -1):
        lines.append(f"{j:>3d} " + "".join(f"{field[i, j]:>{width}.1f}" for i in range(nx)))
    return "\n".join(lines)


@command("field")
def cmd_field(args) -> int:
    from fluxpilot import plume
    from fluxpilot.scenario import load_scenario

    scenario = load_scenario(args.scenario)
    flux = scenario.evaluation.flux if args.flux is None else args.flux
    field = plume.concentration_field(scenario, flux)
    if args.plot:
        from fluxpilot.figures import field_figure, save_figure
        save_figure(field_figure(scenario, flux), args.plot, force=args.force)
    if args.json:
        print(json.dumps({"flux": flux, "field_ppm": field.tolist()}))
    else:
        i, j = np.unravel_index(field.argmax(), field.shape)
        g = scenario.grid
        print(f"scenario {scenario.name}: noise-free {scenario.gas.name} concentration [ppm] at "
              f"z = {g.altitude_m:g} m for a source flux of {flux:g} mg m^-2 s^-1")
        print(f"cells of {g.cell_size_m:g} m; cell (x, y) is centred at ((x+0.5), (y+0.5)) x "
              f"{g.cell_size_m:g} m; source in cell {scenario.source_cell}")
        print(_format_table(field, scenario))
        print(f"peak {field[i, j]:.1f} ppm in cell ({i}, {j}); background "
              f"{scenario.weather.background_ppm:g} ppm; observation noise sd "
              f"{scenario.sensor.observation_sd_ppm:.2f} ppm")
        if args.plot:
            print(f"wrote {args.plot}")
    return 0


@command("scenario")
def cmd_scenario(args) -> int:
    from fluxpilot.scenario import load_scenario, scenario_to_toml

    print(scenario_to_toml(load_scenario(args.scenario)), end="")
    return 0


def build_parser() -> argparse.ArgumentParser:
    from fluxpilot import __version__

    parser = _Parser(prog="fluxpilot", description="Drone-based greenhouse-gas flux inference "
                     "and flight planning (van Hove et al. 2023).")
    parser.add_argument("--version", action="version", version=f"fluxpilot {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    p = sub.add_parser("field", help="print or plot a scenario's noise-free concentration field")
    _add_scenario(p)
    p.add_argument("--flux", type=_positive_float, default=None,
                   help="source flux in mg m^-2 s^-1 (default: the scenario's evaluation flux, 250)")
    p.add_argument("--json", action="store_true",
                   help='print {"flux": F, "field_ppm": [[...]]} indexed [x][y]')
    p.add_argument("--plot", metavar="FILE.png", help="draw a heatmap to this PNG")
    p.add_argument("--force", action="store_true", help="overwrite an existing output file")

    p = sub.add_parser("scenario", help="print the fully resolved scenario as TOML")
    _add_scenario(p)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``fluxpilot`` console script; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return COMMANDS[args.command](args)
    except FluxpilotError as exc:
        print(f"fluxpilot {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"fluxpilot {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # e.g. piped into `head`
        return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
