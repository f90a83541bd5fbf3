"""The field's building blocks: trilinear grid, resampling, SE(3) corrections, renderer sums."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from scipy.spatial.transform import Rotation

from fitngp.fitting.field.grid import DenseGrid, Texture2D
from fitngp.fitting.field.model import FieldModel, RayBundle, _cell_max, _dilate, _distortion
from fitngp.fitting.field.poses import PoseCorrections, predict_corrections, rotvec_to_matrix


def test_trilinear_grid_reproduces_a_linear_function_and_resamples_exactly():
    lo, hi = torch.tensor([0.0, -0.1, 0.0]), torch.tensor([0.2, 0.1, 0.05])
    g = DenseGrid(lo, hi, 0.01, 2)
    p = g.vertex_points()
    coef = torch.tensor([[1.0, -2.0], [3.0, 0.5], [-1.0, 4.0]])
    g.data.data.copy_(p @ coef + torch.tensor([0.1, -0.2]))
    q = torch.rand(1000, 3) * (hi - lo) + lo
    assert torch.allclose(g(q), q @ coef + torch.tensor([0.1, -0.2]), atol=1e-5)
    fine = g.resampled(0.004)
    assert torch.allclose(fine(q), g(q), atol=1e-5)


def test_grid_gradient_matches_finite_differences():
    g = DenseGrid(torch.zeros(3), torch.ones(3) * 0.1, 0.02, 1, init_std=1.0)
    q = torch.rand(50, 3) * 0.1
    g(q).sum().backward()
    grad = g.data.grad.clone()
    # the gradient of a sum of interpolations w.r.t. each vertex is the sum of its weights
    idx, w = g._corners(q)
    expect = torch.zeros_like(grad[:, 0]).index_add(0, idx.reshape(-1), w.reshape(-1))
    assert torch.allclose(grad[:, 0], expect, atol=1e-6)


def test_table_texture_is_bilinear_with_the_gradient_of_its_weights():
    tex = Texture2D(torch.tensor([0.3, -0.15]), torch.tensor([0.6, 0.15]), 0.01, 2)
    X, Y = tex.shape
    gx = torch.linspace(0.3, 0.6, X)[:, None].expand(X, Y)
    gy = torch.linspace(-0.15, 0.15, Y)[None, :].expand(X, Y)
    tex.data.data.copy_(torch.stack([2 * gx - gy, gx + 3 * gy + 1], -1).reshape(-1, 2))
    q = (torch.rand(500, 2) * 0.3 + torch.tensor([0.3, -0.15])).requires_grad_()
    out = tex(q)
    assert torch.allclose(out, torch.stack([2 * q[:, 0] - q[:, 1], q[:, 0] + 3 * q[:, 1] + 1], 1), atol=1e-5)
    out[:, 0].sum().backward()
    assert torch.allclose(q.grad, torch.tensor([2.0, -1.0]).expand(500, 2), atol=1e-3)
    # each texel's gradient is the sum of the bilinear weights it got
    assert abs(float(tex.data.grad[:, 0].sum()) - 500.0) < 1e-3 and float(tex.data.grad[:, 1].abs().sum()) == 0.0


def test_occupancy_cell_max_and_dilation_are_the_max_pools():
    g = torch.Generator().manual_seed(0)
    for shape in [(31, 17, 9), (2, 2, 2), (5, 1, 3), (1, 1, 1), (40, 3, 1)]:
        v = torch.rand(shape, generator=g) ** 8 * 100
        if min(shape) >= 2:
            assert torch.equal(_cell_max(v), F.max_pool3d(v[None, None], 2, 1)[0, 0])
        occ = torch.rand(shape, generator=g) > 0.9
        assert torch.equal(_dilate(occ), F.max_pool3d(occ.float()[None, None], 3, 1, 1)[0, 0] > 0)


def test_rotvec_matches_scipy_and_is_smooth_at_zero():
    v = np.random.default_rng(0).normal(size=(20, 3)) * 0.5
    v[0] = 0.0
    v[1] = 1e-5
    R = rotvec_to_matrix(torch.tensor(v, dtype=torch.float64)).numpy()
    assert np.allclose(R, Rotation.from_rotvec(v).as_matrix(), atol=1e-9)
    phi = torch.zeros(1, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: rotvec_to_matrix(x), (phi,))


def test_pose_clamp_and_prediction():
    T = np.tile(np.eye(4), (3, 1, 1))
    pc = PoseCorrections(T)
    pc.rho.data[:] = torch.tensor([[0.05, 0, 0], [0.001, 0, 0], [0, 0, 0]])
    pc.phi.data[:] = torch.tensor([[0, 0, 0.2], [0, 0, 0.001], [0, 0, 0]])
    hits = pc.clamp_(0.01, np.radians(2.0))
    assert hits == 2
    t_mm, r_deg = pc.sizes()
    assert np.allclose(t_mm, [10.0, 1.0, 0.0], atol=1e-4) and np.allclose(r_deg[:2], [2.0, np.degrees(0.001)])
    rho, phi = predict_corrections(np.array([[0, 0, 0], [1, 0, 0.0]]), np.array([[1, 0, 0], [3, 0, 0.0]]),
                                   np.zeros((2, 3)), np.array([[0.0, 0, 0], [0.5, 0, 0]]), k=2)
    assert np.allclose(rho[0], [1, 0, 0], atol=1e-4) and np.allclose(rho[1], [2, 0, 0])


def test_distortion_matches_brute_force():
    torch.manual_seed(0)
    B = 3
    rid = torch.tensor([0, 0, 0, 1, 1, 2])
    t = torch.tensor([0.1, 0.2, 0.4, 0.3, 0.5, 0.2])
    w = torch.rand(6) * 0.3
    t0 = torch.tensor([0.0, 0.1, 0.0])
    t_end = torch.tensor([1.0, 1.0, 0.5])
    t_final = 1 - torch.zeros(B).index_add(0, rid, w)
    got = _distortion(rid, t, w, t_final, t_end, 0.05, B, t0)
    for r in range(B):
        sel = rid == r
        span = t_end[r] - t0[r]
        m = torch.cat([(t[sel] - t0[r]) / span, torch.ones(1)])
        ww = torch.cat([w[sel], t_final[r:r + 1]])
        dl = torch.cat([torch.full((int(sel.sum()),), 0.05 / span), torch.zeros(1)])
        brute = (ww[:, None] * ww[None, :] * (m[:, None] - m[None, :]).abs()).sum() + (ww ** 2 * dl).sum() / 3
        assert abs(float(brute) - float(got[r])) < 1e-5


def test_empty_field_renders_the_table_at_the_plane_and_pruning_skips_samples():
    m = FieldModel([0, -0.05, 0.0], [0.1, 0.05, 0.04], 0.004, density_init=-20.0)
    o = torch.tensor([[0.05, 0.0, 0.3], [0.02, 0.01, 0.2]])
    d = torch.tensor([[0.0, 0.0, -1.0], [0.1, 0.0, -1.0]])
    d = d / d.norm(dim=1, keepdim=True)
    r = m.render(RayBundle(o, d))
    assert bool(r["on_table"].all())
    assert torch.allclose(r["t"], (o[:, 2] / -d[:, 2]), atol=1e-4)  # depth = the table plane
    assert torch.allclose(r["rgb"], torch.full((2, 3), 0.5), atol=1e-4)
    assert int(r["n_samples"]) > 0
    assert m.update_occupancy(0.01) == 0.0
    assert int(m.render(RayBundle(o, d))["n_samples"]) == 0



def test_the_two_level_sampling_keeps_exactly_the_samples_of_every_candidate(monkeypatch):
    """FieldModel.sample tests groups of samples against a coarse occupancy grown by one coarse
    cell before it tests each sample: the same (ray, t) in the same order as testing them all,
    for rays from above, grazing ones, ones from inside and outside the box, non-unit directions,
    with jitter, on an occupancy of a few small clusters (a cell or two wide) and a mostly full one."""
    import fitngp.fitting.field.model as fm

    g = torch.Generator().manual_seed(3)
    m = FieldModel([0.0, -0.05, 0.0], [0.1, 0.05, 0.04], 0.002)
    occ = torch.zeros_like(m.occupancy)
    for x, y, z in [(3, 4, 0), (20, 30, 2), (21, 30, 3), (49, 49, 19), (10, 12, 5), (30, 7, 1)]:
        occ[x, y, z] = True                    # single cells, some on the grid's edge
    occ[35:38, 20:24, 0:4] = True              # a small part
    n = 3000
    o = torch.cat([torch.rand(n, 3, generator=g) * torch.tensor([0.3, 0.3, 0.3]) + torch.tensor([-0.1, -0.15, 0.05]),
                   torch.rand(n, 3, generator=g) * torch.tensor([0.1, 0.1, 0.04]) + torch.tensor([0.0, -0.05, 0.0])])
    aim = torch.rand(2 * n, 3, generator=g) * torch.tensor([0.1, 0.1, 0.0]) + torch.tensor([0.0, -0.05, 0.0])
    d = aim - o + 0.02 * torch.randn(2 * n, 3, generator=g)
    d = d / d.norm(dim=1, keepdim=True) * torch.where(torch.rand(2 * n, 1, generator=g) < 0.3, 1.7, 1.0)
    X, Y, Z = occ.shape
    cx, cy, cz = torch.meshgrid(torch.arange(X), torch.arange(Y), torch.arange(Z), indexing="ij")
    dist = ((cx - 25.0) ** 2 + (cy - 25.0) ** 2 + (cz - 4.0) ** 2).sqrt()
    shell = (dist > 6.0) & (dist < 7.0)        # a hollow part: thin walls, empty inside
    coarse = fm.COARSE_CELLS
    for occupancy in (occ, shell):
        m.occupancy = occupancy
        m._update_top()
        t0, t1, valid, _ = m.ray_limits(o, d)
        got = {}
        for cells in (coarse, 1):              # 1: no coarse level, every candidate tested
            monkeypatch.setattr(fm, "COARSE_CELLS", cells)
            got[cells] = m.sample(o, d, t0, t1, valid, True, torch.Generator().manual_seed(9), max_candidates=1 << 16)
        assert m._coarse is not None and m._coarse[3] < 0.5     # the coarse level was used
        (r2, t2), (r1, t1s) = got[coarse], got[1]
        assert len(r1) > 100
        assert torch.equal(r1, r2) and torch.equal(t1s, t2)


def test_local_rays_focus_on_the_object():
    """A local field trains on every ray that crosses its object and a fraction of the rest."""
    from fitngp.fitting.field.data import RayTable
    from fitngp.fitting.field.train import _focus_rays

    m = FieldModel([0.0, 0.0, 0.0], [0.04, 0.04, 0.02], 0.001, density_init=-20.0)
    pts = m.density.vertex_points()
    blob = ((pts - torch.tensor([0.02, 0.02, 0.004])) ** 2).sum(-1) < 0.004 ** 2   # a 4 mm ball
    with torch.no_grad():
        m.density.data[blob.reshape(-1), 0] = 5.0
    # one camera straight above the box's centre, looking down (OpenCV: z forward = −z of the base)
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = [0.02, 0.02, 0.3]
    rng = np.random.default_rng(0)
    xy = rng.uniform(0.0, 0.04, (20000, 2))          # where each ray meets the table
    d_base = np.concatenate([xy - 0.02, np.full((len(xy), 1), -0.3)], 1)
    d_base /= np.linalg.norm(d_base, axis=1, keepdims=True)
    d_cam = d_base @ T[:3, :3]                        # R^T d, row-wise
    rays = RayTable(torch.zeros(len(xy), dtype=torch.int64), torch.tensor(d_cam, dtype=torch.float32),
                    torch.zeros(len(xy), 3, dtype=torch.uint8), torch.arange(len(xy)))
    out = _focus_rays(rays, m, T[None], other_fraction=0.25, seed=0, grow=0.0)
    kept = set(out.pixel.tolist())
    # rays through the box of the ball's solid vertices (±3 mm about the centre at a 1 mm grid)
    through = np.nonzero(np.all(np.abs(xy - 0.02) < 0.0029, axis=1))[0]
    assert through.size > 100 and all(int(i) in kept for i in through)
    far = np.nonzero(np.any(np.abs(xy - 0.02) > 0.006, axis=1))[0]
    frac = np.mean([int(i) in kept for i in far])
    assert 0.2 < frac < 0.3, frac


def test_workspace_error_sees_a_sideways_offset_that_a_turn_compensates():
    from fitngp.fitting.field.train import _pose_errors
    from fitngp.geometry import look_at

    truth = look_at(np.array([0.45, 0.0, 0.30]), np.array([0.45, 0.0, 0.0]), (1.0, 0.0, 0.0))
    box = (np.array([0.40, -0.05, 0.0]), np.array([0.50, 0.05, 0.02]))
    shifted = truth.copy()
    shifted[:3, 3] += truth[:3, 0] * 0.001   # 1 mm along the camera's x
    e = _pose_errors(np.stack([shifted]), {0: truth}, [0], box)
    assert abs(e["translation_mm_median"] - 1.0) < 1e-9 and abs(e["workspace_mm_median"] - 1.0) < 1e-6
    # turning the camera by 1 mm / 0.29 m about its y brings the workspace back; the translation
    # error stays 1 mm
    a = np.arctan(0.001 / 0.29)
    turn = np.array([[np.cos(a), 0, -np.sin(a)], [0, 1, 0], [np.sin(a), 0, np.cos(a)]])
    both = shifted.copy()
    both[:3, :3] = shifted[:3, :3] @ turn
    e2 = _pose_errors(np.stack([both]), {0: truth}, [0], box)
    assert abs(e2["translation_mm_median"] - 1.0) < 1e-9
    assert e2["workspace_mm_median"] < 0.25


def test_the_camera_error_without_the_common_motion_leaves_only_what_each_frame_has_of_its_own():
    """A hemisphere of cameras, all moved by one similarity (1 mm, 0.3°, and 0.4 % closer to the
    scan centre, as a real arm's link lengths do), two of them also by their own 0.3 mm: the raw
    median sees the common motion, the rigid one the scale, the similarity one little more than
    those two frames' pull on the least squares."""
    from fitngp.fitting.field.train import _pose_errors
    from fitngp.geometry import apply_motion, common_motion, look_at

    centre = np.array([0.45, 0.0, 0.0])
    truth = []
    for k in range(12):
        az, el = 2 * np.pi * k / 12, np.radians(45 + 10 * (k % 3))
        eye = centre + 0.3 * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        truth.append(look_at(eye, centre, (0.0, 0.0, 1.0)))
    T = np.stack(truth)
    a = np.radians(0.3)
    G = np.eye(4)
    G[:3, :3] = 0.996 * np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    G[:3, 3] = [0.001, 0.0, 0.0]
    G[:3, 3] += centre - G[:3, :3] @ centre          # scaled about the scan centre
    P = apply_motion(G, T)
    assert np.allclose(np.linalg.det(P[:, :3, :3]), 1.0)
    P[:2, :3, 3] += 0.0003 / np.sqrt(3)              # two frames' own error
    e = _pose_errors(P, dict(enumerate(T)), list(range(12)))
    assert e["translation_mm_median"] > 1.0 and e["rotation_deg_median"] > 0.25
    assert 0.3 < e["rigid_translation_mm_median"] < 1.5          # the scale: 0.4 % of 0.3 m
    assert e["similarity_translation_mm_median"] < 0.08 and e["similarity_rotation_deg_median"] < 0.01
    assert abs(e["common_scale"] - 1 / 0.996) < 3e-4
    # the fitted motion undoes the common one exactly where no frame has its own error
    Q = apply_motion(common_motion(P[2:], T[2:], scale=True), P[2:])
    assert np.abs(Q - T[2:]).max() < 1e-9
