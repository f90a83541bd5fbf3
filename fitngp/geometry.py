"""Small rigid-body helpers on numpy arrays (float64). ``a_T_b`` maps b-coordinates into a."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def make_T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """4×4 from a 3×3 rotation and a translation."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform (or a stack (..., 4, 4))."""
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    out[..., 3, 3] = 1.0
    return out


def from_xyz_quat(v: np.ndarray | tuple) -> np.ndarray:
    """[x y z qx qy qz qw] → 4×4."""
    v = np.asarray(v, dtype=float)
    return make_T(Rotation.from_quat(v[3:7]).as_matrix(), v[:3])


def to_xyz_quat(T: np.ndarray) -> np.ndarray:
    """4×4 → [x y z qx qy qz qw] (qw ≥ 0)."""
    q = Rotation.from_matrix(T[:3, :3]).as_quat()
    if q[3] < 0:
        q = -q
    return np.concatenate([T[:3, 3], q])


def from_rotvec_pose(p: np.ndarray | tuple) -> np.ndarray:
    """UR pose [x y z rx ry rz] (axis-angle) → 4×4."""
    p = np.asarray(p, dtype=float)
    return make_T(Rotation.from_rotvec(p[3:6]).as_matrix(), p[:3])


def look_at(eye: np.ndarray, target: np.ndarray, up_hint: np.ndarray | tuple = (0.0, 0.0, 1.0)) -> np.ndarray:
    """``base_T_cam`` (OpenCV axes) of a camera at ``eye`` looking at ``target``.

    The image's "up" (−y) points toward ``up_hint`` projected on the image plane.
    """
    eye = np.asarray(eye, float)
    z = np.asarray(target, float) - eye
    z /= np.linalg.norm(z)
    up = np.asarray(up_hint, float)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:  # looking along the hint: pick any perpendicular
        x = np.cross(z, np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return make_T(np.stack([x, y, z], axis=1), eye)


def rotation_angle_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """Angle of R_aᵀ R_b in degrees."""
    c = (np.trace(R_a.T @ R_b) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def pose_error(T_est: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    """(translation error mm, rotation error deg) between two poses (no symmetry)."""
    return (float(np.linalg.norm(T_est[:3, 3] - T_true[:3, 3]) * 1000.0),
            rotation_angle_deg(T_est[:3, :3], T_true[:3, :3]))


def common_motion(P: np.ndarray, T: np.ndarray, arm: float = 0.05, scale: bool = False) -> np.ndarray:
    """The one motion G (base frame, 4 × 4) that best maps the camera poses ``P`` (N, 4, 4) onto
    ``T``: least squares over the camera centres and the points ``arm`` m along each camera's axes.
    Rigid by default; ``scale``: a similarity (G's 3 × 3 block is s·R) whose turn is the mean of
    the cameras' turns and whose scale and shift come from their centres (a camera's axes do not
    scale). Images cannot see this motion: it moves every camera and the scene alike, and a scale
    about a point of the table keeps the table where it is."""
    P, T = np.asarray(P, float), np.asarray(T, float)

    def nearest_rotation(M: np.ndarray) -> np.ndarray:
        U, _, Vt = np.linalg.svd(M)
        return U @ np.diag([1, 1, np.sign(np.linalg.det(U @ Vt))]) @ Vt

    if scale:
        R = nearest_rotation(np.einsum("nij,nkj->ik", T[:, :3, :3], P[:, :3, :3]))
        a, b = P[:, :3, 3], T[:, :3, 3]
        ma, mb = a.mean(0), b.mean(0)
        s = float(np.sum((b - mb) * ((a - ma) @ R.T)) / max(float(((a - ma) ** 2).sum()), 1e-30))
    else:
        def pts(X):
            c = X[:, :3, 3]
            return np.concatenate([c] + [c + arm * X[:, :3, k] for k in range(3)])

        a, b = pts(P), pts(T)
        ma, mb = a.mean(0), b.mean(0)
        R = nearest_rotation((b - mb).T @ (a - ma))
        s = 1.0
    G = np.eye(4)
    G[:3, :3] = s * R
    G[:3, 3] = mb - s * R @ ma
    return G


def apply_motion(G: np.ndarray, P: np.ndarray) -> np.ndarray:
    """``G · P_i`` for camera poses (N, 4, 4), with G's scale (if any) kept off the rotations."""
    s = float(np.cbrt(np.linalg.det(G[:3, :3])))
    R = G[:3, :3] / s
    out = np.array(P, float)
    out[:, :3, :3] = R @ out[:, :3, :3]
    out[:, :3, 3] = (G[:3, :3] @ out[:, :3, 3].T).T + G[:3, 3]
    return out
