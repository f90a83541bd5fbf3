"""Per-frame SE(3) corrections of the camera poses, with a clamp to a plausible kinematic error.

``base_T_cam_refined = base_T_cam · [R(φ) ρ; 0 1]``: the correction acts in the camera frame,
``ρ`` in metres, ``φ`` a rotation vector in radians. Its size is reported as the shift of the
camera centre (|ρ|, mm) and the rotation angle (|φ|, deg).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn


def rotvec_to_matrix(phi: torch.Tensor) -> torch.Tensor:
    """(N, 3) rotation vectors → (N, 3, 3), differentiable at zero."""
    theta2 = (phi * phi).sum(1, keepdim=True)
    theta = torch.sqrt(theta2 + 1e-20)
    small = theta2 < 1e-6
    a = torch.where(small, 1 - theta2 / 6, torch.sin(theta) / theta)
    safe2 = torch.where(small, torch.ones_like(theta2), theta2)
    b = torch.where(small, 0.5 - theta2 / 24, (1 - torch.cos(theta)) / safe2)
    x, y, z = phi[:, 0], phi[:, 1], phi[:, 2]
    zero = torch.zeros_like(x)
    K = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], 1).view(-1, 3, 3)
    eye = torch.eye(3, device=phi.device, dtype=phi.dtype).expand_as(K)
    return eye + a[:, :, None] * K + b[:, :, None] * (K @ K)


class PoseCorrections(nn.Module):
    """Learnable corrections for ``n`` frames around nominal ``base_T_cam`` (N, 4, 4)."""

    def __init__(self, base_T_cam: np.ndarray, device: torch.device | str = "cpu"):
        super().__init__()
        T = torch.as_tensor(np.asarray(base_T_cam), dtype=torch.float32, device=device)
        self.register_buffer("nominal", T.clone())
        n = T.shape[0]
        self.rho = nn.Parameter(torch.zeros(n, 3, device=device))
        self.phi = nn.Parameter(torch.zeros(n, 3, device=device))

    def rotation_translation(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Refined (N, 3, 3) rotations and (N, 3) camera centres."""
        R0 = self.nominal[:, :3, :3]
        t0 = self.nominal[:, :3, 3]
        R = R0 @ rotvec_to_matrix(self.phi)
        t = t0 + (R0 @ self.rho[:, :, None])[:, :, 0]
        return R, t

    @torch.no_grad()
    def clamp_(self, max_translation: float, max_rotation_rad: float) -> int:
        """Project every correction back inside the limits; returns how many frames hit them."""
        hits = 0
        for p, lim in ((self.rho, max_translation), (self.phi, max_rotation_rad)):
            nrm = p.norm(dim=1, keepdim=True)
            over = nrm > lim
            hits += int(over.sum())
            p.mul_(torch.where(over, lim / nrm.clamp(min=1e-12), torch.ones_like(nrm)))
        return hits

    @torch.no_grad()
    def refined(self) -> np.ndarray:
        """(N, 4, 4) float64 refined ``base_T_cam``."""
        R, t = self.rotation_translation()
        T = np.tile(np.eye(4), (R.shape[0], 1, 1))
        T[:, :3, :3] = R.double().cpu().numpy()
        T[:, :3, 3] = t.double().cpu().numpy()
        return T

    @torch.no_grad()
    def sizes(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-frame correction sizes: translation mm, rotation deg."""
        return (self.rho.norm(dim=1).cpu().numpy() * 1000.0,
                np.degrees(self.phi.norm(dim=1).cpu().numpy()))


def predict_corrections(train_centres: np.ndarray, train_rho: np.ndarray, train_phi: np.ndarray,
                        query_centres: np.ndarray, k: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Corrections for frames that were not trained (held-out views) by inverse-distance
    weighting of the ``k`` nearest trained frames: kinematic errors vary smoothly with the
    arm's configuration, so neighbouring views share most of theirs."""
    if len(train_centres) == 0:
        z = np.zeros((len(query_centres), 3))
        return z, z.copy()
    d = np.linalg.norm(query_centres[:, None, :] - train_centres[None, :, :], axis=2)
    k = min(k, len(train_centres))
    nn_idx = np.argsort(d, axis=1)[:, :k]
    dd = np.take_along_axis(d, nn_idx, 1)
    w = 1.0 / np.maximum(dd, 1e-6)
    w /= w.sum(1, keepdims=True)
    rho = (train_rho[nn_idx] * w[..., None]).sum(1)
    phi = (train_phi[nn_idx] * w[..., None]).sum(1)
    return rho, phi


DEG = math.pi / 180.0
