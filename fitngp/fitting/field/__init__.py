"""The radiance field: dense grids on the table's workspace, pose refinement, density queries.

Public API::

    train_field(dataset, config, out_dir, progress=None, should_stop=None, region=None, resume=False)
        -> (Field, report dict)
    train_local_field(dataset, box_min, box_max, config, poses=None, init_from=None, budget_s=20.0, ...)
        -> (FieldModel, report dict)
    load_field(dir) -> Field
    Field.density(points (N,3) m) -> (N,) σ 1/m   (satisfies fitting.density.DensityField)
    Field.render(base_T_cam, intrinsics) -> {"rgb", "depth", "depth_mean", "opacity"}
    Field.bake(box_min, box_max, voxel) -> BakedDensity
    Field.export_mesh(path, voxel=0.0005)

See docs/field.md for the design and the measurements behind it.
"""

from fitngp.fitting.field.field import BakedDensity, Field, load_field
from fitngp.fitting.field.train import FieldProgress, propose_boxes, train_field, train_local_field

__all__ = ["BakedDensity", "Field", "FieldProgress", "load_field", "propose_boxes", "train_field",
           "train_local_field"]
