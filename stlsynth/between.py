"""Between the steps without a ``substeps`` line: how many trajectories satisfy the spec at
every step but not on the path between two steps (issue 30).

A spec without ``substeps K`` judges the steps only, so a controller may cross an avoided
region (or leave a required one) between two steps and still satisfy it. After ``train``
and ``simulate`` the CLI counts such trajectories on the straight lines between consecutive
steps, sampled densely (:data:`DENSE` states per step): the spec judged as if it declared
``substeps DENSE`` with linear interpolation (:mod:`stlsynth.semantics.substeps`), against
the spec at the steps. Where the count is positive it says so and suggests the line.
"""

from __future__ import annotations

import dataclasses
from typing import Any

#: States per step on the straight path between two steps (the check's resolution).
DENSE = 20
#: The most trajectories checked (the first ones).
LIMIT = 10_000
#: Fresh scenarios simulated after ``train`` for the check (seed :data:`TRAIN_CHECK_SEED`).
TRAIN_CHECK_N = 2_000
TRAIN_CHECK_SEED = 30_030
#: Trajectories judged at once.
_CHUNK = 1_000


def between_steps(spec, trajectories, *, dense: int = DENSE, limit: int = LIMIT
                  ) -> dict[str, Any] | None:
    """Count the trajectories ``[N, H+1, n]`` (array or tensor, steps) that satisfy ``spec``
    at every step but not on the straight path between the steps, sampled ``dense`` states
    per step. None where the spec declares ``substeps`` (it judges the path itself) or the
    refined formula looks past the trajectories' last step.

    Returns ``{"checked": M, "violating_between_steps": C, "states_per_step": dense,
    "path": "straight lines between steps"}`` for the first ``M = min(N, limit)``.
    """
    import torch

    from stlsynth.semantics import satisfied
    from stlsynth.semantics.exact import exact_robustness
    from stlsynth.semantics.substeps import refine_linear

    if spec.substeps > 1:
        return None
    traj = torch.as_tensor(trajectories)[:limit]
    if traj.shape[0] == 0:
        return None
    at_steps = exact_robustness(spec)
    on_path = exact_robustness(dataclasses.replace(spec, substeps=dense))
    if on_path.horizon > (traj.shape[1] - 1) * dense:
        return None
    count = 0
    with torch.no_grad():
        for a in range(0, traj.shape[0], _CHUNK):
            t = traj[a:a + _CHUNK].double()
            ok = satisfied(at_steps(t)) & ~satisfied(on_path(refine_linear(t, dense)))
            count += int(ok.sum())
    return {"checked": int(traj.shape[0]), "violating_between_steps": count,
            "states_per_step": dense, "path": "straight lines between steps"}


def warning(info: dict[str, Any] | None) -> str | None:
    """The sentence for a positive count of :func:`between_steps`, else None."""
    if not info or not info["violating_between_steps"]:
        return None
    c, m = info["violating_between_steps"], info["checked"]
    return (f"{c} of {m} trajectories satisfy the spec at every step but not on the "
            f"straight path between two steps (checked at {info['states_per_step']} states "
            "per step): they cross an avoided region, or leave a required one, between "
            "samples, which the spec does not judge. Add a line `substeps 10` to the spec to "
            "judge the path between the steps too, and train again (docs/semantics.md, "
            '"Between the steps").')


def after_training(spec, controller, *, n: int = TRAIN_CHECK_N, seed: int = TRAIN_CHECK_SEED
                   ) -> dict[str, Any] | None:
    """:func:`between_steps` of ``n`` fresh seeded scenarios of a trained controller for
    ``spec`` (None for a spec with ``substeps`` or without dynamics)."""
    from pathlib import Path

    import torch

    from stlsynth.dynamics.registry import make
    from stlsynth.rollout import simulate_chunks

    if spec.substeps > 1 or spec.dynamics is None:
        return None
    plugin = make(spec.dynamics, Path(spec.filename).parent if spec.filename else None)
    trajs = [ch.traj.cpu() for ch in simulate_chunks(spec, plugin, controller, n, seed=seed)]
    return between_steps(spec, torch.cat(trajs))
