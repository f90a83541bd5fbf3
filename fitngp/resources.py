"""Where the shipped data is: the config presets, object catalogues and part meshes.

In a source checkout they are the repository's ``config/`` folder; in an installed package (a
plain ``pip install .``) the same files are the package data ``fitngp/presets/`` (the wheel maps
``config/`` there, see ``setup.py``). ``config_dir()`` answers for both, so a path such as
``config/objects/m8.yaml`` in a config file means the same file wherever fitngp runs.
"""

from __future__ import annotations

from pathlib import Path

PACKAGE_DIR = Path(__file__).resolve().parent
CHECKOUT_ROOT = PACKAGE_DIR.parent


def config_dir() -> Path:
    """The folder of the shipped configs: ``<checkout>/config``, else the installed ``fitngp/presets``."""
    checkout = CHECKOUT_ROOT / "config"
    if (checkout / "sim.yaml").is_file():
        return checkout
    return PACKAGE_DIR / "presets"


def shipped(path: str | Path) -> Path:
    """A path as written in a config file: absolute or existing as given; ``config/...`` in the
    shipped configs; anything else relative to the checkout (as shipped)."""
    p = Path(path)
    if p.is_absolute() or p.exists():
        return p
    if p.parts and p.parts[0] == "config":
        return config_dir().joinpath(*p.parts[1:])
    return CHECKOUT_ROOT / p
