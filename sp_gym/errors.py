"""The exception hierarchy of sp_gym.

Every error the library raises on bad input derives from :class:`SPGymError` *and* from the
built-in exception a caller would expect (``ValueError`` for bad values, ``TypeError`` for bad
types or unknown keywords), so ``except ValueError`` keeps working.
"""

from __future__ import annotations


class SPGymError(Exception):
    """Base class of every exception raised by sp_gym."""


class InvalidParameterError(SPGymError, ValueError):
    """A parameter value is outside its allowed range (e.g. ``eps < 0``, ``dt <= 0``)."""


class InvalidActionError(SPGymError, ValueError):
    """An action has the wrong shape or is not finite."""


class UnknownArgumentError(SPGymError, TypeError):
    """A keyword argument is not accepted (a typo would otherwise be silently swallowed)."""


class SolverError(SPGymError, RuntimeError):
    """A QP solver could not be set up (failures *during* a solve are reported, never raised)."""
