"""The command line's user error, which ``vrirl.cli.common.run_command`` prints as one
line, ``vrirl <cmd>: error: <message>``, with exit status 2."""

from __future__ import annotations

__all__ = ["CliError"]


class CliError(Exception):
    """A user error: printed as one line ``vrirl <cmd>: error: <message>``, exit status 2."""
