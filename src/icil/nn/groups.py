"""How the members of a stage are split over worker processes (``runtime.workers``).

Results must not depend on the split. Member-batched kernels give each member the same bits
whatever its neighbours, with one exception: torch's ``bmm`` over a single matrix with a
one-column output takes a matrix-vector kernel that rounds differently from the batched one. So
no group ever holds a single member when there are two or more.
"""

from __future__ import annotations

import numpy as np


def member_groups(n_members: int, workers: int) -> list[np.ndarray]:
    """Contiguous, near-equal index groups [k] covering range(n_members), at most ``workers``
    of them and none of size 1 (unless n_members is 1)."""
    if n_members < 1:
        raise ValueError("member_groups needs at least one member")
    n_groups = max(1, min(workers, n_members // 2))
    return np.array_split(np.arange(n_members), n_groups)
