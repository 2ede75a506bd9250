"""Synthetic RGB-D orchard frames with exact ground truth (`harvest synth`). Start at `generate.run_synth`.

- `config`: SynthConfig (frames, seed, format, size, distance range, occlusion level) and the D435-like camera;
- `scene`: per-frame scene sampling (apples, leaves, branches, ground, background row, sun, exposure);
- `render`: `render(scene, intrinsics)`, the vectorised NumPy ray caster: `raster` (the z-buffer) over
  `primitives` (each primitive's bounds, row spans and ray hits) and `fragments` (pixel bookkeeping), then
  `shading` (deferred shading, shadows, the far row's texture);
- `sensor`: the RealSense-like depth model (noise ∝ z², dropouts, range limits);
- `truth`: masks, boxes, occlusion, approach axes and angles, occupancy voxels from the exact geometry;
- `robot`: the UR5 set-up written to robot.yaml;
- `generate`: `run_synth(config, out)` writes a folder or a recording plus every ground-truth file
  (the layout is described in generate.py).

Determinism: frame i draws from SeedSequence([seed, i, ...]) only, so the same seed and version give
byte-identical files, and frames can be made in any order (resume, `workers` processes).
"""

from harvestcli.core.synth.config import FORMATS, OCCLUSION_LEVELS, SynthConfig, parse_range, parse_size
from harvestcli.core.synth.generate import SynthFrame, frame_key, make_frame, run_synth

__all__ = ["FORMATS", "OCCLUSION_LEVELS", "SynthConfig", "SynthFrame", "frame_key", "make_frame",
           "parse_range", "parse_size", "run_synth"]
