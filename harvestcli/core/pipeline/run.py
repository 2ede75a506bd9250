"""`harvest run`: segment → model-fruits → build-octree → plan on every frame of an RGB-D SOURCE, with a report.

    summary = run_pipeline("rec.bag", out_dir="runs/day1", weights="dasnet.pt", robot_path="robot.yaml",
                           config=RunConfig())

Streaming: one frame at a time goes through every stage (batch 1, no read-ahead), so memory stays flat and each
stage's time per frame is measured exactly. Each stage is its module's own core function, never a subprocess:

    segment       `Segmenter.stream` (core.segment) → `SegmentationWriter.add`: DIR/predictions.json, semantic/
    model-fruits  `fruits.model_instances` on the rows written to predictions.json (same boxes, scores, masks and
                  annotation ids, hence the same fits as `harvest model-fruits` on that file) → DIR/fruits.json
    build-octree  `workspace.frame_points` + `WorkspaceBuilder` → DIR/octree/ (see "octree" below)
    plan          `planning.plan_frame` per frame, `planning.finish_plan` at the end → DIR/plan.json
    report        an overlay per frame (DIR/overlays/*.jpg), workspace views (DIR/workspace/, drawn at the end from
                  the final plan), the plan as a Foxglove scene (DIR/scene.mcap) → DIR/report.html (core.report),
                  DIR/summary.json

Octree, two modes:
- per frame (default): every frame gets its own model in its camera frame, DIR/octree/frames/KEY/ (+
  DIR/octree/frames.json), exactly what `harvest build-octree --per-frame` writes; each frame's fruits are planned
  against the obstacles of the view they were seen in, moved to the base frame with that frame's camera pose.
  This is right for independent frames (separate trees, stops along a row, synth's frames: every one is its own
  scene) and still safe for a moving camera (every obstacle it uses was seen). No cross-frame duplicate removal:
  in independent scenes two fruits at the same base-frame place are different fruits.
- fused (`RunConfig.fuse`): one moving camera over one scene with every frame's pose known in one base frame
  (robot.yaml `frames:` or `tf_topic`): all frames fuse into DIR/octree/octree.json in the base frame (the
  thesis's one-frame model, extended as SPEC §4 says), and every fruit is planned at the end against the fused
  obstacles, so a branch seen from one view blocks an approach to a fruit seen from another; fruits seen in
  several frames are planned once. Memory: the fused model (voxel counts) and a thinned cloud for cloud.ply.

Resume: every finished frame appends one line to DIR/run.part.jsonl (fruits record, octree counts, timings).
`resume=True` skips frames already there (their segmentation comes back from predictions.json, their plan is
recomputed from their stored fruits and obstacles, which is cheap and lets robot.yaml change between runs). The
final files are written atomically at the end; the part file is then removed, and summary.json's `frames` (with
fruits.json) carries the same per-frame records, so a finished run resumes too.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np

from harvestcli.core.errors import InputError, UsageError
from harvestcli.core.fruits.model import FruitConfig
from harvestcli.core.detect.predictor import PredictConfig
from harvestcli.core.records import Annotation, Frame
from harvestcli.core.octree.workspace import WorkspaceConfig

PART_NAME = "run.part.jsonl"
SUMMARY_NAME = "summary.json"
REPORT_NAME = "report.html"
OVERLAY_DIR = "overlays"
OCTREE_DIR = "octree"
VIEW_DIR = "workspace"  # the report's workspace views (PNG), one per frame shown and one for the fused octree
SCENE_NAME = "scene.mcap"  # the plan as a Foxglove scene (what `harvest plan --mcap-out` writes)
STAGES = ("read", "segment", "fruits", "octree", "plan", "report")
FUSED_CLOUD_POINTS_PER_FRAME = 50_000


@dataclass(frozen=True, kw_only=True)
class RunConfig:
    """Settings of every stage. `predict.conf_thr` also filters the apples model-fruits models (as `--conf` does
    for both commands)."""

    predict: PredictConfig = field(default_factory=PredictConfig)
    fruits: FruitConfig = field(default_factory=FruitConfig)
    workspace: WorkspaceConfig = field(default_factory=WorkspaceConfig)
    fuse: bool = False
    overlay_width: int = 640
    report_images: int = 200  # frames whose overlay is embedded in report.html (evenly spread beyond that)

    def __post_init__(self) -> None:
        # one frame at a time through every stage: exact per-frame timings, flat memory
        object.__setattr__(self, "predict", dataclasses.replace(self.predict, batch=1, prefetch=False))
        if self.overlay_width < 64:
            raise UsageError(f"overlay width must be at least 64 px, got {self.overlay_width}")

    def resume_settings(self, weights: Path) -> dict[str, Any]:
        return {"weights": str(Path(weights).resolve()), "conf": self.predict.conf_thr, "fuse": self.fuse,
                "fruits": self.fruits.to_dict(), "workspace": self.workspace.to_dict()}


# -- resume state --------------------------------------------------------------------------------------------------

def _read_part(path: Path) -> tuple[dict[str, Any] | None, list[dict[str, Any]]]:
    settings, records = None, []
    lines = path.read_text(encoding="utf-8").splitlines()
    for n, line in enumerate(lines):
        try:
            obj = json.loads(line)
        except ValueError:
            if n == len(lines) - 1:
                break  # the line being written when the run stopped
            raise InputError(path, f"line {n + 1}: not JSON; delete the file (or use a new --out) to start afresh") from None
        if "settings" in obj:
            settings = obj["settings"]
        elif isinstance(obj.get("key"), str) and isinstance(obj.get("fruits"), dict):
            records.append(obj)
        else:
            raise InputError(path, f"line {n + 1}: expected a frame record {{key, fruits, ...}}; delete the file "
                                   "to start afresh")
    return settings, records


def _read_finished(out: Path) -> tuple[dict[str, Any] | None, list[dict[str, Any]]]:
    """The per-frame records of a finished run: summary.json's `frames` joined with fruits.json by key."""
    spath, fpath = out / SUMMARY_NAME, out / "fruits.json"
    if not spath.is_file() or not fpath.is_file():
        return None, []
    try:
        summary = json.loads(spath.read_text(encoding="utf-8"))
        fruits = json.loads(fpath.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as err:
        raise InputError(out, f"cannot resume from {SUMMARY_NAME} and fruits.json: {err}") from None
    by_key = {fr.get("key"): fr for fr in fruits.get("frames", []) if isinstance(fr, dict)}
    records = []
    for rec in summary.get("frames", []):
        if isinstance(rec, dict) and rec.get("key") in by_key:
            records.append({**rec, "fruits": by_key[rec["key"]]})
    return summary.get("settings"), records


def _check_settings(previous: dict[str, Any] | None, now: dict[str, Any], where: Path) -> None:
    if not previous:
        return
    differ = [k for k in now if k in previous and previous[k] != now[k]]
    if differ:
        said = ", ".join(f"{k} {previous[k]!r} (now {now[k]!r})" for k in differ)
        raise UsageError(f"--resume: {where} was made with {said}; use the same settings or a new --out")


# -- the pipeline --------------------------------------------------------------------------------------------------

@dataclass
class _Stages:
    """Open handles of one run (so `run_pipeline` reads as the sequence of stages)."""

    out: Path
    config: RunConfig
    robot: Any
    poses: Any
    source_path: Path
    frame_docs: list[dict[str, Any]] = field(default_factory=list)
    picks: list[Any] = field(default_factory=list)
    obstacles_base: list[Any] = field(default_factory=list)
    first_ee: np.ndarray | None = None
    fused: Any = None


def _timed(frames: Iterator[Frame], read_s: dict[str, float]) -> Iterator[Frame]:
    """The frames, with the time the source took to yield each one recorded by key (the stream reads one ahead)."""
    while True:
        t0 = time.perf_counter()
        frame = next(frames, None)
        if frame is None:
            return
        read_s[frame.key] = read_s.get(frame.key, 0.0) + time.perf_counter() - t0
        yield frame


def _first_frame(src: Any, source_path: Path, read_s: dict[str, float]) -> tuple[Frame, Iterator[Frame]]:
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


def _frame_points(frame: Frame, *, anns: list[Annotation], masks: np.ndarray, semantic: np.ndarray,
                  frec: dict[str, Any], st: _Stages):
    from harvestcli.core.octree.workspace import frame_points, spheres_from_doc

    spheres = spheres_from_doc({"frames": [frec]}).get(frec["key"], [])
    apples = [(a.id, m) for a, m in zip(anns, masks) if a.category_id == 1]
    return frame_points(frame, apple_masks=apples, semantic=semantic, config=st.config.workspace, fruits=spheres,
                        source=st.source_path)


def _T_base_ee(st: _Stages, key: str, stamp_ns: int) -> np.ndarray:  # noqa: N802
    return st.poses.T_base_ee(key, stamp_ns)


def _plan(st: _Stages, frec: dict[str, Any], obstacles_base: Any) -> list[Any]:
    from harvestcli.core.planning import fruits_from_doc, plan_frame

    fr = fruits_from_doc({"frames": [frec]})[0]
    T = _T_base_ee(st, fr.key, fr.stamp_ns)  # noqa: N806
    return plan_frame(st.robot, targets=fr.targets, T_base_ee=T, obstacles=obstacles_base)


def _register_frame(st: _Stages, frec: dict[str, Any]) -> np.ndarray:
    from harvestcli.core.planning.api import frame_doc

    T = _T_base_ee(st, frec["key"], int(frec["stamp_ns"]))  # noqa: N806
    if st.first_ee is None:
        st.first_ee = T
    st.frame_docs.append(frame_doc(st.robot, key=frec["key"], stamp_ns=int(frec["stamp_ns"]), T_base_ee=T))
    return T


def _per_frame_obstacles(st: _Stages, rec: dict[str, Any], ws_obstacles: list[dict] | None) -> Any:
    """A frame's obstacle boxes in the base frame (from its fresh model, or its octree.json on resume)."""
    from harvestcli.core.planning import camera_pose, obstacles_from_doc, transform_boxes
    from harvestcli.core.planning.inputs import load_obstacles

    if ws_obstacles is not None:
        ob = obstacles_from_doc({"obstacles": ws_obstacles})
    else:
        ob = load_obstacles(st.out / OCTREE_DIR / rec["octree"]["dir"] / "octree.json")
    T = _T_base_ee(st, rec["key"], int(rec["stamp_ns"]))  # noqa: N806
    return transform_boxes(ob.obstacles, camera_pose(st.robot, T))


def _done_ok(rec: dict[str, Any] | None, st: _Stages, writer: Any) -> bool:
    if rec is None or rec["key"] not in writer.done:
        return False
    if not (st.out / rec.get("overlay", "")).is_file():
        return False
    if not st.config.fuse and not (st.out / OCTREE_DIR / rec.get("octree", {}).get("dir", "?") / "octree.json").is_file():
        return False
    return True


def run_pipeline(
    source_path: str | os.PathLike[str], *, out_dir: str | os.PathLike[str], weights: str | os.PathLike[str],
    robot_path: str | os.PathLike[str], config: RunConfig | None = None, source_options: Any = None,
    resume: bool = False, progress: Callable[[Iterator[Any], int | None], Iterator[Any]] | None = None,
    args: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Run every stage on every frame of SOURCE into `out_dir`; returns the summary (also DIR/summary.json)."""
    from harvestcli.core.atomic import write_json, write_text, write_yaml
    from harvestcli.core.io.sources import SourceOptions, open_source
    from harvestcli.core.planning import Obstacles, PoseSource, load_robot, obstacles_from_doc
    from harvestcli.core.planning.api import prepare_robot
    from harvestcli.core.detect.predictor import detections_rows, model_summary
    from harvestcli.core.names import FrameNames
    from harvestcli.core.segment.predictor import Segmenter, SegmentationWriter
    from harvestcli.core.octree.workspace import WorkspaceBuilder, write_outputs

    from harvestcli.core.pipeline import report as rp

    t_start = time.perf_counter()
    config = config or RunConfig()
    source_path, out, weights = Path(source_path), Path(out_dir), Path(weights)
    opts = dataclasses.replace(source_options or SourceOptions(), require_depth=True)
    src = open_source(source_path, opts)
    robot = load_robot(robot_path)
    recording = source_path if (robot.tf_topic and robot.recording is None
                                and getattr(src, "kind", "") in ("ros1", "ros2", "mcap")) else None
    poses = PoseSource(robot, recording=recording)
    read_s: dict[str, float] = {}
    first, frames = _first_frame(src, source_path, read_s)
    robot = prepare_robot(robot, poses, stamp_ns=first.stamp_ns, frame_id=first.frame_id or None)
    from harvestcli.core.many import shared  # one load for every source of a many-source run

    segmenter = shared(("segment", str(weights), repr(config.predict)),
                       lambda: Segmenter.load(weights, config=config.predict))

    # resume state: the part file of an interrupted run, else the records of a finished one
    out.mkdir(parents=True, exist_ok=True)
    part = out / PART_NAME
    settings = config.resume_settings(weights)
    previous: dict[str, dict[str, Any]] = {}
    if resume:
        prev_settings, prev_records = _read_part(part) if part.is_file() else _read_finished(out)
        _check_settings(prev_settings, settings, part if part.is_file() else out / SUMMARY_NAME)
        previous = {r["key"]: r for r in prev_records}
    seg_settings = {"source": str(source_path.resolve()), "weights": str(weights.resolve()),
                    "conf": config.predict.conf_thr, "iou": config.predict.iou_thr, "imgsz": segmenter.imgsz,
                    "half": config.predict.half, "max_det": config.predict.max_det}
    writer = SegmentationWriter(out, settings=seg_settings, resume=resume, image_dir=src.image_dir)
    if args is not None:
        write_yaml(out / "args.yaml", args)
    with open(part, "w", encoding="utf-8") as fh:
        fh.write(json.dumps({"settings": settings}, sort_keys=True) + "\n")
        for rec in previous.values():
            fh.write(json.dumps(rec) + "\n")
    part_fh = open(part, "a", encoding="utf-8")  # noqa: SIM115 - closed below

    st = _Stages(out=out, config=config, robot=robot, poses=poses, source_path=source_path)
    if config.fuse:
        st.fused = WorkspaceBuilder(config.workspace, frame_id=robot.base_frame,
                                    cloud_max_per_frame=FUSED_CLOUD_POINTS_PER_FRAME)
    records: list[dict[str, Any]] = []
    seen: set[str] = set()
    names = FrameNames()  # a frame's overlay and octree folder stem, unique (core/names.py)
    for rec in previous.values():
        ov = rec.get("overlay")
        if isinstance(ov, str) and ov.startswith(f"{OVERLAY_DIR}/") and ov.endswith(".jpg"):
            names.reserve(rec["key"], ov[len(OVERLAY_DIR) + 1:-4])
    n_new = n_resumed = 0
    ann_cache = (-1, 0)  # (len(writer.records), their annotation count)
    t = segmenter.timings
    last = t.pre + t.forward + t.post
    stream = segmenter.stream(frames, skip=writer.previous if resume else None)
    wrapped = progress(stream, src.count_hint()) if progress is not None else stream
    try:
        for seg in wrapped:
            frame = seg.frame
            now = t.pre + t.forward + t.post
            key = frame.key
            timing = {"read": read_s.pop(key, 0.0), "segment": now - last}
            last = now
            if key in seen:
                continue
            seen.add(key)
            rec = previous.get(key)
            if _done_ok(rec, st, writer):
                n_resumed += 1
                records.append(rec)
                T = _register_frame(st, rec["fruits"])  # noqa: N806
                if config.fuse:  # the fused model needs the frame's points again (masks from predictions.json)
                    anns = [Annotation(id=int(rec.get("ann_base") or 0) + i + 1, image_id=0, category_id=int(c),
                                       bbox_xywh=(0, 0, 0, 0)) for i, c in enumerate(seg.category_ids)]
                    fp = _frame_points(frame, anns=anns, masks=seg.masks, semantic=seg.semantic, frec=rec["fruits"], st=st)
                    st.fused.add(fp, T_ref_camera=_camera(st, T))
                else:
                    obs = _per_frame_obstacles(st, rec, None)
                    st.obstacles_base.append(obs)
                    st.picks.extend(_plan(st, rec["fruits"], obs))
                continue

            # segment: the network ran in the stream; write the frame into predictions.json
            t0 = time.perf_counter()
            if len(writer.records) != ann_cache[0]:
                ann_cache = (len(writer.records), sum(len(r.dets) for r in writer.records))
            ann_base = ann_cache[1]
            rows = detections_rows(seg)
            if key not in writer.done:
                writer.add(seg)
                ann_cache = (len(writer.records), ann_base + len(rows))
            else:  # segmented by an earlier run (its masks came back from predictions.json)
                ann_base = _ann_base(writer, key)
            timing["segment"] += time.perf_counter() - t0

            t0 = time.perf_counter()
            anns, kept, frec = _stage_fruits(frame, rows, seg.masks, ann_base=ann_base, config=config)
            timing["fruits"] = time.perf_counter() - t0

            t0 = time.perf_counter()
            fp = _frame_points(frame, anns=anns, masks=seg.masks, semantic=seg.semantic, frec=frec, st=st)
            T = _register_frame(st, frec)  # noqa: N806
            octree_rec: dict[str, Any] = {"points": int(len(fp.points_m))}
            ws = None
            if config.fuse:
                st.fused.add(fp, T_ref_camera=_camera(st, T))
            else:
                b = WorkspaceBuilder(config.workspace, frame_id=fp.frame_id)
                b.add(fp)
                ws = b.finish()
                rel = names.stem(key)
                write_outputs(ws, out / OCTREE_DIR / "frames" / rel)
                octree_rec = {"dir": f"frames/{rel}", "occupied": len(ws.occupied), "removed_by_clearance": ws.removed,
                              "obstacles": len(ws.obstacles), "fruits": len(ws.fruits), "points": ws.points_in}
            timing["octree"] = time.perf_counter() - t0

            t0 = time.perf_counter()
            if not config.fuse:
                base_rec = {"key": key, "stamp_ns": frame.stamp_ns}
                obs = _per_frame_obstacles(st, base_rec, ws.obstacles)
                st.obstacles_base.append(obs)
                st.picks.extend(_plan(st, frec, obs))
            timing["plan"] = time.perf_counter() - t0

            t0 = time.perf_counter()
            overlay_rel = f"{OVERLAY_DIR}/{names.stem(key)}.jpg"
            ids = [f["id"] for f in frec["fruits"]]
            status = [f["status"] for f in frec["fruits"]]
            rp.write_overlay_jpeg(out / overlay_rel, rp.draw_overlay(
                frame.color, masks=seg.masks[kept], semantic=seg.semantic, fruit_ids=ids, statuses=status,
                width=config.overlay_width))
            timing["report"] = time.perf_counter() - t0

            rec = {"key": key, "stamp_ns": int(frame.stamp_ns), "ann_base": ann_base,
                   "apples": int(sum(1 for a in anns if a.category_id == 1)), "scores": [round(float(anns[i].score), 5) for i in kept],
                   "overlay": overlay_rel, "octree": octree_rec,
                   "timings_s": {k: round(v, 6) for k, v in timing.items()}, "fruits": frec}
            part_fh.write(json.dumps(rec) + "\n")
            part_fh.flush()
            records.append(rec)
            n_new += 1
        part_fh.close()
        if not records:
            raise InputError(source_path, "yielded no frames")
        counts = writer.finish(info={"description": "harvest run", "model": model_summary(segmenter)})
    except BaseException:
        part_fh.close()
        writer.close()
        raise

    # final files -------------------------------------------------------------------------------------------------
    _fix_annotation_ids(records, writer)
    write_json(out / "fruits.json", {"frames": [r["fruits"] for r in records], "config": config.fruits.to_dict()})
    t0 = time.perf_counter()
    if config.fuse:
        ws = st.fused.finish()
        write_outputs(ws, out / OCTREE_DIR)
        fused_obs = obstacles_from_doc({"obstacles": ws.obstacles}).obstacles
        st.obstacles_base = [fused_obs]
        octree_info = {"mode": "fused", "frame_id": ws.frame_id, "occupied": len(ws.occupied),
                       "removed_by_clearance": ws.removed, "obstacles": len(ws.obstacles), "points": ws.points_in}
        fuse_s = time.perf_counter() - t0
        for rec in records:  # every fruit against the fused obstacles
            t1 = time.perf_counter()
            st.picks.extend(_plan(st, rec["fruits"], fused_obs))
            rec["timings_s"]["plan"] = round(time.perf_counter() - t1, 6)
    else:
        write_json(out / OCTREE_DIR / "frames.json",
                   {"frames": [{"key": r["key"], **r["octree"]} for r in records]}, indent=1)
        octree_info = {"mode": "per_frame", "frames_dir": f"{OCTREE_DIR}/frames",
                       "occupied": sum(r["octree"].get("occupied", 0) for r in records),
                       "obstacles": sum(r["octree"].get("obstacles", 0) for r in records)}
        fuse_s = 0.0
    from harvestcli.core.planning import finish_plan

    t0 = time.perf_counter()
    all_obs = Obstacles.empty()
    for ob in st.obstacles_base:
        all_obs = all_obs.concat(ob)
    doc = finish_plan(robot, st.picks, obstacles=all_obs, frames=st.frame_docs, home_T_base_ee=st.first_ee,
                      dedupe=config.fuse)
    doc["summary"]["frames"] = len(records)
    doc["summary"]["obstacles_frame"] = (f"{robot.base_frame} (fused octree)" if config.fuse
                                         else "camera of each frame (per-frame octrees)")
    write_json(out / "plan.json", doc, indent=1)
    finish_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    views = _workspace_views(st, records, doc, all_obs=all_obs, fused=ws if config.fuse else None,
                             max_images=config.report_images)
    views_s = time.perf_counter() - t0

    summary = _summary(records, doc=doc, counts=counts, octree_info=octree_info, st=st, weights=weights,
                       source_path=source_path, n_new=n_new, n_resumed=n_resumed, segmenter=segmenter,
                       settings=settings, fuse_s=fuse_s, finish_s=finish_s, views_s=views_s)
    summary["wall_s"] = round(time.perf_counter() - t_start, 3)
    summary["source_start_ns"] = getattr(src, "start_ns", None)  # a recording's start: the report's frame times
    write_json(out / SUMMARY_NAME, summary, indent=1)
    write_text(out / REPORT_NAME, rp.render_report(summary=summary, plan=doc, frames=_report_frames(records, doc),
                                                   out_dir=out, max_images=config.report_images, views=views))
    part.unlink(missing_ok=True)
    return summary


def _camera(st: _Stages, T_base_ee: np.ndarray) -> np.ndarray:  # noqa: N803
    from harvestcli.core.planning import camera_pose

    return camera_pose(st.robot, T_base_ee)


def _ann_base(writer: Any, key: str) -> int:
    n = 0
    for r in writer.records:
        if r.image.get("file_name") == key:
            return n
        n += len(r.dets)
    return n


def _fix_annotation_ids(records: list[dict[str, Any]], writer: Any) -> None:
    """predictions.json numbers annotations in its image order; a frame re-done on resume moves to the end, so
    the frames after its old place get new ids: shift their fruits' annotation_id to match."""
    base, n = {}, 0
    for r in writer.records:
        base[r.image.get("file_name")] = n
        n += len(r.dets)
    for rec in records:
        new = base.get(rec["key"])
        if new is None or new == rec.get("ann_base"):
            continue
        delta = new - int(rec.get("ann_base") or 0)
        for f in rec["fruits"]["fruits"]:
            if isinstance(f.get("annotation_id"), int):
                f["annotation_id"] += delta
        rec["ann_base"] = new


def _stage_totals(records: list[dict[str, Any]]) -> dict[str, dict[str, float]]:
    out = {}
    n = max(len(records), 1)
    for s in STAGES:
        vals = [float(r["timings_s"].get(s, 0.0)) for r in records]
        tot = float(sum(vals))
        out[s] = {"total_s": round(tot, 4), "mean_ms": round(1000 * tot / n, 2),
                  "max_ms": round(1000 * max(vals, default=0.0), 2)}
    return out


def _summary(records: list[dict[str, Any]], *, doc: dict[str, Any], counts: dict[str, Any], octree_info: dict[str, Any],
             st: _Stages, weights: Path, source_path: Path, n_new: int, n_resumed: int, segmenter: Any,
             settings: dict[str, Any], fuse_s: float, finish_s: float, views_s: float = 0.0) -> dict[str, Any]:
    from harvestcli.core.detect.predictor import model_summary

    fr = [f for r in records for f in r["fruits"]["fruits"]]
    ps = doc["summary"]
    stages = _stage_totals(records)
    per_frame_s = sum(v["total_s"] for v in stages.values()) / max(len(records), 1)
    frames = []
    for r in records:
        frames.append({k: v for k, v in r.items() if k != "fruits"})
    return {
        "command": "run", "source": str(source_path), "out": str(st.out), "weights": str(weights),
        "robot": str(st.robot.path) if st.robot.path else None, "model": model_summary(segmenter),
        "octree_mode": octree_info["mode"],
        "counts": {"frames": len(records), "new": n_new, "resumed": n_resumed, "apples": sum(r["apples"] for r in records),
                   "fruits_ok": sum(f["status"] == "ok" for f in fr),
                   "fruits_rejected": sum(f["status"] != "ok" for f in fr),
                   "occupied_voxels": octree_info.get("occupied", 0), "obstacles": octree_info.get("obstacles", 0),
                   "picks_planned": ps["planned"], "picks_skipped": ps["skipped"],
                   "predictions_images": counts["images"], "predictions_annotations": counts["annotations"]},
        "timings": {"stages": stages, "per_frame_s": round(per_frame_s, 4),
                    "frames_per_s": round(1.0 / per_frame_s, 3) if per_frame_s > 0 else None,
                    "octree_fuse_s": round(fuse_s, 4), "plan_finish_s": round(finish_s, 4),
                    "views_s": round(views_s, 4),
                    "segment_breakdown_s": segmenter.timings.as_dict()},
        "plan": ps, "octree": octree_info, "settings": settings,
        "files": {"predictions": "predictions.json", "semantic": "semantic/", "fruits": "fruits.json",
                  "octree": f"{OCTREE_DIR}/", "plan": "plan.json", "summary": SUMMARY_NAME, "report": REPORT_NAME,
                  "overlays": f"{OVERLAY_DIR}/", "workspace_views": f"{VIEW_DIR}/", "scene": SCENE_NAME},
        "frames": frames,
    }


def _workspace_views(st: _Stages, records: list[dict[str, Any]], doc: dict[str, Any], *, all_obs: Any, fused: Any,
                     max_images: int) -> dict[str, Any]:
    """The report's pictures of where things are: DIR/scene.mcap (the plan as a Foxglove scene, as `harvest plan
    --mcap-out` writes it) and, for the frames whose overlay the report shows, DIR/workspace/frames/STEM.png (top and side
    view in the frame's camera frame, with its octree's boxes and voxels, or the fused ones), plus
    DIR/workspace/fused.png for a fused octree (base frame, every frame). Sets each record's `workspace`."""
    from harvestcli.core.planning.scene import write_scene_mcap

    from harvestcli.core.pipeline import report as rp

    out = st.out
    write_scene_mcap(out / SCENE_NAME, doc, all_obs, stamp_ns=int(records[0]["stamp_ns"]) if records else 0)
    T_bc = {f["key"]: np.asarray(f["T_base_camera"], np.float64) for f in doc["frames"]}  # noqa: N806
    picks: dict[str, list[dict[str, Any]]] = {}
    for p in doc["picks"]:
        picks.setdefault(p["key"], []).append(p)
    if fused is not None:
        f_obs, f_vox, f_size = fused.obstacles, fused.occupied.centers_m, fused.config.voxel_m
    shown = rp._image_indices(len(records), max_images)
    for i, rec in enumerate(records):
        rec.pop("workspace", None)
        key = rec["key"]
        if i not in shown or key not in T_bc:
            continue
        T_cb = np.linalg.inv(T_bc[key])  # noqa: N806
        if fused is None:
            oc = json.loads((out / OCTREE_DIR / rec["octree"]["dir"] / "octree.json").read_text(encoding="utf-8"))
            obs, vox, size, T_vo = oc["obstacles"], [v["center_m"] for v in oc["voxels"]], oc["voxel_size_m"], None  # noqa: N806
        else:
            obs, vox, size, T_vo = f_obs, f_vox, f_size, T_cb  # noqa: N806
        scene = rp.workspace_scene(frame="camera", frame_name=rec["fruits"].get("frame_id") or "", title=f"{key}: camera frame",
                                   T_view_base=T_cb, frames=[(rec["fruits"], T_bc[key])], picks=picks.get(key, []),
                                   obstacles=obs, voxels_m=np.asarray(vox, np.float64), voxel_size_m=size, T_view_octree=T_vo)
        rel = f"{VIEW_DIR}/frames/{Path(rec['overlay']).stem}.png"
        rp.write_workspace_view(out / rel, scene)
        rec["workspace"] = rel
    views: dict[str, Any] = {"mcap": str((out / SCENE_NAME).resolve()), "fused": None}
    if fused is not None:
        scene = rp.workspace_scene(frame="base", frame_name=st.robot.base_frame, title="fused octree: base frame",
                                   T_view_base=np.eye(4), frames=[(r["fruits"], T_bc[r["key"]]) for r in records
                                                                  if r["key"] in T_bc],
                                   picks=doc["picks"], obstacles=f_obs, voxels_m=f_vox, voxel_size_m=f_size)
        views["fused"] = f"{VIEW_DIR}/fused.png"
        rp.write_workspace_view(out / views["fused"], scene)
    return views


def _report_frames(records: list[dict[str, Any]], doc: dict[str, Any]) -> list[dict[str, Any]]:
    """Per frame: what the report shows (fruit rows joined with their pick)."""
    picks = {(p["key"], p["fruit_id"]): p for p in doc["picks"]}
    out = []
    for r in records:
        rows = []
        scores = r.get("scores") or []
        for i, f in enumerate(r["fruits"]["fruits"]):
            p = picks.get((r["key"], f["id"]), {})
            c = f.get("center_m")
            rows.append({"id": f["id"], "score": scores[i] if i < len(scores) else None, "center_m": c,
                         "radius_m": f.get("radius_m"), "distance_m": float(np.linalg.norm(c)) if c else None,
                         "status": f["status"], "reason": f.get("reason") or "",
                         "plan_status": p.get("status"), "plan_reason": p.get("reason") or "",
                         "order": p.get("order"), "approach_source": p.get("approach_source"),
                         "blocked_by": p.get("blocked_by") or p.get("own_blocked_by") or []})
        planned = sum(1 for x in rows if x["plan_status"] == "planned")
        out.append({"key": r["key"], "stamp_ns": r["stamp_ns"], "overlay": r["overlay"], "apples": r["apples"],
                    "workspace": r.get("workspace"),
                    "octree": r["octree"], "timings_s": r["timings_s"], "fruits": rows, "planned": planned})
    return out


__all__ = ["RunConfig", "run_pipeline"]
