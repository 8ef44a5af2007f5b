"""Exceptions raised by torch_msql.

They subclass the builtins so that callers can catch them naturally (``except ValueError``).
The CLI turns every :class:`MsqlInputError` into one line and exit status 2.
"""

__all__ = ["MsqlInputError", "ConfigError", "PlantError", "RiccatiError", "NumericalError"]


class MsqlInputError(ValueError):
    """Base class of every error caused by what the user handed in (config, plant, data)."""


class ConfigError(MsqlInputError):
    """A config key is unknown, has the wrong type or shape, or an out-of-range value."""


class PlantError(MsqlInputError):
    """The plant or exosystem violates an assumption of the method (observability, stability)."""


class RiccatiError(MsqlInputError):
    """The discounted augmented ARE has no stabilizing solution for this plant and cost."""


class NumericalError(ArithmeticError):
    """A computation produced NaN or Inf, or lost rank where it must not."""
