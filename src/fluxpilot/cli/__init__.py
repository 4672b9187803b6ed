"""TODO"""

from fluxpilot.cli.main import main

__all__ = ["main"]
