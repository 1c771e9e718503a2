"""Exception types of the core.

Only caller mistakes raise; a simulation or plan that fails is a result with a status, not an
exception. Every error names the offending field (as a dotted key path) and its value.
"""

from __future__ import annotations

from typing import Any


class NeedlePlannerError(ValueError):
    """Base class of every documented error the core raises for bad input.

    Parameters
    ----------
    key_path : str
        Dotted path of the offending field, e.g. ``"tissue.material.poisson_ratio"`` or
        ``"request.target"``.
    value : Any
        The offending value (shown with ``repr``, shortened when long).
    reason : str
        What is wrong with it, in words a user can act on.
    """

    def __init__(self, key_path: str, value: Any, reason: str) -> None:
        self.key_path = key_path
        self.value = value
        self.reason = reason
        shown = repr(value)
        if len(shown) > 120:
            shown = shown[:117] + "..."
        super().__init__(f"{key_path}: {reason} (got {shown})")


class InvalidSceneError(NeedlePlannerError):
    """A scene file or scene dictionary is malformed or physically meaningless."""


class InvalidRequestError(NeedlePlannerError):
    """A simulation or planning request is malformed (bad plan, limits, target, obstacles)."""


class ModelTooLargeError(NeedlePlannerError):
    """A request would need more mesh, memory or time than the configured limits allow."""
