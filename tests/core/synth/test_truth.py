"""Ground truth against pixels: masks, depth, boxes, occlusion, approach axes, occupancy, determinism."""

from __future__ import annotations

import math

import numpy as np
import pytest

from harvestcli.core.synth import SynthConfig, make_frame
from harvestcli.core.synth.render import sphere_bounds
from harvestcli.core.synth.scene import CLASS_APPLE
from harvestcli.core.synth.sensor import depth_sigma_m, sense_depth
from harvestcli.core.synth.truth import (
    MIN_VISIBLE_PX,
    VOXEL_M,
    angles_from_approach,
    occupancy_truth,
    rotation_from_angles,
)

CONFIG = SynthConfig(frames=3, seed=7, width=160, height=120, distance_m=(0.35, 1.0), occlusion="high")


@pytest.fixture(scope="module")
def frames():
    return [make_frame(CONFIG, i) for i in range(3)]


def _points(intr, us, vs, z):
    return np.column_stack([(us - intr.cx) / intr.fx * z, (vs - intr.cy) / intr.fy * z, z])


def test_frames_hold_visible_apples(frames):
    assert sum(len(f.apples) for f in frames) >= 5
    for f in frames:
        assert f.view.color.shape == (120, 160, 3) and f.view.color.dtype == np.uint8
        assert f.depth_mm.dtype == np.uint16


def test_mask_pixels_lie_on_their_sphere(frames):
    intr = CONFIG.intrinsics
    for f in frames:
        for t in f.apples:
            vs, us = np.nonzero(t["mask"])
            c, r = np.array(t["center_m"]), t["radius_m"]
            exact = _points(intr, us, vs, f.view.z_true[vs, us])
            assert np.abs(np.linalg.norm(exact - c, axis=1) - r).max() < 1e-5  # rounding of center_m to 1 µm
            mm = f.depth_mm[vs, us]
            ok = mm > 0
            noisy = _points(intr, us[ok], vs[ok], mm[ok] / 1000.0)
            err = np.abs(np.linalg.norm(noisy - c, axis=1) - r)
            tol = 5 * depth_sigma_m(noisy[:, 2]) * 1.2 + 0.0008  # 5 sigma along the ray, plus mm quantisation
            assert np.all(err <= tol)


def test_centre_projects_inside_its_box(frames):
    intr = CONFIG.intrinsics
    for f in frames:
        for t in f.apples:
            if t["occlusion"] > 0.5:  # a mostly hidden apple's centre may lie under the occluder, outside its box
                continue
            x, y, w, h = t["bbox"]
            c = t["center_m"]
            u, v = intr.cx + intr.fx * c[0] / c[2], intr.cy + intr.fy * c[1] / c[2]
            assert x - 0.5 <= u <= x + w - 0.5 and y - 0.5 <= v <= y + h - 0.5


def test_semantic_masks_and_boxes_agree(frames):
    for f in frames:
        union = np.zeros(f.view.semantic.shape, dtype=bool)
        for t in f.apples:
            m = t["mask"]
            assert not (union & m).any(), "instance masks overlap"
            union |= m
            vs, us = np.nonzero(m)
            assert t["bbox"] == [us.min(), vs.min(), us.max() - us.min() + 1, vs.max() - vs.min() + 1]
            assert m.sum() == t["n_visible_px"] >= MIN_VISIBLE_PX
        sem_apple = f.view.semantic == CLASS_APPLE
        assert not (union & ~sem_apple).any()
        leftover = f.view.prim[sem_apple & ~union]  # apples too small to annotate
        for i in np.unique(leftover):
            assert (f.view.prim == i).sum() < MIN_VISIBLE_PX
        assert set(np.unique(f.view.semantic)) <= {0, 1, 2}


