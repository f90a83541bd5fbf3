"""A plain (non-editable) install carries its data: the config presets, catalogues and meshes
(``config/`` ships as ``fitngp/presets``), the scenes, the URDF and the UI's stylesheet, and the
installed package finds its default config from any folder.

The wheel is built from a copy of the sources and unpacked instead of installed (an install is
the wheel unpacked into site-packages), which keeps this test to seconds."""

import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _wheel(tmp_path: Path) -> Path:
    src = tmp_path / "src"
    src.mkdir()
    for name in ("setup.py", "pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, src / name)
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
    shutil.copytree(ROOT / "fitngp", src / "fitngp", ignore=ignore)
    shutil.copytree(ROOT / "config", src / "config", ignore=ignore)
    out = tmp_path / "dist"
    cmd = [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(out), str(src)]
    r = subprocess.run([*cmd, "--no-build-isolation"], capture_output=True, text=True, timeout=300)
    if r.returncode != 0:  # this environment's setuptools cannot build it: let pip fetch the build backend
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    (wheel,) = out.glob("fitngp-*.whl")
    return wheel


def test_the_wheel_carries_the_data_and_finds_the_default_config_from_any_folder(tmp_path):
    wheel = _wheel(tmp_path)
    names = set(zipfile.ZipFile(wheel).namelist())
    shipped = {f"fitngp/presets/{p.relative_to(ROOT / 'config').as_posix()}"
               for p in (ROOT / "config").rglob("*") if p.is_file()}
    assert shipped and shipped <= names, sorted(shipped - names)
    scenes = {f"fitngp/sim/scenes/{p.name}" for p in (ROOT / "fitngp" / "sim" / "scenes").glob("*.yaml")}
    assert scenes <= names and "fitngp/drivers/ur5e.urdf" in names and "fitngp/tui/fitngp.tcss" in names
    assert "fitngp/cli/__init__.py" in names and "fitngp/presets/sim.yaml" in names

    site = tmp_path / "site"
    zipfile.ZipFile(wheel).extractall(site)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    env = {**os.environ, "PYTHONPATH": str(site)}
    code = ("import fitngp, sys; from fitngp.config import load_config; c = load_config(); "
            "cat = c.resolve(c.objects.catalogue); demo = load_config('config/demo.yaml'); "
            "print(fitngp.__file__); print(c.source); print(cat, cat.is_file()); print(demo.source)")
    r = subprocess.run([sys.executable, "-c", code], cwd=elsewhere, env=env, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    pkg, source, catalogue, demo = r.stdout.strip().splitlines()
    assert pkg.startswith(str(site)), pkg  # the unpacked package, not the checkout
    assert source == str(site / "fitngp" / "presets" / "sim.yaml")
    assert catalogue == f"{site / 'fitngp' / 'presets' / 'objects' / 'm8.yaml'} True"
    assert demo == str(site / "fitngp" / "presets" / "demo.yaml")
    for argv, expect in ((["config"], "presets/sim.yaml: ok"), (["run", "--headless", "--sim", "--help"], "--resume")):
        r = subprocess.run([sys.executable, "-m", "fitngp.cli", *argv], cwd=elsewhere, env=env,
                           capture_output=True, text=True, timeout=120)
        assert r.returncode == 0 and expect in r.stdout, (argv, r.stdout, r.stderr)
