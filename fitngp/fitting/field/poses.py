"""SE(3) corrections of the camera poses, with a clamp to a plausible kinematic error.

``base_T_cam_refined = base_T_cam · C_shared · C_i`` with ``C = [R(φ) ρ; 0 1]`` acting in the
camera frame, ``ρ`` in metres, ``φ`` a rotation vector in radians. ``C_shared`` is one
correction common to all frames: an eye-in-hand camera's hand-eye error is exactly such a
constant right factor (``base_T_tcp · tcp_T_cam_true = base_T_cam_nominal · E``), and unlike a
common shift of all cameras in the base frame it is observable, because the cameras point in
different directions. ``C_i`` takes the rest (joint offsets, encoder noise). Each frame's
correction is reported as the shift of the camera centre (mm) and the rotation angle (deg) of
``C_shared · C_i``.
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

    nominal: torch.Tensor  # a buffer, registered in __init__

    def __init__(self, base_T_cam: np.ndarray, device: torch.device | str = "cpu"):
        super().__init__()
        T = torch.as_tensor(np.asarray(base_T_cam), dtype=torch.float32, device=device)
        self.register_buffer("nominal", T.clone())
        n = T.shape[0]
        self.rho = nn.Parameter(torch.zeros(n, 3, device=device))
        self.phi = nn.Parameter(torch.zeros(n, 3, device=device))
        self.rho_shared = nn.Parameter(torch.zeros(1, 3, device=device))
        self.phi_shared = nn.Parameter(torch.zeros(1, 3, device=device))
        # each image's own exposure and white balance: colour = rendered · exp(gain) + bias per
        # channel (learned only where field.appearance is on; zero is the identity)
        self.gain = nn.Parameter(torch.zeros(n, 3, device=device))
        self.bias = nn.Parameter(torch.zeros(n, 3, device=device))

    def appearance(self, rgb: torch.Tensor, frame: torch.Tensor) -> torch.Tensor:
        """``rgb`` (B, 3) rendered for rays of ``frame`` (B,) as that image's camera saw it."""
        return rgb * torch.exp(self.gain[frame]) + self.bias[frame]

    def combined(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(N, 3, 3) rotation and (N, 3) translation of ``C_shared · C_i`` (camera frame)."""
        Rs = rotvec_to_matrix(self.phi_shared)
        Ri = rotvec_to_matrix(self.phi)
        R = Rs @ Ri
        t = self.rho_shared + (Rs @ self.rho[:, :, None])[:, :, 0]
        return R, t

    def rotation_translation(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Refined (N, 3, 3) rotations and (N, 3) camera centres."""
        R0 = self.nominal[:, :3, :3]
        t0 = self.nominal[:, :3, 3]
        Rc, tc = self.combined()
        R = R0 @ Rc
        t = t0 + (R0 @ tc[:, :, None])[:, :, 0]
        return R, t

    @torch.no_grad()
    def clamp_(self, max_translation: float, max_rotation_rad: float) -> int:
        """Project the corrections back inside the limits so that every frame's total
        (shared · own) stays within them (triangle inequality: the own part gets what the
        shared part leaves); returns how many corrections hit a limit."""
        hits = 0
        for shared, own, lim in ((self.rho_shared, self.rho, max_translation),
                                 (self.phi_shared, self.phi, max_rotation_rad)):
            for p, cap in ((shared, lim), (own, None)):
                if cap is None:
                    cap = max(lim - float(shared.norm()), 0.0)
                nrm = p.norm(dim=1, keepdim=True)
                over = nrm > cap
                hits += int(over.sum())
                p.mul_(torch.where(over, cap / nrm.clamp(min=1e-12), torch.ones_like(nrm)))
        return hits

    @torch.no_grad()
    def saturation(self, max_translation: float, max_rotation_rad: float) -> float:
        """Fraction of frames whose total correction sits at a limit: a plausible kinematic error
        lies well inside them, so a correction pinned there means refinement is diverging."""
        R, t = self.combined()
        _, r = self.sizes()
        at_t = t.norm(dim=1) >= 0.98 * max_translation
        at_r = torch.as_tensor(np.radians(r) >= 0.98 * max_rotation_rad, device=t.device)
        return float((at_t | at_r).float().mean())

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
        """Per-frame correction sizes (shared and own together): translation mm, rotation deg."""
        R, t = self.combined()
        R = R.double()
        v = torch.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], 1)
        ang = torch.atan2(v.norm(dim=1) / 2, (R.diagonal(dim1=1, dim2=2).sum(1) - 1) / 2)  # stable near 0
        return t.norm(dim=1).cpu().numpy() * 1000.0, np.degrees(ang.cpu().numpy())

    @torch.no_grad()
    def shared_size(self) -> tuple[float, float]:
        """The shared (hand-eye-like) correction: translation mm, rotation deg."""
        return float(self.rho_shared.norm()) * 1000.0, float(np.degrees(float(self.phi_shared.norm())))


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
