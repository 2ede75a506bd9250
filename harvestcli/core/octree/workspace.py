"""The robot's workspace: classified points from RGB-D frames, fruit spheres, the occupancy octree and obstacles.

Points of one frame (camera optical frame, metres), from its depth and the predictions' masks:
- fruit: pixels of an apple instance mask (or semantic class 1), kept apart, per instance (cloud.ply and the
  fruit spheres when no `fruits.json` is given);
- branch: semantic class 2;
- leaf: every other pixel with valid depth in (0, max_range] that is *canopy*, i.e. whose depth lies within
  `canopy_band_m` of the frame's canopy depth, the median depth of its fruit and branch pixels. The semantic
  masks have no leaf class (leaves are 0 there, as sky, ground and the far row are), so "non-background"
  is decided by depth: the range cut drops the far row and the sky (no depth), the canopy band drops
  the ground and anything well in front of or behind the tree row. With fewer than 50 fruit and
  branch pixels the band is not applied (range only);
- other: when a frame has no semantic mask, its non-fruit points cannot be told apart: class "other".

Fruit spheres: from `fruits.json` (status ok) when given, else estimated from each mask's points: radius from
the mask's lateral extent (robust 5–95 % range), centre = centroid of the visible surface pushed back by
radius/2 along the viewing ray (the centroid of a visible hemisphere lies r/2 in front of the centre).

Octree (`octree.py`), per `WorkspaceConfig.mode`:
- count (the thesis): a voxel is occupied when one frame puts at least `min_points` points in it; several
  frames fuse in the reference frame by union (counts summed), so the rule does not depend on how many
  frames saw a voxel;
- logodds (OctoMap): per frame, voxels with at least `min_points` points are hits, the voxels on the rays from
  the camera to every endpoint voxel (all classified points, fruit included) are misses; log-odds clamped.
Then voxels within `clearance_m` of a fruit's surface are removed, and each class's remaining voxels merge
into axis-aligned boxes.
"""

from __future__ import annotations

import math
import os
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping

import numpy as np

from harvestcli.core.errors import InputError, UsageError
from harvestcli.core.octree import tree as ot
from harvestcli.core.geometry.transforms import apply, check_transform, invert, transform_from_any, transform_from_pq_xyzw
from harvestcli.core.records import Frame

BRANCH, LEAF, OTHER, FRUIT = 0, 1, 2, 3
POINT_CLASS_NAMES = ("branch", "leaf", "other", "fruit")
CLASS_COLORS = np.array([[140, 90, 40], [60, 170, 60], [150, 150, 150], [220, 30, 30]], np.uint8)
MODES = ("count", "logodds")
MIN_CANOPY_PIXELS = 50


