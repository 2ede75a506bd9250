"""Making a synthetic data set: frames, ground truth and recordings on disk (the body of `harvest synth`).

Output folder (every file written atomically; same seed and settings → byte-identical files):

    args.yaml           the settings (compared on --resume)
    camera.yaml         ROS camera_info YAML of the colour camera (depth is aligned to it)
    robot.yaml          UR5 set-up: T_ee_gripper, T_gripper_camera, T_base_ee (first frame) and
                        frames: {KEY: {T_base_ee}} for every frame (see robot.py)
    annotations.json    COCO: apples (category 1) with box, RLE mask of the visible part and the 3D truth
                        (center_m, radius_m, distance_m, occlusion, approach, theta_rad, phi_rad; see truth.py);
                        image entries: file_name = frame key, width, height, semantic_file, stamp_ns
                        (+ source, topic for recordings)
    fruits_gt.json      the same apples in the fruits.json schema (SPEC §2)
    occupancy_gt.json   {"frame_id", "voxel_size_m", "frames": [{"key", "voxels": [{"index", "center_m",
                        "size_m", "class": "branch"|"leaf"}]}]}
    semantic/KEY.png    uint8 0 background (sky, ground, leaves, stems) / 1 apple / 2 branch and trunk,
                        named after the frame key made file-safe
    folder format:      color/NNNNNN.png (RGB), depth/NNNNNN.png (uint16 mm, 0 = invalid); frame key
                        'color/NNNNNN.png', so `open_source(DIR/'annotations.json')` or
                        `open_source(DIR/'color', SourceOptions(depth_dir=DIR/'depth', ...))` read it back
    ros1 / ros2 / mcap: recording.bag, recording/ (ROS2 bag, mcap storage) or recording.mcap (plain MCAP, ROS2
                        CDR) with /camera/color/image_raw (rgb8), /camera/aligned_depth_to_color/image_raw
                        (16UC1), both camera_info topics and /tf (base → tool0 → gripper → camera); frame key
                        '/camera/color/image_raw@STAMP_NS'
    .parts/NNNNNN.json  per-frame ground truth, the resume cache of an unfinished run; deleted once the run
                        completes (a finished run resumes from annotations.json, occupancy_gt.json and robot.yaml)

Workers: frames are rendered by a pool of `workers` processes (each frame depends on (seed, index) only, so the
files are the same for any worker count); at most 2 frames per worker are in flight, and results are taken in
frame order, so recordings are written in order and memory stays flat.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from harvestcli.core.atomic import atomic_path, write_json, write_text, write_yaml
from harvestcli.core.errors import HarvestError, InputError, UsageError
from harvestcli.core.names import file_safe
from harvestcli.core.progress import ProgressFn
from harvestcli.core.records import CATEGORIES, Annotation, Dataset, Frame, ImageEntry
from harvestcli.core.synth.config import CAMERA_FRAME_ID, MAX_RANGE_M, SynthConfig
from harvestcli.core.synth.render import Rendered, render
from harvestcli.core.synth.robot import (
    BASE_FRAME,
    EE_FRAME,
    GRIPPER_FRAME,
    T_EE_GRIPPER,
    T_GRIPPER_CAMERA,
    robot_yaml,
    sample_T_base_ee,
)
from harvestcli.core.synth.scene import Scene, sample_scene
from harvestcli.core.synth.sensor import sense_depth
from harvestcli.core.synth.truth import VOXEL_M, apple_truth, fruit_record, occupancy_truth

COLOR_TOPIC = "/camera/color/image_raw"
RECORDING_NAMES = {"ros1": "recording.bag", "ros2": "recording", "mcap": "recording.mcap"}
WRITER_FORMATS = {"ros1": "ros1", "ros2": "ros2-mcap", "mcap": "mcap"}


def _stream(seed: int, index: int, purpose: int) -> np.random.Generator:
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence([int(seed), int(index), int(purpose)])))


def frame_key(config: SynthConfig, index: int) -> str:
    if config.format == "folder":
        return f"color/{index:06d}.png"
    return f"{COLOR_TOPIC}@{config.stamp_ns(index)}"


@dataclass
class SynthFrame:
    """One generated frame: what the camera sees and the exact truth."""

    index: int
    key: str
    stamp_ns: int
    scene: Scene
    view: Rendered
    depth_mm: np.ndarray  # (H, W) uint16, 0 = invalid
    apples: list[dict[str, Any]]
    T_base_ee: np.ndarray

    def frame(self, config: SynthConfig) -> Frame:
        return Frame(key=self.key, stamp_ns=self.stamp_ns, color=self.view.color,
                     depth=self.depth_mm.astype(np.float32) * np.float32(0.001), intrinsics=config.intrinsics,
                     frame_id=CAMERA_FRAME_ID)


def make_frame(config: SynthConfig, index: int) -> SynthFrame:
    """Render frame `index` with its ground truth; depends on (config, index) only."""
    intr = config.intrinsics
    scene = sample_scene(config, index)
    view = render(scene, intr, rng=_stream(config.seed, index, 1))
    depth_mm = sense_depth(view.z_true, view.color, view.specular, rng=_stream(config.seed, index, 2),
                           max_range_m=MAX_RANGE_M)
    T_base_ee = sample_T_base_ee(_stream(config.seed, index, 3), canopy_distance_m=scene.canopy_z)
    return SynthFrame(index=index, key=frame_key(config, index), stamp_ns=config.stamp_ns(index), scene=scene,
                      view=view, depth_mm=depth_mm, apples=apple_truth(scene, view, intr), T_base_ee=T_base_ee)


def _part(config: SynthConfig, sf: SynthFrame) -> dict[str, Any]:
    """The JSON-able ground truth of one frame (the .parts cache entry)."""
    from harvestcli.core.io.formats.coco import rle_from_mask

    anns = []
    for t in sf.apples:
        anns.append({
            "bbox": t["bbox"], "segmentation": rle_from_mask(t["mask"]), "area": float(t["n_visible_px"]),
            **{k: t[k] for k in ("center_m", "radius_m", "distance_m", "occlusion", "approach", "theta_rad",
                                 "phi_rad", "variety")},
            "n_visible_px": t["n_visible_px"], "disc_px": t["disc_px"],
        })
    voxels = occupancy_truth(sf.scene, config.intrinsics, voxel_m=VOXEL_M, max_range_m=MAX_RANGE_M)
    return {
        "index": sf.index, "key": sf.key, "stamp_ns": sf.stamp_ns, "semantic_file": f"semantic/{file_safe(sf.key)}.png",
        "canopy_distance_m": round(float(sf.scene.canopy_z), 6), "annotations": anns, "voxels": voxels,
        "T_base_ee": [[round(float(v), 9) for v in row] for row in sf.T_base_ee],
    }


def _write_unsynced(path: Path, data: bytes) -> None:
    """Atomic (a temporary file renamed into place: a killed run never leaves half a file) but not fsync'ed: the
    four files of every frame each cost ~17 ms of waiting in fsync, a fifth of a frame's time. The data-set files
    written at the end are fsync'ed (core.atomic); after a power cut, re-run without --resume."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def _png(image: np.ndarray) -> bytes:
    """PNG bytes exactly as core.io.images.write_image encodes them (RGB stored as BGR, compression 3)."""
    import cv2

    arr = cv2.cvtColor(image, cv2.COLOR_RGB2BGR) if image.ndim == 3 else image
    ok, buf = cv2.imencode(".png", arr, [cv2.IMWRITE_PNG_COMPRESSION, 3])
    if not ok:  # pragma: no cover - uint8/uint16 images always encode
        raise HarvestError(f"cannot encode a {arr.dtype} image of shape {arr.shape} as PNG")
    return buf.tobytes()


