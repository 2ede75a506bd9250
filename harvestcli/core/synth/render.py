"""A vectorised z-buffer ray caster for the synthetic scenes (NumPy only, one core).

`render(scene, intrinsics, rng=...)` is `raster.rasterize` (the z-buffer; `primitives` holds each primitive's
geometry, `fragments` the pixel bookkeeping) followed by `shading.shade`.

Every primitive is intersected with the rays of the pixels inside its projected bounding box: the boxes of all
primitives of one kind are expanded into one flat array of (primitive, pixel) fragments, each fragment's exact
intersection depth is computed at once, and the nearest fragment per pixel wins (`np.minimum.at`). The winning
depth is exact: a pixel's 3D point is `z * ((u - cx) / fx, (v - cy) / fy, 1)`. Shading is deferred: normals and
albedo are computed only for the visible pixel of each ray. Shadows come from a light-space map (an orthographic
view from the sun) into which every occluder is splatted as a disc.

Pixel centres are at integer coordinates (u right, v down). Primitive ids: spheres 0..S-1 (apples first, apple i has
id i), leaves S..S+M-1, cones after them; SKY, GROUND and ROW (the background row) are negative.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from harvestcli.core.records import CameraIntrinsics
from harvestcli.core.synth.primitives import hit_spheres, sphere_bounds
from harvestcli.core.synth.raster import GROUND, ROW, SKY, rasterize
from harvestcli.core.synth.scene import CLASS_APPLE, CLASS_BACKGROUND, CLASS_BRANCH, Scene
from harvestcli.core.synth.shading import shade


@dataclass
class Rendered:
    """One rendered view. `z_true` is the exact depth along the optical axis (metres, inf where nothing is hit)."""

    color: np.ndarray  # (H, W, 3) uint8 RGB
    z_true: np.ndarray  # (H, W) float64; inf for sky
    prim: np.ndarray  # (H, W) int32 primitive id (negative: SKY, GROUND, ROW)
    semantic: np.ndarray  # (H, W) uint8: 0 background, 1 apple, 2 branch
    specular: np.ndarray  # (H, W) float32 specular term (for the depth sensor's dropouts)
    disc_pixels: np.ndarray  # (n_apples,) pixel centres inside each apple's projected disc, image border ignored


def render(scene: Scene, intr: CameraIntrinsics, *, rng: np.random.Generator) -> Rendered:
    zbuf, ids, disc_pixels = rasterize(scene, intr)
    color, semantic, spec = shade(scene, intr, zbuf, ids, rng=rng)
    semantic[(ids < 0)] = CLASS_BACKGROUND
    return Rendered(color=color, z_true=zbuf, prim=ids, semantic=semantic, specular=spec, disc_pixels=disc_pixels)



__all__ = ["CLASS_APPLE", "CLASS_BRANCH", "GROUND", "ROW", "SKY", "Rendered", "rasterize", "render", "shade",
           "sphere_bounds", "hit_spheres"]
