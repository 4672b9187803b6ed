"""``python -m fluxpilot``: the command line."""

import sys

from fluxpilot.cli import console

sys.exit(console())
