"""Object symmetry groups (docs/dev/CONTRACTS.md) and symmetry-aware rotation distances.

A symmetry ``S`` (3×3 rotation about the model origin) leaves the model unchanged, so the poses
``T`` and ``T · S`` are the same physical pose (BOP convention). Names:

- ``none``
- ``cyclic:N``: N-fold about the model's z
- ``dihedral:N``: N-fold about z and a half-turn about x (2N elements)
- ``revolution``: any angle about z
- ``revolution_flip``: any angle about z and the half-turn about x
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SYMMETRY_NAMES = ("none", "cyclic:N", "dihedral:N", "revolution", "revolution_flip")
_FLIP_X = np.diag([1.0, -1.0, -1.0])


def _rot_z(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class Symmetry:
    """A symmetry group of a model. ``order`` is N for cyclic/dihedral (1 for none)."""

    name: str
    kind: str  # none | cyclic | dihedral | revolution | revolution_flip
    order: int = 1

    @property
    def continuous(self) -> bool:
        return self.kind in ("revolution", "revolution_flip")

    @property
    def has_flip(self) -> bool:
        return self.kind in ("dihedral", "revolution_flip")

    def elements(self, continuous_steps: int = 360) -> np.ndarray:
        """(G, 3, 3) the group's rotations; continuous groups are sampled every 360°/steps."""
        n = continuous_steps if self.continuous else (self.order if self.kind in ("cyclic", "dihedral") else 1)
        rots = [_rot_z(2 * np.pi * k / n) for k in range(n)]
        if self.has_flip:
            rots += [r @ _FLIP_X for r in rots]
        return np.stack(rots)

    def generators(self) -> np.ndarray:
        """(K, 3, 3) a few elements that generate (or, for continuous groups, probe) the group."""
        gens = []
        if self.kind in ("cyclic", "dihedral") and self.order > 1:
            gens.append(_rot_z(2 * np.pi / self.order))
        if self.continuous:
            gens += [_rot_z(np.radians(a)) for a in (37.0, 113.0)]
        if self.has_flip:
            gens.append(_FLIP_X)
        return np.stack(gens) if gens else np.zeros((0, 3, 3))

    def rotation_error_deg(self, R_est: np.ndarray, R_true: np.ndarray) -> float:
        """Symmetry-aware angle between two rotations: min over S of ∠(R_est S, R_true), degrees.

        Continuous groups analytically: about z any angle is free, so the error is the angle
        between the two z axes (with the flip, between the axes as lines).
        """
        R_est = np.asarray(R_est, float)
        R_true = np.asarray(R_true, float)
        if self.continuous:
            c = float(np.clip(R_est[:, 2] @ R_true[:, 2], -1.0, 1.0))
            if self.has_flip:
                c = abs(c)
            return float(np.degrees(np.arccos(c)))
        G = self.elements()
        M = R_true.T @ R_est  # angle(R_est S, R_true) = angle of R_trueᵀ R_est S
        tr = np.einsum("ij,gji->g", M, G)
        c = np.clip((tr.max() - 1.0) / 2.0, -1.0, 1.0)
        return float(np.degrees(np.arccos(c)))

    def canonical(self, R: np.ndarray) -> np.ndarray:
        """The representative ``R · S`` of R's equivalence class closest to the identity.

        One pose per physical pose, so results compare and average; for continuous groups the
        free angle about z is solved in closed form.
        """
        R = np.asarray(R, float)
        cands = [R]
        if self.has_flip:
            cands.append(R @ _FLIP_X)
        best, best_tr = R, -np.inf
        for C in cands:
            if self.continuous:
                # maximise trace(C Rz(θ)) = (C00 + C11) cos θ + (C01 − C10) sin θ + C22
                theta = np.arctan2(C[0, 1] - C[1, 0], C[0, 0] + C[1, 1])
                opts = [C @ _rot_z(theta)]
            elif self.kind in ("cyclic", "dihedral"):
                opts = [C @ _rot_z(2 * np.pi * k / self.order) for k in range(self.order)]
            else:
                opts = [C]
            for O in opts:
                tr = np.trace(O)
                if tr > best_tr + 1e-12:
                    best, best_tr = O, tr
        return best

    def __str__(self) -> str:
        return self.name


def parse_symmetry(name: str) -> Symmetry:
    """A symmetry from its name; raise ValueError listing the allowed names."""
    if not isinstance(name, str):
        raise ValueError(f"expected a symmetry name, got {name!r}; allowed: {', '.join(SYMMETRY_NAMES)}")
    s = name.strip().lower()
    if s in ("none", "revolution", "revolution_flip"):
        return Symmetry(s, s, 1)
    kind, sep, n = s.partition(":")
    if sep and kind in ("cyclic", "dihedral"):
        try:
            order = int(n)
        except ValueError:
            order = 0
        if order < 1 or order > 360:
            raise ValueError(f"{name!r}: N must be a whole number from 1 to 360 (e.g. {kind}:6)")
        return Symmetry(f"{kind}:{order}", kind, order)
    raise ValueError(f"unknown symmetry {name!r}; allowed: {', '.join(SYMMETRY_NAMES)}")
