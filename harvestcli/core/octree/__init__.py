"""The build-octree stage: occupancy octrees on OctoMap's key grid, and the robot's workspace built from them.

Split along OctoMap's lines (NumPy only):
- `keys`: metres ↔ voxel keys ↔ Morton codes (OctoMap's `OcTreeKey`);
- `tree`: `Octree` (known leaves, hierarchy, root cube), `voxelize` (points → per-class counts per voxel);
- `bt`: OctoMap's binary `.bt` stream (`Octree.to_bt`, `read_bt`);
- `sensor`: OctoMap's log-odds sensor model with ray-cast free space (`LogOddsMap`);
- `boxes`: fruit clearance (`near_spheres`) and obstacle boxes (`merge_boxes`, `boxes_by_class`);
- `workspace/`: the stage itself (classified points of RGB-D frames → octree, fruit spheres, obstacle boxes and
  the files of `harvest build-octree`); start at `workspace/run.py` (`run_build_octree`).
This package re-exports the tree API below; `workspace` is imported on its own (it reads sources and masks).
"""

from harvestcli.core.octree.boxes import boxes_by_class, merge_boxes, near_spheres
from harvestcli.core.octree.keys import (
    KEY_LIMIT,
    TREE_DEPTH,
    TREE_MAX_VAL,
    centers_from_keys,
    keys_from_morton,
    keys_from_points,
    morton_from_keys,
)
from harvestcli.core.octree.sensor import LogOddsMap, SensorModel, logodds
from harvestcli.core.octree.tree import CLASS_NAMES, FREE_CLASS, Octree, read_bt, union_counts, voxel_class, voxelize

__all__ = ["CLASS_NAMES", "FREE_CLASS", "KEY_LIMIT", "LogOddsMap", "Octree", "SensorModel", "TREE_DEPTH",
           "TREE_MAX_VAL", "boxes_by_class", "centers_from_keys", "keys_from_morton", "keys_from_points",
           "logodds", "merge_boxes", "morton_from_keys", "near_spheres", "read_bt", "union_counts", "voxel_class",
           "voxelize"]