@dataclass(frozen=True, kw_only=True)
class WorkspaceConfig:
    voxel_m: float = 0.05
    min_points: int = 50
    clearance_m: float = 0.10
    mode: str = "count"
    max_range_m: float = 1.5
    min_range_m: float = 0.1
    canopy_band_m: float | None = 0.5
    branch_share: float = 0.2

    def __post_init__(self) -> None:
        if not (0.001 <= self.voxel_m <= 10):
            raise UsageError(f"--voxel must be between 0.001 and 10 m, got {self.voxel_m}")
        if self.min_points < 1:
            raise UsageError(f"--min-points must be at least 1, got {self.min_points}")
        if self.clearance_m < 0:
            raise UsageError(f"--clearance must not be negative, got {self.clearance_m}")
        if self.mode not in MODES:
            raise UsageError(f"--mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        if not (self.max_range_m > self.min_range_m >= 0):
            raise UsageError(f"--max-range must be above {self.min_range_m} m, got {self.max_range_m}")
        if self.canopy_band_m is not None and self.canopy_band_m <= 0:
            raise UsageError(f"--canopy-band must be positive, got {self.canopy_band_m}")

    def to_dict(self) -> dict[str, Any]:
        return {"voxel_m": self.voxel_m, "min_points": self.min_points, "clearance_m": self.clearance_m,
                "mode": self.mode, "max_range_m": self.max_range_m, "canopy_band_m": self.canopy_band_m}


@dataclass(frozen=True, kw_only=True)
class FruitSphere:
    id: int
    key: str
    center_m: np.ndarray  # (3,) in the frame it is expressed in
    radius_m: float
    annotation_id: int | None = None
    source: str = "mask"  # "mask" (estimated here) or "fruits" (fruits.json)


@dataclass(kw_only=True, eq=False)
class FramePoints:
    """Classified points of one frame in its camera frame: classes BRANCH/LEAF/OTHER/FRUIT, fruit_ids for FRUIT."""

    key: str
    stamp_ns: int
    frame_id: str
    points_m: np.ndarray  # (N, 3) float32
    classes: np.ndarray  # (N,) uint8
    fruit_ids: np.ndarray  # (N,) int32, -1 for non-fruit
    fruits: list[FruitSphere] = field(default_factory=list)
    canopy_depth_m: float | None = None


# -- predictions and fruits.json -----------------------------------------------------------------------------------

def _key_match(key: str, table: Mapping[str, Any]) -> Any:
    """Exact key, else the one entry whose key ends with '/' + key or that key ends with (folder vs COCO keys)."""
    if key in table:
        return table[key]
    hits = [k for k in table if k.endswith("/" + key) or key.endswith("/" + k)]
    return table[hits[0]] if len(hits) == 1 else None


@dataclass(kw_only=True)
class PredictionEntry:
    key: str
    width: int
    height: int
    apples: list[tuple[int, dict]]  # (annotation id, RLE)
    semantic_path: Path | None


class Predictions:
    """A predictions (or ground-truth) COCO file: apple masks and semantic PNG per frame key."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        from harvestcli.core.io.formats.coco import load_coco

        self.path = Path(path)
        ds = load_coco(self.path)
        by_image = ds.annotations_by_image()
        self.entries: dict[str, PredictionEntry] = {}
        for im in ds.images:
            apples = [(a.id, dict(a.rle)) for a in by_image.get(im.id, []) if a.category_id == 1 and a.rle]
            sem = im.extra.get("semantic_file")
            sem_path = (self.path.parent / sem) if isinstance(sem, str) and sem else None
            self.entries[im.file_name] = PredictionEntry(key=im.file_name, width=im.width, height=im.height,
                                                         apples=apples, semantic_path=sem_path)

    def get(self, key: str) -> PredictionEntry | None:
        return _key_match(key, self.entries)

    def masks(self, entry: PredictionEntry) -> tuple[list[tuple[int, np.ndarray]], np.ndarray | None]:
        """Decoded apple masks [(annotation id, (H, W) bool)] and the semantic mask (H, W) uint8 or None."""
        from harvestcli.core.io.formats.coco import mask_from_rle

        apples = []
        for ann_id, rle in entry.apples:
            try:
                apples.append((ann_id, mask_from_rle(rle)))
            except Exception as err:  # noqa: BLE001 - pycocotools raises assorted errors on bad RLE
                raise InputError(self.path, f"annotation {ann_id}: cannot decode its mask: {err}") from None
        semantic = None
        if entry.semantic_path is not None:
            import cv2

            if not entry.semantic_path.is_file():
                raise InputError(entry.semantic_path, f"semantic mask of {entry.key!r} listed in {self.path} "
                                                      "does not exist")
            semantic = cv2.imread(str(entry.semantic_path), cv2.IMREAD_UNCHANGED)
            if semantic is None or semantic.ndim != 2:
                raise InputError(entry.semantic_path, "not a single-channel semantic PNG (0 background, 1 apple, "
                                                      "2 branch)")
        return apples, semantic


def load_fruits(path: str | os.PathLike[str]) -> dict[str, list[FruitSphere]]:
    """fruits.json (SPEC §2) → {frame key: [FruitSphere]} of the fruits with status ok, camera frame."""
    from harvestcli.core.io.formats.coco import read_json

    p = Path(path)
    return spheres_from_doc(read_json(p), path=p)


def spheres_from_doc(data: Any, *, path: Path | None = None) -> dict[str, list[FruitSphere]]:
    """A fruits.json document (SPEC §2, already parsed) → {frame key: [FruitSphere]} of its ok fruits."""
    p = path
    if not isinstance(data, dict) or not isinstance(data.get("frames"), list):
        raise InputError(p, "not a fruits.json: expected an object with a 'frames' list")
    out: dict[str, list[FruitSphere]] = {}
    for i, fr in enumerate(data["frames"]):
        if not isinstance(fr, dict) or not isinstance(fr.get("key"), str):
            raise InputError(p, f"frames[{i}]: missing 'key'")
        spheres = out.setdefault(fr["key"], [])
        for j, f in enumerate(fr.get("fruits") or []):
            where = f"frames[{i}].fruits[{j}]"
            if not isinstance(f, dict):
                raise InputError(p, f"{where}: expected an object")
            if f.get("status", "ok") != "ok":
                continue
            try:
                c = np.asarray(f["center_m"], dtype=np.float64).reshape(3)
                r = float(f["radius_m"])
            except (KeyError, TypeError, ValueError):
                raise InputError(p, f"{where}: needs 'center_m' [x, y, z] and 'radius_m'") from None
            if not (np.all(np.isfinite(c)) and math.isfinite(r) and r > 0):
                raise InputError(p, f"{where}: centre and radius must be finite, radius positive")
            spheres.append(FruitSphere(id=int(f.get("id", j)), key=fr["key"], center_m=c, radius_m=r,
                                       annotation_id=f.get("annotation_id"), source="fruits"))
    return out


# -- points of one frame -------------------------------------------------------------------------------------------

def sphere_from_points(points_m: np.ndarray) -> tuple[np.ndarray, float] | None:
    """A rough fruit sphere from its visible surface points (see the module docstring); None when < 10 points."""
    p = np.asarray(points_m, dtype=np.float64)
    if len(p) < 10:
        return None
    z_med = float(np.median(p[:, 2]))
    p = p[np.abs(p[:, 2] - z_med) < 0.08]  # drop flying pixels at the mask's edge
    if len(p) < 10:
        return None
    lo, hi = np.percentile(p[:, :2], [5, 95], axis=0)
    r = float(np.clip(np.mean(hi - lo) / 2 / 0.9, 0.015, 0.10))
    centroid = p.mean(axis=0)
    ray = centroid / max(np.linalg.norm(centroid), 1e-9)
    return centroid + ray * (r / 2), r


def frame_points(frame: Frame, *, apple_masks: list[tuple[int, np.ndarray]], semantic: np.ndarray | None,
                 config: WorkspaceConfig, fruits: list[FruitSphere] | None = None,
                 source: object = None) -> FramePoints:
    """Classify the valid depth pixels of `frame` (module docstring) into camera-frame points."""
    from harvestcli.core.geometry.camera import deproject_pixels

    where = source or frame.source or frame.key
    if frame.depth is None:
        raise InputError(where, f"frame {frame.key!r} has no depth: build-octree needs RGB-D frames "
                                "(folders: --depth-dir)")
    if frame.intrinsics is None:
        raise InputError(where, f"frame {frame.key!r} has no intrinsics (folders: --intrinsics camera.yaml)")
    H, W = frame.depth.shape
    depth = frame.depth
    valid = np.isfinite(depth) & (depth > config.min_range_m) & (depth <= config.max_range_m)
    fruit_id = np.full((H, W), -1, np.int32)
    for ann_id, mask in apple_masks:
        if mask.shape != (H, W):
            raise InputError(where, f"annotation {ann_id}'s mask is {mask.shape[1]}x{mask.shape[0]}, the frame "
                                    f"{frame.key!r} is {W}x{H}")
        fruit_id[mask & (fruit_id < 0)] = ann_id
    if semantic is not None and semantic.shape != (H, W):
        raise InputError(where, f"semantic mask is {semantic.shape[1]}x{semantic.shape[0]}, the frame "
                                f"{frame.key!r} is {W}x{H}")
    is_fruit = fruit_id >= 0
    if semantic is not None:
        is_fruit |= semantic == 1
        is_branch = (semantic == 2) & ~is_fruit
    else:
        is_branch = np.zeros((H, W), bool)
    cls = np.full((H, W), 255, np.uint8)
    cls[valid & is_fruit] = FRUIT
    cls[valid & is_branch] = BRANCH
    rest = valid & ~is_fruit & ~is_branch
    anchor = depth[valid & (is_fruit | is_branch)]
    canopy = float(np.median(anchor)) if len(anchor) >= MIN_CANOPY_PIXELS else None
    if canopy is not None and config.canopy_band_m is not None:
        rest &= np.abs(depth - canopy) <= config.canopy_band_m
    cls[rest] = LEAF if semantic is not None else OTHER
    v, u = np.nonzero(cls != 255)
    pts = deproject_pixels(u, v, depth[v, u], frame.intrinsics).astype(np.float32)
    classes = cls[v, u]
    fids = np.where(classes == FRUIT, fruit_id[v, u], -1).astype(np.int32)
    if fruits is None:
        fruits = []
        for ann_id, _ in apple_masks:
            sel = fids == ann_id
            est = sphere_from_points(pts[sel])
            if est is not None:
                fruits.append(FruitSphere(id=int(ann_id), key=frame.key, center_m=est[0], radius_m=est[1],
                                          annotation_id=int(ann_id), source="mask"))
    return FramePoints(key=frame.key, stamp_ns=frame.stamp_ns, frame_id=frame.frame_id or "camera", points_m=pts,
                       classes=classes, fruit_ids=fids, fruits=list(fruits), canopy_depth_m=canopy)


# -- camera poses --------------------------------------------------------------------------------------------------

class TfTable:
    """Transforms read from a recording's /tf and /tf_static: lookups of parent → child at a stamp.

    Each edge keeps its samples; a lookup chains edges along the tree path and takes each edge's sample nearest
    in time (static edges: the latest). The recording is read once, through the source's own reader."""

    def __init__(self, edges: dict[tuple[str, str], list[tuple[int, np.ndarray]]], *, source: object) -> None:
        self.source = source
        self.edges = {k: (np.array([s for s, _ in v], np.int64), [T for _, T in v]) for k, v in edges.items()}
        self.children: dict[str, list[str]] = defaultdict(list)
        self.parent: dict[str, str] = {}
        for parent, child in self.edges:
            self.parent[child] = parent

    @classmethod
    def from_recording(cls, source: Any, *, topics: tuple[str, ...] = ("/tf", "/tf_static")) -> "TfTable":
        if not hasattr(source, "_open") or not hasattr(source, "topics"):
            raise InputError(getattr(source, "path", None), "transforms from /tf need a recording (bag or MCAP) "
                                                            "as SOURCE; give --poses robot.yaml with frames instead")
        names = {t.name for t in source.topics}
        wanted = [t for t in names if t.lstrip("/") in {x.lstrip("/") for x in topics}]
        if not wanted:
            raise InputError(source.path, "the recording has no /tf or /tf_static topic")
        edges: dict[tuple[str, str], list[tuple[int, np.ndarray]]] = defaultdict(list)
        with source._open() as reader:
            decoders = {t: reader.decoder(t) for t in wanted}
            for topic, log_ns, payload in reader.messages(wanted):
                msg = decoders[topic](payload)
                static = topic.lstrip("/") == "tf_static"
                for parent, child, stamp, T in _transforms_of(msg):
                    edges[(parent.lstrip("/"), child.lstrip("/"))].append((-1 if static else (stamp or log_ns), T))
        return cls(dict(edges), source=source.path)

    def lookup(self, target: str, frame: str, stamp_ns: int) -> np.ndarray:
        """T_target_frame at stamp_ns."""
        target, frame = target.lstrip("/"), frame.lstrip("/")

        def chain(f: str) -> list[str]:
            out = [f]
            while out[-1] in self.parent and len(out) < 64:
                out.append(self.parent[out[-1]])
            return out

        up_f, up_t = chain(frame), chain(target)
        common = next((f for f in up_f if f in up_t), None)
        if common is None:
            raise InputError(self.source, f"/tf holds no chain from {target!r} to {frame!r} (frames: "
                                          f"{', '.join(sorted(set(self.parent) | set(self.parent.values())))})")

        def to_root(path: list[str]) -> np.ndarray:  # T_common_path[0]
            T = np.eye(4)
            for child in path[:path.index(common)][::-1]:
                stamps, mats = self.edges[(self.parent[child], child)]
                i = int(np.argmin(np.abs(np.where(stamps < 0, stamp_ns, stamps) - stamp_ns)))
                T = T @ mats[i]
            return T

        # to_root builds T_common_x walking down from common to x
        return invert(to_root(up_t)) @ to_root(up_f)


def _transforms_of(msg: Any) -> Iterator[tuple[str, str, int | None, np.ndarray]]:
    """(parent, child, stamp_ns, T_parent_child) of a tf2_msgs/TFMessage or foxglove.FrameTransforms (any decoding)."""
    def get(o: Any, name: str) -> Any:
        return o.get(name) if isinstance(o, dict) else getattr(o, name)

    for t in get(msg, "transforms"):
        if isinstance(t, dict) or hasattr(t, "parent_frame_id"):  # Foxglove
            parent, child = get(t, "parent_frame_id"), get(t, "child_frame_id")
            tr, rot = get(t, "translation"), get(t, "rotation")
            ts = get(t, "timestamp")
            stamp = ts if isinstance(ts, int) else None
            if isinstance(ts, dict):
                stamp = int(ts.get("sec", 0)) * 1_000_000_000 + int(ts.get("nsec", 0))
        else:
            header = get(t, "header")
            parent, child = get(header, "frame_id"), get(t, "child_frame_id")
            st = get(header, "stamp")
            sec = getattr(st, "sec", getattr(st, "secs", 0))
            nsec = getattr(st, "nanosec", getattr(st, "nsecs", 0))
            stamp = int(sec) * 1_000_000_000 + int(nsec)
            tf = get(t, "transform")
            tr, rot = get(tf, "translation"), get(tf, "rotation")
        xyz = [float(get(tr, a)) for a in "xyz"]
        q = [float(get(rot, a)) for a in "xyzw"]
        yield str(parent), str(child), stamp, transform_from_pq_xyzw(xyz, q)


class Poses:
    """Per-frame T_ref_camera from robot.yaml (`frames: {KEY: {T_base_ee | T_base_camera}}`, a fixed `T_base_ee`,
    or `tf_topic` to read T_base_ee from the recording) chained as T_base_ee · T_ee_gripper · T_gripper_camera."""

    def __init__(self, path: str | os.PathLike[str], *, source: Any = None) -> None:
        import yaml

        self.path = Path(path)
        try:
            data = yaml.safe_load(self.path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise InputError(self.path, "no such file") from None
        except (OSError, UnicodeDecodeError, yaml.YAMLError) as err:
            raise InputError(self.path, f"cannot read as YAML: {' '.join(str(err).split())}") from None
        if not isinstance(data, dict):
            raise InputError(self.path, "robot.yaml must be a mapping")
        from harvestcli.core.errors import GeometryError

        def T(value: Any, name: str) -> np.ndarray:  # noqa: N802
            try:
                return transform_from_any(value, name=name)
            except GeometryError as err:
                raise InputError(self.path, str(err)) from None

        self.base_frame = str(data.get("base_frame", "base"))
        self.ee_frame = str(data.get("ee_frame", "tool0"))
        self.camera_frame = str(data.get("camera_frame", "camera_color_optical_frame"))
        self.T_ee_gripper = T(data.get("T_ee_gripper", np.eye(4).tolist()), "T_ee_gripper")
        self.T_gripper_camera = T(data.get("T_gripper_camera", np.eye(4).tolist()), "T_gripper_camera")
        self.T_ee_camera = self.T_ee_gripper @ self.T_gripper_camera
        self.fixed = T(data["T_base_ee"], "T_base_ee") if data.get("T_base_ee") is not None else None
        self.frames: dict[str, np.ndarray] = {}
        for key, entry in (data.get("frames") or {}).items():
            if not isinstance(entry, dict):
                raise InputError(self.path, f"frames[{key!r}] must be a mapping with T_base_ee or T_base_camera")
            if "T_base_camera" in entry:
                self.frames[str(key)] = T(entry["T_base_camera"], f"frames[{key!r}].T_base_camera")
            elif "T_base_ee" in entry:
                self.frames[str(key)] = T(entry["T_base_ee"], f"frames[{key!r}].T_base_ee") @ self.T_ee_camera
            else:
                raise InputError(self.path, f"frames[{key!r}] has neither T_base_ee nor T_base_camera")
        self.tf: TfTable | None = None
        if data.get("tf_topic") and not self.frames:
            if source is None:
                raise InputError(self.path, "tf_topic needs a recording as SOURCE")
            self.tf = TfTable.from_recording(source, topics=(str(data["tf_topic"]), "/tf_static"))

    def T_ref_camera(self, key: str, stamp_ns: int) -> np.ndarray:  # noqa: N802
        hit = _key_match(key, self.frames)
        if hit is not None:
            return hit
        if self.tf is not None:
            return self.tf.lookup(self.base_frame, self.ee_frame, stamp_ns) @ self.T_ee_camera
        if self.fixed is not None:
            return self.fixed @ self.T_ee_camera
        raise InputError(self.path, f"no pose for frame {key!r}: add it under 'frames' or give a fixed T_base_ee")


class TfPoses:
    """T_base_camera straight from the recording's /tf (+ /tf_static) at each frame's stamp."""

    def __init__(self, source: Any, *, base_frame: str = "base") -> None:
        self.tf = TfTable.from_recording(source)
        self.base_frame = base_frame

    def T_ref_camera(self, key: str, stamp_ns: int, *, camera_frame: str) -> np.ndarray:  # noqa: N802
        return self.tf.lookup(self.base_frame, camera_frame, stamp_ns)


# -- the build -----------------------------------------------------------------------------------------------------

@dataclass(kw_only=True, eq=False)
class Workspace:
    frame_id: str
    config: WorkspaceConfig
    octree: ot.Octree  # every known leaf (occupied after clearance, plus free leaves in logodds mode)
    removed: int  # occupied voxels removed by the fruit clearance
    obstacles: list[dict]
    fruits: list[FruitSphere]  # in frame_id
    cloud_m: np.ndarray  # (N, 3) float32 in frame_id
    cloud_classes: np.ndarray
    cloud_fruit_ids: np.ndarray
    frames: list[str]
    points_in: int = 0

    @property
    def occupied(self) -> ot.Octree:
        return self.octree.occupied_only()


class WorkspaceBuilder:
    """Feed frames with `add(points, T_ref_camera)`, then `finish()`: streaming, memory = the model + the cloud."""

    def __init__(self, config: WorkspaceConfig, *, frame_id: str, cloud_max_points: int = 3_000_000,
                 cloud_max_per_frame: int | None = None) -> None:
        self.config = config
        self.frame_id = frame_id
        self.parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self.logodds = ot.LogOddsMap(resolution_m=config.voxel_m) if config.mode == "logodds" else None
        self.fruits: list[FruitSphere] = []
        self.cloud: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self.frames: list[str] = []
        self.points_in = 0
        self.cloud_max_points = cloud_max_points
        self.cloud_max_per_frame = cloud_max_per_frame  # long fusions: keep an even subsample of each frame's cloud

    def add(self, fp: FramePoints, *, T_ref_camera: np.ndarray | None = None) -> None:  # noqa: N803
        c = self.config
        T = np.eye(4) if T_ref_camera is None else check_transform(T_ref_camera, name=f"pose of {fp.key}")
        pts = fp.points_m if T_ref_camera is None else apply(T, fp.points_m).astype(np.float32)
        solid = fp.classes != FRUIT
        keys, counts = ot.voxelize(pts[solid], resolution_m=c.voxel_m, classes=fp.classes[solid])
        occ = counts.sum(axis=1) >= c.min_points
        self.points_in += int(solid.sum())
        if self.logodds is not None:
            end_keys = np.unique(ot.keys_from_points(pts, resolution_m=c.voxel_m), axis=0)
            ends = ot.centers_from_keys(end_keys, resolution_m=c.voxel_m)
            free = self.logodds.ray_codes(origin_m=T[:3, 3], endpoints_m=ends)
            self.logodds.integrate(hit_keys=keys[occ], hit_counts=counts[occ], free_codes=free, endpoint_keys=end_keys)
        else:
            self.parts.append((keys, counts, occ))
        for f in fp.fruits:
            self.fruits.append(FruitSphere(id=f.id, key=f.key, center_m=apply(T, f.center_m), radius_m=f.radius_m,
                                           annotation_id=f.annotation_id, source=f.source))
        cap = self.cloud_max_per_frame
        step = int(math.ceil(len(pts) / cap)) if cap and len(pts) > cap else 1
        self.cloud.append((pts[::step], fp.classes[::step], fp.fruit_ids[::step]))
        self.frames.append(fp.key)

    def finish(self) -> Workspace:
        c = self.config
        if self.logodds is not None:
            tree = self.logodds.octree()
        else:
            keys, counts, occ = ot.union_counts(self.parts)
            keys, counts = keys[occ], counts[occ]
            tree = ot.Octree.from_keys(keys, resolution_m=c.voxel_m, counts=counts.sum(axis=1),
                                       class_ids=ot.voxel_class(counts, branch_share=c.branch_share))
        removed = 0
        if self.fruits and c.clearance_m >= 0 and len(tree):
            near = ot.near_spheres(tree.centers_m, size_m=c.voxel_m,
                                   sphere_centers_m=np.array([f.center_m for f in self.fruits]),
                                   sphere_radii_m=np.array([f.radius_m for f in self.fruits]), clearance_m=c.clearance_m)
            drop = near & tree.occupied
            removed = int(drop.sum())
            tree = tree.subset(~drop)
        occ_tree = tree.occupied_only()
        obstacles = ot.boxes_by_class(occ_tree.keys, occ_tree.class_ids, resolution_m=c.voxel_m)
        if self.cloud:
            cloud = np.concatenate([p for p, _, _ in self.cloud])
            cls = np.concatenate([k for _, k, _ in self.cloud])
            fids = np.concatenate([f for _, _, f in self.cloud])
        else:
            cloud, cls, fids = np.zeros((0, 3), np.float32), np.zeros(0, np.uint8), np.zeros(0, np.int32)
        if len(cloud) > self.cloud_max_points:  # a long fusion: keep an even subsample for cloud.ply
            step = int(math.ceil(len(cloud) / self.cloud_max_points))
            cloud, cls, fids = cloud[::step], cls[::step], fids[::step]
        return Workspace(frame_id=self.frame_id, config=c, octree=tree, removed=removed, obstacles=obstacles,
                         fruits=self.fruits, cloud_m=cloud, cloud_classes=cls, cloud_fruit_ids=fids,
                         frames=self.frames, points_in=self.points_in)


# -- outputs -------------------------------------------------------------------------------------------------------

def octree_json(ws: Workspace) -> dict[str, Any]:
    """octree.json (SPEC §2) plus what the run used: mode, frames, counts, root cube, fruit spheres."""
    occ = ws.occupied
    centers = occ.centers_m
    voxels = [{"center_m": [round(float(v), 6) for v in centers[i]], "size_m": ws.config.voxel_m,
               "count": int(occ.counts[i]), "class": ot.CLASS_NAMES[int(occ.class_ids[i])]} for i in range(len(occ))]
    root = None
    if len(ws.octree):
        depth, lo, size = ws.octree.root_node()
        root = {"depth": depth, "min_m": [round(float(v), 6) for v in lo], "size_m": size}
    return {
        "frame_id": ws.frame_id, "voxel_size_m": ws.config.voxel_m, "min_points": ws.config.min_points,
        "clearance_m": ws.config.clearance_m, "mode": ws.config.mode, "frames": ws.frames,
        "n_occupied": len(occ), "n_free": int(len(ws.octree) - len(occ)), "n_removed_by_clearance": ws.removed,
        "root": root,
        "fruits": [{"id": f.id, "key": f.key, "center_m": [round(float(v), 6) for v in f.center_m],
                    "radius_m": round(float(f.radius_m), 6), "source": f.source} for f in ws.fruits],
        "voxels": voxels, "obstacles": ws.obstacles,
    }


def ply_bytes(points_m: np.ndarray, colors: np.ndarray, *, comment: str = "harvestcli") -> bytes:
    """Binary little-endian PLY of (N, 3) float32 vertices with uchar red/green/blue."""
    pts = np.asarray(points_m, dtype="<f4").reshape(-1, 3)
    col = np.asarray(colors, dtype=np.uint8).reshape(-1, 3)
    rec = np.empty(len(pts), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"), ("g", "u1"), ("b", "u1")])
    rec["x"], rec["y"], rec["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    rec["r"], rec["g"], rec["b"] = col[:, 0], col[:, 1], col[:, 2]
    header = (f"ply\nformat binary_little_endian 1.0\ncomment {comment}\nelement vertex {len(pts)}\n"
              "property float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
    return header.encode("ascii") + rec.tobytes()


def fruit_palette(ids: np.ndarray) -> np.ndarray:
    """Distinct colours per fruit id (golden-ratio hues, saturated, never green or brown-dark)."""
    ids = np.asarray(ids, dtype=np.int64)
    h = (ids * 0.618033988749895) % 1.0
    # HSV (h, 0.85, 1.0) → RGB
    i = np.floor(h * 6).astype(int) % 6
    f = h * 6 - np.floor(h * 6)
    v, s = 1.0, 0.85
    p, q, t = v * (1 - s), v * (1 - s * f), v * (1 - s * (1 - f))
    table = np.stack([np.stack([np.full_like(f, v), t, np.full_like(f, p)], 1),
                      np.stack([q, np.full_like(f, v), np.full_like(f, p)], 1),
                      np.stack([np.full_like(f, p), np.full_like(f, v), t], 1),
                      np.stack([np.full_like(f, p), q, np.full_like(f, v)], 1),
                      np.stack([t, np.full_like(f, p), np.full_like(f, v)], 1),
                      np.stack([np.full_like(f, v), np.full_like(f, p), q], 1)], 0)
    rgb = table[i, np.arange(len(ids))]
    return (rgb * 255).round().astype(np.uint8)


def cloud_colors(classes: np.ndarray, fruit_ids: np.ndarray) -> np.ndarray:
    col = CLASS_COLORS[np.minimum(classes, FRUIT)].copy()
    fruit = classes == FRUIT
    if fruit.any():
        col[fruit] = fruit_palette(fruit_ids[fruit])
    return col


def write_outputs(ws: Workspace, out: Path, *, mcap_out: Path | None = None, stamp_ns: int = 0) -> dict[str, str]:
    """octree.json, octree.ply, cloud.ply, octree.bt in `out` (atomic); `mcap_out` a Foxglove SceneUpdate log."""
    from harvestcli.core.atomic import write_bytes, write_json

    out.mkdir(parents=True, exist_ok=True)
    files = {}
    write_json(out / "octree.json", octree_json(ws))
    files["octree.json"] = str(out / "octree.json")
    occ = ws.occupied
    write_bytes(out / "octree.ply", ply_bytes(occ.centers_m, CLASS_COLORS[occ.class_ids], comment="voxel centres"))
    files["octree.ply"] = str(out / "octree.ply")
    write_bytes(out / "cloud.ply", ply_bytes(ws.cloud_m, cloud_colors(ws.cloud_classes, ws.cloud_fruit_ids),
                                             comment="semantic point cloud"))
    files["cloud.ply"] = str(out / "cloud.ply")
    write_bytes(out / "octree.bt", ws.octree.to_bt())
    files["octree.bt"] = str(out / "octree.bt")
    if mcap_out is not None:
        write_scene_mcap(mcap_out, [(stamp_ns, ws)])
        files["mcap"] = str(mcap_out)
    return files


SCENE_UPDATE_SCHEMA: dict[str, Any] = {
    "title": "foxglove.SceneUpdate", "type": "object",
    "properties": {
        "deletions": {"type": "array", "items": {"type": "object"}},
        "entities": {"type": "array", "items": {
            "type": "object", "title": "foxglove.SceneEntity",
            "properties": {
                "timestamp": {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}},
                "frame_id": {"type": "string"}, "id": {"type": "string"},
                "lifetime": {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}},
                "frame_locked": {"type": "boolean"},
                "metadata": {"type": "array", "items": {"type": "object"}},
                "cubes": {"type": "array", "items": {"type": "object", "title": "foxglove.CubePrimitive"}},
                "spheres": {"type": "array", "items": {"type": "object", "title": "foxglove.SpherePrimitive"}},
            }}},
    },
}


def _pose(center: Iterable[float]) -> dict[str, Any]:
    x, y, z = (float(v) for v in center)
    return {"position": {"x": x, "y": y, "z": z}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}


def _rgba(rgb: np.ndarray, a: float) -> dict[str, float]:
    return {"r": float(rgb[0]) / 255, "g": float(rgb[1]) / 255, "b": float(rgb[2]) / 255, "a": a}


def scene_update(ws: Workspace, *, stamp_ns: int) -> dict[str, Any]:
    """A foxglove.SceneUpdate: one entity of obstacle boxes (per class colour), one of voxels, one of fruits."""
    ts = {"sec": stamp_ns // 1_000_000_000, "nsec": stamp_ns % 1_000_000_000}
    names = list(ot.CLASS_NAMES)
    boxes = []
    for b in ws.obstacles:
        lo, hi = np.array(b["min_m"]), np.array(b["max_m"])
        boxes.append({"pose": _pose((lo + hi) / 2), "size": dict(zip("xyz", (float(v) for v in hi - lo))),
                      "color": _rgba(CLASS_COLORS[names.index(b["class"])], 0.6)})
    occ = ws.occupied
    voxels = [{"pose": _pose(c), "size": {"x": ws.config.voxel_m, "y": ws.config.voxel_m, "z": ws.config.voxel_m},
               "color": _rgba(CLASS_COLORS[int(k)], 0.35)} for c, k in zip(occ.centers_m, occ.class_ids)]
    spheres = [{"pose": _pose(f.center_m), "size": dict(zip("xyz", [2 * f.radius_m] * 3)),
                "color": _rgba(fruit_palette(np.array([f.id]))[0], 0.9)} for f in ws.fruits]
    base = {"timestamp": ts, "frame_id": ws.frame_id, "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": False,
            "metadata": []}
    return {"deletions": [], "entities": [
        {**base, "id": "obstacles", "cubes": boxes, "spheres": []},
        {**base, "id": "voxels", "cubes": voxels, "spheres": []},
        {**base, "id": "fruits", "cubes": [], "spheres": spheres},
    ]}


def write_scene_mcap(path: Path, items: list[tuple[int, Workspace]], *, topic: str = "/harvest/octree") -> None:
    """Foxglove SceneUpdate messages (JSON encoding) in a plain MCAP file, written atomically (through
    `core.io.foxglove.FoxgloveMcapWriter`, with SCENE_UPDATE_SCHEMA)."""
    from harvestcli.core.io.writers.foxglove import FoxgloveMcapWriter

    with FoxgloveMcapWriter(path) as log:
        log.channel(topic, "foxglove.SceneUpdate", schema=SCENE_UPDATE_SCHEMA)
        for stamp_ns, ws in items:
            log.write(topic, scene_update(ws, stamp_ns=stamp_ns), schema_name="foxglove.SceneUpdate", stamp_ns=stamp_ns)


# -- the command's body --------------------------------------------------------------------------------------------

def run_build_octree(*, source: Path, options: Any, predictions: Path, out: Path, config: WorkspaceConfig,
                     fruits: Path | None = None, poses: str | None = None, base_frame: str = "base",
                     per_frame: bool = False, mcap_out: Path | None = None, args: dict | None = None,
                     progress: Any = None) -> dict[str, Any]:
    """Read SOURCE's frames, classify their points, build the model(s) and write every output into `out`.

    Without `poses` a single frame gives a model in its camera frame; several frames need `poses` (fused in
    the base frame) or `per_frame` (one model per frame under out/frames/KEY/)."""
    from harvestcli.core.atomic import write_json, write_yaml
    from harvestcli.core.io.sources import open_source
    from harvestcli.core.names import file_safe

    if poses is not None and per_frame:
        raise UsageError("--poses fuses frames into one model; --per-frame keeps one model per frame: choose one")
    src = open_source(source, options)
    preds = Predictions(predictions)
    fruit_table = load_fruits(fruits) if fruits is not None else None
    pose_table: Any = None
    if poses is not None:
        pose_table = TfPoses(src, base_frame=base_frame) if poses == "tf" else Poses(poses, source=src)
    out = Path(out)
    total = src.count_hint()
    if poses is None and not per_frame and total is not None and total > 1:
        raise UsageError(f"{source} holds {total} frames: give --poses robot.yaml (or 'tf') to fuse them, "
                         "--per-frame for one model per frame, or --limit 1")
    frames_iter = src.frames()
    if progress is not None:
        frames_iter = progress(frames_iter, total)
    builder: WorkspaceBuilder | None = None
    results: list[dict[str, Any]] = []
    scenes: list[tuple[int, Workspace]] = []
    skipped = n_frames = 0
    totals = {"occupied": 0, "removed_by_clearance": 0, "obstacles": 0, "fruits": 0, "points": 0}

    def finish(ws: Workspace, where: Path, stamp_ns: int) -> dict[str, Any]:
        write_outputs(ws, where)
        if mcap_out is not None:
            scenes.append((stamp_ns, ws))
        r = {"occupied": len(ws.occupied), "removed_by_clearance": ws.removed, "obstacles": len(ws.obstacles),
             "fruits": len(ws.fruits), "points": ws.points_in}
        for k, v in r.items():
            totals[k] += v
        return r

    for frame in frames_iter:
        entry = preds.get(frame.key)
        if entry is None:
            skipped += 1
            continue
        apples, semantic = preds.masks(entry)
        spheres = None
        if fruit_table is not None:
            spheres = _key_match(frame.key, fruit_table) or []
        fp = frame_points(frame, apple_masks=apples, semantic=semantic, config=config, fruits=spheres, source=source)
        n_frames += 1
        if per_frame or pose_table is None:
            if not per_frame and builder is not None:  # a source whose count was unknown turned out longer
                raise UsageError(f"{source} holds several frames: give --poses, --per-frame or --limit 1")
            b = WorkspaceBuilder(config, frame_id=fp.frame_id)
            b.add(fp)
            if per_frame:
                where = out / "frames" / file_safe(frame.key)
                r = finish(b.finish(), where, frame.stamp_ns)
                results.append({"key": frame.key, "dir": str(where.relative_to(out)), **r})
            else:
                builder = b
                stamp0 = frame.stamp_ns
        else:
            if builder is None:
                builder = WorkspaceBuilder(config, frame_id=pose_table.base_frame if hasattr(pose_table, "base_frame")
                                           else base_frame)
                stamp0 = frame.stamp_ns
            if isinstance(pose_table, TfPoses):
                T = pose_table.T_ref_camera(frame.key, frame.stamp_ns, camera_frame=fp.frame_id)
            else:
                T = pose_table.T_ref_camera(frame.key, frame.stamp_ns)
            builder.add(fp, T_ref_camera=T)
    if n_frames == 0:
        raise InputError(predictions, f"none of the frames of {source} has an entry here (image file_name = frame "
                                      "key)" if skipped else f"{source} yielded no frames")
    if builder is not None:
        ws = builder.finish()
        r = finish(ws, out, stamp0)
    if mcap_out is not None:
        write_scene_mcap(Path(mcap_out), scenes)
    if per_frame:
        write_json(out / "frames.json", {"frames": results}, indent=1)
    if args is not None:
        write_yaml(out / "args.yaml", args)
    return {"out": str(out), "frames": n_frames, "skipped": skipped, "mode": config.mode,
            "per_frame": per_frame, **totals, "mcap": str(mcap_out) if mcap_out else None}
