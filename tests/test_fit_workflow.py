"""The fit's workflow (fitngp.fitting.workflow): the pieces both `fitngp fit` and the cell's stages call."""

from types import SimpleNamespace

import numpy as np

from fitngp.fitting.config import FitConfig
from fitngp.fitting.workflow import overlay_views, proposals_from_json, reference_view, search_box


def _dataset(heights):
    frames = []
    for z in heights:
        T = np.eye(4)
        T[2, 3] = z
        frames.append(SimpleNamespace(base_T_cam=T))
    return _Frames(frames)


class _Frames:
    def __init__(self, frames):
        self.frames = frames

    def __len__(self):
        return len(self.frames)


def test_overlays_always_include_the_reference_view():
    ds = _dataset([0.1] * 40 + [0.5] + [0.1] * 37)  # the most top-down view is 40
    assert reference_view(ds) == 40
    assert overlay_views(ds, 3) == [0, 40, 77]
    assert overlay_views(ds, 1) == [40]
    small = _dataset([0.16, 0.14, 0.14])
    assert overlay_views(small, 2) == [0, 2]  # two views, not the reference twice
    assert overlay_views(small, 9) == [0, 1, 2]


def test_search_box_is_around_the_scan_centre_and_inside_the_field():
    cfg = FitConfig()
    lo, hi = search_box(SimpleNamespace(box=None), cfg, (0.5, 0.1, 0.0), 0.02)
    assert np.allclose((lo[:2] + hi[:2]) / 2, [0.5, 0.1]) and lo[2] == 0.02
    assert np.isclose(hi[2] - lo[2], cfg.search_height_m)
    clipped, _ = search_box(SimpleNamespace(box=([0.49, -1, -1], [1, 1, 1])), cfg, (0.5, 0.1, 0.0), 0.02)
    assert clipped[0] == 0.49


def test_proposals_round_trip_through_json():
    from fitngp.fitting.proposals import Proposal

    p = Proposal(centre=np.array([0.4, 0.0, 0.01]), extent=np.array([0.01, 0.02, 0.005]), volume_mm3=12.0, label=3)
    (q,) = proposals_from_json([p.to_json()])
    assert np.allclose(q.centre, p.centre) and np.allclose(q.extent, p.extent) and q.label == 3


def test_fragments_of_one_part_merge_into_one_proposal_when_asked():
    """Two blobs 2 mm apart (one part whose field came out in two pieces): two clusters by default,
    one with ``merge`` wider than the gap; a third blob 20 mm away stays apart."""
    import torch

    from fitngp.fitting.proposals import propose_from_density

    class Blobs:
        device = torch.device("cpu")

        def density(self, p):
            c = torch.tensor([[0.0, 0.0, 0.004], [0.008, 0.0, 0.004], [0.030, 0.0, 0.004]])
            d = torch.cdist(p, c).min(1).values
            return torch.where(d < 0.003, torch.full_like(d, 1e5), torch.zeros_like(d))

    lo, hi = np.array([-0.01, -0.01, 0.0]), np.array([0.04, 0.01, 0.01])
    apart, _ = propose_from_density(Blobs(), lo, hi, 0.0, voxel=0.0005, min_volume_mm3=1.0)
    merged, _ = propose_from_density(Blobs(), lo, hi, 0.0, voxel=0.0005, min_volume_mm3=1.0, merge=0.003)
    assert len(apart) == 3 and len(merged) == 2
    big = max(merged, key=lambda p: p.volume_mm3)
    assert abs(big.centre[0] - 0.004) < 0.001 and big.extent[0] > 0.013


