"""build-octree occupancy against synth's exact occupancy_gt.json, by canopy distance bin.

For each distance bin, `harvest synth` frames (640x480, seed fixed) are modelled one frame at a time in count mode
on the ground-truth masks (annotations.json + semantic PNGs), clearance 0 (the ground truth keeps the voxels next
to fruit), and compared voxel by voxel (same 5 cm grid, camera frame) with occupancy_gt.json. Pooled over the
bin's frames: precision = TP / predicted, recall = TP / ground truth; `recall@1pt` is the recall of every voxel
holding at least one classified point, the ceiling that occlusion leaves; `class_acc` is the share of true
positives whose class (branch/leaf) matches the ground truth's.

    python3 benchmarks/octree_accuracy.py [--frames-per-bin 6] [--seed 11] [--out /tmp/octree_acc]

`score_set` also scores `harvest segment`'s predicted masks, by the voxel centre's distance bin
(benchmarks/e2e_synth.py uses it for the end-to-end figure).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from harvestcli.core.io.sources import SourceOptions, open_source  # noqa: E402
from harvestcli.core.octree import tree as ot
from harvestcli.core.octree.workspace import Predictions, WorkspaceBuilder, WorkspaceConfig, frame_points  # noqa: E402
from harvestcli.core.synth import SynthConfig, run_synth  # noqa: E402

BINS = ((0.3, 0.5), (0.5, 0.7), (0.7, 1.0), (1.0, 1.5))
VOXEL_BINS = (("0.3-0.5m", 0.3, 0.5), ("0.5-0.7m", 0.5, 0.7), (">0.7m", 0.7, float("inf")))


def _voxel_bin(dist: float, bins) -> str | None:
    for label, lo, hi in bins:
        if lo <= dist < hi:
            return label
    return None


def score_set(d: Path, *, predictions: Path, settings, max_range: float, voxel_bins=None) -> tuple[dict, int, float]:
    """Model every frame of the synth folder `d` from `predictions` (its annotations.json for the ground-truth
    masks, or `harvest segment`'s predictions.json) for each (min_points, canopy_band) setting and count against
    occupancy_gt.json: ({setting: {bin: [tp, predicted, true, class matches]}}, frames, build seconds). Bins:
    "all", and with `voxel_bins` ((label, lo, hi) on the voxel centre's distance from the camera) one per bin."""
    gt = {f["key"]: f["voxels"] for f in json.loads((d / "occupancy_gt.json").read_text())["frames"]}
    preds = Predictions(predictions)
    src = open_source(d / "annotations.json", SourceOptions(depth_dir=d / "depth", intrinsics_path=d / "camera.yaml"))
    labels = ["all"] + [b[0] for b in (voxel_bins or ())]
    tally = {s: {b: [0, 0, 0, 0] for b in labels} for s in settings}
    t_build = 0.0
    n_frames = 0
    for frame in src.frames():
        entry = preds.get(frame.key)
        if entry is None:
            raise SystemExit(f"{predictions}: no predictions for frame {frame.key!r}")
        apples, semantic = preds.masks(entry)
        g = {tuple(v["index"]): v["class"] for v in gt[frame.key]}
        g_bin = {tuple(v["index"]): _voxel_bin(float(np.linalg.norm(v["center_m"])), voxel_bins or ())
                 for v in gt[frame.key]}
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
            idx = (occ.keys - ot.TREE_MAX_VAL).astype(np.int64)
            mine = {tuple(k): ot.CLASS_NAMES[c] for k, c in zip(idx.tolist(), occ.class_ids.tolist())}
            centres = (idx + 0.5) * cfg.voxel_m
            m_bin = {tuple(k): _voxel_bin(float(r), voxel_bins or ())
                     for k, r in zip(idx.tolist(), np.linalg.norm(centres, axis=1).tolist())}
            tp = mine.keys() & g.keys()
            for label in labels:
                t = tally[(mp, band)][label]
                sel = (lambda _: True) if label == "all" else (lambda b, label=label: b == label)
                tp_l = [k for k in tp if sel(g_bin[k])]
                t[0] += len(tp_l)
                t[1] += sum(1 for k in mine if sel(m_bin[k]))
                t[2] += sum(1 for k in g if sel(g_bin[k]))
                t[3] += sum(mine[k] == g[k] for k in tp_l)
    return tally, n_frames, t_build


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
        max_range = 1.5 if hi <= 1.0 else 2.0
        settings = [(mp, 0.5) for mp in a.min_points] + [(a.min_points[0], None), (1, 0.5)]
        tallies, n_frames, t_build = score_set(d, predictions=d / "annotations.json", settings=settings,
                                               max_range=max_range)
        tally = {s: t["all"] for s, t in tallies.items()}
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
