"""core.fruits: the along-ray robust polish of the Hough cell, the thinned work cloud, the voxel grid."""

from __future__ import annotations

import numpy as np
import pytest

from harvestcli.core.fruits import FruitConfig, fit_hough, model_points
from harvestcli.core.fruits.points import denoise, voxel_downsample
from harvestcli.core.fruits.polish import _ray_residuals, depth_sigma, ray_polish
from tests.core.test_fruits import pixel_rays, visible_cap


def _noisy_cap(rng, *, z_range, sigma_at_1m=0.008, keep_frac=None):
    """A sphere seen by the test camera with RealSense-like noise along the rays (sigma ∝ z²), optionally only
    the part of the cap on one side of a random line (an occluder's edge)."""
    c = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.08, 0.08), rng.uniform(*z_range)])
    r = rng.uniform(0.036, 0.049)
    keep = None
    if keep_frac is not None:
        side = rng.normal(size=2)
        side /= np.linalg.norm(side)
        keep = lambda p: (p[:, :2] - c[:2]) @ side < keep_frac * r  # noqa: E731
    pts = visible_cap(c, r, keep=keep, sigma_at_1m=sigma_at_1m, rng=rng)
    return c, r, pts


def test_ray_residual_jacobian_matches_finite_differences():
    rng = np.random.default_rng(3)
    c, r = np.array([0.01, -0.02, 0.6]), 0.04
    u = rng.normal(size=(400, 3)) * 0.03 + [0.0, 0.0, 1.0]
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    t = 0.58 + rng.normal(size=400) * 0.01
    sigma, lateral = np.full(400, 0.003), np.full(400, 0.001)
    b = u @ c
    hit = r * r - (c @ c - b * b) > (0.3 * r) ** 2  # clear of the switch to the silhouette residual
    e, J = _ray_residuals(t, u, sigma, lateral, c, r)
    x, eps = np.append(c, r), 1e-8
    for k in range(4):
        xk = x + eps * np.eye(4)[k]
        num = (_ray_residuals(t, u, sigma, lateral, xk[:3], xk[3])[0] - e) / eps
        np.testing.assert_allclose(J[hit, k], num[hit], rtol=1e-4, atol=1e-3)
    # on the sphere itself the depth residual is zero
    from harvestcli.core.fruits.orientation import surface_from_rays

    on, miss = surface_from_rays(u, c, r)
    e0, _ = _ray_residuals(np.linalg.norm(on, axis=1), u, sigma, lateral, c, r)
    np.testing.assert_allclose(e0[hit & (miss == 0)], 0.0, atol=1e-6)


def test_ray_polish_removes_the_bias_of_a_radial_fit_on_far_noisy_caps():
    """At about 1 m the depth noise (8 mm) nears the cap's sag: radial residuals pull the sphere nearer and
    smaller; along-ray residuals are the sensor's own error and stay unbiased."""
    rng = np.random.default_rng(11)
    err = {"ray": [], "radial": [], "lsq": []}
    along = {"ray": [], "radial": []}
    for i in range(8):
        c, r, pts = _noisy_cap(rng, z_range=(0.9, 1.1), keep_frac=None if i % 2 else 0.3)
        for polish in ("ray", "radial"):
            res = model_points(pts, config=FruitConfig(polish=polish, clamp="none"), rng=np.random.default_rng(i))
            e = res.center - c
            err[polish].append(np.linalg.norm(e))
            along[polish].append(e @ c / np.linalg.norm(c))
        res = model_points(pts, config=FruitConfig(method="lsq", clamp="none"), rng=np.random.default_rng(i))
        err["lsq"].append(np.linalg.norm(res.center - c))
    mean = {k: float(np.mean(v)) for k, v in err.items()}
    assert mean["ray"] < 0.006, mean
    assert mean["ray"] < 0.7 * mean["radial"], mean
    assert mean["ray"] < 0.4 * mean["lsq"], mean
    assert abs(np.mean(along["ray"])) < 0.5 * abs(np.mean(along["radial"])), along


