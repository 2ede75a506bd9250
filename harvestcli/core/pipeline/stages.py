"""`harvest run`'s stages on one frame, and their end-of-run steps (see `core.pipeline.run` for the whole pass).

A new frame goes through `new_frame`: its segmentation (already run by the stream) into predictions.json, then
model-fruits, build-octree, plan and its overlay, each timed; a frame finished by an earlier run goes through
`resumed_frame`, which only redoes what later stages need from it (its camera pose, its plan or its points for the
fused octree). `RunState` holds what the frames add up to: the plan's frames and picks, the obstacles, the fused
model. `SegmentModel` is what the stages need of the segmenter the command hands in. At the end `finish_octree` closes the octree stage (the fused model, or the per-frame listing) and
`write_plan` orders every pick into plan.json.
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from harvestcli.core.errors import InputError
from harvestcli.core.names import FrameNames
from harvestcli.core.pipeline.config import OCTREE_DIR, OVERLAY_DIR, RunConfig
from harvestcli.core.pipeline.report import draw_overlay, write_overlay_jpeg
from harvestcli.core.pipeline.resume import annotation_base
from harvestcli.core.records import Annotation, Frame

if TYPE_CHECKING:
    from harvestcli.core.detect import Timings
    from harvestcli.core.io.sources import Source
    from harvestcli.core.octree.workspace import FramePoints, Workspace, WorkspaceBuilder
    from harvestcli.core.planning import Obstacles, Pick, PoseSource, RobotConfig
    from harvestcli.core.segment import FrameSegmentation, SegmentationWriter


class SegmentModel(Protocol):
    """What the pipeline uses of a loaded `core.segment.predictor.Segmenter` (and `detect.model_summary` reads of
    it: model_config, device, amp_dtype, parameters): a test may hand in a stand-in with the same interface."""

    weights: Path  # the checkpoint: summary.json's `weights`, and a setting `--resume` compares
    imgsz: int
    timings: Timings

    def stream(self, frames: Iterable[Frame], *,
               skip: Callable[[Frame], FrameSegmentation | None] | None = None) -> Iterator[FrameSegmentation]: ...


# a loaded model, or the function that loads it (called once SOURCE and robot.yaml have passed their checks, so a
# wrong input fails before the network loads, as it did when the pipeline loaded it itself)
SegmenterArg = SegmentModel | Callable[[], SegmentModel]


# -- read ----------------------------------------------------------------------------------------------------------

def _timed(frames: Iterator[Frame], read_s: dict[str, float]) -> Iterator[Frame]:
    """The frames, with the time the source took to yield each one recorded by key (the stream reads one ahead)."""
    while True:
        t0 = time.perf_counter()
        frame = next(frames, None)
        if frame is None:
            return
        read_s[frame.key] = read_s.get(frame.key, 0.0) + time.perf_counter() - t0
        yield frame


def first_frame(src: Source, source_path: Path, read_s: dict[str, float]) -> tuple[Frame, Iterator[Frame]]:
    """The source's frames with the first one checked for depth and intrinsics before any output is written."""
    t0 = time.perf_counter()
    it = iter(src.frames())
    first = next(it, None)
    if first is None:
        raise InputError(source_path, "yielded no frames (check --every, --start, --end, --limit)")
    if first.depth is None:
        raise InputError(source_path, f"frame {first.key!r} has no depth: harvest run needs RGB-D (image folders: "
                                      "--depth-dir; recordings: a depth topic, --depth-topic)")
    if first.intrinsics is None:
        raise InputError(source_path, f"frame {first.key!r} has no camera intrinsics: give --intrinsics "
                                      "(camera_info YAML or JSON) or --info-topic")
    read_s[first.key] = time.perf_counter() - t0
    return first, itertools.chain([first], _timed(it, read_s))


# -- one frame's stages --------------------------------------------------------------------------------------------

