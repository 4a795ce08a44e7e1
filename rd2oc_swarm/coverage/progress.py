"""Coverage progress: how much of the target mass the team's belief says is covered.

Only numpy: the world and the simulator compute it every tick, and the world
process imports neither scipy nor POT for it (:mod:`.metrics`, the W2
distance, needs both; it re-exports :func:`coverage_progress`).
"""

from __future__ import annotations

import numpy as np

from .._arrays import as_float_array
from ..errors import ShapeError


def coverage_progress(belief_or_beliefs: object, beta0: object) -> float:
    """Fraction of the target mass the team has covered: ``1 - sum_j beta_j / sum_j beta0_j``.

    For several agents' beliefs, ``beta_j`` is their element-wise minimum:
    the team's combined knowledge (what remains by the agent that knows of
    the most consumption of sample ``j``), as the authors' stopping test
    ``1 - sum_j min_i beta^i_j`` does. With ``sum(beta0) = 1`` this is
    ``1 - sum_j beta_j``.

    Parameters
    ----------
    belief_or_beliefs : array_like, shape=[N] or [A, N], or a sequence of A arrays of shape [N]
        Remaining mass per sample, ``0 <= beta <= beta0``.
    beta0 : array_like, shape=[N]
        Initial weights, >= 0 with a positive sum.

    Returns
    -------
    float
        In ``[0, 1]``.
    """
    b0 = as_float_array(beta0, "beta0")
    if b0.ndim != 1:
        raise ShapeError(f"beta0: expected shape (N,), got {b0.shape}")
    if np.any(b0 < 0) or b0.sum() <= 0:
        raise ValueError("beta0: expected weights >= 0 with a positive sum")
    if isinstance(belief_or_beliefs, (list, tuple)) and len(belief_or_beliefs) == 0:
        raise ValueError("belief_or_beliefs: expected at least one belief, got an empty sequence")
    beliefs = as_float_array(belief_or_beliefs, "belief_or_beliefs")
    if beliefs.ndim == 1:
        beliefs = beliefs[None]
    if beliefs.ndim != 2 or beliefs.shape[1] != b0.shape[0]:
        raise ShapeError(
            f"belief_or_beliefs: expected shape ({b0.shape[0]},) or (A, {b0.shape[0]}), got {beliefs.shape}"
        )
    if np.any(beliefs < 0):
        raise ValueError(f"belief_or_beliefs: remaining mass must be >= 0, got {float(beliefs.min())!r}")
    excess = beliefs - b0
    if np.any(excess > 1e-12):
        raise ValueError(f"belief_or_beliefs: remaining mass exceeds beta0 by {float(excess.max())!r}")
    merged = beliefs.min(axis=0)
    return float(1.0 - merged.sum() / b0.sum())
