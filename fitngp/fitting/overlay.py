"""Overlays: each fitted model's silhouette in magenta over a captured view (as in the paper).

The mesh is projected with OpenCV (``cv2.projectPoints``, with the camera's distortion) and its
triangles are filled one by one (``cv2.fillConvexPoly``: a triangle is convex, and filling them
apart avoids the even-odd holes a single ``fillPoly`` over overlapping triangles leaves).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fitngp.camera import Intrinsics
from fitngp.geometry import invert

MAGENTA = (255, 0, 255)


def silhouette_mask(mesh_vertices: np.ndarray, faces: np.ndarray, base_T_obj: np.ndarray, base_T_cam: np.ndarray,
                    intrinsics: Intrinsics, near: float = 0.01) -> np.ndarray:
    """(H, W) bool: pixels covered by the posed mesh (vertices in the model frame, m)."""
    import cv2

    cam_T_obj = invert(np.asarray(base_T_cam, float)) @ np.asarray(base_T_obj, float)
    v_cam = mesh_vertices @ cam_T_obj[:3, :3].T + cam_T_obj[:3, 3]
    mask = np.zeros((intrinsics.height, intrinsics.width), np.uint8)
    front = v_cam[:, 2] > near
    if not front.any():
        return mask.astype(bool)
    px, _ = cv2.projectPoints(v_cam.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), intrinsics.K,
                              np.asarray(intrinsics.dist, float))
    px = px.reshape(-1, 2)
    ok_face = front[faces].all(axis=1)
    tri = np.round(px[faces[ok_face]] * 16).astype(np.int32)  # 4 fractional bits: sub-pixel edges
    lim = 16 * 4 * max(intrinsics.width, intrinsics.height)
    tri = tri[(np.abs(tri) < lim).all(axis=(1, 2))]
    for t in tri:
        cv2.fillConvexPoly(mask, t, 1, lineType=cv2.LINE_8, shift=4)
    return mask.astype(bool)


def draw_overlay(image: np.ndarray, masks: list[np.ndarray], labels: list[str] | None = None,
                 alpha: float = 0.55) -> np.ndarray:
    """The image with each mask blended in magenta, outlined, and labelled at its centre."""
    import cv2

    out = image.astype(np.float32).copy()
    colour = np.array(MAGENTA, np.float32)
    for m in masks:
        out[m] = (1 - alpha) * out[m] + alpha * colour
    out8 = np.clip(out, 0, 255).astype(np.uint8)
    for k, m in enumerate(masks):
        if not m.any():
            continue
        contours, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(out8, contours, -1, MAGENTA, 1)
        if labels:
            v, u = np.nonzero(m)
            cv2.putText(out8, labels[k], (int(u.mean()) + 8, int(v.mean())), cv2.FONT_HERSHEY_SIMPLEX, 0.35,
                        (255, 255, 255), 1, cv2.LINE_AA)
    return out8


def write_overlays(out_dir: str | Path, dataset, results: list, models: dict, views: list[int] | None = None,
                   ) -> list[Path]:
    """Overlay PNGs of the fitted results over some of the dataset's views; returns the paths.

    ``models``: model name → :class:`~fitngp.fitting.models.ObjectModel`; ``views``: frame indices
    (default: four spread over the dataset).
    """
    from fitngp.io import write_image

    out_dir = Path(out_dir)
    n = len(dataset)
    if views is None:
        views = sorted({int(round(k)) for k in np.linspace(0, n - 1, min(4, n))})
    paths = []
    for i in views:
        fr = dataset.frames[i]
        img = dataset.image(i)
        K = fr.intrinsics
        if (img.shape[1], img.shape[0]) != (K.width, K.height):
            K = K.scaled(img.shape[1], img.shape[0])
        masks, labels = [], []
        for r in results:
            m = models[r.model]
            masks.append(silhouette_mask(np.asarray(m.mesh.vertices), np.asarray(m.mesh.faces), r.base_T_obj,
                                         fr.base_T_cam, K))
            labels.append(r.name)
        p = out_dir / f"overlay_{i:04d}.png"
        write_image(p, draw_overlay(img, masks, labels))
        paths.append(p)
    return paths
