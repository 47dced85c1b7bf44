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


class WorkerError(SPGymError, RuntimeError):
    """A worker process of a vector env with ``workers > 1`` failed or died (the workers are
    then stopped: build a new vector env), or did not answer (:class:`WorkerTimeoutError`)."""


class WorkerTimeoutError(WorkerError):
    """A vector env's worker process did not answer within its timeout (``worker_timeout``,
    ``SP_GYM_WORKER_TIMEOUT``); the env needs ``reset()``, which waits for the worker again."""


class ResetNeededError(SPGymError, RuntimeError):
    """``step`` was called on an env whose state is undefined (its last step was interrupted,
    e.g. by ``KeyboardInterrupt`` or a worker timeout) before ``reset``."""


class NotCopyableError(SPGymError, TypeError):
    """An object that owns processes or shared memory (a vector env with ``workers > 1``) was
    copied or pickled; build a new one with the same arguments instead."""
