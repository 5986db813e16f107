"""The project's error hierarchy.

Every error says what was wrong and how to fix it. Non-convergence of a solver is *not* an
error (it is a result with ``success=False``); these are for bad input and broken environments.
"""

from __future__ import annotations


class GaitprefError(Exception):
    """Base class of every error gaitpref raises on purpose."""


class InputError(GaitprefError, ValueError):
    """Bad input: the message names the field and the fix.

    Args:
        field: dotted name of the offending field (e.g. ``action.step_length_m``).
        problem: what is wrong with it.
        fix: what to do instead.
    """

    def __init__(self, field: str, problem: str, fix: str) -> None:
        self.field = field
        self.problem = problem
        self.fix = fix
        super().__init__(f"{field}: {problem}. Fix: {fix}")


class ModelMismatchError(GaitprefError):
    """A gait or posterior belongs to a different robot model (model id) than the consumer's."""


class ServiceUnavailableError(GaitprefError):
    """A required service (Redis, a zenoh router, a worker pool) could not be reached in time."""


class WorkFailedError(GaitprefError):
    """A command did its work and the work did not succeed (a solve that did not converge, a
    trial that did not complete); the command line exits ``FAILED`` (:mod:`shared.cli`)."""


class BatchTimeoutError(GaitprefError, TimeoutError):
    """A batch of solves did not finish within its timeout."""
