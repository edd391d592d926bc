"""Flat parameter vectors: the layout that packs named parameters into one ``[size]``
tensor (the step functions work on flat vectors) and unpacks them as views."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass(frozen=True)
class FlatLayout:
    """Names, shapes and offsets of parameters packed into one flat vector."""

    names: tuple[str, ...]
    shapes: tuple[tuple[int, ...], ...]
    offsets: tuple[int, ...]
    size: int

    @classmethod
    def of(cls, named: Mapping[str, Tensor]) -> FlatLayout:
        names, shapes, offsets, off = [], [], [], 0
        for name, p in named.items():
            names.append(name)
            shapes.append(tuple(p.shape))
            offsets.append(off)
            off += p.numel()
        return cls(tuple(names), tuple(shapes), tuple(offsets), off)

    def flatten(self, named: Mapping[str, Tensor]) -> Tensor:
        """``{name: tensor}`` -> ``[size]``."""
        return torch.cat([named[n].detach().reshape(-1) for n in self.names])

    def views(self, flat: Tensor) -> dict[str, Tensor]:
        """``[*lead, size]`` -> ``{name: [*lead, *shape]}`` (views)."""
        lead = flat.shape[:-1]
        return {n: flat[..., o:o + math.prod(s)].reshape((*lead, *s))
                for n, s, o in zip(self.names, self.shapes, self.offsets, strict=True)}
