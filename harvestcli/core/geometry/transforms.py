"""SE(3) transforms as 4x4 float64 matrices.

Convention: `T_a_b` maps points expressed in frame b into frame a, `p_a = T_a_b @ p_b`, so compositions chain
inner indices: `T_base_camera = T_base_tool @ T_tool_camera`. Quaternions are always named with their order;
ROS messages use (x, y, z, w).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from harvestcli.core.errors import GeometryError
from harvestcli.core.records import MAX_MAGNITUDE, sane_number


def check_transform(T: Any, *, name: str = "transform") -> np.ndarray:
    """Return T as a (4, 4) float64 rigid transform, or raise GeometryError quoting what is wrong."""
    arr = np.asarray(T, dtype=np.float64)
    if arr.shape == (16,):
        arr = arr.reshape(4, 4)
    if arr.shape != (4, 4):
        raise GeometryError(f"{name} must be a 4x4 matrix, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise GeometryError(f"{name} holds non-finite values")
    if np.any(np.abs(arr) > MAX_MAGNITUDE):  # before any product: 1e300 would overflow into warnings
        raise GeometryError(f"{name} holds a value beyond ±{MAX_MAGNITUDE:g} (metres, or a rotation's entries)")
    if not np.allclose(arr[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
        raise GeometryError(f"{name} last row must be [0, 0, 0, 1], got {arr[3].tolist()}")
    R = arr[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-5) or np.linalg.det(R) < 0:
        raise GeometryError(f"{name} rotation is not orthonormal with determinant +1")
    return arr


def transform_from(R: Any, t: Any) -> np.ndarray:
    """(3, 3) rotation and (3,) translation → (4, 4) transform."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(R, dtype=np.float64)
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform: `invert(T_a_b) == T_b_a`."""
    R = T[:3, :3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ T[:3, 3]
    return out


def apply(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Map (N, 3) points (or one (3,) point) from frame b into frame a with `T_a_b`."""
    pts = np.asarray(points, dtype=np.float64)
    return pts @ T[:3, :3].T + T[:3, 3]


def rot_x(angle_rad: float) -> np.ndarray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle_rad: float) -> np.ndarray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(angle_rad: float) -> np.ndarray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def matrix_from_quat_xyzw(q: Sequence[float]) -> np.ndarray:
    """Unit quaternion (x, y, z, w) → (3, 3) rotation matrix (normalised first; scipy's `Rotation`)."""
    from scipy.spatial.transform import Rotation

    x, y, z, w = (float(v) for v in q)
    n = np.sqrt(x * x + y * y + z * z + w * w)
    if n < 1e-12:
        raise GeometryError("quaternion has zero length")
    return Rotation.from_quat([x, y, z, w]).as_matrix()


def quat_xyzw_from_matrix(R: np.ndarray) -> np.ndarray:
    """(3, 3) rotation → unit quaternion (x, y, z, w) with w >= 0."""
    m = np.asarray(R, dtype=np.float64)
    tr = np.trace(m)
    if tr > 0:
        s = np.sqrt(tr + 1.0) * 2
        w, x, y, z = 0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        w, x, y, z = (m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s
    elif m[1, 1] > m[2, 2]:
        s = np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        w, x, y, z = (m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s
    else:
        s = np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        w, x, y, z = (m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s
    q = np.array([x, y, z, w])
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q


def transform_from_pq_xyzw(xyz: Sequence[float], quat_xyzw: Sequence[float]) -> np.ndarray:
    """Translation and (x, y, z, w) quaternion (the ROS / robot.yaml spelling) → (4, 4)."""
    return transform_from(matrix_from_quat_xyzw(quat_xyzw), xyz)


def transform_from_any(value: Any, *, name: str = "transform") -> np.ndarray:
    """A 4x4 (nested list or 16 numbers) or `{xyz: [...], quat_xyzw: [...]}` mapping → checked (4, 4)."""
    if isinstance(value, dict):
        if "xyz" not in value or "quat_xyzw" not in value:
            raise GeometryError(f"{name} must be a 4x4 matrix or {{xyz: [x, y, z], quat_xyzw: [x, y, z, w]}}")
        xyz, quat = value["xyz"], value["quat_xyzw"]
        if not (isinstance(xyz, (list, tuple)) and len(xyz) == 3 and isinstance(quat, (list, tuple)) and len(quat) == 4
                and all(sane_number(v) for v in [*xyz, *quat])):
            raise GeometryError(f"{name}: xyz must be 3 and quat_xyzw 4 finite numbers within ±{MAX_MAGNITUDE:g}")
        return check_transform(transform_from_pq_xyzw(xyz, quat), name=name)
    return check_transform(value, name=name)


def to_list(T: np.ndarray) -> list[list[float]]:
    """(4, 4) → row-major nested list for JSON/YAML."""
    return [[float(v) for v in row] for row in np.asarray(T)]


def angles_from_axis(axis: Sequence[float]) -> tuple[float, float]:
    """Approach axis (camera optical frame) → (theta_rad, phi_rad) with Rz(θ)·Ry(φ)·ẑ = axis/|axis|.

    Rz(θ)·Ry(φ)·(0, 0, 1) = (cos θ sin φ, sin θ sin φ, cos φ). Of the two solutions the one with θ in (-π/2, π/2]
    and φ signed is taken, so both are 0 for +z and small for near-frontal axes (which is what makes the SPEC's
    clamp of θ and φ to ±π/3 meaningful):
        θ = atan(a_y / a_x)   (0 when a_x = a_y = 0; π/2 when a_x = 0 < |a_y|)
        φ = atan2(a_x cos θ + a_y sin θ, a_z)
    The synthetic ground truth (`core.synth.truth`) uses this same function.
    """
    a = np.asarray(axis, dtype=np.float64)
    n = np.linalg.norm(a)
    if n < 1e-12:
        raise GeometryError("axis has zero length")
    ax, ay, az = (float(v) for v in a)  # the angles do not depend on the length
    if abs(ax) < 1e-12:
        theta = 0.0 if abs(ay) < 1e-12 else math.pi / 2
    else:
        theta = math.atan(ay / ax)
    phi = math.atan2(ax * math.cos(theta) + ay * math.sin(theta), az)
    return theta, phi


def rotation_from_angles(theta_rad: float, phi_rad: float) -> np.ndarray:
    """Rz(θ)·Ry(φ): its third column is the approach axis."""
    return rot_z(theta_rad) @ rot_y(phi_rad)
