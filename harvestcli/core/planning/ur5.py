"""UR5 forward and analytic inverse kinematics (standard DH parameters), batched over poses.

Frames: `base` is the DH base frame (z up along joint 1), `tool0` the flange (DH frame 6, z out of the flange).
The inverse follows the structure of Hawkins, "Analytic Inverse Kinematics for the Universal Robots UR-5/UR-10
Arms" (2013), written for standard DH (joints 2-4 then turn about frame 1's z axis, a planar 2-link problem):
shoulder (θ1, 2 branches) → wrist 2 (θ5, 2) → wrist 3 (θ6) → elbow (θ3, 2) → shoulder lift (θ2) → wrist 1 (θ4),
so a generic reachable pose has 8 solutions. Every solution is checked against the forward kinematics and
dropped when it does not reproduce the pose (guards the acos/asin clipping at the edge of the workspace).

Joint angles are radians; the UR5's joints turn ±2π, so each joint's angle may also be shifted by ±2π:
`nearest_solution` picks, per solution and joint, the shift closest to a reference configuration within the
joint limits, then the solution nearest (Euclidean distance in joint space) to that reference.
"""

from __future__ import annotations

import math

import numpy as np

# Standard UR5 DH parameters (metres, radians).
D = np.array([0.089159, 0.0, 0.0, 0.10915, 0.09465, 0.0823])
A = np.array([0.0, -0.425, -0.39225, 0.0, 0.0, 0.0])
ALPHA = np.array([math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0])
TWO_PI = 2.0 * math.pi
DEFAULT_JOINT_LIMITS_RAD = np.array([[-TWO_PI, TWO_PI]] * 6)
FK_TOLERANCE = 1e-7  # metres and rotation-matrix entries: looser only than float64 round-off near singularities


def _dh(theta: np.ndarray, i: int) -> np.ndarray:
    """DH link transform A_i(θ) for any array of angles: shape θ.shape + (4, 4)."""
    theta = np.asarray(theta, dtype=np.float64)
    ct, st = np.cos(theta), np.sin(theta)
    ca, sa = math.cos(ALPHA[i]), math.sin(ALPHA[i])
    out = np.zeros(theta.shape + (4, 4))
    out[..., 0, 0], out[..., 0, 1], out[..., 0, 2], out[..., 0, 3] = ct, -st * ca, st * sa, A[i] * ct
    out[..., 1, 0], out[..., 1, 1], out[..., 1, 2], out[..., 1, 3] = st, ct * ca, -ct * sa, A[i] * st
    out[..., 2, 1], out[..., 2, 2], out[..., 2, 3] = sa, ca, D[i]
    out[..., 3, 3] = 1.0
    return out


def _inv(T: np.ndarray) -> np.ndarray:
    """Batched rigid inverse, shape (..., 4, 4)."""
    out = np.zeros_like(T)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def forward(joints_rad: np.ndarray) -> np.ndarray:
    """T_base_tool0 for joint angles of shape (..., 6): shape (..., 4, 4)."""
    q = np.asarray(joints_rad, dtype=np.float64)
    if q.shape[-1] != 6:
        raise ValueError(f"UR5 joints must have 6 values, got shape {q.shape}")
    T = _dh(q[..., 0], 0)
    for i in range(1, 6):
        T = T @ _dh(q[..., i], i)
    return T


