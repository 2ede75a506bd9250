"""Octree on OctoMap's key grid: keys, counting, constructed clouds, clearance, boxes, log-odds, .bt I/O."""

from __future__ import annotations

import numpy as np
import pytest

from harvestcli.core import octree as ot
from harvestcli.core.geometry.transforms import apply, invert, rot_y, rot_z, transform_from
from harvestcli.core.octree import tree as tree_module
from harvestcli.core.octree.workspace import BRANCH, LEAF, FramePoints, FruitSphere, WorkspaceBuilder, WorkspaceConfig

RES = 0.05


def occupied_set(tree: ot.Octree) -> set[tuple[int, int, int]]:
    return set(map(tuple, (tree.occupied_only().keys - ot.TREE_MAX_VAL).tolist()))


def test_keys_follow_octomap_formula_and_morton_child_order():
    pts = np.array([[0.0, 0.0, 0.0], [-1e-9, 0.049999, 0.05], [-0.05, -0.0500001, 1.2345], [3.1, -2.2, 0.7]])
    keys = ot.keys_from_points(pts, resolution_m=RES)
    assert keys.tolist()[0] == [32768, 32768, 32768]
    assert keys.tolist()[1] == [32767, 32768, 32769]
    assert np.array_equal(keys, np.floor(pts * (1 / RES)).astype(int) + 32768)
    codes = ot.morton_from_keys(keys)
    assert np.array_equal(ot.keys_from_morton(codes), keys)
    # child index at the finest level = x bit + 2 y bit + 4 z bit (OctoMap's computeChildIdx)
    k = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]])
    assert (ot.morton_from_keys(k) & np.uint64(7)).tolist() == [1, 2, 4, 7]
    centers = ot.centers_from_keys(keys, resolution_m=RES)
    assert np.all(np.abs(centers - pts) <= RES / 2 + 1e-12)
    with pytest.raises(Exception, match="outside"):
        ot.keys_from_points(np.array([[2000.0, 0, 0]]), resolution_m=RES)


def test_voxelize_dense_and_sparse_paths_agree(monkeypatch):
    rng = np.random.default_rng(1)
    pts = rng.uniform(-1, 1, (20000, 3))
    cls = rng.integers(0, 3, len(pts))
    k1, c1 = ot.voxelize(pts, resolution_m=RES, classes=cls)
    monkeypatch.setattr(tree_module, "DENSE_CELLS_MAX", 10)
    k2, c2 = ot.voxelize(pts, resolution_m=RES, classes=cls)
    assert np.array_equal(k1, k2) and np.array_equal(c1, c2)
    assert c1.sum() == len(pts)
    ref_keys, ref_counts = np.unique(ot.keys_from_points(pts, resolution_m=RES), axis=0, return_counts=True)
    assert np.array_equal(k1, ref_keys) and np.array_equal(c1.sum(axis=1), ref_counts)


def _build(points: np.ndarray, classes: np.ndarray | None = None, *, min_points: int = 50,
           fruits: list[FruitSphere] | None = None, clearance: float = 0.1):
    cls = np.full(len(points), LEAF, np.uint8) if classes is None else classes
    fp = FramePoints(key="k", stamp_ns=0, frame_id="cam", points_m=points.astype(np.float32), classes=cls,
                     fruit_ids=np.full(len(points), -1, np.int32), fruits=fruits or [])
    b = WorkspaceBuilder(WorkspaceConfig(min_points=min_points, clearance_m=clearance), frame_id="cam")
    b.add(fp)
    return b.finish()


def test_plane_gives_one_layer_of_voxels_and_one_box():
    g = np.arange(0.001, 1.0, 0.004)  # 250 x 250 points over [0, 1) m: 12.5^2 ≈ 156 per voxel
    x, y = np.meshgrid(g, g)
    pts = np.column_stack([x.ravel(), y.ravel(), np.full(x.size, 0.52)])
    ws = _build(pts)
    want = {(i, j, 10) for i in range(20) for j in range(20)}
    assert occupied_set(ws.octree) == want
    assert len(ws.obstacles) == 1
    box = ws.obstacles[0]
    assert box["class"] == "leaf"
    assert np.allclose(box["min_m"], [0, 0, 0.5]) and np.allclose(box["max_m"], [1.0, 1.0, 0.55])


def test_cylinder_gives_its_voxel_column_as_branch_box():
    # a vertical branch of radius 1.5 cm centred in voxel column (2, 3): surface points, dense
    t, h = np.meshgrid(np.linspace(0, 2 * np.pi, 120, endpoint=False), np.arange(0.0005, 0.5, 0.001))
    c = np.array([0.125, 0.175])
    pts = np.column_stack([c[0] + 0.015 * np.cos(t).ravel(), h.ravel(), c[1] + 0.015 * np.sin(t).ravel()])
    ws = _build(pts, np.full(len(pts), BRANCH, np.uint8))
    assert occupied_set(ws.octree) == {(2, j, 3) for j in range(10)}
    assert [(b["class"], b["min_m"], b["max_m"]) for b in ws.obstacles] == [
        ("branch", [0.1, 0.0, 0.15], [0.15, 0.5, 0.2])]
    assert set(ws.octree.class_ids.tolist()) == {0}