def test_a_cluster_with_nothing_under_it_is_set_aside_as_floating():
    """Parts rest on the table or on a part they touch: a blob 40 mm up in the air (a floater of the
    field, as they form near the box's top) is not proposed; a part on the table, and a block with a
    second block stacked on it (one cluster), are."""
    import torch

    from fitngp.fitting.workflow import propose

    class Scene:
        device = torch.device("cpu")
        table_z = 0.0
        box = (np.array([0.35, -0.05, 0.0]), np.array([0.55, 0.05, 0.08]))

        def density(self, p):
            on_table = torch.cdist(p, torch.tensor([[0.42, 0.0, 0.004]])).min(1).values < 0.004
            stack = ((p[:, 0] - 0.48).abs() < 0.005) & (p[:, 1].abs() < 0.005) & (p[:, 2] < 0.03)
            floater = torch.cdist(p, torch.tensor([[0.45, 0.03, 0.045]])).min(1).values < 0.004
            return torch.where(on_table | stack | floater, torch.full_like(p[:, 0], 1e5), torch.zeros_like(p[:, 0]))

    cfg = FitConfig(proposal_voxel_m=0.001, table_from_density=False)
    found = propose(Scene(), cfg, (0.45, 0.0, 0.0), 0.0)
    centres = sorted(round(float(p.centre[0]), 2) for p in found.proposals)
    assert centres == [0.42, 0.48]
    assert len(found.floating) == 1 and abs(found.floating[0].centre[2] - 0.045) < 0.002
    assert found.ignored().endswith("1 floating cluster ignored)")
    assert found.to_json()["floating"][0]["centre_m"][1] == found.floating[0].centre[1]
    off = propose(Scene(), FitConfig(proposal_voxel_m=0.001, table_from_density=False, max_float_m=0.0),
                  (0.45, 0.0, 0.0), 0.0)
    assert len(off.proposals) == 3 and not off.floating


def test_an_unexplained_cluster_gets_the_fittest_model_of_its_own_size():
    """A part the field rendered poorly: its own model scores under min_fitness, a small nut sunk in
    its densest matter scores more and is withdrawn by the volume check. With
    ``fit.fallback_min_fitness`` the cluster takes the fittest model whose volume matches it (not
    the nut, not a model twice too large), and a cluster already explained keeps its object."""
    from types import SimpleNamespace

    import trimesh

    from fitngp.fitting.config import FitConfig
    from fitngp.fitting.models import model_from_mesh
    from fitngp.fitting.optimise import _fallback
    from fitngp.fitting.results import Candidate, FitResult

    nut = model_from_mesh(trimesh.creation.box((5.5, 5.5, 2.4)), "small_nut", "none", units_to_m=1e-3)
    block = model_from_mesh(trimesh.creation.box((20.0, 20.0, 10.0)), "block", "none", units_to_m=1e-3)
    slab = model_from_mesh(trimesh.creation.box((40.0, 40.0, 10.0)), "slab", "none", units_to_m=1e-3)
    models = [nut, block, slab]

    def at(x):
        T = np.eye(4)
        T[:3, 3] = [x, 0.0, 0.005]
        return T

    # proposal 0: a block-sized cluster nothing explains; proposal 1: a nut, already fitted
    proposals = [SimpleNamespace(volume_mm3=4000.0), SimpleNamespace(volume_mm3=80.0)]
    cands = [Candidate(0, at(0.40), 0.45, 0, nut, 1), Candidate(1, at(0.40), 0.24, 0, block, 2),
             Candidate(2, at(0.40), 0.28, 0, slab, 3), Candidate(0, at(0.50), 0.6, 1, nut, 4),
             Candidate(1, at(0.50), 0.25, 1, block, 5)]
    kept = [FitResult("small_nut_1", "small_nut", 0, at(0.50), 0.6, 0.6, nut.symmetry, proposal=1, hypothesis=4)]
    cfg = FitConfig(fallback_min_fitness=0.2)
    report: dict = {}
    out = _fallback(cands, list(kept), proposals, models, [None, None, None], cfg, report)
    assert [(r.model, r.proposal, r.model_from) for r in out] == [("small_nut", 1, "field"), ("block", 0, "volume")]
    assert report["fallback"] == [{"proposal": 0, "model": "block", "fitness": 0.24}]
    # under the floor nothing is added
    assert _fallback(cands, list(kept), proposals, models, [None] * 3, FitConfig(fallback_min_fitness=0.3), {}) == kept
