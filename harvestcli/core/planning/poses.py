"""Grasp, pre-grasp and observation poses along an approach axis, and the candidate axes of the approach cone.

For a fruit with centre c and approach axis a (the direction the gripper moves, the third column of
T_base_fruit), radius r:

    grasp       the gripper tip frame at c - a·grasp_offset_m (default: at the centre), z = a
    pre-grasp   ("approach") the tip at c - a·(r + approach_distance_m): approach_distance_m clear of the surface
    observation the camera optical frame at c - a·observe_distance_m, z = a (so it looks at the centre)

The roll about a is free for a round fruit: the gripper's x axis is the capture pose's gripper x axis made
perpendicular to a (and the camera's likewise), so the wrist turns as little as possible.
"""

from __future__ import annotations

import math

import numpy as np


def frames_along(axes: np.ndarray, origins: np.ndarray, x_hint: np.ndarray) -> np.ndarray:
    """(K, 4, 4) frames with z = axes[k] (unit, (K, 3)), origin origins[k], x as close to x_hint (3,) as possible."""
    z = np.asarray(axes, dtype=np.float64)
    z = z / np.linalg.norm(z, axis=1, keepdims=True)
    hint = np.broadcast_to(np.asarray(x_hint, dtype=np.float64), z.shape)
    x = hint - np.sum(hint * z, axis=1, keepdims=True) * z
    bad = np.linalg.norm(x, axis=1) < 1e-6
    if bad.any():  # hint parallel to the axis: any perpendicular will do, chosen deterministically
        alt = np.where(np.abs(z[bad, 0:1]) < 0.9, np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 1.0, 0.0]]))
        x[bad] = alt - np.sum(alt * z[bad], axis=1, keepdims=True) * z[bad]
    x = x / np.linalg.norm(x, axis=1, keepdims=True)
    y = np.cross(z, x)
    T = np.zeros((len(z), 4, 4))
    T[:, :3, 0], T[:, :3, 1], T[:, :3, 2], T[:, :3, 3] = x, y, z, origins
    T[:, 3, 3] = 1.0
    return T


def cone_axes(axis: np.ndarray, *, x_ref: np.ndarray, cone_rad: float, rings: int = 3,
              first_ring_count: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """The axis itself, then `rings` rings of directions at deviations cone·k/rings (k = 1..rings) around it.

    Ring k holds first_ring_count·(k+1)/2 directions (8, 12, 16 by default) starting at the x_ref side.
    Returns (axes (K, 3), deviation_rad (K,)), ordered by deviation.
    """
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    u = np.asarray(x_ref, dtype=np.float64) - np.dot(x_ref, a) * a
    if np.linalg.norm(u) < 1e-6:
        u = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
    u = u / np.linalg.norm(u)
    v = np.cross(a, u)
    out, dev = [a], [0.0]
    if cone_rad > 0:
        for k in range(1, rings + 1):
            alpha = cone_rad * k / rings
            count = int(round(first_ring_count * (k + 1) / 2))
            for j in range(count):
                beta = 2.0 * math.pi * j / count
                out.append(math.cos(alpha) * a + math.sin(alpha) * (math.cos(beta) * u + math.sin(beta) * v))
                dev.append(alpha)
    return np.array(out), np.array(dev)


__all__ = ["cone_axes", "frames_along"]
