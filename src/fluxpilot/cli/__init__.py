"""The ``fluxpilot`` command line: flags in, one-line errors out (exit status 2), no traceback.

Holds :mod:`~fluxpilot.cli.main` (the parser, ``field``, ``scenario``, ``train``, ``policy``,
``evaluate``, ``reproduce``), :mod:`~fluxpilot.cli.survey` (``simulate``, ``infer``, ``plan``,
``next``) and :mod:`~fluxpilot.cli.argtypes` (argparse value types).

May import: every other part of fluxpilot (it is the top of the house), e.g.
:mod:`fluxpilot.experiments`; nothing imports it.
"""

import sys

__all__ = ["main"]

try:  # the command line's modules load here: Ctrl-C meanwhile ends with one line, no traceback
    from fluxpilot.cli.main import main
except KeyboardInterrupt:
    sys.stderr.write("fluxpilot: interrupted while starting\n")
    raise SystemExit(130) from None