def test_ray_polish_keeps_the_radius_in_range_and_near_the_start():
    c = np.array([0.02, 0.0, 0.5])
    pts = visible_cap(c, 0.06, step_px=3)  # bigger than any apple
    p0 = c + [0.003, -0.002, 0.004]
    center, radius = ray_polish(pts, p0, 0.045, sigma_m=depth_sigma(pts[:, 2], 0.008), r_min=0.035, r_max=0.05)
    assert radius == pytest.approx(0.05)
    assert np.all(np.isfinite(center))
    # a start far from anything the points support: the start comes back rather than a runaway
    far = np.array([0.5, 0.5, 3.0])
    center, radius = ray_polish(pts, far, 0.04, sigma_m=depth_sigma(pts[:, 2], 0.008), r_min=0.035, r_max=0.05,
                                max_move_m=0.01)
    assert np.linalg.norm(center - far) <= 0.01 + 1e-12


def test_hough_with_ray_polish_shrugs_off_an_occluding_leaf_edge():
    rng = np.random.default_rng(5)
    errs = []
    for _ in range(5):
        c, r, pts = _noisy_cap(rng, z_range=(0.45, 0.6), keep_frac=0.4)
        n_out = len(pts) // 8  # a leaf edge: 12 % of the points 2-4 cm in front of the fruit
        pick = rng.choice(len(pts), n_out, replace=False)
        pts[pick] *= (1.0 - rng.uniform(0.02, 0.04, n_out) / pts[pick, 2])[:, None]
        s = fit_hough(pts, radius_range_m=(0.035, 0.05), tol_m=0.004, rng=np.random.default_rng(0))
        errs.append(np.linalg.norm(s.center - c))
    assert np.mean(errs) < 0.003, errs


