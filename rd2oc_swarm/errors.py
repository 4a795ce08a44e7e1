"""Domain exceptions of rd2oc-swarm.

Every error caused by bad input subclasses :class:`ValueError` (or
:class:`TypeError`), so callers that only know the standard library can still
catch it; the message names the argument and says what was expected and what
was found.
"""

from __future__ import annotations


class Rd2ocError(Exception):
    """Base class of every exception raised on purpose by rd2oc-swarm."""


class ShapeError(Rd2ocError, ValueError):
    """An array argument has the wrong shape."""


class NonFiniteError(Rd2ocError, ValueError):
    """An array argument holds NaN or infinity."""


class ManifoldError(Rd2ocError, ValueError):
    """Bad geometric input: a manifold's parameters, points or vectors."""


class PointNotOnManifoldError(ManifoldError):
    """A point lies off the manifold by more than the tolerance."""


class NotTangentError(ManifoldError):
    """A vector is not tangent to the manifold at its base point."""


class LogUnavailableError(ManifoldError):
    """``log`` was asked for a point it cannot solve exactly.

    Raised instead of returning a vector that might not be the minimizing
    geodesic's initial velocity: beyond the manifold's ``log_radius``, at a
    cut point, or where Newton shooting did not converge.
    """


class ConvergenceError(Rd2ocError, RuntimeError):
    """An iterative method did not reach its tolerance."""


class ConfigError(Rd2ocError, ValueError):
    """A scenario, configuration file or command-line value is invalid."""


class TargetFileError(Rd2ocError, ValueError):
    """A target-sample file could not be read or holds invalid samples."""


class LedgerError(Rd2ocError, ValueError):
    """A ledger delta breaks the rules of :class:`~rd2oc_swarm.coverage.delta.Delta`."""


class ProtocolError(Rd2ocError, ValueError):
    """A network message failed validation."""