def _write_frame_files(out: Path, config: SynthConfig, sf: SynthFrame) -> dict[str, Any]:
    part = _part(config, sf)
    if config.format == "folder":
        _write_unsynced(out / sf.key, _png(sf.view.color))
        _write_unsynced(out / "depth" / f"{sf.index:06d}.png", _png(sf.depth_mm))
    _write_unsynced(out / part["semantic_file"], _png(sf.view.semantic))
    # last: on --resume a frame counts as done only when its part (and its image files) exist
    _write_unsynced(out / ".parts" / f"{sf.index:06d}.json",
                    (json.dumps(part, allow_nan=False, separators=(",", ":")) + "\n").encode("utf-8"))
    return part


def _load_part(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


_ANN_KEYS = ("center_m", "radius_m", "distance_m", "occlusion", "approach", "theta_rad", "phi_rad", "variety")


def _parts_from_outputs(out: Path, config: SynthConfig) -> dict[int, dict[str, Any]]:
    """The parts of a finished run, rebuilt from its annotations.json, occupancy_gt.json and robot.yaml ({} if any
    is missing or unreadable). `disc_px` is not kept there (None): the data-set files do not use it."""
    import yaml

    try:
        coco = json.loads((out / "annotations.json").read_text(encoding="utf-8"))
        occupancy = json.loads((out / "occupancy_gt.json").read_text(encoding="utf-8"))
        robot = yaml.safe_load((out / "robot.yaml").read_text(encoding="utf-8"))
        voxels = {f["key"]: f["voxels"] for f in occupancy["frames"]}
        poses = {k: v["T_base_ee"] for k, v in robot["frames"].items()}
        by_image: dict[int, list[dict[str, Any]]] = {}
        for a in coco["annotations"]:
            by_image.setdefault(a["image_id"], []).append({
                "bbox": a["bbox"], "segmentation": a["segmentation"], "area": a["area"],
                **{k: a[k] for k in _ANN_KEYS}, "n_visible_px": int(a["area"]), "disc_px": None})
        parts = {}
        for im in coco["images"]:
            index, key = int(im["id"]) - 1, im["file_name"]
            if index < 0 or key != frame_key(config, index) or key not in voxels or key not in poses:
                continue
            parts[index] = {"index": index, "key": key, "stamp_ns": im["stamp_ns"],
                            "semantic_file": im["semantic_file"], "canopy_distance_m": im["canopy_distance_m"],
                            "annotations": by_image.get(im["id"], []), "voxels": voxels[key],
                            "T_base_ee": poses[key]}
        return parts
    except (OSError, ValueError, KeyError, TypeError, AttributeError, yaml.YAMLError):
        return {}


def _cached_parts(out: Path, config: SynthConfig) -> dict[int, dict[str, Any]]:
    """Parts usable on --resume: the .parts cache of an unfinished run over those of a finished one."""
    parts = _parts_from_outputs(out, config)
    for i in range(config.frames):
        p = _load_part(out / ".parts" / f"{i:06d}.json")
        if p is not None and p.get("key") == frame_key(config, i):
            parts[i] = p
    return {i: p for i, p in parts.items() if i < config.frames}


@dataclass
class _Made:
    """What a (worker) process hands back for one frame: its part, and the pixels a recording needs."""

    index: int
    part: dict[str, Any]
    color: np.ndarray | None = None
    depth_mm: np.ndarray | None = None
    T_base_ee: np.ndarray | None = None


def _make_and_write(config: SynthConfig, index: int, out: Path) -> _Made:
    """Render frame `index`, write its image files and .parts entry; the pixels come back only for recordings."""
    sf = make_frame(config, index)
    part = _write_frame_files(out, config, sf)
    if config.format == "folder":
        return _Made(index=index, part=part)
    return _Made(index=index, part=part, color=sf.view.color, depth_mm=sf.depth_mm, T_base_ee=sf.T_base_ee)


def _one_blas_thread():
    """BLAS on one thread while frames are made: the renderer's only BLAS calls are (N, 3) @ (3,) products, which
    run many times slower split over threads on a busy machine; the results are the same."""
    import contextlib

    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover - a dependency; without it only the speed differs
        return contextlib.nullcontext()
    return threadpool_limits(limits=1, user_api="blas")


_WORKER_LIMITS: list[Any] = []


# imported once by the fork server, before it forks the workers: each worker starts with them loaded instead of
# importing them itself (about 0.3 s of CPU per worker) and its first frame pays no lazy imports
_WORKER_PRELOAD = ["numpy", "cv2", "pycocotools.mask", "yaml", "harvestcli.core.synth.generate",
                   "harvestcli.core.io.images", "harvestcli.core.io.formats.coco"]


def _worker_init() -> None:
    import cv2

    cv2.setNumThreads(1)  # one process per core already
    _WORKER_LIMITS.append(_one_blas_thread())  # kept for the worker's life


def _made_in_order(config: SynthConfig, out: Path, indices: list[int], workers: int) -> Iterator[_Made]:
    """Frames `indices` made by `workers` processes, yielded in order, at most 2 per worker in flight."""
    if workers <= 1 or len(indices) <= 1:
        with _one_blas_thread():
            for i in indices:
                yield _make_and_write(config, i, out)
        return
    import multiprocessing
    from collections import deque
    from concurrent.futures import ProcessPoolExecutor

    # forkserver: workers do not inherit this process's threads (progress display, torch/OpenMP pools)
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(_WORKER_PRELOAD)  # takes effect when this process starts its fork server
    pool = ProcessPoolExecutor(max_workers=min(workers, len(indices)), mp_context=ctx, initializer=_worker_init)
    pending: deque = deque()
    todo = iter(indices)
    try:
        for i in todo:
            pending.append(pool.submit(_make_and_write, config, i, out))
            if len(pending) >= 2 * workers:
                break
        while pending:
            made = pending.popleft().result()
            nxt = next(todo, None)
            if nxt is not None:
                pending.append(pool.submit(_make_and_write, config, nxt, out))
            yield made
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _check_resume(out: Path, config: SynthConfig) -> None:
    import yaml

    args_path = out / "args.yaml"
    if not args_path.is_file():
        return
    try:
        old = yaml.safe_load(args_path.read_text(encoding="utf-8")) or {}
    except (OSError, yaml.YAMLError) as err:
        raise InputError(args_path, f"cannot read the previous run's settings: {err}") from None
    new = {"look": "default", **config.to_args()}  # args.yaml names the look only when it is not the default
    old = {"look": "default", **old} if isinstance(old, dict) else {}
    diff = [k for k in new if k != "frames" and str(old.get(k)) != str(new[k])]
    if diff:
        raise UsageError(f"{out} was made with other settings ({', '.join(f'{k}={old.get(k)}' for k in diff)}): "
                         "--resume needs the same --seed, --size, --distance, --occlusion, --look and --format")


def _finish(out: Path, config: SynthConfig, parts: list[dict[str, Any]]) -> dict[str, Any]:
    """Assemble the data-set files from the per-frame parts."""
    from harvestcli.core.io.formats.coco import save_coco
    from harvestcli.core.io.intrinsics import save_camera_yaml

    intr = config.intrinsics
    images, annotations, fruit_frames, occ_frames, poses = [], [], [], [], {}
    ann_id = 0
    recording = RECORDING_NAMES.get(config.format)
    for part in parts:
        image_id = part["index"] + 1
        extra: dict[str, Any] = {"semantic_file": part["semantic_file"], "stamp_ns": part["stamp_ns"],
                                 "canopy_distance_m": part["canopy_distance_m"]}
        if recording:
            extra.update({"source": recording, "topic": COLOR_TOPIC})
        images.append(ImageEntry(id=image_id, file_name=part["key"], width=config.width, height=config.height,
                                 extra=extra))
        fruits = []
        for a in part["annotations"]:
            ann_id += 1
            keys = ("area", "center_m", "radius_m", "distance_m", "occlusion", "approach", "theta_rad", "phi_rad",
                    "variety")
            annotations.append(Annotation(id=ann_id, image_id=image_id, category_id=1, bbox_xywh=tuple(a["bbox"]),
                                          rle=a["segmentation"], extra={k: a[k] for k in keys}))
            fruits.append(fruit_record(a, fruit_id=len(fruits) + 1, annotation_id=ann_id))
        fruit_frames.append({"key": part["key"], "stamp_ns": part["stamp_ns"], "frame_id": CAMERA_FRAME_ID,
                             "intrinsics": intr.to_dict(), "fruits": fruits})
        occ_frames.append({"key": part["key"], "stamp_ns": part["stamp_ns"], "voxels": part["voxels"]})
        poses[part["key"]] = np.array(part["T_base_ee"])
    info = {"description": "harvest synth: synthetic RGB-D orchard frames with exact ground truth",
            "synth": config.to_args()}
    save_coco(out / "annotations.json", Dataset(images=images, annotations=annotations,
                                                categories=[dict(c) for c in CATEGORIES], info=info))
    write_json(out / "fruits_gt.json", {"frames": fruit_frames})
    write_json(out / "occupancy_gt.json", {
        "frame_id": CAMERA_FRAME_ID, "voxel_size_m": VOXEL_M,
        "note": "true voxels of leaves and branches in view, grid aligned at multiples of voxel_size_m; "
                "class branch wins over leaf in a voxel", "frames": occ_frames})
    save_camera_yaml(out / "camera.yaml", intr)
    import yaml

    write_text(out / "robot.yaml", yaml.safe_dump(robot_yaml(poses), sort_keys=False, default_flow_style=None))
    return {"frames": len(parts), "apples": len(annotations),
            "voxels": sum(len(f["voxels"]) for f in occ_frames)}


def _transforms(T_base_ee: np.ndarray):
    from harvestcli.core.io.writers.recording import StampedTransform

    return [StampedTransform(parent_frame_id=BASE_FRAME, child_frame_id=EE_FRAME, T_parent_child=T_base_ee),
            StampedTransform(parent_frame_id=EE_FRAME, child_frame_id=GRIPPER_FRAME, T_parent_child=T_EE_GRIPPER),
            StampedTransform(parent_frame_id=GRIPPER_FRAME, child_frame_id=CAMERA_FRAME_ID,
                             T_parent_child=T_GRIPPER_CAMERA)]


def run_synth(config: SynthConfig, out: Path, *, resume: bool = False, workers: int = 1,
              progress: ProgressFn | None = None) -> dict[str, Any]:
    """Generate the data set into `out` with `workers` processes; returns a JSON-able summary. `progress` wraps the
    iterator of finished frames (one item per frame, in order). The files do not depend on `workers`."""
    import shutil

    out = Path(out)
    if workers < 1:
        raise UsageError(f"--workers must be at least 1, got {workers}")
    if out.exists() and not out.is_dir():
        raise InputError(out, "exists and is not a folder")
    if resume:
        _check_resume(out, config)
    cached = _cached_parts(out, config) if resume else {}
    out.mkdir(parents=True, exist_ok=True)
    write_yaml(out / "args.yaml", config.to_args())
    wrap = progress or (lambda it, total, stage: it)
    parts: list[dict[str, Any]] = []
    skipped = 0
    recording = RECORDING_NAMES.get(config.format)
    if recording is None:
        def have(i: int) -> bool:
            p = cached.get(i)
            return p is not None and (out / p["key"]).is_file() and (out / "depth" / f"{i:06d}.png").is_file() \
                and (out / p["semantic_file"]).is_file()

        reuse = {i for i in range(config.frames) if have(i)}
        made = _made_in_order(config, out, [i for i in range(config.frames) if i not in reuse], workers)

        def all_frames() -> Iterator[dict[str, Any]]:
            for i in range(config.frames):
                yield cached[i] if i in reuse else next(made).part

        try:
            for part in wrap(all_frames(), config.frames, "synth"):
                parts.append(part)
        finally:
            made.close()  # stops the pool if the loop ends early
        skipped = len(reuse)
    else:
        from harvestcli.core.io.writers.recording import write_recording

        target = out / recording
        if target.exists() and len(cached) == config.frames:  # the recording is complete: nothing to redo
            parts = [cached[i] for i in range(config.frames)]
            skipped = config.frames
        else:
            poses: list[np.ndarray] = []

            def frames() -> Iterator[Frame]:
                for m in wrap(_made_in_order(config, out, list(range(config.frames)), workers), config.frames, "synth"):
                    parts.append(m.part)
                    poses.append(m.T_base_ee)
                    yield Frame(key=m.part["key"], stamp_ns=m.part["stamp_ns"], color=m.color,
                                depth=m.depth_mm.astype(np.float32) * np.float32(0.001),
                                intrinsics=config.intrinsics, frame_id=CAMERA_FRAME_ID)

            write_recording(target, frames(), format=WRITER_FORMATS[config.format],
                            transforms=lambda fr: _transforms(poses[-1]), overwrite=True)
    summary = _finish(out, config, parts)
    shutil.rmtree(out / ".parts", ignore_errors=True)  # complete: the data-set files now hold every part
    summary.update({"out": str(out), "format": config.format, "skipped": skipped,
                    "recording": str(out / recording) if recording else None, **config.to_args()})
    summary["frames"] = len(parts)
    summary["workers"] = workers
    return summary


__all__ = ["SynthFrame", "frame_key", "make_frame", "run_synth"]
