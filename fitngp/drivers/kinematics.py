"""UR arm kinematics: Universal Robots' published DH tables, a URDF built from them, and a
pinocchio model loaded from that URDF.

The URDF is generated from the DH table (``urdf_from_dh``) and shipped beside this file as
``ur5e.urdf``; a test checks that the shipped file, the pinocchio model and the plain DH
product agree (to 1e-9 m). The flange frame is ``tool0`` (DH frame 6). pinocchio is imported
lazily so importing this module stays cheap.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

URDF_DIR = Path(__file__).resolve().parent


@dataclass(frozen=True)
class DH:
    """A standard (distal) Denavit–Hartenberg table: T_i = Rz(θ_i + offset_i) Tz(d_i) Tx(a_i) Rx(α_i)."""

    name: str
    d: tuple[float, ...]
    a: tuple[float, ...]
    alpha: tuple[float, ...]
    offset: tuple[float, ...] = (0.0,) * 6


UR5E = DH("ur5e",
          d=(0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996),
          a=(0.0, -0.425, -0.3922, 0.0, 0.0, 0.0),
          alpha=(np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0))
MODELS = {"ur5e": UR5E}


def _dh_link(theta: float, d: float, a: float, alpha: float) -> np.ndarray:
    ct, st, ca, sa = np.cos(theta), np.sin(theta), np.cos(alpha), np.sin(alpha)
    return np.array([[ct, -st * ca, st * sa, a * ct],
                     [st, ct * ca, -ct * sa, a * st],
                     [0.0, sa, ca, d],
                     [0.0, 0.0, 0.0, 1.0]])


def dh_fk(q: np.ndarray, dh: DH = UR5E) -> np.ndarray:
    """``base_T_tool0`` from the DH table by the plain product (reference implementation)."""
    T = np.eye(4)
    for i in range(6):
        T = T @ _dh_link(q[i] + dh.offset[i], dh.d[i], dh.a[i], dh.alpha[i])
    return T


def _fixed(d: float, a: float, alpha: float) -> np.ndarray:
    """Tz(d) Tx(a) Rx(α): the fixed part of a DH link after its joint rotation."""
    return _dh_link(0.0, d, a, alpha)


def _rpy(R: np.ndarray) -> tuple[float, float, float]:
    from scipy.spatial.transform import Rotation

    r, p, y = Rotation.from_matrix(R).as_euler("xyz")
    return float(r), float(p), float(y)


def urdf_from_dh(dh: DH = UR5E) -> str:
    """A URDF whose revolute-Z joints reproduce the DH table (joint i rotates about DH z_{i-1})."""
    lines = ['<?xml version="1.0"?>', f'<robot name="{dh.name}">', '  <link name="base_link"/>']
    parent = "base_link"
    placement = np.eye(4)
    for i in range(6):
        child = f"link{i + 1}"
        xyz = placement[:3, 3]
        rpy = _rpy(placement[:3, :3])
        lines += [f'  <link name="{child}"/>',
                  f'  <joint name="joint{i + 1}" type="revolute">',
                  f'    <parent link="{parent}"/><child link="{child}"/>',
                  f'    <origin xyz="{xyz[0]:.17g} {xyz[1]:.17g} {xyz[2]:.17g}" '
                  f'rpy="{rpy[0]:.17g} {rpy[1]:.17g} {rpy[2]:.17g}"/>',
                  '    <axis xyz="0 0 1"/>',
                  '    <limit lower="-6.283185307179586" upper="6.283185307179586" effort="150" velocity="3.14"/>',
                  '  </joint>']
        placement = _fixed(dh.d[i], dh.a[i], dh.alpha[i])
        parent = child
    xyz = placement[:3, 3]
    rpy = _rpy(placement[:3, :3])
    lines += ['  <link name="tool0"/>',
              '  <joint name="flange" type="fixed">',
              f'    <parent link="{parent}"/><child link="tool0"/>',
              f'    <origin xyz="{xyz[0]:.17g} {xyz[1]:.17g} {xyz[2]:.17g}" '
              f'rpy="{rpy[0]:.17g} {rpy[1]:.17g} {rpy[2]:.17g}"/>',
              '  </joint>', '</robot>', '']
    return "\n".join(lines)


def urdf_path(model: str = "ur5e") -> Path:
    return URDF_DIR / f"{model}.urdf"


class Kinematics:
    """Forward kinematics and Jacobians of an arm through pinocchio.

    ``joint_offsets`` are added to the joint readings before FK: zero for the nominal model, a
    few tenths of a milliradian for the simulated arm's TRUE kinematics (encoder offsets).
    """

    def __init__(self, model: str = "ur5e", joint_offsets: np.ndarray | None = None):
        import pinocchio as pin

        if model not in MODELS:
            raise ValueError(f"unknown arm model {model!r}; known: {', '.join(MODELS)}")
        self._pin = pin
        self.model = _load_model(model)
        self.data = self.model.createData()
        self.tool_id = self.model.getFrameId("tool0")
        self.joint_offsets = np.zeros(6) if joint_offsets is None else np.asarray(joint_offsets, float)

    def fk(self, q: np.ndarray) -> np.ndarray:
        """4×4 ``base_T_tool0`` at joints ``q`` (6,) rad."""
        pin = self._pin
        qq = np.asarray(q, float) + self.joint_offsets
        pin.framesForwardKinematics(self.model, self.data, qq)
        return self.data.oMf[self.tool_id].homogeneous.copy()

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        """(6, 6) spatial Jacobian of tool0 in the base-aligned frame (LOCAL_WORLD_ALIGNED): rows v, ω."""
        pin = self._pin
        qq = np.asarray(q, float) + self.joint_offsets
        pin.computeJointJacobians(self.model, self.data, qq)
        pin.framesForwardKinematics(self.model, self.data, qq)
        return pin.getFrameJacobian(self.model, self.data, self.tool_id, pin.LOCAL_WORLD_ALIGNED).copy()


@lru_cache(maxsize=4)
def _load_model(model: str):
    import pinocchio as pin

    return pin.buildModelFromUrdf(str(urdf_path(model)))
