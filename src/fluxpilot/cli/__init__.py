"""The ``fluxpilot`` command line: flags in, one-line errors out (exit status 2), no traceback.

Holds :mod:`~fluxpilot.cli.main` (the parser, ``field``, ``scenario``, ``train``, ``policy``,
``evaluate``, ``reproduce``), :mod:`~fluxpilot.cli.survey` (``simulate``, ``infer``, ``plan``,
``next``) and :mod:`~fluxpilot.cli.argtypes` (argparse value types).

May import: every other part of fluxpilot (it is the top of the house), e.g.
:mod:`fluxpilot.experiments`; nothing imports it.
"""

from fluxpilot.cli.main import main

__all__ = ["main"]
