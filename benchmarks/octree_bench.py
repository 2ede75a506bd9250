"""build-octree throughput and .bt size, against baselines timed in the same run.

Cloud: a canopy-like camera-frame cloud (leaf patches and branch cylinders 0.4–1.5 m ahead, like one 640x480
RealSense frame fused a few times), N points. Figures (median of --repeat runs):
- points/s into the 5 cm count model (harvestcli: voxelize + threshold + octree with its hierarchy)
  vs np.unique(axis=0) on the same voxel keys (the plain-NumPy baseline), and vs octomap-python's
  `updateNodes(points, True)` (endpoint-only insertion into OctoMap) when it is installed;
- points/s of the log-odds mode with ray-cast free space (one scan) vs octomap-python `insertPointCloud`
  (discretised rays, OpenMP) on the same cloud;
- bytes per occupied voxel of octree.bt (and OctoMap's own writeBinary of the same tree, which must be equal).
open3d's VoxelGrid is timed when open3d imports (it is not a dependency: ~0.3–0.9 GB).

    python3 benchmarks/octree_bench.py [--points 1000000] [--repeat 5]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from harvestcli.core.octree import tree as ot

RES = 0.05


def canopy_cloud(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    n_leaf = int(n * 0.8)
    patches = max(1, n_leaf // 400)
    centers = np.column_stack([rng.uniform(-0.8, 0.8, patches), rng.uniform(-0.6, 0.6, patches),
                               rng.normal(0.9, 0.12, patches)])
    normals = rng.normal(size=(patches, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    e1 = np.cross(normals, [0.0, 0.0, 1.0])
    e1 /= np.maximum(np.linalg.norm(e1, axis=1, keepdims=True), 1e-9)
    e2 = np.cross(normals, e1)
    idx = rng.integers(0, patches, n_leaf)
    a, b = rng.uniform(-0.035, 0.035, n_leaf), rng.uniform(-0.015, 0.015, n_leaf)
    leaves = centers[idx] + a[:, None] * e1[idx] + b[:, None] * e2[idx]
    n_br = n - n_leaf
    t = rng.uniform(-0.8, 0.8, n_br)
    ang = rng.uniform(0, 2 * np.pi, n_br)
    which = rng.integers(0, 6, n_br)
    y0 = np.linspace(-0.5, 0.5, 6)[which]
    branches = np.column_stack([t, y0 + 0.02 * np.cos(ang) + 0.1 * t, 0.95 + 0.02 * np.sin(ang)])
    pts = np.concatenate([leaves, branches]).astype(np.float32)
    cls = np.concatenate([np.full(n_leaf, 1), np.full(n_br, 0)]).astype(np.uint8)
    return pts, cls


def timed(fn, repeat: int) -> tuple[float, object]:
    times, out = [], None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def harvest_count_model(pts: np.ndarray, cls: np.ndarray, min_points: int) -> ot.Octree:
    keys, counts = ot.voxelize(pts, resolution_m=RES, classes=cls)
    occ = counts.sum(axis=1) >= min_points
    tree = ot.Octree.from_keys(keys[occ], resolution_m=RES, counts=counts[occ].sum(axis=1),
                               class_ids=ot.voxel_class(counts[occ]))
    tree.levels()  # the hierarchy, root to leaves
    return tree


def numpy_unique_baseline(pts: np.ndarray, min_points: int) -> np.ndarray:
    keys = np.floor(pts.astype(np.float64) / RES).astype(np.int64)
    uniq, counts = np.unique(keys, axis=0, return_counts=True)
    return uniq[counts >= min_points]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--points", type=int, default=1_000_000)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--min-points", type=int, default=50)
    a = ap.parse_args()
    pts, cls = canopy_cloud(a.points)
    n = len(pts)
    threads = os.environ.get("OMP_NUM_THREADS", str(os.cpu_count()))
    print(f"# cloud: {n} points, voxel {RES} m, min_points {a.min_points}, cpu_count {os.cpu_count()}, "
          f"OMP_NUM_THREADS {threads}, median of {a.repeat}")

    t_ours, tree = timed(lambda: harvest_count_model(pts, cls, a.min_points), a.repeat)
    t_np, base = timed(lambda: numpy_unique_baseline(pts, a.min_points), a.repeat)
    assert len(base) == len(tree), (len(base), len(tree))
    print(f"count model, harvestcli: {n / t_ours / 1e6:.2f} M points/s ({t_ours * 1e3:.0f} ms, {len(tree)} occupied "
          f"voxels, {tree.node_count()} nodes)")
    print(f"count model, np.unique(axis=0) baseline: {n / t_np / 1e6:.2f} M points/s ({t_np * 1e3:.0f} ms); "
          f"ratio harvestcli/baseline {t_np / t_ours:.1f}x")

    try:
        import octomap
    except ImportError:
        octomap = None
        print("octomap-python: not installed (pip install octomap-python), OctoMap baselines skipped")
    pts64 = pts.astype(np.float64)
    if octomap is not None:
        def om_update():
            t = octomap.OcTree(RES)
            t.updateNodes(pts64, True)
            return t
        t_om, _ = timed(om_update, max(1, a.repeat // 2))
        print(f"octomap-python updateNodes (endpoints only): {n / t_om / 1e6:.2f} M points/s ({t_om * 1e3:.0f} ms); "
              f"ratio harvestcli count/octomap {t_om / t_ours:.1f}x")

    def ours_logodds():
        m = ot.LogOddsMap(resolution_m=RES)
        keys, counts = ot.voxelize(pts, resolution_m=RES, classes=cls)
        occ = counts.sum(axis=1) >= a.min_points
        ends = ot.centers_from_keys(keys, resolution_m=RES)
        free = m.ray_codes(origin_m=np.zeros(3), endpoints_m=ends)
        m.integrate(hit_keys=keys[occ], hit_counts=counts[occ], free_codes=free, endpoint_keys=keys)
        return m.octree()
    t_lo, lo_tree = timed(ours_logodds, a.repeat)
    print(f"log-odds scan with ray-cast free space, harvestcli: {n / t_lo / 1e6:.2f} M points/s "
          f"({t_lo * 1e3:.0f} ms, {int(lo_tree.occupied.sum())} occupied, {int((~lo_tree.occupied).sum())} free)")
    if octomap is not None:
        def om_insert():
            t = octomap.OcTree(RES)
            t.insertPointCloud(pts64, np.zeros(3), -1.0, False, True)
            return t
        t_oi, om_tree = timed(om_insert, max(1, a.repeat // 2))
        print(f"octomap-python insertPointCloud (discretize=True, rays): {n / t_oi / 1e6:.2f} M points/s "
              f"({t_oi * 1e3:.0f} ms); ratio harvestcli/octomap {t_oi / t_lo:.1f}x")

    try:
        import open3d as o3d  # noqa: F401
    except Exception as err:  # noqa: BLE001 - ImportError or a missing system library
        print(f"open3d VoxelGrid: not timed ({type(err).__name__}: open3d is not installed here)")
    else:
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts64))
        t_o3, _ = timed(lambda: o3d.geometry.VoxelGrid.create_from_point_cloud(pc, voxel_size=RES), a.repeat)
        print(f"open3d VoxelGrid.create_from_point_cloud: {n / t_o3 / 1e6:.2f} M points/s; "
              f"ratio harvestcli/open3d {t_o3 / t_ours:.1f}x")

    for name, t in (("count", tree), ("logodds", lo_tree)):
        data = t.to_bt()
        n_occ = int(t.occupied.sum())
        line = f"octree.bt ({name} model): {len(data)} bytes, {n_occ} occupied voxels, {len(data) / max(n_occ, 1):.2f} bytes per occupied voxel"
        if octomap is not None:
            with tempfile.TemporaryDirectory() as tmp:
                p = Path(tmp) / "t.bt"
                p.write_bytes(data)
                o = octomap.OcTree(0.1)
                o.readBinary(str(p).encode())
                o.writeBinary(str(p).encode())
                line += f"; OctoMap re-written: {p.stat().st_size} bytes (identical: {p.read_bytes() == data})"
        print(line)


if __name__ == "__main__":
    main()
