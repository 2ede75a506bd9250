"""The build-octree stage: RGB-D frames and their masks → classified points, fruit spheres, octree, obstacle boxes.

One responsibility per module, in the order the data flows:
- `points`: the settings (`WorkspaceConfig`) and one frame's classified points (`frame_points`, `FramePoints`,
  `FruitSphere`, `sphere_from_points`);
- `inputs`: the predictions' masks per frame key (`Predictions`) and fruits.json's clearance spheres;
- `poses`: each frame's camera pose when frames are fused (robot.yaml through `planning`, or the recording's /tf);
- `builder`: `WorkspaceBuilder` fuses posed frames into a `Workspace` (octree, clearance, obstacle boxes);
- `writers`: octree.json, the PLY files, octree.bt and the Foxglove SceneUpdate MCAP;
- `run`: `run_build_octree`, the body of `harvest build-octree` (start here).
"""

from harvestcli.core.octree.workspace.builder import Workspace, WorkspaceBuilder
from harvestcli.core.octree.workspace.inputs import (
    PredictionEntry,
    Predictions,
    load_fruits,
    spheres_from_doc,
    spheres_from_frames,
)
from harvestcli.core.octree.workspace.points import (
    BRANCH,
    FRUIT,
    LEAF,
    MIN_CANOPY_PIXELS,
    MODES,
    OTHER,
    POINT_CLASS_NAMES,
    FramePoints,
    FruitSphere,
    WorkspaceConfig,
    frame_points,
    sphere_from_points,
)
from harvestcli.core.octree.workspace.run import BuildOctreeSummary, run_build_octree
from harvestcli.core.octree.workspace.writers import (
    CLASS_COLORS,
    SCENE_UPDATE_SCHEMA,
    cloud_colors,
    fruit_palette,
    octree_json,
    ply_bytes,
    scene_update,
    write_outputs,
    write_scene_mcap,
)

__all__ = ["BRANCH", "BuildOctreeSummary", "CLASS_COLORS", "FRUIT", "FramePoints", "FruitSphere", "LEAF", "MIN_CANOPY_PIXELS", "MODES",
           "OTHER", "POINT_CLASS_NAMES", "PredictionEntry", "Predictions", "SCENE_UPDATE_SCHEMA", "Workspace",
           "WorkspaceBuilder", "WorkspaceConfig", "cloud_colors", "frame_points", "fruit_palette", "load_fruits",
           "octree_json", "ply_bytes", "run_build_octree", "scene_update", "spheres_from_doc", "spheres_from_frames",
           "sphere_from_points", "write_outputs", "write_scene_mcap"]
