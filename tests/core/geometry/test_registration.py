"""Depth registration: a scene rendered analytically from two known cameras; the depth camera's view,
registered into the colour camera, matches the colour camera's own true depth."""

from __future__ import annotations

import numpy as np
import pytest

from harvestcli.core.errors import GeometryError
from harvestcli.core.geometry.registration import (
    normalized_from_pixels,
    pixels_from_normalized,
    register_depth,
    same_camera,
)
from harvestcli.core.geometry.transforms import rot_x, rot_y, transform_from
from harvestcli.core.records import CameraIntrinsics

DEPTH_CAM = CameraIntrinsics(fx=200.0, fy=201.0, cx=161.3, cy=118.7, width=320, height=240)
COLOR_CAM = CameraIntrinsics(fx=330.0, fy=331.5, cx=197.2, cy=152.1, width=400, height=300)
T_COLOR_DEPTH = transform_from(rot_y(np.radians(1.5)) @ rot_x(np.radians(-1.0)), [0.03, -0.005, 0.004])

# the scene in the depth camera's frame: a tilted background plane n·p = c and two spheres (centre, radius)
PLANE = (np.array([0.1, -0.05, 1.0]) / np.linalg.norm([0.1, -0.05, 1.0]), 2.0)
SPHERES = [(np.array([0.10, 0.05, 1.2]), 0.15), (np.array([-0.25, -0.10, 1.5]), 0.20)]


def render(intr: CameraIntrinsics, T_cam_scene: np.ndarray) -> np.ndarray:
    """True z depth (m) of every pixel of `intr`, the scene seen from a camera at T_cam_scene."""
    R, t = T_cam_scene[:3, :3], T_cam_scene[:3, 3]
    u, v = np.meshgrid(np.arange(intr.width, dtype=float), np.arange(intr.height, dtype=float))
    d = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u)], -1)  # rays with z = 1
    n, c = R @ PLANE[0], PLANE[1] + (R @ PLANE[0]) @ t
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.where(d @ n > 0, c / (d @ n), np.inf)
    for centre, r in SPHERES:
        s = R @ centre + t
        a, b, cc = (d * d).sum(-1), -2 * (d @ s), s @ s - r * r
        disc = b * b - 4 * a * cc
        root = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)
        z = np.where((disc >= 0) & (root > 0) & (root < z), root, z)
    return np.where(np.isfinite(z), z, 0.0).astype(np.float32)


def test_registered_depth_matches_the_colour_cameras_true_depth():
    depth = render(DEPTH_CAM, np.eye(4))
    truth = render(COLOR_CAM, T_COLOR_DEPTH)
    reg = register_depth(depth, DEPTH_CAM, COLOR_CAM, T_COLOR_DEPTH)
    assert reg.shape == (COLOR_CAM.height, COLOR_CAM.width) and reg.dtype == np.float32
    has = reg > 0
    assert np.median(np.abs(reg[has] - truth[has])) < 0.005
    # away from occlusion edges (depth jumps in the truth, widened beyond the parallax of the 3 cm baseline)
    import cv2

    jump = np.zeros_like(truth, bool)
    jump[:, 1:] |= np.abs(np.diff(truth, axis=1)) > 0.05
    jump[1:, :] |= np.abs(np.diff(truth, axis=0)) > 0.05
    near_edge = cv2.dilate(jump.astype(np.uint8), np.ones((25, 25), np.uint8)) > 0
    away = ~near_edge & (truth > 0)
    assert away.mean() > 0.5
    assert has[away].mean() > 0.9
    assert np.percentile(np.abs(reg[away & has] - truth[away & has]), 95) < 0.01
    # the camera-as-one shortcut (the old behaviour: depth pixels read as colour pixels) is far off
    naive = np.zeros_like(truth)
    naive[: DEPTH_CAM.height, : DEPTH_CAM.width] = depth[: COLOR_CAM.height, : COLOR_CAM.width]
    both = (naive > 0) & away
    assert np.median(np.abs(naive[both] - truth[both])) > 0.02


def test_nearest_depth_wins_where_two_surfaces_land_on_one_pixel():
    depth_cam = CameraIntrinsics(fx=100.0, fy=100.0, cx=1.5, cy=0.0, width=4, height=1)
    color_cam = CameraIntrinsics(fx=100.0, fy=100.0, cx=1.5, cy=0.0, width=4, height=1)
    depth = np.array([[1.0, 2.0, 2.0, 2.0]], np.float32)
    # the colour camera 1 cm to the depth camera's left: the far pixels shift by 0.5 px, the near one by 1 px
    T = transform_from(np.eye(3), [0.01, 0.0, 0.0])
    reg = register_depth(depth, depth_cam, color_cam, T)
    assert reg[0, 1] == pytest.approx(1.0)  # the near pixel covers colour pixel 1, the far one would too


def test_same_camera_is_the_identity_bit_for_bit():
    depth = render(DEPTH_CAM, np.eye(4))
    depth[10:20, 30:40] = 0.0
    assert np.array_equal(register_depth(depth, DEPTH_CAM, DEPTH_CAM, np.eye(4)), depth)
    assert same_camera(DEPTH_CAM, CameraIntrinsics(fx=200.2, fy=201.0, cx=161.3, cy=118.7, width=320, height=240))
    assert not same_camera(DEPTH_CAM, COLOR_CAM)
    assert not same_camera(DEPTH_CAM, CameraIntrinsics(fx=200.0, fy=201.0, cx=161.3, cy=118.7, width=320, height=200))


@pytest.mark.parametrize("model, coeffs", [
    ("plumb_bob", (0.08, -0.12, 0.001, -0.0015, 0.02)),
    ("Inverse Brown Conrady", (-0.05, 0.06, 0.0008, 0.0005, -0.02)),
])
def test_distortion_round_trips(model, coeffs):
    intr = CameraIntrinsics(fx=600.0, fy=602.0, cx=320.5, cy=240.2, width=640, height=480,
                            distortion_model=model, distortion=coeffs)
    u, v = np.meshgrid(np.linspace(0, 639, 17), np.linspace(0, 479, 13))
    x, y = normalized_from_pixels(u.ravel(), v.ravel(), intr)
    pinhole = CameraIntrinsics(fx=600.0, fy=602.0, cx=320.5, cy=240.2, width=640, height=480)
    px, _ = normalized_from_pixels(u.ravel(), v.ravel(), pinhole)
    assert np.abs(x - px).max() > 1e-3  # the coefficients do something
    uu, vv = pixels_from_normalized(x, y, intr)
    assert np.abs(uu - u.ravel()).max() < 0.01 and np.abs(vv - v.ravel()).max() < 0.01


def test_zero_coefficients_are_a_pinhole_and_unknown_models_are_refused():
    rs = CameraIntrinsics(fx=600.0, fy=600.0, cx=320.0, cy=240.0, width=640, height=480,
                          distortion_model="Brown Conrady", distortion=(0.0,) * 5)
    x, y = normalized_from_pixels(np.array([0.0]), np.array([0.0]), rs)
    assert x[0] == pytest.approx(-320 / 600) and y[0] == pytest.approx(-240 / 600)
    odd = CameraIntrinsics(fx=600.0, fy=600.0, cx=320.0, cy=240.0, width=640, height=480,
                           distortion_model="ftheta", distortion=(0.1, 0.0, 0.0, 0.0))
    with pytest.raises(GeometryError, match="not supported"):
        normalized_from_pixels(np.array([0.0]), np.array([0.0]), odd)
