"""`harvest run`: segment → model-fruits → build-octree → plan on every frame of an RGB-D SOURCE, with a report.

    config = RunConfig()
    summary = run_pipeline("rec.bag", out_dir="runs/day1", robot_path="robot.yaml", config=config,
                           segmenter=lambda: Segmenter.load("dasnet.pt", config=config.predict))

Streaming: one frame at a time goes through every stage (batch 1, no read-ahead), so memory stays flat and each
stage's time per frame is measured exactly. Each stage is its module's own core function, never a subprocess:

    segment       `Segmenter.stream` (core.segment.predictor) → `SegmentationWriter.add`: DIR/predictions.json, semantic/
    model-fruits  `fruits.model_instances` on the rows written to predictions.json (same boxes, scores, masks and
                  annotation ids, hence the same fits as `harvest model-fruits` on that file) → DIR/fruits.json
    build-octree  `workspace.frame_points` + `WorkspaceBuilder` → DIR/octree/ (see "octree" below)
    plan          `planning.plan_frame` per frame, `planning.finish_plan` at the end → DIR/plan.json
    report        an overlay per frame (DIR/overlays/*.jpg), workspace views (DIR/workspace/, drawn at the end from
                  the final plan), the plan as a Foxglove scene (DIR/scene.mcap) → DIR/report.html (core.pipeline.report),
                  DIR/summary.json (core.pipeline.summary)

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
fruits.json) carries the same per-frame records, so a finished run resumes too (core.pipeline.resume).

Where the rest is: `config` (RunConfig, DIR's file names), `stages` (one frame's stages, the octree's and the
plan's end), `views` (workspace views, scene.mcap), `report` (overlays, report.html), `summary`, `resume`.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from harvestcli.core.errors import InputError
from harvestcli.core.pipeline.config import (
    FUSED_CLOUD_POINTS_PER_FRAME,
    OVERLAY_DIR,
    PART_NAME,
    REPORT_NAME,
    SUMMARY_NAME,
    RunConfig,
)
from harvestcli.core.pipeline.resume import fix_annotation_ids, open_part, previous_records
from harvestcli.core.pipeline.stages import RunState, SegmenterArg, SegmentModel, finish_octree, first_frame, write_plan
from harvestcli.core.progress import ProgressFn

if TYPE_CHECKING:
    from harvestcli.core.io.sources import SourceOptions
    from harvestcli.core.pipeline.summary import RunSummary


def run_pipeline(
    source_path: str | os.PathLike[str], *, out_dir: str | os.PathLike[str], segmenter: SegmenterArg,
    robot_path: str | os.PathLike[str], config: RunConfig | None = None, source_options: SourceOptions | None = None,
    resume: bool = False, progress: ProgressFn | None = None,
    args: dict[str, Any] | None = None,
) -> RunSummary:
    """Run every stage on every frame of SOURCE into `out_dir`; returns the summary (DIR/summary.json's content).
    `segmenter`: the DaSNet (loaded with `config.predict`), or a function loading it."""
    from harvestcli.core.atomic import write_json, write_text, write_yaml
    from harvestcli.core.detect import model_summary
    from harvestcli.core.io.sources import SourceOptions, open_source
    from harvestcli.core.octree.workspace import WorkspaceBuilder
    from harvestcli.core.pipeline.report import render_report, report_frames
    from harvestcli.core.pipeline.summary import run_summary
    from harvestcli.core.pipeline.views import workspace_views
    from harvestcli.core.planning import PoseSource, load_robot
    from harvestcli.core.planning.api import prepare_robot
    from harvestcli.core.segment import SegmentationWriter

    t_start = time.perf_counter()
    config = config or RunConfig()
    source_path, out = Path(source_path), Path(out_dir)
    opts = dataclasses.replace(source_options or SourceOptions(), require_depth=True)
    src = open_source(source_path, opts)
    robot = load_robot(robot_path)
    recording = source_path if (robot.tf_topic and robot.recording is None
                                and getattr(src, "kind", "") in ("ros1", "ros2", "mcap")) else None
    poses = PoseSource(robot, recording=recording)
    read_s: dict[str, float] = {}
    first, frames = first_frame(src, source_path, read_s)
    robot = prepare_robot(robot, poses, stamp_ns=first.stamp_ns, frame_id=first.frame_id or None)
    model = segmenter if hasattr(segmenter, "stream") else segmenter()
    weights = Path(model.weights)

    # resume state: the part file of an interrupted run, else the records of a finished one
    out.mkdir(parents=True, exist_ok=True)
    part = out / PART_NAME
    settings = config.resume_settings(weights)
    previous = previous_records(out, settings) if resume else {}
    seg_settings = {"source": str(source_path.resolve()), "weights": str(weights.resolve()),
                    "conf": config.predict.conf_thr, "iou": config.predict.iou_thr, "imgsz": model.imgsz,
                    "half": config.predict.half, "max_det": config.predict.max_det}
    writer = SegmentationWriter(out, settings=seg_settings, resume=resume, image_dir=src.image_dir)
    if args is not None:
        write_yaml(out / "args.yaml", args)
    part_fh = open_part(out, settings, previous)

    st = RunState(out=out, config=config, robot=robot, poses=poses, source_path=source_path, writer=writer)
    if config.fuse:
        st.fused = WorkspaceBuilder(config.workspace, frame_id=robot.base_frame,
                                    cloud_max_per_frame=FUSED_CLOUD_POINTS_PER_FRAME)
    records: list[dict[str, Any]] = []
    seen: set[str] = set()
    for rec in previous.values():  # a resumed frame keeps its overlay's and octree folder's stem
        ov = rec.get("overlay")
        if isinstance(ov, str) and ov.startswith(f"{OVERLAY_DIR}/") and ov.endswith(".jpg"):
            st.names.reserve(rec["key"], ov[len(OVERLAY_DIR) + 1:-4])
    n_new = n_resumed = 0
    t = model.timings
    last = t.pre + t.forward + t.post
    stream = model.stream(frames, skip=writer.previous if resume else None)
    wrapped = progress(stream, src.count_hint(), "run") if progress is not None else stream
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
            if st.done_ok(rec):
                n_resumed += 1
                records.append(rec)
                st.resumed_frame(seg, rec)
                continue
            rec = st.new_frame(seg, timing)
            part_fh.write(json.dumps(rec) + "\n")
            part_fh.flush()
            records.append(rec)
            n_new += 1
        part_fh.close()
        if not records:
            raise InputError(source_path, "yielded no frames")
        counts = writer.finish(info={"description": "harvest run", "model": model_summary(model)})
    except BaseException:
        part_fh.close()
        writer.close()
        raise

    # final files -------------------------------------------------------------------------------------------------
    fix_annotation_ids(records, writer)
    write_json(out / "fruits.json", {"frames": [r["fruits"] for r in records], "config": config.fruits.to_dict()})
    ws, octree_info, fuse_s = finish_octree(st, records)
    t0 = time.perf_counter()
    doc, all_obs = write_plan(st, records)
    finish_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    views = workspace_views(st, records, doc, all_obs=all_obs, fused=ws, max_images=config.report_images)
    views_s = time.perf_counter() - t0

    summary = run_summary(records, doc=doc, counts=counts, octree_info=octree_info, st=st, weights=weights,
                          source_path=source_path, n_new=n_new, n_resumed=n_resumed, segmenter=model,
                          settings=settings, fuse_s=fuse_s, finish_s=finish_s, views_s=views_s,
                          wall_s=round(time.perf_counter() - t_start, 3),
                          source_start_ns=getattr(src, "start_ns", None))  # a recording's start: the report's frame times
    doc_summary = summary.as_dict()
    write_json(out / SUMMARY_NAME, doc_summary, indent=1)
    write_text(out / REPORT_NAME, render_report(summary=doc_summary, plan=doc, frames=report_frames(records, doc),
                                                out_dir=out, max_images=config.report_images, views=views))
    part.unlink(missing_ok=True)
    return summary


__all__ = ["RunConfig", "SegmentModel", "SegmenterArg", "run_pipeline"]
