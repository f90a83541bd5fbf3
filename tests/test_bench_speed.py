"""``fitngp bench speed`` and ``bench/gpu_check.sh``: the table of a job timed stage by stage per
device with what each stage reached, and the GPU check run end to end on CPU on a tiny config —
as on a bare machine too (no arm simulator, a stored scan) — and its refusals, each with its
own exit code and message."""

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "bench" / "gpu_check.sh"
TINY = ROOT / "tests" / "data" / "speed_tiny.yaml"
SIM_PACKAGES = ("pinocchio", "ruckig", "manifold3d", "shapely", "mapbox_earcut")
# what else the GPU machine's python lacks (docs: its package list); trimesh and embreex come as wheels
BARE = SIM_PACKAGES + ("textual", "textual_image", "mitsuba", "drjit", "ray", "rtree", "rtde_control", "rtde_receive",
                       "dashboard_client", "depthai", "serial")


def _block(tmp_path: Path, modules: tuple[str, ...]) -> str:
    """A folder whose sitecustomize makes ``modules`` unimportable (as on a bare GPU machine)."""
    d = tmp_path / f"block_{len(modules)}_{modules[0]}"
    d.mkdir()
    (d / "sitecustomize.py").write_text("import sys\n" + "".join(f"sys.modules[{m!r}] = None\n" for m in modules))
    return str(d)


def _script(tmp_path: Path, *args: str, block: tuple[str, ...] = (), out: Path | None = None,
            timeout: float = 600, hide_gpus: bool = False) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("OUT", "PYTHONPATH")}
    env["PYTHON"] = sys.executable
    if hide_gpus:  # torch then sees no CUDA device, on a GPU machine too
        env["CUDA_VISIBLE_DEVICES"] = ""
    if out is not None:
        env["OUT"] = str(out)
    if block:
        env["PYTHONPATH"] = _block(tmp_path, block)
    return subprocess.run(["bash", str(SCRIPT), "--work", str(tmp_path / "work"), *args], env=env,
                          capture_output=True, text=True, timeout=timeout)


@pytest.mark.slow
def test_gpu_check_runs_end_to_end_on_cpu_and_on_a_stored_scan_without_the_arm_simulator(tmp_path):
    out = tmp_path / "out"
    p = _script(tmp_path, "--device", "cpu", "--config", str(TINY), "--scan", "sim", "--cap", "1200", out=out)
    log = p.stdout + p.stderr
    assert p.returncode == 0, log
    assert "torch.cuda.is_available() = False" in log or "torch.cuda.is_available() = True" in log
    assert "scan: the simulated cell scans here" in log
    assert sorted(x.name for x in out.iterdir()) == ["gpu_check.log", "speed.json", "speed.md"]
    md = (out / "speed.md").read_text()
    for row in ("scan: arm time", "field: training (step budget)", "proposals", "fit (all objects",
                "whole job on a real cell"):
        assert row in md
    raw = json.loads((out / "speed.json").read_text())
    (first,) = raw["devices"]
    # the step budget, not the clock, ends the field: 60 steps (the tiny config's max_steps)
    assert first["device"] == "cpu" and first["field"]["steps"] == 60 == first["budget"]["max_steps"]
    assert first["field"]["stopped_by"] == "max_steps" and "60/60 steps" in md
    assert first["truth"]["objects"] == 5 and raw["scan"]["views"] == 12 and not raw["scan"]["stored"]
    scan = tmp_path / "work" / "speed" / "scan"
    assert (scan / "scan.json").is_file() and (scan / "scan" / "transforms.json").is_file()

    # a bare machine: no arm simulator (nor the UI, the renderer, Ray, the vendor SDKs), so the check
    # runs the field and the fit on the stored scan
    out2 = tmp_path / "out2"
    p = _script(tmp_path, "--device", "cpu", "--config", str(TINY), "--scan", str(scan), "--cap", "1200", "--work",
                str(tmp_path / "work2"), block=BARE, out=out2)
    log = p.stdout + p.stderr
    assert p.returncode == 0, log
    assert f"scan: the stored one in {scan}" in log
    again = json.loads((out2 / "speed.json").read_text())
    assert again["scan"]["stored"] and again["scan"]["arm_time_s"] == raw["scan"]["arm_time_s"]
    # the same scan, device and step budget give the same field, step for step
    assert again["devices"][0]["field"]["steps"] == 60
    assert again["devices"][0]["field"]["held_out_psnr"] == first["field"]["held_out_psnr"]
    assert "(stored scan)" in (out2 / "speed.md").read_text()


