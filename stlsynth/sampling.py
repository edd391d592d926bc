"""Seeded sampling of scenarios: initial states from ``spec.init`` and uncertain parameters.

A scenario is one ``(x0, params)`` pair. Initial states: :class:`~stlsynth.spec.model.BoxSet`
uniform (``lo == hi`` fixes a state), :class:`~stlsynth.spec.model.BallSet` uniform in volume
(direction from normals, radius ``r U^(1/d)``) or on the surface. Parameters: the ranges in
``spec.params`` uniform, ``spec.fixed_params`` as given, the plugin's defaults for the rest.

:func:`sample_scenarios` is reproducible across runs *and* chunkings: scenario ``i`` depends
only on ``(seed, i)``. Scenarios are drawn in fixed blocks of :data:`BLOCK` with one generator
per block, seeded from ``(seed, block index)``; a range ``start:stop`` draws the blocks it
touches and slices them. Draws are made in float64 on the CPU, then cast and moved, so the
values do not depend on the device either.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch
from torch import Tensor

from stlsynth.checks import check_seed
from stlsynth.dynamics.base import Dynamics
from stlsynth.errors import UsageError, did_you_mean
from stlsynth.spec.model import BallSet, BoxSet, Spec

#: Scenarios per independently seeded block.
BLOCK = 2**16


def _check(spec: Spec, dynamics: Dynamics | type[Dynamics]) -> None:
    if tuple(spec.states) != tuple(dynamics.state_names):
        raise UsageError(f"The spec's states ({', '.join(spec.states)}) do not match the "
                         f"dynamics' states ({', '.join(dynamics.state_names)}). A control "
                         "spec must use its plugin's states, in order.")
    if not spec.init:
        raise UsageError("The spec declares no initial set, so no trajectory can be simulated. "
                         "Add an init line (e.g. init x in [0, 1], y = 0).")
    covered = [n for s in spec.init for n in s.names]
    missing = [n for n in spec.states if n not in covered]
    if missing:
        raise UsageError(f"The initial set does not cover state(s) {', '.join(missing)}. "
                         "Give every state a range or a fixed value in an init line.")
    for name in [p.name for p in spec.params] + list(spec.fixed_params):
        if name not in dynamics.params:
            raise UsageError(f'The dynamics "{dynamics.name}" has no parameter "{name}".'
                             f"{did_you_mean(name, dynamics.params)} Its parameters: "
                             f"{', '.join(dynamics.params) or 'none'}.")


def _draw(spec: Spec, dynamics: Dynamics | type[Dynamics], n: int,
          generator: torch.Generator) -> tuple[Tensor, dict[str, Tensor]]:
    """``n`` scenarios in float64 on the generator's device: ``x0 [n, s]``, ``{p: [n]}``."""
    dev = generator.device
    f64 = dict(dtype=torch.float64, device=dev)
    index = spec.state_index
    x0 = torch.empty(n, len(spec.states), **f64)
    for s in spec.init:
        cols = [index[name] for name in s.names]
        d = len(cols)
        if isinstance(s, BoxSet):
            lo = torch.tensor(s.lo, **f64)
            hi = torch.tensor(s.hi, **f64)
            x0[:, cols] = lo + (hi - lo) * torch.rand(n, d, generator=generator, **f64)
        elif isinstance(s, BallSet):
            z = torch.randn(n, d, generator=generator, **f64)
            direction = z / z.norm(dim=1, keepdim=True).clamp_min(1e-300)
            if s.surface:
                r = torch.full((n, 1), float(s.radius), **f64)
            else:
                u = torch.rand(n, 1, generator=generator, **f64)
                r = s.radius * u.pow(1.0 / d)
            x0[:, cols] = torch.tensor(s.center, **f64) + r * direction
        else:  # pragma: no cover - the checked Spec only holds the two kinds
            raise TypeError(f"unknown initial set {type(s).__name__}")
    params: dict[str, Tensor] = {}
    for pr in spec.params:
        params[pr.name] = pr.lo + (pr.hi - pr.lo) * torch.rand(n, generator=generator, **f64)
    for name, value in spec.fixed_params.items():
        params[name] = torch.full((n,), float(value), **f64)
    for name, info in dynamics.params.items():
        params.setdefault(name, torch.full((n,), float(info.default), **f64))
    return x0, params


def _cast(x0: Tensor, params: Mapping[str, Tensor], dtype: torch.dtype,
          device: torch.device | str) -> tuple[Tensor, dict[str, Tensor]]:
    return (x0.to(device=device, dtype=dtype),
            {k: v.to(device=device, dtype=dtype) for k, v in params.items()})


def block_seed(seed: int, block: int) -> int:
    """The 64-bit generator seed of block ``block`` under ``seed``."""
    return int(np.random.SeedSequence([seed, block]).generate_state(1, dtype=np.uint64)[0])


def sample_scenarios(spec: Spec, dynamics: Dynamics | type[Dynamics], start: int, stop: int,
                     seed: int = 0, dtype: torch.dtype = torch.float32,
                     device: torch.device | str = "cpu") -> tuple[Tensor, dict[str, Tensor]]:
    """Scenarios ``start .. stop-1`` under ``seed``: ``x0 [M, n]`` and ``{param: [M]}``,
    ``M = stop - start``; scenario ``i`` depends only on ``(seed, i)``."""
    check_seed(seed)
    if not 0 <= start <= stop:
        raise UsageError(f"Bad scenario range {start}:{stop}; need 0 <= start <= stop.")
    _check(spec, dynamics)
    if stop == start:
        x0, params = _draw(spec, dynamics, 0, torch.Generator())
        return _cast(x0, params, dtype, device)
    parts_x, parts_p = [], []
    for b in range(start // BLOCK, (stop - 1) // BLOCK + 1):
        gen = torch.Generator().manual_seed(block_seed(seed, b))
        x0, params = _draw(spec, dynamics, BLOCK, gen)
        lo, hi = max(start - b * BLOCK, 0), min(stop - b * BLOCK, BLOCK)
        parts_x.append(x0[lo:hi])
        parts_p.append({k: v[lo:hi] for k, v in params.items()})
    x0 = torch.cat(parts_x)
    params = {k: torch.cat([p[k] for p in parts_p]) for k in parts_p[0]}
    return _cast(x0, params, dtype, device)


def sample_batch(spec: Spec, dynamics: Dynamics | type[Dynamics], n: int,
                 generator: torch.Generator, dtype: torch.dtype = torch.float32,
                 device: torch.device | str | None = None) -> tuple[Tensor, dict[str, Tensor]]:
    """``n`` fresh scenarios from one long-lived ``generator`` (training loops):
    ``x0 [n, s]``, ``{param: [n]}``, on ``device`` (default: the generator's)."""
    _check(spec, dynamics)
    x0, params = _draw(spec, dynamics, n, generator)
    return _cast(x0, params, dtype, generator.device if device is None else device)
