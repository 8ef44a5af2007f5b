"""What every command line of the package does with an exception: one line and an exit status.

Bad input (:class:`MsqlInputError`) is exit status 2 with ``error: <message>``; anything else is
an internal error, exit status 1, with the traceback only under ``--debug``.
"""

from __future__ import annotations

import sys
import traceback

from ..errors import MsqlInputError

__all__ = ["one_line", "exit_status"]


def one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split("\n"))


def exit_status(exc: Exception, debug: bool) -> int:
    """Print ``exc`` the way the CLIs do and return the exit status for it."""
    if isinstance(exc, MsqlInputError):
        print(f"error: {one_line(exc)}", file=sys.stderr)
        return 2
    if debug:
        traceback.print_exc()
    else:
        print(f"internal error: {type(exc).__name__}: {one_line(exc)} (run with --debug for the "
              "traceback)", file=sys.stderr)
    return 1
