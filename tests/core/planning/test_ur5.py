import math

import numpy as np
import pytest

from harvestcli.core.planning import ur5


def _random_reachable(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    q = rng.uniform(-math.pi, math.pi, (n, 6))
    return q, ur5.forward(q)


def test_every_ik_solution_reproduces_the_pose_by_fk():
    q, T = _random_reachable(500, seed=7)
    sol, valid = ur5.inverse_all(T)
    assert sol.shape == (500, 8, 6) and valid.shape == (500, 8)
    assert valid.any(axis=1).all()
    err = np.abs(ur5.forward(sol) - T[:, None]).max(axis=(2, 3))
    assert err[valid].max() < 1e-9
    # the configuration the pose came from is among the solutions (angles modulo 2π)
    diff = np.abs((sol - q[:, None] + math.pi) % (2 * math.pi) - math.pi).max(axis=2)
    assert np.all(np.where(valid, diff, np.inf).min(axis=1) < 1e-6)
    # a generic pose has all 8
    assert np.mean(valid.sum(axis=1) == 8) > 0.6


def test_single_pose_and_known_home():
    home = np.array([0.0, -math.pi / 2, math.pi / 2, -math.pi / 2, -math.pi / 2, 0.0])
    T = ur5.forward(home)
    # standard DH parameters: the flange at x = a3 - d5 (behind the base), y = -d4, z = d1 - a2 - d6, pointing down
    assert np.allclose(T[:3, 3], [-(0.39225 + 0.09465), -(0.10915), 0.089159 + 0.425 - 0.0823], atol=1e-9)
    sol, valid = ur5.inverse_all(T)
    assert sol.shape == (8, 6)
    best, n = ur5.nearest_solution(sol, valid, reference=home)
    assert n >= 1 and np.allclose(best, home, atol=1e-9)


def test_unreachable_pose_has_no_solution():
    T = np.eye(4)
    T[:3, 3] = (2.0, 0.0, 0.5)
    sol, valid = ur5.inverse_all(T)
    assert not valid.any()
    best, n = ur5.nearest_solution(sol, valid, reference=np.zeros(6))
    assert best is None and n == 0


def test_nearest_solution_picks_the_closest_and_uses_2pi_shifts():
    q, T = _random_reachable(1, seed=3)
    sol, valid = ur5.inverse_all(T[0])
    ref = q[0] + 0.01
    best, _ = ur5.nearest_solution(sol, valid, reference=ref)
    assert np.allclose(best, q[0], atol=1e-6)
    # reference near +2π on the base joint: the 2π-shifted angle is nearer and within ±2π
    ref2 = q[0].copy()
    ref2[0] += 2 * math.pi if q[0][0] < 0 else -2 * math.pi
    best2, _ = ur5.nearest_solution(sol, valid, reference=ref2)
    assert np.allclose(best2, ref2, atol=1e-6)
    assert np.allclose(ur5.forward(best2), T[0], atol=1e-9)


def test_joint_limits_are_respected():
    q, T = _random_reachable(200, seed=11)
    sol, valid = ur5.inverse_all(T)
    limits = np.array([[-math.pi, math.pi], [-math.pi, 0.0], [-math.pi, math.pi], [-math.pi, math.pi],
                       [-math.pi, math.pi], [-math.pi, math.pi]])
    joints, found, counts = ur5.nearest_solutions(sol, valid, reference=np.zeros(6), limits=limits)
    assert found.any() and not found.all()  # the shoulder limit removes some
    ok = joints[found]
    assert np.all(ok >= limits[:, 0] - 1e-12) and np.all(ok <= limits[:, 1] + 1e-12)
    assert np.all(counts[found] >= 1) and np.all(counts[~found] == 0)
    # nothing allowed: nothing found
    tight = np.array([[5.0, 5.1]] * 6)
    _, found_none, _ = ur5.nearest_solutions(sol, valid, reference=np.zeros(6), limits=tight)
    assert not found_none.any()


@pytest.mark.parametrize("seed", [0, 1])
def test_close_to_the_wrist_singularity_still_exact(seed):
    rng = np.random.default_rng(seed)
    q = rng.uniform(-math.pi, math.pi, (50, 6))
    q[:, 4] = 1e-7 * rng.choice([-1.0, 1.0], 50)  # close to the wrist singularity θ5 = 0
    T = ur5.forward(q)
    sol, valid = ur5.inverse_all(T)
    assert valid.any(axis=1).all()
    err = np.abs(ur5.forward(sol) - T[:, None]).max(axis=(2, 3))
    assert err[valid].max() < 1e-9
