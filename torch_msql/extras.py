"""The optional extras' imports: a missing one is one clear line naming what to install."""

from __future__ import annotations

from .errors import MsqlInputError

__all__ = ["import_control", "INSTALL_HINT"]

INSTALL_HINT = 'python-control is not installed; install the extra: pip install -e ".[control]"'


def import_control():
    """The ``control`` module, or one :class:`MsqlInputError` line that says what to install."""
    try:
        import control
    except ImportError:
        raise MsqlInputError(INSTALL_HINT) from None
    return control
