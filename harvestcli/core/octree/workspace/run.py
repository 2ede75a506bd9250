"""The body of `harvest build-octree`: SOURCE's frames and their masks → the workspace model(s) and their files."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from harvestcli.core.errors import InputError, UsageError
from harvestcli.core.octree.workspace.builder import Workspace, WorkspaceBuilder
from harvestcli.core.octree.workspace.inputs import Predictions, load_fruits, match_key
from harvestcli.core.octree.workspace.points import WorkspaceConfig, frame_points
from harvestcli.core.octree.workspace.poses import RobotPoses, TfPoses, camera_poses
from harvestcli.core.octree.workspace.writers import write_outputs, write_scene_mcap
from harvestcli.core.progress import ProgressFn


@dataclass(frozen=True, kw_only=True)
class BuildOctreeSummary:
    """What `harvest build-octree` reports (`--json` prints `as_dict()`); counts summed over the models written."""

    out: str
    frames: int  # frames that had an entry in the predictions
    skipped: int  # frames without one
    mode: str
    per_frame: bool
    occupied: int
    removed_by_clearance: int
    obstacles: int
    fruits: int
    points: int  # non-fruit points classified
    mcap: str | None

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def run_build_octree(*, source: Path, options: Any, predictions: Path, out: Path, config: WorkspaceConfig,
                     fruits: Path | None = None, poses: str | None = None, base_frame: str = "base",
                     per_frame: bool = False, mcap_out: Path | None = None, args: dict | None = None,
                     progress: ProgressFn | None = None) -> BuildOctreeSummary:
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
    pose_table: RobotPoses | TfPoses | None = None
    if poses is not None:
        pose_table = camera_poses(poses, source=src, base_frame=base_frame)
    out = Path(out)
    total = src.count_hint()
    if poses is None and not per_frame and total is not None and total > 1:
        raise UsageError(f"{source} holds {total} frames: give --poses robot.yaml (or 'tf') to fuse them, "
                         "--per-frame for one model per frame, or --limit 1")
    frames_iter = src.frames()
    if progress is not None:
        frames_iter = progress(frames_iter, total, "build-octree")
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
            spheres = match_key(frame.key, fruit_table) or []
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
                builder = WorkspaceBuilder(config, frame_id=pose_table.frame_id)
                stamp0 = frame.stamp_ns
            T = pose_table.T_ref_camera(frame.key, frame.stamp_ns, camera_frame=fp.frame_id)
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
    return BuildOctreeSummary(out=str(out), frames=n_frames, skipped=skipped, mode=config.mode, per_frame=per_frame,
                              **totals, mcap=str(mcap_out) if mcap_out else None)


__all__ = ["BuildOctreeSummary", "run_build_octree"]