def test_gpu_check_refuses_cuda_where_torch_sees_none(tmp_path):
    p = _script(tmp_path, out=tmp_path / "out", hide_gpus=True)
    assert p.returncode == 4, p.stdout + p.stderr
    assert "torch.cuda.is_available() = False" in p.stdout
    assert "--device cuda asked for, but this torch sees no CUDA GPU: nothing run" in p.stdout
    assert "torch.cuda.is_available() = False" in (tmp_path / "out" / "gpu_check.log").read_text()


def test_gpu_check_without_torch_says_so_and_runs_nothing(tmp_path):
    p = _script(tmp_path, block=("torch",))
    assert p.returncode == 3, p.stdout + p.stderr
    assert f"torch: NOT importable by {sys.executable}" in p.stdout and "nothing run" in p.stdout


def test_gpu_check_says_which_package_is_missing_and_runs_nothing(tmp_path):
    p = _script(tmp_path, "--device", "cpu", block=("embreex",))
    assert p.returncode == 3, p.stdout + p.stderr
    assert "missing for the field and the fit: embreex" in p.stdout
    assert not (tmp_path / "work" / "speed").exists()


def test_gpu_check_without_a_scan_or_the_arm_simulator_says_how_to_make_one(tmp_path):
    p = _script(tmp_path, "--device", "cpu", "--scan", "sim", block=SIM_PACKAGES)
    assert p.returncode == 5, p.stdout + p.stderr
    assert "missing: pinocchio ruckig manifold3d shapely mapbox_earcut" in p.stdout
    assert "bash bench/gpu_check.sh --prepare (then carry .whl and .gpu_check/scan)" in p.stdout


def _device_run(device: str, steps: int, psnr: float, found: int, secs: dict) -> dict:
    return {"device": device, "stages_s": secs,
            "field": {"steps": steps, "stopped_by": "max_steps", "held_out_psnr": psnr, "rays_per_s": 22277.5,
                      "samples_per_s": 126670.4, "samples_per_ray": 2.43},
            "local_fields": [{"steps": 60}, {"steps": 41}],
            "budget": {"max_steps": 800, "local_steps": 60, "cap_s": 600.0},
            "fit": {"proposals": 5, "results": 5,
                    "seconds": {"bake": 1.1, "optimise": 17.44, "polish": 7.67, "spin": 31.58, "total": 57.8}},
            "truth": {"objects": 5, "found": found, "median_translation_mm": 0.681, "median_rotation_deg": 1.404,
                      "pairs_median_mm": 1.2, "pairs_median_deg": 1.7}}