def test_sparse_noise_below_the_threshold_gives_nothing():
    rng = np.random.default_rng(2)
    pts = rng.uniform(0, 1, (4000, 3))  # 0.5 points per 5 cm voxel on average
    ws = _build(pts)
    assert len(ws.occupied) == 0 and ws.obstacles == []
    assert len(_build(pts, min_points=1).occupied) > 0


def test_clearance_removes_exactly_the_voxels_near_a_fruit():
    g = np.arange(0.001, 1.0, 0.004)
    x, y = np.meshgrid(g, g)
    pts = np.column_stack([x.ravel(), y.ravel(), np.full(x.size, 0.52)])
    fruit = FruitSphere(id=7, key="k", center_m=np.array([0.5, 0.5, 0.45]), radius_m=0.04)
    full = _build(pts)
    cut = _build(pts, fruits=[fruit], clearance=0.10)
    removed = occupied_set(full.octree) - occupied_set(cut.octree)
    # brute force: nearest point of each voxel cube to the centre, minus the radius, below the clearance
    expect = set()
    for k in occupied_set(full.octree):
        lo = np.array(k) * RES
        nearest = np.clip(fruit.center_m, lo, lo + RES)
        if np.linalg.norm(nearest - fruit.center_m) - fruit.radius_m < 0.10:
            expect.add(k)
    assert removed == expect and 0 < len(expect) < 100
    assert cut.removed == len(expect)
    assert occupied_set(cut.octree) <= occupied_set(full.octree)


def test_merge_boxes_cover_exactly_and_are_disjoint():
    rng = np.random.default_rng(3)
    grid = rng.random((9, 7, 8)) < 0.45
    keys = np.argwhere(grid) + 100
    boxes = ot.merge_boxes(keys)
    cover = np.zeros((9, 7, 8), int)
    for lo, hi in boxes:
        lo, hi = lo - 100, hi - 100
        cover[lo[0]:hi[0] + 1, lo[1]:hi[1] + 1, lo[2]:hi[2] + 1] += 1
    assert np.array_equal(cover, grid.astype(int))
    assert len(boxes) < grid.sum()
    assert ot.merge_boxes(np.zeros((0, 3))) == []


def test_hierarchy_levels_and_root_cube():
    keys = np.array([[32770, 32770, 32770], [32771, 32772, 32770]])
    tree = ot.Octree.from_keys(keys, resolution_m=RES)
    levels = tree.levels()
    assert len(levels) == 17 and len(levels[0]) == 1 and len(levels[16]) == 2
    for d in range(16):  # every node's parent exists one level up
        assert set((levels[d + 1] >> np.uint64(3)).tolist()) == set(levels[d].tolist())
    depth, lo, size = tree.root_node()
    assert depth == 13 and size == pytest.approx(0.4)  # keys 32768..32775 on each axis: an 8-voxel cube
    assert np.allclose(lo, [0, 0, 0])
    assert tree.node_count() == sum(len(lv) for lv in levels)


def _random_tree(seed: int = 0) -> ot.Octree:
    rng = np.random.default_rng(seed)
    keys = np.unique(rng.integers(32700, 32840, (3000, 3)), axis=0)
    block = np.argwhere(np.ones((4, 4, 4), bool)) + 32800  # aligned full block: prunes to one node
    keys = np.unique(np.concatenate([keys, block]), axis=0)
    occ = rng.random(len(keys)) < 0.7
    occ[np.all((keys >= 32800) & (keys < 32804), axis=1)] = True
    return ot.Octree.from_keys(keys, resolution_m=RES, occupied=occ)


def test_bt_round_trip_with_pruning():
    tree = _random_tree()
    data = tree.to_bt()
    assert data.startswith(b"# Octomap OcTree binary file\n")
    assert b"\nid OcTree\n" in data and b"\nres 0.05\ndata\n" in data
    n = tree.bt_node_count(prune=True)
    assert n < tree.bt_node_count(prune=False) == tree.node_count()
    assert f"\nsize {n}\n".encode() in data
    back = ot.read_bt(data)
    assert np.array_equal(back.codes, tree.codes) and np.array_equal(back.occupied, tree.occupied)
    unpruned = ot.read_bt(tree.to_bt(prune=False))
    assert np.array_equal(unpruned.codes, tree.codes)
    # every inner node costs 2 bytes
    body = data[data.index(b"\ndata\n") + 6:]
    _, states = tree._bt_nodes(prune=True)
    assert len(body) == 2 * sum(int((s == 3).sum()) for s in states)
    with pytest.raises(Exception, match="OctoMap"):
        ot.read_bt(b"not a tree")


