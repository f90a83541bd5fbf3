"""Hand-eye math on synthetic pose pairs: accuracy against the truth, every method, refusals."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fitngp.calibration.detect import CalibrationError
from fitngp.calibration.handeye import (
    METHOD_NAMES,
    axxb_residuals,
    calibrate_hand_eye,
    check_motion,
    motion_diversity,
    solve,
)
from fitngp.errors import InputError
from fitngp.geometry import invert, look_at, make_T, pose_error

X_TRUE = make_T(Rotation.from_euler("xyz", [1.0, -2.0, 3.0], degrees=True).as_matrix(), [0.0015, -0.0612, 0.0431])
BOARD = make_T(np.diag([1.0, -1.0, -1.0]), [0.345, 0.075, 0.0])
CENTRE = np.array([0.45, 0.0, 0.0])


def _perturb(T, rng, mm, deg):
    dR = Rotation.from_rotvec(rng.normal(0.0, np.radians(deg), 3)).as_matrix()
    return T @ make_T(dR, rng.normal(0.0, mm / 1000.0, 3))


def _session(n=20, arm_mm=0.0, arm_deg=0.0, pnp_mm=0.0, pnp_deg=0.0, seed=0, rotate=True, axis=None):
    """Arm poses looking at the board and the board poses the camera would see."""
    rng = np.random.default_rng(seed)
    Ts, Cs = [], []
    for _ in range(n):
        if rotate and axis is None:
            ang = rng.uniform(-25, 25, 3)
        elif axis is not None:
            ang = np.asarray(axis, float) * rng.uniform(-40, 40)
        else:
            ang = np.zeros(3)
        ref = look_at(CENTRE + [0, 0, 0.35], CENTRE, up_hint=(1, 0, 0))
        R = ref[:3, :3] @ Rotation.from_euler("xyz", ang, degrees=True).as_matrix()
        base_T_cam = make_T(R, CENTRE + rng.uniform(-0.03, 0.03, 3) * [1, 1, 0] - R[:, 2] * rng.uniform(0.3, 0.4))
        base_T_tcp = base_T_cam @ invert(X_TRUE)
        cam_T_board = invert(base_T_cam) @ BOARD
        Ts.append(_perturb(base_T_tcp, rng, arm_mm, arm_deg))
        Cs.append(_perturb(cam_T_board, rng, pnp_mm, pnp_deg))
    return np.array(Ts), np.array(Cs)


def test_every_method_recovers_an_exact_hand_eye():
    T, C = _session()
    for m in METHOD_NAMES:
        mm, deg = pose_error(solve(T, C, m), X_TRUE)
        assert mm < 1e-3 and deg < 1e-4, m


def test_tsai_within_half_a_millimetre_and_a_tenth_of_a_degree_on_realistic_noise():
    # arm 0.2 mm / 0.02° (HARDWARE.md), PnP 0.1 mm / 0.03° per view
    T, C = _session(arm_mm=0.2, arm_deg=0.02, pnp_mm=0.1, pnp_deg=0.03, seed=1)
    r = calibrate_hand_eye(T, C)
    mm, deg = pose_error(r.tcp_T_cam, X_TRUE)
    assert mm < 0.5 and deg < 0.1
    assert r.method == "tsai" and r.n_poses == 20
    assert set(r.methods) == set(METHOD_NAMES)
    # the quality figures are those of noisy-but-good data: sub-mm, sub-0.1°
    assert 0 < r.axxb_trans_mm < 2.0 and 0 < r.axxb_rot_deg < 0.15
    assert 0 < r.board_spread_mm < 1.0 and 0 < r.board_spread_deg < 0.1
    assert 0 < r.held_out_mm < 1.5 and 0 < r.held_out_deg < 0.15
    assert r.agreement["park"][0] < 0.2 and r.agreement["horaud"][1] < 0.02
    assert np.allclose(r.base_T_board, BOARD, atol=1e-3)


def test_the_method_reaches_opencv():
    # with noise the methods give different answers; identical answers would mean every call ran Tsai
    T, C = _session(arm_mm=0.3, arm_deg=0.05, pnp_mm=0.2, pnp_deg=0.05, seed=2)
    results = {m: solve(T, C, m) for m in METHOD_NAMES}
    for m in METHOD_NAMES[1:]:
        assert np.abs(results[m] - results["tsai"]).max() > 1e-9, m


def test_residuals_vanish_for_the_truth_and_grow_for_a_wrong_hand_eye():
    T, C = _session()
    rot, trans = axxb_residuals(T, X_TRUE, C)
    assert rot.max() < 1e-4 and trans.max() < 1e-6  # arccos resolves ~1e-6°
    wrong = X_TRUE @ make_T(np.eye(3), [0.003, 0, 0])
    assert axxb_residuals(T, wrong, C)[1].mean() > 0.5


def test_pure_translations_are_refused():
    T, C = _session(rotate=False)
    with pytest.raises(CalibrationError, match="never rotates") as e:
        calibrate_hand_eye(T, C)
    assert "tilt the camera" in str(e.value)
    assert isinstance(e.value, InputError)


def test_two_poses_are_refused():
    T, C = _session(n=2)
    with pytest.raises(CalibrationError, match="only 2 usable pose"):
        calibrate_hand_eye(T, C)


def test_rotations_about_parallel_axes_are_refused():
    T, C = _session(axis=(0, 0, 1))  # every pose only turns about the optical axis
    d = motion_diversity(T)
    assert d.axis_spread_deg < 1.0 and d.max_rotation_deg > 20
    with pytest.raises(CalibrationError, match="parallel axes"):
        check_motion(T)


def test_methods_disagreeing_beyond_the_threshold_are_refused():
    T, C = _session(arm_mm=0.2, arm_deg=0.02, pnp_mm=0.1, pnp_deg=0.03, seed=3)
    C[5] = _perturb(C[5], np.random.default_rng(9), 20.0, 3.0)  # one wild detection
    with pytest.raises(CalibrationError, match="methods disagree") as e:
        calibrate_hand_eye(T, C, max_disagreement_mm=0.05, max_disagreement_deg=0.01)
    assert "board did not move" in str(e.value)


def test_mismatched_inputs_are_refused():
    T, C = _session(n=5)
    with pytest.raises(CalibrationError, match="must pair up"):
        calibrate_hand_eye(T, C[:4])
    with pytest.raises(CalibrationError, match="unknown hand-eye method"):
        calibrate_hand_eye(T, C, method="magic")