def test_occlusion_matches_mask_and_disc_areas(frames):
    intr = CONFIG.intrinsics
    for f in frames:
        for t in f.apples:
            # the whole projected disc, counted independently on a generous pixel grid around the centre
            c, r = np.array(t["center_m"]), t["radius_m"]
            c = f.scene.spheres.center[t["apple"]]
            r = f.scene.spheres.radius[t["apple"]]
            u0, u1, v0, v1 = (float(b[0]) for b in sphere_bounds(c[None], np.array([r]), intr))
            uu, vv = np.meshgrid(np.arange(math.floor(u0) - 3, math.ceil(u1) + 4), np.arange(math.floor(v0) - 3, math.ceil(v1) + 4))
            d = np.stack([(uu - intr.cx) / intr.fx, (vv - intr.cy) / intr.fy, np.ones_like(uu, dtype=float)], -1)
            b = d @ c
            disc = (b * b - (d * d).sum(-1) * (c @ c - r * r)) >= 0
            assert disc.sum() == t["disc_px"]
            assert t["occlusion"] == pytest.approx(1 - t["n_visible_px"] / disc.sum(), abs=1e-6)
            assert 0.0 <= t["occlusion"] < 1.0


def test_approach_axis_and_angles(frames):
    for f in frames:
        for t in f.apples:
            a = np.array(t["approach"])
            c = np.array(t["center_m"])
            assert np.linalg.norm(a) == pytest.approx(1.0, abs=1e-5)
            assert a @ c / np.linalg.norm(c) > 0.2  # from the seen side through the centre: away from the camera
            R = rotation_from_angles(t["theta_rad"], t["phi_rad"])
            assert np.allclose(R[:, 2], a, atol=1e-5)


@pytest.mark.parametrize("axis", [(0, 0, 1), (0.3, 0, 0.95), (-0.3, 0, 0.95), (0, 0.4, 0.9), (0, -0.4, 0.9),
                                  (0.2, -0.3, 0.9), (-0.5, 0.5, 0.7), (1, 0, 0)])
def test_angles_reconstruct_the_axis(axis):
    a = np.array(axis, dtype=float)
    a /= np.linalg.norm(a)
    theta, phi = angles_from_approach(a)
    assert -math.pi / 2 < theta <= math.pi / 2
    assert np.allclose(rotation_from_angles(theta, phi)[:, 2], a, atol=1e-12)
    if axis == (0, 0, 1):
        assert theta == 0.0 and phi == 0.0


def test_depth_noise_and_range():
    rng = np.random.default_rng(0)
    z = np.full((120, 160), 0.5)
    z[:, 120:] = 3.5  # beyond the maximum range
    color = np.full((120, 160, 3), 128, np.uint8)
    mm = sense_depth(z, color, np.zeros((120, 160), np.float32), rng=rng)
    near = mm[10:-10, 10:100]
    assert (near > 0).mean() > 0.95
    assert np.std(near[near > 0] / 1000.0) == pytest.approx(0.002, rel=0.2)
    assert not mm[:, 125:].any()
    dark = sense_depth(z, np.zeros_like(color), np.zeros((120, 160), np.float32), rng=rng)
    assert (dark[:, :100] == 0).mean() > 0.5


def test_occupancy_holds_leaf_and_branch_voxels(frames):
    f = frames[0]
    vox = occupancy_truth(f.scene, CONFIG.intrinsics)
    assert vox and {v["class"] for v in vox} <= {"leaf", "branch"}
    keys = {tuple(v["index"]): v for v in vox}
    for v in vox[:50]:
        assert np.allclose(np.array(v["center_m"]) / VOXEL_M - 0.5, v["index"], atol=1e-6)
    intr = CONFIG.intrinsics
    D = f.scene.discs
    for c in D.center:  # every leaf centre in view lies in an occupied voxel
        u, v = intr.cx + intr.fx * c[0] / c[2], intr.cy + intr.fy * c[1] / c[2]
        if 0 <= u < intr.width - 1 and 0 <= v < intr.height - 1 and 0 < c[2] <= 3.0:
            assert tuple(int(i) for i in np.floor(c / VOXEL_M)) in keys


def test_frames_are_deterministic_and_independent():
    a = make_frame(CONFIG, 1)
    b = make_frame(SynthConfig(frames=9, seed=7, width=160, height=120, distance_m=(0.35, 1.0), occlusion="high"), 1)
    assert np.array_equal(a.view.color, b.view.color) and np.array_equal(a.depth_mm, b.depth_mm)
    c = make_frame(SynthConfig(frames=3, seed=8, width=160, height=120, distance_m=(0.35, 1.0), occlusion="high"), 1)
    assert not np.array_equal(a.view.color, c.view.color)
