"""The contract between the field and the fit: anything that answers density queries.

A trained radiance field, a bake of one, or the ideal density of the true meshes (the fit's
test control) all satisfy :class:`DensityField`. Density is the volumetric density σ in 1/m
(after the field's activation), so that the opacity of a segment of length Δ is
``1 − exp(−σ Δ)``; points are (N, 3) float32 tensors in metres, base frame.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import torch


@runtime_checkable
class DensityField(Protocol):
    """A queryable density, in the base frame."""

    @property
    def device(self) -> torch.device: ...

    def density(self, points: torch.Tensor) -> torch.Tensor:
        """(N, 3) float32 metres → (N,) float32 σ ≥ 0 in 1/m. Batched internally; no grad needed."""
