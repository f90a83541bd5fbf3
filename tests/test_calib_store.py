"""Saving and loading: the hand-eye YAML and the intrinsics in OpenCV's YAML layout."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation

from fitngp.calibration.store import load_hand_eye, load_intrinsics, save_hand_eye, save_intrinsics
from fitngp.camera import Intrinsics
from fitngp.errors import InputError
from fitngp.geometry import make_T


def test_hand_eye_round_trip_with_provenance(tmp_path):
    X = make_T(Rotation.from_euler("xyz", [1, 2, 3], degrees=True).as_matrix(), [0.001, -0.06, 0.04])
    path = save_hand_eye(tmp_path / "hand_eye.yaml", X, "tsai", {"axxb_translation_mm": np.float64(0.3)},
                         camera_serial="184430102111AB2100")
    doc = yaml.safe_load(path.read_text())
    assert set(doc["tcp_T_cam"]) == {"translation_m", "quaternion_xyzw", "rotation_matrix"}
    assert doc["method"] == "tsai" and doc["camera_serial"] == "184430102111AB2100" and doc["date"]
    back = load_hand_eye(path)
    assert np.allclose(back.tcp_T_cam, X, atol=1e-12)
    assert back.residuals["axxb_translation_mm"] == pytest.approx(0.3)


def test_a_corrupt_hand_eye_file_is_refused(tmp_path):
    path = save_hand_eye(tmp_path / "he.yaml", np.eye(4), "park")
    doc = yaml.safe_load(path.read_text())
    doc["tcp_T_cam"]["quaternion_xyzw"] = [0.0, 0.0, 0.7071068, 0.7071068]
    path.write_text(yaml.safe_dump(doc))
    with pytest.raises(InputError, match="disagree"):
        load_hand_eye(path)
    with pytest.raises(InputError, match="no such hand-eye file"):
        load_hand_eye(tmp_path / "missing.yaml")


def test_intrinsics_in_opencv_layout(tmp_path):
    K = Intrinsics(600.5, 601.25, 321.5, 238.75, 640, 480, (-0.1, 0.02, 0.0, 0.0, 0.0))
    path = save_intrinsics(tmp_path / "intrinsics.yaml", K, rms_px=0.07, camera_serial="sim")
    assert path.read_text().startswith("%YAML")  # OpenCV 4 writes "%YAML:1.0", OpenCV 5 "%YAML 1.2"
    assert "!!opencv-matrix" in path.read_text()
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)  # any OpenCV program reads it
    assert np.allclose(fs.getNode("camera_matrix").mat(), K.K)
    assert fs.getNode("avg_reprojection_error").real() == pytest.approx(0.07)
    fs.release()
    assert load_intrinsics(path) == K
