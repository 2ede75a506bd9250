"""Ground truth of one rendered frame, computed from the exact geometry.

Per apple (category 1) that shows at least MIN_VISIBLE_PX pixels:
- `bbox` and RLE `segmentation` of its visible pixels (those whose nearest surface is this apple);
- `center_m`, `radius_m`, `distance_m` (|centre|, metres from the camera's optical centre);
- `occlusion`: 1 - visible pixels / pixels of its whole projected disc, the disc counted on the unbounded image
  plane, so hiding by leaves, branches, other fruit and the image border all count;
- `approach`: the unit vector from C, the centroid of the apple's visible surface points (the exact ray
  intersections of its visible pixels, no sensor noise), through its centre: (centre - C) / |centre - C|. For an
  unoccluded apple straight ahead this is +z;
- `theta_rad`, `phi_rad` such that the third column of Rz(theta)·Ry(phi) is the approach axis
  a = (cos θ sin φ, sin θ sin φ, cos φ), taken with θ in (-π/2, π/2] and φ signed so both are 0 for a = +z and
  small for near-frontal axes:
      θ = atan(a_y / a_x)  (θ = 0 when a_x = a_y = 0; θ = π/2 when a_x = 0 < |a_y|)
      φ = atan2(a_x cos θ + a_y sin θ, a_z)
  and `T_camera_fruit` = [[Rz(θ)·Ry(φ), centre], [0 0 0 1]] (fruits_gt.json).

occupancy: the 5 cm voxels (grid aligned at multiples of VOXEL_M in the camera frame, voxel (i, j, k) spans
[i, i+1)·VOXEL_M on each axis) that hold true branch or leaf geometry inside the camera's view: leaf discs and
branch/trunk cylinders are sampled densely (<= 1 cm spacing, cylinders through their volume), samples kept when
they project inside the image at 0 < z <= the depth camera's maximum range, and each occupied voxel is labelled
"branch" if any branch sample falls in it, else "leaf". Computed from the primitives, never from rendered pixels.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from harvestcli.core.geometry.transforms import angles_from_axis
from harvestcli.core.records import CameraIntrinsics

from .config import MAX_RANGE_M
from .render import Rendered
from .scene import CLASS_BRANCH, Scene

MIN_VISIBLE_PX = 20
VOXEL_M = 0.05


def angles_from_approach(a: np.ndarray) -> tuple[float, float]:
    """(theta_rad, phi_rad) with Rz(θ)·Ry(φ)·e_z = a (see the module docstring for the branch choice)."""
    return angles_from_axis(a)


def rotation_from_angles(theta: float, phi: float) -> np.ndarray:
    """Rz(θ)·Ry(φ), shape (3, 3)."""
    ct, st, cp, sp = math.cos(theta), math.sin(theta), math.cos(phi), math.sin(phi)
    rz = np.array([[ct, -st, 0.0], [st, ct, 0.0], [0.0, 0.0, 1.0]])
    ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    return rz @ ry


def _r(v: float, nd: int = 6) -> float:
    return round(float(v), nd)


def apple_truth(scene: Scene, view: Rendered, intr: CameraIntrinsics) -> list[dict[str, Any]]:
    """One record per apple shown by at least MIN_VISIBLE_PX pixels, in apple order: mask, box and 3D truth."""
    H, W = view.prim.shape
    out = []
    if scene.n_apples == 0:
        return out
    flat = view.prim.ravel()
    apple_px = np.flatnonzero((flat >= 0) & (flat < scene.n_apples))
    counts = np.bincount(flat[apple_px], minlength=scene.n_apples)
    order = np.argsort(flat[apple_px], kind="stable")
    sorted_px = apple_px[order]
    starts = np.concatenate([[0], np.cumsum(counts)])
    for i in range(scene.n_apples):
        n_vis = int(counts[i])
        if n_vis < MIN_VISIBLE_PX:
            continue
        px = sorted_px[starts[i]:starts[i + 1]]
        vs, us = px // W, px % W
        mask = np.zeros((H, W), dtype=bool)
        mask[vs, us] = True
        z = view.z_true.ravel()[px]
        pts = np.column_stack([(us - intr.cx) / intr.fx * z, (vs - intr.cy) / intr.fy * z, z])
        c = scene.spheres.center[i]
        r = float(scene.spheres.radius[i])
        centroid = pts.mean(axis=0)
        axis = c - centroid
        axis = axis / np.linalg.norm(axis)
        theta, phi = angles_from_approach(axis)
        disc = int(view.disc_pixels[i])
        x0, x1, y0, y1 = int(us.min()), int(us.max()), int(vs.min()), int(vs.max())
        out.append({
            "apple": i, "mask": mask, "n_visible_px": n_vis, "disc_px": disc,
            "bbox": [float(x0), float(y0), float(x1 - x0 + 1), float(y1 - y0 + 1)],
            "center_m": [_r(v) for v in c], "radius_m": _r(r), "distance_m": _r(np.linalg.norm(c)),
            "occlusion": _r(1.0 - n_vis / max(disc, 1)), "approach": [_r(v, 6) for v in axis],
            "theta_rad": _r(theta), "phi_rad": _r(phi),
            "variety": ["red", "bicolour", "green"][int(scene.spheres.variety[i])],
        })
    return out


def fruit_record(t: dict[str, Any], *, fruit_id: int, annotation_id: int) -> dict[str, Any]:
    """A fruits.json fruit (SPEC §2) from an apple_truth record."""
    R = rotation_from_angles(t["theta_rad"], t["phi_rad"])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t["center_m"]
    return {
        "id": fruit_id, "annotation_id": annotation_id, "status": "ok", "reason": "",
        "center_m": t["center_m"], "radius_m": t["radius_m"], "theta_rad": t["theta_rad"], "phi_rad": t["phi_rad"],
        "T_camera_fruit": [[_r(v, 9) for v in row] for row in T], "n_points": t["n_visible_px"], "votes": 0,
        "approach": t["approach"], "occlusion": t["occlusion"], "distance_m": t["distance_m"],
    }


def _disc_samples(scene: Scene, spacing: float) -> np.ndarray:
    D = scene.discs
    if len(D.a) == 0:
        return np.zeros((0, 3))
    g = np.linspace(-1.0, 1.0, max(3, int(np.ceil(2 * 0.05 / spacing)) + 1))
    s1, s2 = np.meshgrid(g, g)
    s1, s2 = s1.ravel(), s2.ravel()
    taper = 1.0 - 0.45 * np.clip(s1, 0.0, 1.0) ** 2
    keep = s1 * s1 + (s2 / taper) ** 2 <= 1.0
    s1, s2 = s1[keep], s2[keep]
    e2 = np.cross(D.normal, D.axis)
    return (D.center[:, None, :] + (s1[None, :, None] * D.a[:, None, None]) * D.axis[:, None, :]
            + (s2[None, :, None] * D.b[:, None, None]) * e2[:, None, :]).reshape(-1, 3)


def _cone_samples(scene: Scene, spacing: float) -> np.ndarray:
    C = scene.cones
    sel = np.flatnonzero(C.cls == CLASS_BRANCH)
    if len(sel) == 0:
        return np.zeros((0, 3))
    parts = []
    for i in sel:  # a few hundred segments at most
        L, r0, r1 = C.length[i], C.r0[i], C.r1[i]
        w = C.axis[i]
        e1 = np.cross(w, [1.0, 0.0, 0.0] if abs(w[0]) < 0.9 else [0.0, 1.0, 0.0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(w, e1)
        s = np.linspace(0.0, L, max(2, int(np.ceil(L / spacing)) + 1))
        rmax = max(r0, r1)
        n_ang = max(6, int(np.ceil(2 * np.pi * rmax / spacing)))
        ang = np.linspace(0, 2 * np.pi, n_ang, endpoint=False)
        fr = np.linspace(0.0, 1.0, max(2, int(np.ceil(rmax / spacing)) + 1))
        S, A, F = np.meshgrid(s, ang, fr, indexing="ij")
        rad = (r0 + (r1 - r0) * S / L) * F
        pts = (C.start[i] + S[..., None] * w + (rad * np.cos(A))[..., None] * e1 + (rad * np.sin(A))[..., None] * e2)
        parts.append(pts.reshape(-1, 3))
    return np.concatenate(parts)


def occupancy_truth(scene: Scene, intr: CameraIntrinsics, *, voxel_m: float = VOXEL_M,
                    max_range_m: float = MAX_RANGE_M) -> list[dict[str, Any]]:
    """Occupied voxels of leaves and branches in view (see the module docstring), sorted by index."""
    spacing = min(0.01, voxel_m / 5)
    out: dict[tuple[int, int, int], str] = {}
    for cls, pts in (("leaf", _disc_samples(scene, spacing)), ("branch", _cone_samples(scene, spacing))):
        if len(pts) == 0:
            continue
        z = pts[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = intr.cx + intr.fx * pts[:, 0] / z
            v = intr.cy + intr.fy * pts[:, 1] / z
        ok = (z > 0) & (z <= max_range_m) & (u >= -0.5) & (u < intr.width - 0.5) & (v >= -0.5) & (v < intr.height - 0.5)
        ijk = np.floor(pts[ok] / voxel_m).astype(np.int64)
        packed = np.unique((ijk[:, 0] + 2**20) * 2**42 + (ijk[:, 1] + 2**20) * 2**21 + (ijk[:, 2] + 2**20))
        idx = np.column_stack([packed // 2**42, (packed // 2**21) % 2**21, packed % 2**21]) - 2**20
        for key in ((int(a), int(b), int(c)) for a, b, c in idx):
            if cls == "branch" or key not in out:
                out[key] = cls
    return [{"index": list(k), "center_m": [_r((i + 0.5) * voxel_m) for i in k], "size_m": voxel_m, "class": c}
            for k, c in sorted(out.items())]
