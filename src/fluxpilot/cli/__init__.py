"""The ``fluxpilot`` command line: flags in, one-line errors out (exit status 2), no traceback.

Holds :mod:`~fluxpilot.cli.main` (the parser, ``field``, ``scenario``, ``train``, ``policy``,
``evaluate``, ``reproduce``), :mod:`~fluxpilot.cli.survey` (``simulate``, ``infer``, ``plan``,
``next``), :mod:`~fluxpilot.cli.sweep` (``sweep``), :mod:`~fluxpilot.cli.neural` (``train --agent
ppo|dqn``, ``reproduce --study survey``) and :mod:`~fluxpilot.cli.argtypes` (argparse value
types).

May import: every other part of fluxpilot (it is the top of the house), e.g.
:mod:`fluxpilot.experiments`; nothing imports it.
"""

import _signal  # the C module: importing it runs no Python code (``signal`` imports enum)
import sys

__all__ = ["console", "main"]

# The command line's modules load with SIGINT and SIGTERM deferred (an interrupt that lands
# inside the import of a compiled module would make it fail with a traceback); this comes
# first, before any other import, so that only the interpreter's own start-up is unguarded.
_pending: list[int] = []
_previous = {}
for _s, _default in ((_signal.SIGINT, _signal.default_int_handler),
                     (_signal.SIGTERM, _signal.SIG_DFL)):
    try:
        if _signal.getsignal(_s) is _default:
            _previous[_s] = _signal.signal(_s, lambda signum, frame: _pending.append(signum))
    except ValueError:  # not the main thread: nothing to guard
        break
try:
    from fluxpilot.cli.main import console, main
finally:
    for _s, _old in _previous.items():
        _signal.signal(_s, _old)
if _pending:
    _name = {_signal.SIGINT: "SIGINT", _signal.SIGTERM: "SIGTERM"}[_pending[0]]
    sys.stderr.write(f"fluxpilot: stopped by {_name} while starting\n")
    raise SystemExit(128 + _pending[0])