def test_bt_opens_in_octomap_with_the_same_leaves(tmp_path):
    octomap = pytest.importorskip("octomap", reason="octomap-python (pip install harvestcli[dev]) is not installed")
    tree = _random_tree(4)
    path = tmp_path / "t.bt"
    path.write_bytes(tree.to_bt())
    o = octomap.OcTree(0.1)
    assert o.readBinary(str(path).encode())
    assert o.getResolution() == pytest.approx(RES) and o.size() == tree.bt_node_count()
    occ, free = [], []
    for leaf in o.begin_leafs():
        n = int(round(leaf.getSize() / RES))
        lo = np.asarray(leaf.getCoordinate()) - (n - 1) / 2 * RES
        cells = np.argwhere(np.ones((n, n, n), bool)) * RES + lo
        (occ if o.isNodeOccupied(leaf) else free).append(cells)
    occ_keys = ot.keys_from_points(np.concatenate(occ), resolution_m=RES)
    free_keys = ot.keys_from_points(np.concatenate(free), resolution_m=RES)
    assert set(map(tuple, occ_keys.tolist())) == set(map(tuple, tree.keys[tree.occupied].tolist()))
    assert set(map(tuple, free_keys.tolist())) == set(map(tuple, tree.keys[~tree.occupied].tolist()))
    # OctoMap writing the tree back gives our bytes exactly
    again = tmp_path / "again.bt"
    o.writeBinary(str(again).encode())
    assert again.read_bytes() == path.read_bytes()
    # and a point query on an occupied voxel centre finds an occupied node
    c = tree.occupied_only().centers_m[0]
    node = o.search(c)
    assert o.isNodeOccupied(node)


def test_logodds_sensor_model_and_rays():
    m = ot.LogOddsMap(resolution_m=RES)
    hit = ot.keys_from_points(np.array([[0.0, 0.0, 1.0]]), resolution_m=RES)
    free = m.ray_codes(origin_m=np.zeros(3), endpoints_m=ot.centers_from_keys(hit, resolution_m=RES))
    ray_keys = ot.keys_from_morton(free) - ot.TREE_MAX_VAL
    assert len(ray_keys) == 20 and set(ray_keys[:, 2].tolist()) == set(range(20))  # voxels z = 0 .. 0.95
    for _ in range(10):
        m.integrate(hit_keys=hit, hit_counts=np.array([[0, 60, 0]]), free_codes=free, endpoint_keys=hit)
    tree = m.octree()
    lo = dict(zip(tree.codes.tolist(), tree.log_odds.tolist()))
    assert lo[int(ot.morton_from_keys(hit)[0])] == pytest.approx(ot.logodds(0.971), abs=1e-5)  # clamped high
    assert lo[int(free[0])] == pytest.approx(ot.logodds(0.1192), abs=1e-5)  # clamped low
    assert tree.occupied.sum() == 1 and tree.counts[tree.occupied][0] == 600
    # one scan: occupied wins over free for the same voxel, each voxel updated once
    m2 = ot.LogOddsMap(resolution_m=RES)
    m2.integrate(hit_keys=hit, hit_counts=np.array([[0, 1, 0]]), free_codes=np.r_[free, ot.morton_from_keys(hit)])
    t2 = m2.octree()
    assert t2.log_odds[t2.occupied][0] == pytest.approx(ot.logodds(0.7), abs=1e-6)
    assert np.allclose(t2.log_odds[~t2.occupied], ot.logodds(0.4), atol=1e-6)


def _view(points_world: np.ndarray, T_world_camera: np.ndarray, key: str) -> FramePoints:
    pts = apply(invert(T_world_camera), points_world).astype(np.float32)
    return FramePoints(key=key, stamp_ns=0, frame_id="cam", points_m=pts, classes=np.full(len(pts), LEAF, np.uint8),
                       fruit_ids=np.full(len(pts), -1, np.int32))


@pytest.mark.parametrize("mode", ["count", "logodds"])
def test_two_views_fuse_to_the_single_view_models_where_they_overlap(mode):
    # an object (a 0.6 x 0.6 m board at x = 1 m in the world) seen from two camera poses; each view sees part
    g = np.arange(0.0015, 0.6, 0.003)
    yy, zz = np.meshgrid(g, g)
    board = np.column_stack([np.full(yy.size, 1.02), yy.ravel(), zz.ravel()])
    look_x = rot_y(np.pi / 2)  # camera z along world +x
    T_a = transform_from(look_x, [0.0, 0.2, 0.3])
    T_b = transform_from(rot_z(0.2) @ look_x, [0.1, 0.35, 0.3])
    part_a, part_b = board[board[:, 1] < 0.4], board[board[:, 1] >= 0.2]
    cfg = WorkspaceConfig(min_points=50, clearance_m=0.1, mode=mode)

    def model(views):
        b = WorkspaceBuilder(cfg, frame_id="world")
        for fp, T in views:
            b.add(fp, T_ref_camera=T)
        return occupied_set(b.finish().octree)

    va, vb = _view(part_a, T_a, "a"), _view(part_b, T_b, "b")
    single_a, single_b = model([(va, T_a)]), model([(vb, T_b)])
    fused = model([(va, T_a), (vb, T_b)])
    overlap = single_a & single_b
    assert len(overlap) > 10
    assert fused & overlap == overlap  # where both single views see the object, the fused model agrees
    assert fused == single_a | single_b
    # and the voxels are those of the whole board's front layer (x = 1.0..1.05) that either part fills
    assert {k[0] for k in fused} == {20}