def _stage_fruits(frame: Frame, rows: list[list[float]], masks: np.ndarray, *, ann_base: int,
                  config: RunConfig) -> tuple[list[Annotation], list[int], dict[str, Any]]:
    """model-fruits on one frame, from the rows predictions.json holds for it (ids = its annotation ids)."""
    from harvestcli.core.fruits.model import model_instances
    from harvestcli.core.fruits.run import frame_record

    anns = [Annotation(id=ann_base + i + 1, image_id=0, category_id=int(r[5]), bbox_xywh=tuple(r[:4]), score=r[4])
            for i, r in enumerate(rows)]
    kept = [i for i, a in enumerate(anns) if a.category_id == 1 and a.score >= config.predict.conf_thr]
    inst = [(anns[i], masks[i]) for i in kept]
    fruits = model_instances(frame.depth, frame.intrinsics, inst, config=config.fruits, key=frame.key)
    return anns, kept, frame_record(frame, fruits)


@dataclass
class RunState:
    """What one run's frames add up to, with its open handles (so `run_pipeline` reads as the sequence of stages)."""

    out: Path
    config: RunConfig
    robot: RobotConfig
    poses: PoseSource
    source_path: Path
    writer: SegmentationWriter
    names: FrameNames = field(default_factory=FrameNames)  # a frame's overlay and octree folder stem, unique
    frame_docs: list[dict[str, Any]] = field(default_factory=list)
    picks: list[Pick] = field(default_factory=list)
    obstacles_base: list[Obstacles] = field(default_factory=list)
    first_ee: np.ndarray | None = None
    fused: WorkspaceBuilder | None = None
    ann_cache: tuple[int, int] = (-1, 0)  # (len(writer.records), their annotation count)

    # -- poses and plan --

    def T_base_ee(self, key: str, stamp_ns: int) -> np.ndarray:
        return self.poses.T_base_ee(key, stamp_ns)

    def camera(self, T_base_ee: np.ndarray) -> np.ndarray:
        from harvestcli.core.planning import camera_pose

        return camera_pose(self.robot, T_base_ee)

    def register_frame(self, frec: dict[str, Any]) -> np.ndarray:
        """The frame's flange pose, its entry in plan.json's `frames` added (the first one is the home pose)."""
        from harvestcli.core.planning.api import frame_doc

        T = self.T_base_ee(frec["key"], int(frec["stamp_ns"]))
        if self.first_ee is None:
            self.first_ee = T
        self.frame_docs.append(frame_doc(self.robot, key=frec["key"], stamp_ns=int(frec["stamp_ns"]), T_base_ee=T))
        return T

    def plan(self, frec: dict[str, Any], obstacles_base: Obstacles) -> list[Pick]:
        """The picks of one fruits.json frame record against obstacles in the base frame."""
        from harvestcli.core.planning import fruits_from_doc, plan_frame

        fr = fruits_from_doc({"frames": [frec]})[0]
        T = self.T_base_ee(fr.key, fr.stamp_ns)
        return plan_frame(self.robot, targets=fr.targets, T_base_ee=T, obstacles=obstacles_base)

    def per_frame_obstacles(self, rec: dict[str, Any], ws_obstacles: list[dict] | None) -> Obstacles:
        """A frame's obstacle boxes in the base frame (from its fresh model, or its octree.json on resume)."""
        from harvestcli.core.planning import camera_pose, obstacles_from_doc, transform_boxes
        from harvestcli.core.planning.inputs import load_obstacles

        if ws_obstacles is not None:
            ob = obstacles_from_doc({"obstacles": ws_obstacles})
        else:
            ob = load_obstacles(self.out / OCTREE_DIR / rec["octree"]["dir"] / "octree.json")
        T = self.T_base_ee(rec["key"], int(rec["stamp_ns"]))
        return transform_boxes(ob.obstacles, camera_pose(self.robot, T))

    def plan_in_own_view(self, rec: dict[str, Any], frec: dict[str, Any], ws_obstacles: list[dict] | None) -> None:
        """Per-frame mode: plan the frame's fruits against the obstacles of the view they were seen in."""
        obs = self.per_frame_obstacles(rec, ws_obstacles)
        self.obstacles_base.append(obs)
        self.picks.extend(self.plan(frec, obs))

    # -- points --

    def frame_points(self, frame: Frame, *, anns: list[Annotation], masks: np.ndarray, semantic: np.ndarray,
                     frec: dict[str, Any]) -> FramePoints:
        from harvestcli.core.octree.workspace import frame_points, spheres_from_doc

        spheres = spheres_from_doc({"frames": [frec]}).get(frec["key"], [])
        apples = [(a.id, m) for a, m in zip(anns, masks) if a.category_id == 1]
        return frame_points(frame, apple_masks=apples, semantic=semantic, config=self.config.workspace,
                            fruits=spheres, source=self.source_path)

    # -- a frame --

    def done_ok(self, rec: dict[str, Any] | None) -> bool:
        """`rec` (an earlier run's record of this frame) is finished and its files are still there."""
        if rec is None or rec["key"] not in self.writer.done:
            return False
        if not (self.out / rec.get("overlay", "")).is_file():
            return False
        if not self.config.fuse and not (self.out / OCTREE_DIR / rec.get("octree", {}).get("dir", "?") / "octree.json").is_file():
            return False
        return True

    def resumed_frame(self, seg: FrameSegmentation, rec: dict[str, Any]) -> None:
        """A frame an earlier run finished: its pose, and its plan (per frame) or its points (fused) again."""
        T = self.register_frame(rec["fruits"])
        if self.config.fuse:  # the fused model needs the frame's points again (masks from predictions.json)
            anns = [Annotation(id=int(rec.get("ann_base") or 0) + i + 1, image_id=0, category_id=int(c),
                               bbox_xywh=(0, 0, 0, 0)) for i, c in enumerate(seg.category_ids)]
            fp = self.frame_points(seg.frame, anns=anns, masks=seg.masks, semantic=seg.semantic, frec=rec["fruits"])
            self.fused.add(fp, T_ref_camera=self.camera(T))
        else:
            self.plan_in_own_view(rec, rec["fruits"], None)

    def new_frame(self, seg: FrameSegmentation, timing: dict[str, float]) -> dict[str, Any]:
        """Every stage on a frame the stream just segmented; its record (as the part file and summary.json hold
        it). `timing` ({read, segment}: the stream's seconds) gets each stage's seconds."""
        from harvestcli.core.detect import detections_rows
        from harvestcli.core.octree.workspace import WorkspaceBuilder, write_outputs

        frame, key, config, out, writer = seg.frame, seg.frame.key, self.config, self.out, self.writer
        # segment: the network ran in the stream; write the frame into predictions.json
        t0 = time.perf_counter()
        if len(writer.records) != self.ann_cache[0]:
            self.ann_cache = (len(writer.records), sum(len(r.dets) for r in writer.records))
        ann_base = self.ann_cache[1]
        rows = detections_rows(seg)
        if key not in writer.done:
            writer.add(seg)
            self.ann_cache = (len(writer.records), ann_base + len(rows))
        else:  # segmented by an earlier run (its masks came back from predictions.json)
            ann_base = annotation_base(writer, key)
        timing["segment"] += time.perf_counter() - t0

        t0 = time.perf_counter()
        anns, kept, frec = _stage_fruits(frame, rows, seg.masks, ann_base=ann_base, config=config)
        timing["fruits"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        fp = self.frame_points(frame, anns=anns, masks=seg.masks, semantic=seg.semantic, frec=frec)
        T = self.register_frame(frec)
        octree_rec: dict[str, Any] = {"points": int(len(fp.points_m))}
        ws = None
        if config.fuse:
            self.fused.add(fp, T_ref_camera=self.camera(T))
        else:
            b = WorkspaceBuilder(config.workspace, frame_id=fp.frame_id)
            b.add(fp)
            ws = b.finish()
            rel = self.names.stem(key)
            write_outputs(ws, out / OCTREE_DIR / "frames" / rel)
            octree_rec = {"dir": f"frames/{rel}", "occupied": len(ws.occupied), "removed_by_clearance": ws.removed,
                          "obstacles": len(ws.obstacles), "fruits": len(ws.fruits), "points": ws.points_in}
        timing["octree"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        if not config.fuse:
            self.plan_in_own_view({"key": key, "stamp_ns": frame.stamp_ns}, frec, ws.obstacles)
        timing["plan"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        overlay_rel = f"{OVERLAY_DIR}/{self.names.stem(key)}.jpg"
        ids = [f["id"] for f in frec["fruits"]]
        status = [f["status"] for f in frec["fruits"]]
        write_overlay_jpeg(out / overlay_rel, draw_overlay(
            frame.color, masks=seg.masks[kept], semantic=seg.semantic, fruit_ids=ids, statuses=status,
            width=config.overlay_width))
        timing["report"] = time.perf_counter() - t0

        return {"key": key, "stamp_ns": int(frame.stamp_ns), "ann_base": ann_base,
                "apples": int(sum(1 for a in anns if a.category_id == 1)),
                "scores": [round(float(anns[i].score), 5) for i in kept],
                "overlay": overlay_rel, "octree": octree_rec,
                "timings_s": {k: round(v, 6) for k, v in timing.items()}, "fruits": frec}


# -- the end of the run --------------------------------------------------------------------------------------------

def finish_octree(st: RunState, records: list[dict[str, Any]]) -> tuple[Workspace | None, dict[str, Any], float]:
    """The octree stage's end: the fused model written to DIR/octree/ and every fruit planned against it (each
    record's plan time replaced), or DIR/octree/frames.json listing the per-frame models. Returns the fused
    workspace (None per frame), summary.json's `octree` and the seconds fusing took."""
    from harvestcli.core.atomic import write_json
    from harvestcli.core.octree.workspace import write_outputs
    from harvestcli.core.planning import obstacles_from_doc

    out = st.out
    t0 = time.perf_counter()
    if st.config.fuse:
        ws = st.fused.finish()
        write_outputs(ws, out / OCTREE_DIR)
        fused_obs = obstacles_from_doc({"obstacles": ws.obstacles}).obstacles
        st.obstacles_base = [fused_obs]
        octree_info = {"mode": "fused", "frame_id": ws.frame_id, "occupied": len(ws.occupied),
                       "removed_by_clearance": ws.removed, "obstacles": len(ws.obstacles), "points": ws.points_in}
        fuse_s = time.perf_counter() - t0
        for rec in records:  # every fruit against the fused obstacles
            t1 = time.perf_counter()
            st.picks.extend(st.plan(rec["fruits"], fused_obs))
            rec["timings_s"]["plan"] = round(time.perf_counter() - t1, 6)
        return ws, octree_info, fuse_s
    write_json(out / OCTREE_DIR / "frames.json",
               {"frames": [{"key": r["key"], **r["octree"]} for r in records]}, indent=1)
    octree_info = {"mode": "per_frame", "frames_dir": f"{OCTREE_DIR}/frames",
                   "occupied": sum(r["octree"].get("occupied", 0) for r in records),
                   "obstacles": sum(r["octree"].get("obstacles", 0) for r in records)}
    return None, octree_info, 0.0


def write_plan(st: RunState, records: list[dict[str, Any]]) -> tuple[dict[str, Any], Obstacles]:
    """Every pick ordered into plan.json's document (written to DIR/plan.json), and all obstacles in one."""
    from harvestcli.core.atomic import write_json
    from harvestcli.core.planning import Obstacles, finish_plan

    all_obs = Obstacles.empty()
    for ob in st.obstacles_base:
        all_obs = all_obs.concat(ob)
    doc = finish_plan(st.robot, st.picks, obstacles=all_obs, frames=st.frame_docs, home_T_base_ee=st.first_ee,
                      dedupe=st.config.fuse)
    doc["summary"]["frames"] = len(records)
    doc["summary"]["obstacles_frame"] = (f"{st.robot.base_frame} (fused octree)" if st.config.fuse
                                         else "camera of each frame (per-frame octrees)")
    write_json(st.out / "plan.json", doc, indent=1)
    return doc, all_obs


__all__ = ["RunState", "SegmentModel", "SegmenterArg", "finish_octree", "first_frame", "write_plan"]
