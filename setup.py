"""Packaging beyond what pyproject.toml can say: the repository's ``config/`` folder (presets,
object catalogues, part meshes) ships inside the package as ``fitngp/presets`` (found by
:func:`fitngp.resources.config_dir`), so an installed fitngp has its default config."""

from setuptools import find_packages, setup

setup(
    packages=[*find_packages(include=["fitngp", "fitngp.*"]), "fitngp.presets"],
    package_dir={"fitngp.presets": "config"},
    package_data={
        "fitngp": ["sim/scenes/*.yaml", "drivers/*.urdf", "tui/*.tcss"],
        "fitngp.presets": ["*.yaml", "**/*.yaml", "**/*.ply"],
    },
)
