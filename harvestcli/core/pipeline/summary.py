"""`harvest run`'s summary: DIR/summary.json, what `--json` prints (less `frames` and `settings`) and what the
report's cards and timing table show. Stage timings are totals over the frames, mean and max per frame.

`RunSummary` is typed (`summary.counts.frames`); `as_dict()` is summary.json's document, key for key, and the
summary also reads as that mapping (`summary["counts"]["frames"]`), which the report and `--json` use.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from harvestcli.core.pipeline.config import (
    OCTREE_DIR,
    OVERLAY_DIR,
    REPORT_NAME,
    SCENE_NAME,
    STAGES,
    SUMMARY_NAME,
    VIEW_DIR,
)

if TYPE_CHECKING:
    from harvestcli.core.pipeline.stages import RunState, SegmentModel


@dataclass(frozen=True)
class StageTime:
    total_s: float  # over every frame
    mean_ms: float  # per frame
    max_ms: float


@dataclass(frozen=True)
class RunCounts:
    frames: int
    new: int
    resumed: int
    apples: int
    fruits_ok: int
    fruits_rejected: int
    occupied_voxels: int
    obstacles: int
    picks_planned: int
    picks_skipped: int
    predictions_images: int
    predictions_annotations: int


@dataclass(frozen=True)
class RunTimings:
    stages: dict[str, StageTime]  # read, segment, fruits, octree, plan, report
    per_frame_s: float
    frames_per_s: float | None
    octree_fuse_s: float
    plan_finish_s: float
    views_s: float
    segment_breakdown_s: dict[str, float]  # the segmenter's own split (read, pre, forward, post, frames, batches)


@dataclass(frozen=True, kw_only=True)
class RunSummary(Mapping[str, Any]):
    """summary.json, typed; the field order is the file's key order."""

    command: str = "run"
    source: str
    out: str
    weights: str
    robot: str | None
    model: dict[str, Any]  # detect.model_summary
    octree_mode: str  # per_frame | fused
    counts: RunCounts
    timings: RunTimings
    plan: dict[str, Any]  # plan.json's summary
    octree: dict[str, Any]
    settings: dict[str, Any]  # what --resume compares
    files: dict[str, str]
    frames: list[dict[str, Any]]  # each frame's record (as the part file holds it, less its fruits)
    wall_s: float
    source_start_ns: int | None  # a recording's start: the report's frame times

    def as_dict(self) -> dict[str, Any]:
        """summary.json's document."""
        return dataclasses.asdict(self)

    def __getitem__(self, key: str) -> Any:
        if key not in self.__dataclass_fields__:
            raise KeyError(key)
        value = getattr(self, key)
        return dataclasses.asdict(value) if dataclasses.is_dataclass(value) else value

    def __iter__(self) -> Iterator[str]:
        return iter(self.__dataclass_fields__)

    def __len__(self) -> int:
        return len(self.__dataclass_fields__)


def stage_totals(records: list[dict[str, Any]]) -> dict[str, StageTime]:
    """Per stage: its seconds over every frame, and its mean and max milliseconds per frame."""
    out = {}
    n = max(len(records), 1)
    for s in STAGES:
        vals = [float(r["timings_s"].get(s, 0.0)) for r in records]
        tot = float(sum(vals))
        out[s] = StageTime(total_s=round(tot, 4), mean_ms=round(1000 * tot / n, 2),
                           max_ms=round(1000 * max(vals, default=0.0), 2))
    return out


def run_summary(records: list[dict[str, Any]], *, doc: dict[str, Any], counts: dict[str, Any],
                octree_info: dict[str, Any], st: RunState, weights: Path, source_path: Path, n_new: int,
                n_resumed: int, segmenter: SegmentModel, settings: dict[str, Any], fuse_s: float, finish_s: float,
                views_s: float, wall_s: float, source_start_ns: int | None) -> RunSummary:
    from harvestcli.core.detect import model_summary

    fr = [f for r in records for f in r["fruits"]["fruits"]]
    ps = doc["summary"]
    stages = stage_totals(records)
    per_frame_s = sum(v.total_s for v in stages.values()) / max(len(records), 1)
    frames = []
    for r in records:
        frames.append({k: v for k, v in r.items() if k != "fruits"})
    return RunSummary(
        source=str(source_path), out=str(st.out), weights=str(weights),
        robot=str(st.robot.path) if st.robot.path else None, model=model_summary(segmenter),
        octree_mode=octree_info["mode"],
        counts=RunCounts(frames=len(records), new=n_new, resumed=n_resumed, apples=sum(r["apples"] for r in records),
                         fruits_ok=sum(f["status"] == "ok" for f in fr),
                         fruits_rejected=sum(f["status"] != "ok" for f in fr),
                         occupied_voxels=octree_info.get("occupied", 0), obstacles=octree_info.get("obstacles", 0),
                         picks_planned=ps["planned"], picks_skipped=ps["skipped"],
                         predictions_images=counts["images"], predictions_annotations=counts["annotations"]),
        timings=RunTimings(stages=stages, per_frame_s=round(per_frame_s, 4),
                           frames_per_s=round(1.0 / per_frame_s, 3) if per_frame_s > 0 else None,
                           octree_fuse_s=round(fuse_s, 4), plan_finish_s=round(finish_s, 4),
                           views_s=round(views_s, 4), segment_breakdown_s=segmenter.timings.as_dict()),
        plan=ps, octree=octree_info, settings=settings,
        files={"predictions": "predictions.json", "semantic": "semantic/", "fruits": "fruits.json",
               "octree": f"{OCTREE_DIR}/", "plan": "plan.json", "summary": SUMMARY_NAME, "report": REPORT_NAME,
               "overlays": f"{OVERLAY_DIR}/", "workspace_views": f"{VIEW_DIR}/", "scene": SCENE_NAME},
        frames=frames, wall_s=wall_s, source_start_ns=source_start_ns)


__all__ = ["RunCounts", "RunSummary", "RunTimings", "StageTime", "run_summary", "stage_totals"]
