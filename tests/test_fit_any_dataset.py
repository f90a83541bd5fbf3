"""`fitngp fit` on a dataset from elsewhere: its table 0.95 m from the cell's scan centre, no --config.

The images are the simulated cell's own renders of two M8 parts; the dataset's base frame is then
moved (every camera pose and the truth by the same offset), as another lab's frame would be. The
field's box, the search box and the table come from the data, so the parts are found.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow  # a render, a 300-step field and a fit (minutes on 2 cores)

SCENE = """name: elsewhere
seed: 3
objects:
  - model: m8_nut
    xy: [0.44, 0.012]
    yaw_deg: 20
  - model: m8x25_hex_bolt
    xy: [0.465, -0.02]
    yaw_deg: 70
"""


def _move(ds: Path, offset: np.ndarray) -> None:
    """The other lab's frame: every pose ``offset`` away; its cameras are its own, calibrated
    (the simulated TRUE poses), so the errors below are the fit's, not our cell's hand-eye."""
    from fitngp.camera import cam_to_gl

    truth = json.loads((ds / "truth.json").read_text())
    true_cam = {int(c["view_index"]): np.asarray(c["base_T_cam"], float) for c in truth["cameras"]}
    doc = json.loads((ds / "transforms.json").read_text())
    for f in doc["frames"]:
        T = cam_to_gl(true_cam[int(f["fitngp"]["view_index"])])
        T[:3, 3] += offset
        f["transform_matrix"] = T.tolist()
    (ds / "transforms.json").write_text(json.dumps(doc))
    for o in truth["objects"]:
        for k in range(3):
            o["base_T_obj"][k][3] += float(offset[k])
    for c in truth.get("cameras", []):
        for k in range(3):
            c["base_T_cam"][k][3] += float(offset[k])
    (ds / "truth.json").write_text(json.dumps(truth))


def test_fit_finds_the_objects_of_a_dataset_recorded_elsewhere_with_no_config(tmp_path, capsys):
    from fitngp.cli import main

    (tmp_path / "scene.yaml").write_text(SCENE)
    ds = tmp_path / "ds"
    assert main(["sim", "render", "--scene", str(tmp_path / "scene.yaml"), "--views", "20", "--out", str(ds)]) == 0
    _move(ds, np.array([-0.75, 0.6, 0.0]))
    capsys.readouterr()
    out = tmp_path / "out"
    rc = main(["fit", str(ds), "--objects", str(ROOT / "config" / "objects" / "m8.yaml"), "--out", str(out),
               "--steps", "300", "--budget", "3000", "--truth", str(ds / "truth.json")])
    printed = capsys.readouterr().out
    assert rc == 0, printed
    assert re.search(r"truth: 2/2 found, 0 wrong model, 0 phantoms", printed), printed
    field = json.loads((out / "field" / "field.json").read_text())
    assert field["box_min"][0] < -0.29 < field["box_max"][0] and field["box_min"][1] < 0.6 < field["box_max"][1]
    for o in json.loads((out / "poses.json").read_text())["objects"]:
        # one part is 2.25 mm off since the local fields' distortion loss (1.23 mm with
        # field.local_lambda_distortion 0): its sharper surface sits a little off on 20 views and
        # 300 steps; the M8 row's absolute translation moved the same way (docs/field.md)
        assert o["error"]["translation_mm"] < 2.5 and o["error"]["rotation_deg"] < 5.0, o
