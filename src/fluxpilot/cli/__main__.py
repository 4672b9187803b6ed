"""``python -m fluxpilot.cli``: the command line."""

import sys

from fluxpilot.cli import console

sys.exit(console())
