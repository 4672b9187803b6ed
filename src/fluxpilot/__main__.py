"""``python -m fluxpilot``: the command line."""

import sys

from fluxpilot.cli import main

sys.exit(main())