def test_speed_table_puts_each_device_and_what_it_reached_side_by_side():
    from fitngp.bench.speed import device_cells, fit_seconds, fit_seconds_per_object, speed_table

    scan = {"arm_time_s": 56.9, "scan_wall_s": 30.2, "views": 78, "resolution": [640, 480],
            "made_on": {"cpu": "AMD EPYC"}, "stored": True}
    cpu = _device_run("cpu", 800, 27.78, 5, {"field": 250.0, "propose": 3.1, "fit": 58.39})
    gpu = _device_run("cuda", 800, 27.9, 5, {"field": 20.0, "propose": 1.0, "fit": 35.0})
    cells = device_cells(cpu, 56.9)
    assert cells["field"] == ("250.0 s", "800/800 steps, PSNR 27.78 dB; 2 local fields, 41–60 of 60 steps")
    assert cells["fit"][0] == "58.4 s"
    assert cells["fit"][1].startswith("5/5 found, median 0.68 mm / 1.40°; 11.6 s/object (bake 1.1")
    assert cells["total"][0] == "311.5 s" and cells["job"][0] == "368.4 s"
    table = speed_table(scan, [("cuda (H100)", gpu), ("cpu (AMD EPYC, 2 cores) (stored)", cpu)])
    lines = table.splitlines()
    assert lines[0] == "| stage | cuda (H100) | reached | cpu (AMD EPYC, 2 cores) (stored) | reached |"
    assert "| scan: arm time (trajectories + settle + capture, planned) | 56.9 s | 78 views |  |  |" in table
    assert "on AMD EPYC (stored scan)" in table
    assert "| field: training (step budget) | 20.0 s | 800/800 steps, PSNR 27.90 dB" in table
    assert "| 250.0 s | 800/800 steps, PSNR 27.78 dB" in table
    # a field the wall-clock cap stopped says so; nothing found has no median
    capped = _device_run("cpu", 312, 24.0, 0, {"field": 600.0, "propose": 2.0, "fit": 0.5})
    capped["field"]["stopped_by"] = "time_cap"
    capped["truth"].update(median_translation_mm=float("nan"), median_rotation_deg=float("nan"))
    c = device_cells(capped)
    assert c["field"][1].startswith("312/800 steps (stopped by the 600 s cap)")
    assert c["fit"][1].startswith("0/5 found, median - mm / -°") and c["job"][0] == "- s"
    assert fit_seconds({"seconds": 12.5}) == 12.5 and math.isnan(fit_seconds({}))
    assert math.isnan(fit_seconds_per_object({"seconds": 3.0, "results": 0}))


def test_speed_devices_and_stored_scans_are_checked_before_anything_runs(tmp_path):
    import torch

    from fitngp.bench.speed import read_scan, resolve_devices
    from fitngp.errors import InputError

    assert resolve_devices("cpu") == ["cpu"]
    assert resolve_devices(None) == (["cpu", "cuda"] if torch.cuda.is_available() else ["cpu"])
    with pytest.raises(InputError, match="expected cpu, cuda, cuda:N"):
        resolve_devices("gpu")
    if not torch.cuda.is_available():
        with pytest.raises(InputError, match="sees no CUDA GPU"):
            resolve_devices("cpu,cuda:0")
    with pytest.raises(InputError, match="no scan here"):
        read_scan(tmp_path)
    (tmp_path / "scan").mkdir()
    (tmp_path / "scan" / "transforms.json").write_text("{}")
    (tmp_path / "scan.json").write_text(json.dumps({"arm_time_s": 5.0}))
    assert read_scan(tmp_path) == (tmp_path / "scan", {"arm_time_s": 5.0})
    assert read_scan(tmp_path / "scan") == (tmp_path / "scan", {"arm_time_s": 5.0})


def test_a_scan_carried_as_lossless_webp_reads_the_same_pixels(tmp_path):
    import numpy as np

    from fitngp.bench.speed import webp_scan
    from fitngp.io import read_image, write_image

    rng = np.random.default_rng(0)
    imgs = [rng.integers(0, 256, (48, 64, 3), dtype=np.uint8) for _ in range(2)]
    (tmp_path / "images").mkdir()
    for k, img in enumerate(imgs):
        write_image(tmp_path / "images" / f"frame_{k:04d}.png", img)
    frames = [{"file_path": f"images/frame_{k:04d}.png", "fitngp": {"view_index": k}} for k in range(2)]
    (tmp_path / "transforms.json").write_text(json.dumps({"fl_x": 50.0, "frames": frames}))
    before, after = webp_scan(tmp_path)
    doc = json.loads((tmp_path / "transforms.json").read_text())
    assert [f["file_path"] for f in doc["frames"]] == ["images/frame_0000.webp", "images/frame_0001.webp"]
    assert doc["fl_x"] == 50.0 and doc["frames"][1]["fitngp"] == {"view_index": 1}
    assert sorted(p.name for p in (tmp_path / "images").iterdir()) == ["frame_0000.webp", "frame_0001.webp"]
    for k, img in enumerate(imgs):
        assert np.array_equal(read_image(tmp_path / doc["frames"][k]["file_path"]), img)
    assert before > 0 and after > 0
    assert webp_scan(tmp_path)[0] == 0   # already WebP: nothing to do
