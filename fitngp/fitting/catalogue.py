"""The object catalogue: which models to look for, from a YAML file.

```yaml
objects:
  - name: m8_nut                 # model name (results are named m8_nut_1, m8_nut_2, ...)
    mesh: ../meshes/m8_nut.ply   # any format trimesh reads; relative to this file
    units: mm                    # m, cm, mm, um, in
    symmetry: dihedral:6         # none, cyclic:N, dihedral:N, revolution, revolution_flip
    axis: [0, 0, 1]              # the symmetry axis in the mesh file's frame (default its z)
    count: any                   # expected instances: a whole number, or "any"
```

A mesh may be in any frame, as its CAD export left it: the model's canonical frame (symmetry
axis z, origin at the part's centre) is computed from the mesh (``fitting.models.canonical_frame``)
and ``entry.model.file_T_model`` maps it back; poses are reported in the file's frame too
(``base_T_file`` in poses.json, :meth:`Catalogue.file_pose`).

Every mistake (a missing mesh, a mesh with no faces, a size that says the units are wrong, an
unknown symmetry, a bad count) raises ONE :class:`fitngp.errors.InputError` naming the file,
the line, the entry and the field, before any fitting starts.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from fitngp.errors import InputError
from fitngp.fitting.models import ModelError, ObjectModel, load_model
from fitngp.options import ConfigError, load_yaml

_KEYS = ("name", "mesh", "units", "symmetry", "axis", "count")


@dataclass
class CatalogueEntry:
    """One model of the catalogue and how many instances to expect (None: any number)."""

    model: ObjectModel
    count: int | None
    mesh_path: Path


@dataclass
class Catalogue:
    """The models to look for, in file order (the BOP obj_id is the index + 1)."""

    entries: list[CatalogueEntry]
    source: str = ""

    @property
    def models(self) -> list[ObjectModel]:
        return [e.model for e in self.entries]

    def index(self, name: str) -> int:
        for i, e in enumerate(self.entries):
            if e.model.name == name:
                return i
        raise KeyError(name)

    def __len__(self) -> int:
        return len(self.entries)

    def file_pose(self, name: str, base_T_obj):
        """The pose of model ``name``'s mesh-file frame for a fitted (canonical) pose ``base_T_obj``."""
        return self.entries[self.index(name)].model.to_file_frame(base_T_obj)


def load_catalogue(path: str | Path, n_points: int = 1280, seed: int = 0) -> Catalogue:
    """Read and check a catalogue YAML; load every mesh as an :class:`ObjectModel`."""
    path = Path(path)
    try:
        doc = load_yaml(path)
    except ConfigError as e:
        raise InputError(f"{path}: object catalogue: {e.reason}") from None
    items = doc.data.get("objects")

    def fail(line_path: tuple[str, ...], entry: str, field_name: str, msg: str) -> InputError:
        line = doc.line(line_path)
        where = f"{path}:{line}" if line else str(path)
        return InputError(f"{where}: objects[{entry}].{field_name}: {msg}")

    if not isinstance(items, list) or not items:
        line = doc.line(("objects",))
        where = f"{path}:{line}" if line else str(path)
        raise InputError(f"{where}: objects: expected a non-empty list of entries "
                         f"(each with {', '.join(_KEYS)})")
    entries: list[CatalogueEntry] = []
    names: set[str] = set()
    for i, item in enumerate(items):
        lp = ("objects", str(i))
        if not isinstance(item, dict):
            raise fail(lp, str(i), "(entry)", f"expected a mapping with {', '.join(_KEYS)}")
        label = f"{i}: {item.get('name', '?')}"
        for key in item:
            if key not in _KEYS:
                raise fail((*lp, str(key)), label, str(key), f"unknown key; allowed: {', '.join(_KEYS)}")
        for key in ("name", "mesh"):
            if not isinstance(item.get(key), str) or not item.get(key):
                raise fail((*lp, key), label, key, "required (a string)")
        name = item["name"]
        if name in names:
            raise fail((*lp, "name"), label, "name", f"{name!r} appears twice")
        names.add(name)
        units = item.get("units", None)
        if units is None:
            raise fail(lp, label, "units", "required: the mesh's length units (m, cm, mm, um, in); "
                       "CAD meshes are usually mm")
        count = item.get("count", "any")
        if count == "any" or count is None:
            count_v = None
        elif isinstance(count, int) and not isinstance(count, bool) and count >= 0:
            count_v = count
        else:
            raise fail((*lp, "count"), label, "count", f"expected a whole number >= 0 or \"any\", got {count!r}")
        mesh_path = (path.parent / item["mesh"]).resolve()
        axis = item.get("axis")
        if axis is not None:
            if (not isinstance(axis, list) or len(axis) != 3
                    or not all(isinstance(a, (int, float)) and not isinstance(a, bool) for a in axis)):
                raise fail((*lp, "axis"), label, "axis", f"expected [x, y, z], a direction in the mesh file's frame, "
                           f"got {axis!r}")
        try:
            model = load_model(mesh_path, name=name, symmetry=item.get("symmetry", "none"), units=str(units),
                               n_points=n_points, seed=seed, axis=axis)
        except ModelError as e:
            key = e.field if e.field in item else ("mesh" if e.field == "mesh" else e.field)
            raise fail((*lp, key), label, e.field, str(e)) from None
        entries.append(CatalogueEntry(model, count_v, mesh_path))
    return Catalogue(entries, str(path))
