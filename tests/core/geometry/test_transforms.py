import numpy as np
import pytest

from harvestcli.core.errors import GeometryError
from harvestcli.core.geometry import transforms as tf
from harvestcli.core.geometry.camera import deproject_pixels, points_from_depth, project_points
from harvestcli.core.records import CameraIntrinsics


def _random_T(rng):
    q = rng.normal(size=4)
    return tf.transform_from_pq_xyzw(rng.normal(size=3), q)


def test_inverse_and_composition():
    rng = np.random.default_rng(0)
    T_a_b, T_b_c = _random_T(rng), _random_T(rng)
    assert np.allclose(T_a_b @ tf.invert(T_a_b), np.eye(4))
    p_c = rng.normal(size=(5, 3))
    assert np.allclose(tf.apply(T_a_b @ T_b_c, p_c), tf.apply(T_a_b, tf.apply(T_b_c, p_c)))


def test_quaternion_round_trip():
    rng = np.random.default_rng(1)
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        q = -q if q[3] < 0 else q
        assert np.allclose(tf.quat_xyzw_from_matrix(tf.matrix_from_quat_xyzw(q)), q)


def test_check_transform_rejects():
    with pytest.raises(GeometryError, match="4x4"):
        tf.check_transform(np.eye(3))
    bad = np.eye(4)
    bad[0, 0] = 2
    with pytest.raises(GeometryError, match="orthonormal"):
        tf.check_transform(bad)
    assert tf.transform_from_any({"xyz": [1, 2, 3], "quat_xyzw": [0, 0, 0, 1]})[0, 3] == 1


def test_angles_from_axis():
    for theta, phi in [(0.3, 0.4), (-1.0, 0.9), (2.0, 0.2), (0.5, -0.7)]:
        axis = tf.rotation_from_angles(theta, phi)[:, 2]
        t2, p2 = tf.angles_from_axis(axis)
        assert np.allclose(tf.rotation_from_angles(t2, p2)[:, 2], axis)
        assert -np.pi / 2 < t2 <= np.pi / 2
    assert tf.angles_from_axis([0, 0, 1]) == (0.0, 0.0)
    # near-frontal axes give small angles of either sign (so clamping to ±π/3 is meaningful)
    t, p = tf.angles_from_axis([-0.1, 0.0, 1.0])
    assert t == 0.0 and p < 0 and abs(p) < 0.11


def test_camera_round_trip():
    k = CameraIntrinsics(fx=600, fy=610, cx=320, cy=240, width=640, height=480)
    pts = deproject_pixels(np.array([10.0, 320.0]), np.array([20.0, 240.0]), np.array([0.5, 1.0]), k)
    assert np.allclose(project_points(pts, k), [[10, 20], [320, 240]])
    depth = np.zeros((480, 640), np.float32)
    depth[100, 200] = 0.7
    p, vu = points_from_depth(depth, k)
    assert p.shape == (1, 3) and tuple(vu[0]) == (100, 200) and p[0, 2] == pytest.approx(0.7)
