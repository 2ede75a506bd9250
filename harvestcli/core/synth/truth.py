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
from harvestcli.core.synth.config import MAX_RANGE_M
from harvestcli.core.synth.render import Rendered
from harvestcli.core.synth.scene import CLASS_BRANCH, Scene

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
    """Points through the volume of every branch cylinder: per cylinder an (along, angle, radial fraction) grid of
    max(2, ceil(L/spacing)+1) x max(6, ceil(2π·rmax/spacing)) x max(2, ceil(rmax/spacing)+1) samples, all cylinders
    at once (the values np.linspace would give per cylinder)."""
    C = scene.cones
    sel = np.flatnonzero(C.cls == CLASS_BRANCH)
    if len(sel) == 0:
        return np.zeros((0, 3))
    L, r0, r1, w, start = C.length[sel], C.r0[sel], C.r1[sel], C.axis[sel], C.start[sel]
    helper = np.where((np.abs(w[:, 0]) < 0.9)[:, None], np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 1.0, 0.0]]))
    e1 = np.cross(w, helper)
    e1 /= np.sqrt(e1[:, 0] * e1[:, 0] + e1[:, 1] * e1[:, 1] + e1[:, 2] * e1[:, 2])[:, None]
    e2 = np.cross(w, e1)
    rmax = np.maximum(r0, r1)
    n_s = np.maximum(2, np.ceil(L / spacing).astype(np.int64) + 1)
    n_a = np.maximum(6, np.ceil(2 * np.pi * rmax / spacing).astype(np.int64))
    n_f = np.maximum(2, np.ceil(rmax / spacing).astype(np.int64) + 1)
    per = n_s * n_a * n_f
    ci = np.repeat(np.arange(len(sel)), per)
    k = np.arange(int(per.sum()), dtype=np.int64) - np.repeat(np.cumsum(per) - per, per)
    naf = (n_a * n_f)[ci]
    i_s, rest = k // naf, k % naf
    i_a, i_f = rest // n_f[ci], rest % n_f[ci]
    Lc = L[ci]
    S = np.where(i_s == n_s[ci] - 1, Lc, i_s * (Lc / (n_s[ci] - 1)))  # np.linspace(0, L, n_s)
    A = i_a * (2 * np.pi / n_a[ci])  # np.linspace(0, 2π, n_a, endpoint=False)
    F = np.where(i_f == n_f[ci] - 1, 1.0, i_f * (1.0 / (n_f[ci] - 1)))  # np.linspace(0, 1, n_f)
    rad = (r0[ci] + (r1 - r0)[ci] * S / Lc) * F
    return (start[ci] + S[:, None] * w[ci] + (rad * np.cos(A))[:, None] * e1[ci]
            + (rad * np.sin(A))[:, None] * e2[ci])


def _voxel_keys(pts: np.ndarray, intr: CameraIntrinsics, *, voxel_m: float, max_range_m: float) -> np.ndarray:
    """Sorted unique packed (i, j, k) keys of the voxels holding the samples that lie in view."""
    z = pts[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = intr.cx + intr.fx * pts[:, 0] / z
        v = intr.cy + intr.fy * pts[:, 1] / z
    ok = (z > 0) & (z <= max_range_m) & (u >= -0.5) & (u < intr.width - 0.5) & (v >= -0.5) & (v < intr.height - 0.5)
    ijk = np.floor(pts[ok] / voxel_m).astype(np.int64)
    return np.unique((ijk[:, 0] + 2**20) * 2**42 + (ijk[:, 1] + 2**20) * 2**21 + (ijk[:, 2] + 2**20))


def occupancy_truth(scene: Scene, intr: CameraIntrinsics, *, voxel_m: float = VOXEL_M,
                    max_range_m: float = MAX_RANGE_M) -> list[dict[str, Any]]:
    """Occupied voxels of leaves and branches in view (see the module docstring), sorted by index."""
    spacing = min(0.01, voxel_m / 5)
    leaf = _voxel_keys(_disc_samples(scene, spacing), intr, voxel_m=voxel_m, max_range_m=max_range_m)
    branch = _voxel_keys(_cone_samples(scene, spacing), intr, voxel_m=voxel_m, max_range_m=max_range_m)
    packed = np.union1d(leaf, branch)  # sorted: packed order is (i, j, k) order
    is_branch = np.isin(packed, branch)
    idx = np.column_stack([packed // 2**42, (packed // 2**21) % 2**21, packed % 2**21]) - 2**20
    centers = ((idx + 0.5) * voxel_m).tolist()
    return [{"index": k, "center_m": [_r(c) for c in cen], "size_m": voxel_m, "class": "branch" if b else "leaf"}
            for k, cen, b in zip(idx.tolist(), centers, is_branch.tolist())]
