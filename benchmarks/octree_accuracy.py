"""build-octree occupancy against synth's exact occupancy_gt.json, by canopy distance bin.

For each distance bin, `harvest synth` frames (640x480, seed fixed) are modelled one frame at a time in count mode
on the ground-truth masks (annotations.json + semantic PNGs), clearance 0 (the ground truth keeps the voxels next
to fruit), and compared voxel by voxel (same 5 cm grid, camera frame) with occupancy_gt.json. Pooled over the
bin's frames: precision = TP / predicted, recall = TP / ground truth; `recall@1pt` is the recall of every voxel
holding at least one classified point, the ceiling that occlusion leaves; `class_acc` is the share of true
positives whose class (branch/leaf) matches the ground truth's.

    python3 benchmarks/octree_accuracy.py [--frames-per-bin 6] [--seed 11] [--out /tmp/octree_acc]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from harvestcli.core.geometry import octree as ot  # noqa: E402
from harvestcli.core.io.sources import SourceOptions, open_source  # noqa: E402
from harvestcli.core.synth import SynthConfig, run_synth  # noqa: E402
from harvestcli.core.workspace import FRUIT, Predictions, WorkspaceBuilder, WorkspaceConfig, frame_points  # noqa: E402

BINS = ((0.3, 0.5), (0.5, 0.7), (0.7, 1.0), (1.0, 1.5))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames-per-bin", type=int, default=6)
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--out", type=Path, default=Path("/tmp/octree_acc"))
    ap.add_argument("--min-points", type=int, nargs="+", default=[50, 20, 10])
    a = ap.parse_args()
    print(f"# synth 640x480 seed {a.seed}, {a.frames_per_bin} frames per bin, count mode, ground-truth masks, "
          "clearance 0, max range 1.5 m (2.0 m for the last bin)")
    for lo, hi in BINS:
        d = a.out / f"d{lo}-{hi}"
        if not (d / "occupancy_gt.json").is_file():
            run_synth(SynthConfig(frames=a.frames_per_bin, seed=a.seed, distance_m=(lo, hi)), d)
        gt = {f["key"]: f["voxels"] for f in json.loads((d / "occupancy_gt.json").read_text())["frames"]}
        preds = Predictions(d / "annotations.json")
        src = open_source(d / "annotations.json", SourceOptions(depth_dir=d / "depth", intrinsics_path=d / "camera.yaml"))
        max_range = 1.5 if hi <= 1.0 else 2.0
        settings = [(mp, 0.5) for mp in a.min_points] + [(a.min_points[0], None), (1, 0.5)]
        tally = {s: [0, 0, 0, 0] for s in settings}  # tp, predicted, gt, class matches
        t_build = 0.0
        n_frames = 0
        for frame in src.frames():
            entry = preds.get(frame.key)
            apples, semantic = preds.masks(entry)
            g = {tuple(v["index"]): v["class"] for v in gt[frame.key]}
            n_frames += 1
            for mp, band in settings:
                cfg = WorkspaceConfig(min_points=mp, clearance_m=0.0, max_range_m=max_range, canopy_band_m=band)
                t0 = time.perf_counter()
                fp = frame_points(frame, apple_masks=apples, semantic=semantic, config=cfg)
                b = WorkspaceBuilder(cfg, frame_id="camera")
                b.add(fp)
                ws = b.finish()
                t_build += time.perf_counter() - t0
                occ = ws.occupied
                mine = {tuple(k): ot.CLASS_NAMES[c] for k, c in zip((occ.keys - ot.TREE_MAX_VAL).tolist(),
                                                                    occ.class_ids.tolist())}
                tp = mine.keys() & g.keys()
                t = tally[(mp, band)]
                t[0] += len(tp)
                t[1] += len(mine)
                t[2] += len(g)
                t[3] += sum(mine[k] == g[k] for k in tp)
        ceiling = tally[(1, 0.5)]
        rec1 = ceiling[0] / max(ceiling[2], 1)
        for (mp, band), (tp, npred, ngt, cls_ok) in tally.items():
            if mp == 1:
                continue
            print(f"distance {lo}-{hi} m ({n_frames} frames): min_points {mp}, canopy band "
                  f"{'off' if band is None else f'{band} m'}: precision {tp / max(npred, 1):.3f}, "
                  f"recall {tp / max(ngt, 1):.3f} (recall@1pt {rec1:.3f}), class_acc {cls_ok / max(tp, 1):.3f}, "
                  f"{npred / n_frames:.0f} predicted / {ngt / n_frames:.0f} true voxels per frame")
        print(f"distance {lo}-{hi} m: {t_build / (n_frames * len(settings)) * 1e3:.0f} ms per frame (points + model)")


if __name__ == "__main__":
    main()
