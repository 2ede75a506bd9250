"""`harvest run`'s settings (`RunConfig`, one per stage) and the names of the files and folders it writes in DIR."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from harvestcli.core.detect import PredictConfig
from harvestcli.core.errors import UsageError
from harvestcli.core.fruits.model import FruitConfig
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


__all__ = ["FUSED_CLOUD_POINTS_PER_FRAME", "OCTREE_DIR", "OVERLAY_DIR", "PART_NAME", "REPORT_NAME", "RunConfig",
           "SCENE_NAME", "STAGES", "SUMMARY_NAME", "VIEW_DIR"]
