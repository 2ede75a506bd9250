"""Fruit modelling (`harvest model-fruits`, SPEC §4): centre, radius and grasp orientation of each fruit from
RGB-D and instance masks. Start at `run.run_model_fruits` (the command's one call) or `model.model_instances`.

- `points`: mask ∩ valid depth → camera-frame points; denoising and rejection; voxel down-sampling;
- `sphere`: the 3D sphere Hough transform (coarse to fine, vectorised) and the RANSAC / least-squares baselines;
- `polish`: the fit's refinement (robust depth-noise likelihood along the rays, silhouette; or radial);
- `orientation`: the approach axis, (θ, φ), the ±π/3 limit and `T_camera_fruit`;
- `model`: `FruitConfig` and the per-fruit / per-frame pipeline producing fruits.json records;
- `run`: a SOURCE plus a COCO predictions file → fruits.json (matching frames to predictions, resume);
- `export`: per-frame PLY clouds and Foxglove SceneUpdate messages.
"""

from harvestcli.core.fruits.model import FruitConfig, FruitResult, model_instances, model_points
from harvestcli.core.fruits.orientation import (
    angles_from_approach,
    approach_axis,
    axis_from_angles,
    clamp_angles,
    clamp_axis,
    fruit_pose,
)
from harvestcli.core.fruits.sphere import METHODS, SphereFit, fit_hough, fit_lsq, fit_ransac, fit_sphere

__all__ = ["METHODS", "FruitConfig", "FruitResult", "SphereFit", "angles_from_approach", "approach_axis",
           "axis_from_angles", "clamp_angles", "clamp_axis", "fit_hough", "fit_lsq", "fit_ransac", "fit_sphere",
           "fruit_pose", "model_instances", "model_points"]
