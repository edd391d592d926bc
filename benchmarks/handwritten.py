"""The unicycle spec's three barriers written out by hand, shared by the benchmarks'
hand-written baselines (REFERENCE.md, Table II)."""

from __future__ import annotations

import torch


def unicycle_barriers(traj: torch.Tensor, exp=torch.exp
                      ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``traj [N, 21, 3]`` -> ``in(E1)``, ``in(E2)`` over steps 1..10 (``[N, 10]`` each) and
    ``!in(E3)`` (its outside barrier) over steps 1..20 (``[N, 20]``). Works on numpy arrays
    too, with ``exp=numpy.exp``."""
    x, y = traj[:, :, 0], traj[:, :, 1]
    x10, y10 = x[:, 1:11], y[:, 1:11]
    b1 = 1 - 2 / 3 * ((x10 - 2) ** 2 + (y10 - 8) ** 2)
    b2 = 1 - 2 / 3 * ((x10 - 8) ** 2 + (y10 - 2) ** 2)
    x20, y20 = x[:, 1:21], y[:, 1:21]
    b3 = 1 - exp(1 - 2 / 3 * ((x20 - 5) ** 2 + (y20 - 5) ** 2))
    return b1, b2, b3
