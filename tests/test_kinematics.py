"""UR5e kinematics: the shipped URDF, pinocchio and the DH product agree."""

import numpy as np

from fitngp.drivers.kinematics import UR5E, Kinematics, dh_fk, urdf_from_dh, urdf_path


def test_shipped_urdf_is_generated_from_dh():
    assert urdf_path("ur5e").read_text() == urdf_from_dh(UR5E)


def test_pinocchio_fk_matches_dh_at_random_joints():
    rng = np.random.default_rng(0)
    kin = Kinematics("ur5e")
    for _ in range(200):
        q = rng.uniform(-np.pi, np.pi, 6)
        assert np.abs(kin.fk(q) - dh_fk(q)).max() < 1e-9


def test_known_pose_zero_config():
    # at q = 0 the UR5e's flange is at x = a2 + a3, y = -(d4 + d6), z = d1 - d5 (UR's convention)
    T = dh_fk(np.zeros(6))
    assert np.allclose(T[:3, 3], [-0.425 - 0.3922, -0.1333 - 0.0996, 0.1625 - 0.0997], atol=1e-12)


def test_jacobian_matches_finite_differences():
    kin = Kinematics("ur5e")
    q = np.array([0.1, -1.2, 1.4, -1.7, -1.5, 0.3])
    J = kin.jacobian(q)
    eps = 1e-6
    for j in range(6):
        dq = np.zeros(6)
        dq[j] = eps
        dp = (kin.fk(q + dq)[:3, 3] - kin.fk(q - dq)[:3, 3]) / (2 * eps)
        assert np.allclose(J[:3, j], dp, atol=1e-6)
