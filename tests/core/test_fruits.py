"""core.fruits: sphere fits, denoising/rejection, orientation and its ±π/3 limit, fruits.json records."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from harvestcli.core.fruits import (
    FruitConfig,
    angles_from_approach,
    approach_axis,
    axis_from_angles,
    clamp_angles,
    clamp_axis,
    fit_hough,
    fit_lsq,
    fit_ransac,
    fruit_pose,
    model_points,
)
from harvestcli.core.fruits.orientation import clamp_cone, is_allowed, surface_from_rays
from harvestcli.core.fruits.points import denoise, instance_pixels, voxel_downsample
from harvestcli.core.records import CameraIntrinsics

K = CameraIntrinsics(fx=615.0, fy=615.0, cx=319.5, cy=239.5, width=640, height=480)


def pixel_rays(step_px: int = 1):
    """(u, v) pixel grids of camera K (every `step_px`-th pixel) and their (N, 3) unit viewing rays."""
    u, v = np.meshgrid(np.arange(0, K.width, step_px), np.arange(0, K.height, step_px))
    rays = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones_like(u, float)], -1).reshape(-1, 3)
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    return u, v, rays


def visible_cap(center, radius, *, keep=None, sigma_at_1m=0.0, rng=None, step_px=1):
    """The pixels of a sphere seen by camera K: (points with depth along the rays (+ noise ∝ z²), pixel mask)."""
    c = np.asarray(center, float)
    u, v, rays = pixel_rays(step_px)
    pts, miss = surface_from_rays(rays, c, radius)
    hit = miss == 0
    pts = pts[hit]
    if keep is not None:
        pts = pts[keep(pts)]
    if sigma_at_1m:
        z = pts[:, 2]
        scale = 1.0 + (sigma_at_1m * z * z * rng.standard_normal(len(pts))) / np.linalg.norm(pts, axis=1)
        pts = pts * scale[:, None]
    return pts


# -- sphere fits -------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("center", [(0.0, 0.0, 0.45), (0.12, -0.08, 0.5), (-0.2, 0.1, 0.7)])
@pytest.mark.parametrize("part", ["full", "left-half", "top-third"])
def test_exact_spheres_recover_centre_and_radius(center, part):
    r = 0.042
    c = np.asarray(center)
    keep = {"full": None, "left-half": lambda p: p[:, 0] < c[0], "top-third": lambda p: p[:, 1] < c[1] - r / 3}[part]
    pts = visible_cap(c, r, keep=keep, step_px=2)
    for fit in (fit_hough, fit_ransac, fit_lsq):
        s = fit(pts, radius_range_m=(0.035, 0.05), tol_m=0.0015, rng=np.random.default_rng(0))
        assert np.linalg.norm(s.center - c) < 1.5e-3, (fit.__name__, part, s.center - c)
        assert abs(s.radius - r) < 1.5e-3


def test_hough_beats_least_squares_on_partial_noisy_spheres():
    rng = np.random.default_rng(7)
    err = {"hough": [], "lsq": []}
    for _ in range(6):
        c = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.08, 0.08), rng.uniform(0.6, 0.9)])
        r = rng.uniform(0.036, 0.049)
        side = rng.uniform(-1, 1, size=2)
        side /= np.linalg.norm(side)
        pts = visible_cap(c, r, keep=lambda p: (p[:, :2] - c[:2]) @ side < 0.2 * r, sigma_at_1m=0.008, rng=rng)
        n_out = len(pts) // 10  # a leaf edge: 10 % of the points 2-4 cm in front of the fruit
        pick = rng.choice(len(pts), n_out, replace=False)
        pts[pick] *= (1.0 - rng.uniform(0.02, 0.04, n_out) / pts[pick, 2])[:, None]
        res = {m: model_points(pts, config=FruitConfig(method=m, clamp="none"), rng=np.random.default_rng(1))
               for m in err}
        for m in err:
            assert res[m].status == "ok"
            err[m].append(float(np.linalg.norm(res[m].center - c)))
    hough, lsq = np.mean(err["hough"]), np.mean(err["lsq"])
    assert hough < 0.004, err
    assert hough < 0.5 * lsq, err


def test_hough_search_stays_behind_the_surface():
    c = np.array([0.03, 0.02, 0.5])
    pts = visible_cap(c, 0.045, step_px=2)
    s = fit_hough(pts, radius_range_m=(0.035, 0.05), tol_m=0.0015)
    assert s.center[2] > np.median(pts[:, 2])
    assert s.votes > 0.9 * len(pts)


# -- points, denoising, rejection ---------------------------------------------------------------------------------

def test_denoise_drops_far_points_and_keeps_the_fruit():
    rng = np.random.default_rng(0)
    pts = visible_cap((0.0, 0.0, 0.5), 0.04, step_px=2)
    background = rng.uniform([-0.05, -0.05, 0.9], [0.05, 0.05, 1.0], size=(len(pts) // 5, 3))
    den = denoise(np.vstack([pts, background]), inlier_radius_m=0.075, min_points=20, max_aspect=8)
    assert den.ok
    assert len(den.points) == len(pts)


@pytest.mark.parametrize("points, reason", [
    (np.random.default_rng(0).normal(size=(5, 3)) * 0.01 + [0, 0, 0.5], "too few points"),
    (np.column_stack([np.linspace(-0.04, 0.04, 200), np.random.default_rng(1).uniform(0, 0.004, 200),
                      np.full(200, 0.5)]), "unbalanced extent"),
])
def test_rejections_name_the_reason(points, reason):
    res = model_points(points, config=FruitConfig())
    assert res.status == "rejected"
    assert res.reason.startswith(reason), res.reason
    rec = res.record()
    assert rec["status"] == "rejected" and rec["reason"] == res.reason
    assert rec["center_m"] is None and rec["T_camera_fruit"] is None


def test_voxel_downsample_one_centroid_per_voxel():
    pts = np.array([[0.0005, 0.0005, 0.0005], [0.0015, 0.0015, 0.0015], [0.0105, 0.0, 0.0]])
    out = voxel_downsample(pts, 0.01)
    assert out.shape == (2, 3)
    np.testing.assert_allclose(out[0], [0.001, 0.001, 0.001])
    np.testing.assert_allclose(out[1], [0.0105, 0.0, 0.0])


def test_instance_pixels_split_depth_points_and_rays():
    depth = np.zeros((480, 640), np.float32)
    depth[100:110, 200:210] = 0.5
    mask = np.zeros((480, 640), bool)
    mask[100:112, 200:210] = True  # two rows without depth
    pts, rays = instance_pixels(depth, K, mask, box_xywh=(200, 100, 10, 12))
    assert pts.shape == (100, 3) and rays.shape == (20, 3)
    np.testing.assert_allclose(pts[:, 2], 0.5)
    np.testing.assert_allclose(np.linalg.norm(rays, axis=1), 1.0)
    assert pts[0, 0] == pytest.approx((200 - K.cx) / K.fx * 0.5)


# -- orientation ---------------------------------------------------------------------------------------------------

def test_frontal_apple_approaches_along_plus_z():
    c = np.array([0.0, 0.0, 0.5])
    pts = visible_cap(c, 0.04)  # every pixel: symmetric about the optical axis
    theta, phi, T, clamped = fruit_pose(c, approach_axis(pts, c, 0.04))
    assert (theta, phi, clamped) == (0.0, pytest.approx(0.0, abs=1e-9), False)
    np.testing.assert_allclose(T, [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0.5], [0, 0, 0, 1]], atol=1e-9)
    res = model_points(pts, config=FruitConfig())  # the same through the fit
    assert res.status == "ok" and abs(res.phi) < 0.01
    T = np.asarray(res.record()["T_camera_fruit"])
    np.testing.assert_allclose(T[:3, 2], [0, 0, 1], atol=0.01)
    np.testing.assert_allclose(T[:3, 3], res.center, atol=1e-6)
    np.testing.assert_allclose(res.center, c, atol=1e-3)


@pytest.mark.parametrize("theta, phi", [(0.3, 0.4), (-0.9, 0.2), (1.0, -0.5), (0.0, -0.9), (math.pi / 2, 0.3)])
def test_known_orientations_come_back(theta, phi):
    a = axis_from_angles(theta, phi)
    c = np.array([0.0, 0.0, 0.6])
    r = 0.04
    from harvestcli.core.fruits.export import sphere_samples

    shell = sphere_samples(c, r, n=20000)  # evenly spread
    cap = shell[(shell - c) @ -a > 0.5 * r]  # the cap around the direction -a: its centroid lies at c - k·a
    axis = approach_axis(cap, c, r, map_points="radial")  # not all of it faces the camera: map radially
    np.testing.assert_allclose(axis, a, atol=2e-3)
    t, p = angles_from_approach(axis)
    np.testing.assert_allclose(axis_from_angles(t, p), a, atol=2e-3)
    if abs(theta) < 1.5:  # away from θ = ±π/2, where (θ, φ) and (θ - π, -φ) meet
        assert (t, p) == pytest.approx((theta, phi), abs=5e-3)


def test_angle_convention_matches_synth_ground_truth():
    from harvestcli.core.synth.truth import angles_from_approach as synth_angles
    from harvestcli.core.synth.truth import rotation_from_angles as synth_rotation

    rng = np.random.default_rng(0)
    for a in rng.normal(size=(200, 3)):
        a /= np.linalg.norm(a)
        assert angles_from_approach(a) == pytest.approx(synth_angles(a), abs=1e-12)
        theta, phi, T, _ = fruit_pose(np.zeros(3), a, clamp="none")
        np.testing.assert_allclose(T[:3, :3], synth_rotation(theta, phi), atol=1e-12)
        np.testing.assert_allclose(T[:3, 2], a, atol=1e-12)


def _brute_force_nearest(a, limit):
    g = np.linspace(-limit, limit, 241)
    T, P = np.meshgrid(g, g)
    axes = np.stack([np.cos(T) * np.sin(P), np.sin(T) * np.sin(P), np.cos(P)], -1).reshape(-1, 3)
    return float(np.max(axes @ a))


def test_clamp_keeps_allowed_axes_and_moves_others_to_the_nearest_allowed_axis():
    limit = math.pi / 3
    rng = np.random.default_rng(1)
    for a in rng.normal(size=(300, 3)):
        a /= np.linalg.norm(a)
        b, moved = clamp_axis(a, limit_rad=limit)
        t, p = angles_from_approach(b)
        assert is_allowed(t, p, limit_rad=limit + 1e-9)
        if not moved:
            np.testing.assert_allclose(b, a)
            continue
        assert float(b @ a) >= _brute_force_nearest(a, limit) - 1e-6  # no allowed axis is closer
    # a 20° tilt towards +y (θ = π/2): projected onto the meridian θ = π/3, closer than clamping θ alone
    a = np.array([0.0, math.sin(math.radians(20)), math.cos(math.radians(20))])
    b, moved = clamp_axis(a)
    assert moved
    assert math.degrees(math.acos(b @ a)) == pytest.approx(9.85, abs=0.01)
    naive = axis_from_angles(math.pi / 3, math.radians(20))
    assert b @ a > naive @ a
    # an axis tilted towards -x is allowed as (θ=0, φ<0): φ = arccos(z) >= 0 with θ = π would have been "clamped"
    a = axis_from_angles(0.0, -0.5)
    assert clamp_axis(a)[1] is False
    assert clamp_angles(0.0, -0.5) == (0.0, -0.5)
    t, p = clamp_angles(0.2, 1.3)
    assert abs(t) <= limit and abs(p) <= limit + 1e-12


def test_clamp_cone_limits_only_the_tilt():
    a = axis_from_angles(math.pi / 2, 1.2)
    b, moved = clamp_cone(a)
    assert moved and math.acos(b[2]) == pytest.approx(math.pi / 3)
    assert angles_from_approach(b)[0] == pytest.approx(math.pi / 2)
    _, _, T, clamped = fruit_pose(np.array([0, 0, 1.0]), a, clamp="none")
    assert not clamped and T[:3, 2] == pytest.approx(a)


def test_rays_without_depth_join_the_orientation():
    c = np.array([0.05, 0.0, 0.5])
    r = 0.04
    pts = visible_cap(c, r, step_px=2)
    drop = pts[:, 0] > c[0] + 0.5 * r  # one side without depth (a specular band): its rays still count
    rays = pts[drop] / np.linalg.norm(pts[drop], axis=1, keepdims=True)
    full = approach_axis(pts, c, r)
    with_rays = approach_axis(pts[~drop], c, r, rays=rays)
    without = approach_axis(pts[~drop], c, r)
    np.testing.assert_allclose(with_rays, full, atol=1e-9)
    assert math.acos(min(1.0, without @ full)) > math.radians(3)


# -- records -------------------------------------------------------------------------------------------------------

def test_fruit_record_schema():
    res = model_points(visible_cap((0.1, 0.05, 0.55), 0.045, step_px=2), config=FruitConfig(), fruit_id=3,
                       annotation_id=17)
    rec = json.loads(json.dumps(res.record()))
    for key in ("id", "annotation_id", "status", "reason", "center_m", "radius_m", "theta_rad", "phi_rad",
                "T_camera_fruit", "n_points", "votes"):
        assert key in rec
    assert rec["id"] == 3 and rec["annotation_id"] == 17 and rec["status"] == "ok" and rec["reason"] == ""
    T = np.asarray(rec["T_camera_fruit"])
    assert T.shape == (4, 4)
    np.testing.assert_allclose(T[3], [0, 0, 0, 1])
    np.testing.assert_allclose(T[:3, 3], rec["center_m"], atol=1e-6)
    np.testing.assert_allclose(T[:3, 2], axis_from_angles(rec["theta_rad"], rec["phi_rad"]), atol=1e-5)
    assert rec["n_points"] > rec["votes"] * 0.5 > 0


def test_config_rejects_bad_settings():
    from harvestcli.core.errors import UsageError

    with pytest.raises(UsageError):
        FruitConfig(method="magic")
    with pytest.raises(UsageError):
        FruitConfig(radius_range_m=(0.05, 0.03))
    with pytest.raises(UsageError):
        FruitConfig(clamp="sometimes")
