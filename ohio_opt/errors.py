"""Exception classes of ohio-opt.

Every error the library raises on bad input derives from :class:`OhioError` and also from
the builtin a caller would expect (``ValueError`` or ``TypeError``), so both
``except OhioError`` and ``except ValueError`` catch it. Messages say what was expected,
what came, and what to do.
"""

from __future__ import annotations

__all__ = [
    "OhioError",
    "DeclarationError",
    "InverseError",
    "MethodNotApplicableError",
    "InputError",
    "DatasetError",
    "IdentifiabilityWarning",
    "ConvergenceWarning",
]


class OhioError(Exception):
    """Base class of every error raised by ohio-opt."""


class DeclarationError(OhioError, ValueError):
    """A symbolic declaration (dynamics, policy) is malformed."""


class InverseError(OhioError, ValueError):
    """An inverse cannot be derived with the requested settings."""


class MethodNotApplicableError(InverseError):
    """A forced inverse method does not apply to the declared controller."""


class InputError(OhioError, ValueError):
    """Arrays given to a solve or a dataset have the wrong shape, type or values."""


class DatasetError(OhioError, ValueError):
    """A dataset is inconsistent, or a dataset file is corrupt or of the wrong kind."""


class IdentifiabilityWarning(UserWarning):
    """The data do not determine every component of the recovered goals.

    Emitted by ``solve`` (once per kind and call) when, at converged goals, the Jacobian of
    the target with respect to the goal has rank below the goal's width
    (``InverseResult.rank``), a goal is set-valued (``InverseResult.goal_range``), or starts
    reached different goals of equal fit (``InverseResult.non_unique``): the goals reproduce
    the observations, but other goals would reproduce them equally well. A prior on the
    goal chooses among them.
    """


class ConvergenceWarning(IdentifiabilityWarning):
    """The inverse found no goal that explains some transitions (``InverseResult.converged``).

    Emitted once per ``solve`` (and once per ``relabel``) when transitions did not converge:
    their goals neither reproduce the observation nor solve the least-squares fit, so they
    say nothing about what the data determine. A subclass of ``IdentifiabilityWarning``,
    so a filter on that one covers both.
    """