def _acos_checked(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    ok = np.abs(x) <= 1.0 + 1e-12
    return np.arccos(np.clip(x, -1.0, 1.0)), ok


def inverse_all(T_base_tool0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """All 8 analytic solutions for poses of shape (4, 4) or (N, 4, 4).

    Returns `(joints, valid)`: joints (N, 8, 6) wrapped to (-π, π], valid (N, 8) bool (the solution exists and
    reproduces the pose by forward kinematics). Joint limits are not applied here.
    """
    T = np.asarray(T_base_tool0, dtype=np.float64)
    single = T.ndim == 2
    T = T.reshape(-1, 4, 4)
    n = T.shape[0]
    d4, d6 = D[3], D[5]
    a2, a3 = A[1], A[2]

    # θ1: the wrist centre P05 lies d6 behind the flange along its z axis.
    p05 = T[:, :3, 3] - d6 * T[:, :3, 2]
    r05 = np.hypot(p05[:, 0], p05[:, 1])
    psi = np.arctan2(p05[:, 1], p05[:, 0])
    phi, ok1 = _acos_checked(d4 / np.maximum(r05, 1e-300))
    ok1 &= r05 > 1e-12
    th1 = psi[:, None] + np.stack([phi, -phi], axis=1) + math.pi / 2  # (N, 2)
    valid = np.broadcast_to(ok1[:, None], (n, 2))

    # θ5, θ6 from the flange axes against the shoulder's normal n1 = (sin θ1, -cos θ1, 0):
    # z6·n1 = cos θ5, x6·n1 = sin θ5 cos θ6, y6·n1 = -sin θ5 sin θ6. (By the choice of θ1, z6·n1 also equals
    # (p06·n1 - d4)/d6.) atan2 keeps full precision close to the wrist singularity θ5 = 0. At it (|sin θ5| <
    # 1e-12) θ6 is one of a continuum; 0 is taken, and the FK check drops it when that leaves the elbow short.
    s1, c1 = np.sin(th1), np.cos(th1)
    zn = T[:, 0, 2, None] * s1 - T[:, 1, 2, None] * c1
    xn = T[:, 0, 0, None] * s1 - T[:, 1, 0, None] * c1
    yn = T[:, 0, 1, None] * s1 - T[:, 1, 1, None] * c1
    s5_abs = np.hypot(xn, yn)
    th5_pos = np.arctan2(s5_abs, zn)
    th5 = np.stack([th5_pos, -th5_pos], axis=2)  # (N, 2, 2)
    sign = np.array([1.0, -1.0])[None, None, :]
    singular = (s5_abs < 1e-12)[:, :, None] & np.ones((1, 1, 2), dtype=bool)
    th6 = np.where(singular, 0.0, np.arctan2(-yn[:, :, None] * sign, xn[:, :, None] * sign))
    valid = np.broadcast_to(valid[:, :, None], th5.shape)

    # The planar 3-link problem (θ2, θ3, θ4) in frame 1.
    th1b = np.broadcast_to(th1[:, :, None], th5.shape)
    T01 = _dh(th1b, 0)
    T45 = _dh(th5, 4)
    T56 = _dh(th6, 5)
    T14 = _inv(T01) @ T[:, None, None] @ _inv(T45 @ T56)  # (N, 2, 2, 4, 4)
    # frame 4's origin in frame 1: (a2 c2 + a3 c23, a2 s2 + a3 s23, d4), joints 2-4 turning about z1
    p14x, p14y = T14[..., 0, 3], T14[..., 1, 3]
    r14 = np.hypot(p14x, p14y)
    acos3, ok3 = _acos_checked((r14 ** 2 - a2 ** 2 - a3 ** 2) / (2.0 * a2 * a3))
    th3 = np.stack([acos3, -acos3], axis=3)  # (N, 2, 2, 2)
    valid = valid[..., None] & ok3[..., None]
    th2 = np.arctan2(p14y, p14x)[..., None] - np.arctan2(a3 * np.sin(th3), a2 + a3 * np.cos(th3))
    T12 = _dh(th2, 1)
    T23 = _dh(th3, 2)
    T34 = _inv(T12 @ T23) @ T14[:, :, :, None]
    th4 = np.arctan2(T34[..., 1, 0], T34[..., 0, 0])

    shape = (n, 2, 2, 2)
    q = np.stack([np.broadcast_to(th1[:, :, None, None], shape), th2, th3, th4,
                  np.broadcast_to(th5[..., None], shape), np.broadcast_to(th6[..., None], shape)], axis=-1)
    q = q.reshape(n, 8, 6)
    q = np.mod(q + math.pi, TWO_PI) - math.pi  # (-π, π]
    q = np.where(q <= -math.pi, q + TWO_PI, q)
    valid = np.broadcast_to(valid, shape).reshape(n, 8)
    err = np.abs(forward(q) - T[:, None]).reshape(n, 8, 16).max(axis=2)
    valid = valid & (err < FK_TOLERANCE)
    if single:
        return q[0], valid[0]
    return q, valid


def _shift_towards(q: np.ndarray, reference: np.ndarray, limits: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per joint, the 2π-shift of q nearest the reference within limits: (shifted (..., 6), ok (...))."""
    cand = q[..., None] + TWO_PI * np.array([-2.0, -1.0, 0.0, 1.0, 2.0])  # (..., 6, 5)
    inside = (cand >= limits[:, 0, None] - 1e-12) & (cand <= limits[:, 1, None] + 1e-12)
    dist = np.where(inside, np.abs(cand - reference[..., None]), np.inf)
    k = np.argmin(dist, axis=-1)
    shifted = np.take_along_axis(cand, k[..., None], axis=-1)[..., 0]
    ok = np.all(np.isfinite(np.take_along_axis(dist, k[..., None], axis=-1)[..., 0]), axis=-1)
    return shifted, ok


def nearest_solution(
    solutions: np.ndarray, valid: np.ndarray, *, reference: np.ndarray, limits: np.ndarray = DEFAULT_JOINT_LIMITS_RAD
) -> tuple[np.ndarray | None, int]:
    """The valid solution (shifted by 2π where that is nearer) closest to `reference` within `limits`.

    solutions (8, 6), valid (8,), reference (6,), limits (6, 2). Returns (joints (6,) or None, how many of the
    solutions lie within the limits).
    """
    ref = np.asarray(reference, dtype=np.float64)
    shifted, ok = _shift_towards(np.asarray(solutions), ref, np.asarray(limits, dtype=np.float64))
    ok = ok & np.asarray(valid)
    if not ok.any():
        return None, 0
    dist = np.where(ok, np.linalg.norm(shifted - ref, axis=-1), np.inf)
    return shifted[int(np.argmin(dist))], int(ok.sum())


def nearest_solutions(
    solutions: np.ndarray, valid: np.ndarray, *, reference: np.ndarray, limits: np.ndarray = DEFAULT_JOINT_LIMITS_RAD
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Batched `nearest_solution`: solutions (N, 8, 6), valid (N, 8), reference (N, 6) or (6,).

    Returns (joints (N, 6) with NaN where none, found (N,) bool, counts (N,) solutions within limits).
    """
    sol = np.asarray(solutions)
    ref = np.broadcast_to(np.asarray(reference, dtype=np.float64), (sol.shape[0], 6))
    shifted, ok = _shift_towards(sol, ref[:, None, :], np.asarray(limits, dtype=np.float64))
    ok = ok & np.asarray(valid)
    dist = np.where(ok, np.linalg.norm(shifted - ref[:, None, :], axis=-1), np.inf)
    best = np.argmin(dist, axis=1)
    found = ok.any(axis=1)
    joints = np.take_along_axis(shifted, best[:, None, None], axis=1)[:, 0]
    joints = np.where(found[:, None], joints, np.nan)
    return joints, found, ok.sum(axis=1)


__all__ = ["A", "ALPHA", "D", "DEFAULT_JOINT_LIMITS_RAD", "forward", "inverse_all", "nearest_solution",
           "nearest_solutions"]