def test_voxel_downsample_matches_a_unique_based_reference():
    rng = np.random.default_rng(2)
    p = np.vstack([rng.normal(size=(3000, 3)) * 0.02 + [0, 0, 0.5], rng.normal(size=(50, 3)) * 0.001])
    out = voxel_downsample(p, 0.003)
    idx = np.floor(p / 0.003).astype(np.int64)
    _, first, inverse = np.unique(idx, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.ravel()
    ref = np.stack([np.bincount(inverse, weights=p[:, k]) for k in range(3)], 1) / np.bincount(inverse)[:, None]
    ref = ref[np.argsort(first)]
    np.testing.assert_allclose(out, ref, atol=1e-15)


def test_large_clouds_are_thinned_without_changing_the_fruit():
    rng = np.random.default_rng(8)
    c = np.array([0.03, -0.02, 0.32])
    pts = visible_cap(c, 0.045, sigma_at_1m=0.008, rng=rng)  # a near apple: tens of thousands of pixels
    assert len(pts) > 2 * 8192
    thin = model_points(pts, config=FruitConfig(clamp="none"), rng=np.random.default_rng(0))
    full = model_points(pts, config=FruitConfig(clamp="none", max_work_points=10**7), rng=np.random.default_rng(0))
    assert thin.n_points == full.n_points == len(pts)
    assert np.linalg.norm(thin.center - c) < 5e-4 and np.linalg.norm(full.center - c) < 5e-4
    assert np.degrees(np.arccos(min(1.0, thin.T_camera_fruit[:3, 2] @ full.T_camera_fruit[:3, 2]))) < 0.2
    # the denoising's centre and extent come from a strided subset: the same inliers and verdict
    background = rng.uniform([-0.05, -0.05, 0.9], [0.05, 0.05, 1.0], size=(len(pts) // 5, 3))
    den = denoise(np.vstack([pts, background]), inlier_radius_m=0.075, min_points=20, max_aspect=8)
    assert den.ok and len(den.points) == len(pts)


def test_ray_mapping_orients_noisy_far_caps_closer_than_radial_mapping():
    """The pixels' rays meet the fitted sphere where the true surface is; noisy points mapped radially land
    beside it. With the true sphere, ray mapping gives the ground truth's axis exactly."""
    from harvestcli.core.fruits import approach_axis
    from harvestcli.core.fruits.orientation import surface_from_rays

    rng = np.random.default_rng(4)
    err = {"ray": [], "radial": []}
    for _ in range(6):
        c, r, clean = _noisy_cap(np.random.default_rng(int(rng.integers(1 << 30))), z_range=(0.9, 1.2),
                                 sigma_at_1m=0.0, keep_frac=0.2)
        truth = c - clean.mean(axis=0)
        truth /= np.linalg.norm(truth)
        z = clean[:, 2]
        noisy = clean * (1.0 + 0.008 * z * z * rng.standard_normal(len(clean)) / np.linalg.norm(clean, axis=1))[:, None]
        for mode in err:
            a = approach_axis(noisy, c, r, map_points=mode)
            err[mode].append(np.degrees(np.arccos(min(1.0, a @ truth))))
        on, miss = surface_from_rays(noisy / np.linalg.norm(noisy, axis=1, keepdims=True), c, r)
        np.testing.assert_allclose(approach_axis(noisy, c, r), truth, atol=1e-3)
    assert np.mean(err["ray"]) < 0.3 and np.mean(err["ray"]) < 0.5 * np.mean(err["radial"]), err


def test_background_rays_mark_the_silhouette_but_not_an_occluder_edge():
    from harvestcli.core.fruits.orientation import surface_from_rays
    from harvestcli.core.fruits.points import background_rays
    from tests.core.test_fruits import K

    c, r = np.array([0.0, 0.0, 0.8]), 0.045
    u, v, rays = pixel_rays()
    pts, miss = surface_from_rays(rays, c, r)
    depth = np.where(miss == 0, pts[:, 2], 1.6).reshape(K.height, K.width)  # the fruit before a far backdrop
    leaf = (u > K.cx + 10) & (np.abs(v - K.cy) < 60)  # a leaf in front covers the fruit's right side
    depth[leaf] = 0.7
    mask = (miss == 0).reshape(K.height, K.width) & ~leaf
    out = background_rays(depth.astype(np.float32), K, mask)
    assert len(out) > 50
    x = out[:, 0] / out[:, 2] * K.fx + K.cx
    y = out[:, 1] / out[:, 2] * K.fy + K.cy
    d = np.linalg.norm(np.cross(out, c), axis=1)  # the rays' distance from the centre
    assert np.all(d > r) and np.all(d < r + 3 * 0.8 / K.fx)  # just outside the silhouette
    assert not np.any((x > K.cx + 8) & (np.abs(y - K.cy) < 25))  # none along the leaf's edge across the fruit


def test_the_outline_pins_a_far_half_hidden_fruit():
    import cv2

    from harvestcli.core.fruits import model_instances
    from harvestcli.core.fruits.orientation import surface_from_rays
    from harvestcli.core.records import Annotation
    from tests.core.test_fruits import K

    c, r = np.array([0.02, -0.01, 1.2]), 0.04
    u, v, rays = pixel_rays()
    pts, miss = surface_from_rays(rays, c, r)
    depth = np.where(miss == 0, pts[:, 2], 1.9).reshape(K.height, K.width)
    leaf = u > K.cx + 5  # a leaf 10 cm in front hides the fruit's right part
    depth[leaf] = c[2] - 0.1
    mask = (miss == 0).reshape(K.height, K.width) & ~leaf
    edge = mask & ~cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    ys, xs = np.nonzero(mask)
    ann = Annotation(id=1, image_id=1, category_id=1, bbox_xywh=(xs.min(), ys.min(), np.ptp(xs) + 1, np.ptp(ys) + 1))
    errs = {True: [], False: []}
    for s in range(4):
        rng = np.random.default_rng(s)
        noisy = depth + 0.008 * depth**2 * rng.standard_normal(depth.shape)  # 11.5 mm of depth noise
        noisy[edge] = 0  # depth drops out along the outline, as at any discontinuity
        for sil in errs:
            (res,) = model_instances(noisy.astype(np.float32), K, [(ann, mask)], config=FruitConfig(silhouette=sil))
            errs[sil].append(np.linalg.norm(res.center - c))
    assert np.mean(errs[True]) < 0.003 and np.mean(errs[True]) < 0.5 * np.mean(errs[False]), errs


def test_scored_predictions_get_the_looser_outline():
    from harvestcli.core.fruits import model as model_mod
    from harvestcli.core.fruits import model_instances
    from harvestcli.core.records import Annotation
    from tests.core.test_fruits import K

    seen = []
    real = model_mod.model_points

    def spy(points, **kw):
        seen.append(kw["pixel_rad"])
        return real(points, **kw)

    depth = np.zeros((K.height, K.width), np.float32)
    mask = np.zeros((K.height, K.width), bool)
    mask[200:240, 300:340] = True
    depth[mask] = 0.5
    cfg = FruitConfig(silhouette_px=0.5, silhouette_px_scored=2.0)
    anns = [Annotation(id=1, image_id=1, category_id=1, bbox_xywh=(300, 200, 40, 40)),
            Annotation(id=2, image_id=1, category_id=1, bbox_xywh=(300, 200, 40, 40), score=0.9)]
    model_mod.model_points = spy
    try:
        model_instances(depth, K, [(a, mask) for a in anns], config=cfg)
    finally:
        model_mod.model_points = real
    assert seen == [pytest.approx(0.5 / K.fx), pytest.approx(2.0 / K.fx)]


def test_scored_masks_take_the_axis_from_the_visible_surface_the_depth_shows():
    from harvestcli.core.fruits import model_instances
    from harvestcli.core.fruits.model import visible_surface
    from harvestcli.core.fruits.orientation import approach_axis, surface_from_rays
    from harvestcli.core.metrics.fruits import angle_deg
    from harvestcli.core.records import Annotation
    from tests.core.test_fruits import K

    c, r = np.array([0.03, 0.02, 0.5]), 0.04
    u, v, rays = pixel_rays()
    pts, miss = surface_from_rays(rays, c, r)
    disc = (miss == 0).reshape(K.height, K.width)
    depth = np.where(miss == 0, pts[:, 2], 0.9).reshape(K.height, K.width)
    v_c = K.fy * c[1] / c[2] + K.cy
    leaf = v < v_c - 10  # a leaf 6 cm in front hides the fruit's top
    depth[leaf] = c[2] - 0.1
    visible = disc & ~leaf
    truth = approach_axis(pts[visible.reshape(-1)], c, r)  # what synth's ground truth takes
    np.testing.assert_allclose(visible_surface(depth, K, c, r, tol_m=0.002),
                               pts[visible.reshape(-1)], atol=1e-9)  # exactly the visible pixels
    u_c = K.fx * c[0] / c[2] + K.cx
    # a segmenter's mask: the left part of the visible fruit only
    mask = visible & (u < u_c + 5)
    ys, xs = np.nonzero(mask)
    box = (xs.min(), ys.min(), np.ptp(xs) + 1, np.ptp(ys) + 1)
    errs = {}
    for surface in ("mask", "depth", "auto"):
        for score in (None, 0.9):
            ann = Annotation(id=1, image_id=1, category_id=1, bbox_xywh=box, score=score)
            (res,) = model_instances(depth.astype(np.float32), K, [(ann, mask)],
                                     config=FruitConfig(orient_surface=surface, clamp="none"))
            assert res.status == "ok"
            errs[(surface, score)] = angle_deg(res.T_camera_fruit[:3, 2], truth)
    assert errs[("depth", 0.9)] < 0.5 and errs[("depth", None)] < 0.5, errs
    assert errs[("mask", 0.9)] > 10.0, errs  # the mask alone tilts the axis towards its own side
    assert errs[("auto", 0.9)] == errs[("depth", 0.9)] and errs[("auto", None)] == errs[("mask", None)]


def test_orient_surface_is_checked():
    from harvestcli.core.errors import UsageError

    with pytest.raises(UsageError, match="--orient-surface"):
        FruitConfig(orient_surface="both")


def test_overlapping_masks_of_one_apple_give_one_fruit():
    from harvestcli.core.fruits import model_instances
    from harvestcli.core.fruits.orientation import surface_from_rays
    from harvestcli.core.records import Annotation
    from tests.core.test_fruits import K

    u, v, rays = pixel_rays()
    depth = np.full(K.height * K.width, 0.9)
    discs = []
    for c in (np.array([-0.05, 0.0, 0.5]), np.array([0.035, 0.0, 0.5])):  # two touching apples (8.5 cm apart)
        pts, miss = surface_from_rays(rays, c, 0.042)
        depth = np.where(miss == 0, np.minimum(depth, pts[:, 2]), depth)
        discs.append((miss == 0).reshape(K.height, K.width))
    depth = depth.reshape(K.height, K.width).astype(np.float32)
    a, b = discs[0] & ~discs[1], discs[1] & ~discs[0]
    u_b = K.fx * 0.035 / 0.5 + K.cx
    masks = [a, b & (u < u_b + 8), b & (u > u_b - 8)]  # the second apple found twice, by overlapping halves

    def ann(i, mask):
        ys, xs = np.nonzero(mask)
        return Annotation(id=i, image_id=1, category_id=1, bbox_xywh=(xs.min(), ys.min(), np.ptp(xs) + 1,
                                                                     np.ptp(ys) + 1), score=0.8)

    inst = [(ann(i + 1, m), m) for i, m in enumerate(masks)]
    res = model_instances(depth, K, inst, config=FruitConfig())
    assert [r.status for r in res].count("ok") == 2
    dup = [r for r in res if r.status == "rejected"]
    assert len(dup) == 1 and dup[0].id in (2, 3) and dup[0].reason.startswith(f"duplicate of fruit {5 - dup[0].id}")
    kept = {r.id for r in res if r.status == "ok"}
    assert 1 in kept  # the touching neighbour is its own apple
    res = model_instances(depth, K, inst, config=FruitConfig(dedupe=False))
    assert [r.status for r in res] == ["ok", "ok", "ok"]


def test_duplicate_survivor_prefers_a_radius_inside_the_range():
    """Of two fits of one apple, the one whose radius sits on the search bound (a spilling mask) is rejected even
    though it has more points."""
    from harvestcli.core.fruits.model import FruitResult, reject_duplicates

    spill = FruitResult(id=1, annotation_id=1, status="ok", center=np.array([0.0, 0.0, 0.5]), radius=0.05,
                        n_points=900)
    tight = FruitResult(id=2, annotation_id=2, status="ok", center=np.array([0.01, 0.0, 0.5]), radius=0.04,
                        n_points=400)
    reject_duplicates([spill, tight], radius_range_m=(0.035, 0.05))
    assert tight.status == "ok" and spill.status == "rejected" and "duplicate of fruit 2" in spill.reason
    # without the range (or both inside it) more points win
    a = FruitResult(id=1, annotation_id=1, status="ok", center=np.array([0.0, 0.0, 0.5]), radius=0.045, n_points=900)
    b = FruitResult(id=2, annotation_id=2, status="ok", center=np.array([0.01, 0.0, 0.5]), radius=0.04, n_points=400)
    reject_duplicates([a, b], radius_range_m=(0.035, 0.05))
    assert a.status == "ok" and b.status == "rejected"
