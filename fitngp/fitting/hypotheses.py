"""Initial pose hypotheses: rotations spread evenly over SO(3), translations at the proposal.

Rotations come from a super-Fibonacci spiral (M. Alexa, "Super-Fibonacci Spirals: Fast,
Low-Discrepancy Sampling of SO(3)", CVPR 2022): deterministic, any count, near-uniform.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

_PHI = np.sqrt(2.0)
_PSI = 1.533751168755204288118041


def super_fibonacci_quaternions(n: int) -> np.ndarray:
    """(n, 4) unit quaternions (x, y, z, w), evenly spread over SO(3), deterministic."""
    s = np.arange(n, dtype=float) + 0.5
    t = s / n
    r = np.sqrt(t)
    R = np.sqrt(1.0 - t)
    alpha = 2.0 * np.pi * s / _PHI
    beta = 2.0 * np.pi * s / _PSI
    q = np.stack([r * np.sin(alpha), r * np.cos(alpha), R * np.sin(beta), R * np.cos(beta)], axis=1)
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def rotation_hypotheses(n: int) -> np.ndarray:
    """(n, 3, 3) rotations of the super-Fibonacci set."""
    return Rotation.from_quat(super_fibonacci_quaternions(n)).as_matrix()


def covering_radius_deg(R: np.ndarray, probes: int = 4000, seed: int = 0) -> float:
    """Largest angle from a random rotation to its nearest hypothesis (how even the set is), deg."""
    Q = Rotation.random(probes, random_state=seed).as_matrix()
    tr = np.einsum("pji,hji->ph", Q, R)  # trace(Qᵀ R) for every pair
    c = np.clip((tr.max(axis=1) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.degrees(np.arccos(c)).max())
