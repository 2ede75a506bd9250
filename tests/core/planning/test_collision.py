import math

import numpy as np

from harvestcli.core.geometry.transforms import rot_z, transform_from
from harvestcli.core.planning.collision import (
    Obstacles,
    capsule_hits,
    corners,
    point_box_sq_distance,
    segment_box_distance,
    transform_boxes,
)


def _brute(p0, p1, lo, hi, n=4001):
    t = np.linspace(0.0, 1.0, n)
    pts = p0[:, None, None, :] + t[None, :, None, None] * (p1 - p0)[:, None, None, :]
    return np.sqrt(point_box_sq_distance(pts, lo[None, None], hi[None, None]).min(axis=1))


def test_segment_box_distance_matches_brute_force_sampling():
    rng = np.random.default_rng(5)
    S, B = 80, 12
    p0 = rng.uniform(-1, 1, (S, 3))
    p1 = rng.uniform(-1, 1, (S, 3))
    p1[:8] = p0[:8]  # points
    p1[8:16, 1:] = p0[8:16, 1:]  # axis-parallel segments
    c = rng.uniform(-0.7, 0.7, (B, 3))
    h = rng.uniform(0.01, 0.3, (B, 3))
    exact = segment_box_distance(p0, p1, c - h, c + h)
    brute = _brute(p0, p1, c - h, c + h)
    assert exact.shape == (S, B)
    # exact is a true minimum: never above the sampled one, and within the sampling step of it
    assert np.all(exact <= brute + 1e-12)
    step = np.linalg.norm(p1 - p0, axis=1)[:, None] / 4000
    assert np.all(brute - exact <= step + 1e-12)
    assert (exact == 0).any() and (exact > 0).any()


def test_known_distances():
    lo, hi = np.array([[0.0, 0.0, 0.0]]), np.array([[1.0, 1.0, 1.0]])
    seg = np.array([[2.0, 0.5, 0.5], [3.0, 0.5, 0.5],  # along x, 1 m away
                    [-1.0, 2.0, 0.5], [2.0, 2.0, 0.5],  # passes 1 m above the top face
                    [-1.0, 0.5, 0.5], [2.0, 0.5, 0.5],  # through the box
                    [2.0, 2.0, 2.0], [3.0, 3.0, 3.0]])  # from the corner diagonal
    d = segment_box_distance(seg[0::2], seg[1::2], lo, hi)[:, 0]
    assert np.allclose(d, [1.0, 1.0, 0.0, math.sqrt(3.0)], atol=1e-12)


def test_capsule_hits_by_radius_and_bare_segment_touching():
    ob = Obstacles(("a",), ("branch",), np.array([[0.0, 0.0, 0.0]]), np.array([[1.0, 1.0, 1.0]]))
    p0, p1 = np.array([[-1.0, 1.05, 0.5]]), np.array([[2.0, 1.05, 0.5]])
    assert not capsule_hits(p0, p1, 0.0, ob)[0, 0]
    assert not capsule_hits(p0, p1, 0.04, ob)[0, 0]
    assert capsule_hits(p0, p1, 0.06, ob)[0, 0]
    touch0, touch1 = np.array([[-1.0, 1.0, 0.5]]), np.array([[2.0, 1.0, 0.5]])
    assert capsule_hits(touch0, touch1, 0.0, ob)[0, 0]


def test_transform_boxes_takes_the_aabb_of_the_corners():
    ob = Obstacles((7,), ("leaf",), np.array([[1.0, 0.0, 0.0]]), np.array([[2.0, 1.0, 0.5]]))
    T = transform_from(rot_z(math.pi / 2), [0.0, 0.0, 1.0])  # 90°: the box maps exactly onto a box
    out = transform_boxes(ob, T)
    assert np.allclose(out.min_m, [[-1.0, 1.0, 1.0]]) and np.allclose(out.max_m, [[0.0, 2.0, 1.5]])
    T45 = transform_from(rot_z(math.pi / 4), [0.0, 0.0, 0.0])
    out45 = transform_boxes(ob, T45)
    pts = corners(ob.min_m, ob.max_m)[0] @ T45[:3, :3].T
    assert np.allclose(out45.min_m[0], pts.min(axis=0)) and np.allclose(out45.max_m[0], pts.max(axis=0))
    assert out45.ids == (7,) and out45.classes == ("leaf",)
