"""The default segmenter recipe's joint validation figure (scripts/train_default_segmenter.sh).

One objective serves both kinds of frame the bundled segmenter must handle: the mean of the per-image F1 (IoU 0.5,
core.metrics as `harvest evaluate`) of the synthetic calib frames and of the real tiles' validation photos (both
sets pooled), on a 0.01 threshold grid. The recipe's calibration moves its best threshold to 0.5, and its `ft2pick`
stage chooses the second fine-tune's epoch by its maximum over the grid, so that the epoch and the threshold are
chosen by the same figure (the training loop's best epoch is the box F1 at the uncalibrated 0.5, a threshold the
calibration then moves: session 9's best epoch by it ranked 7th of 8 by its own best-threshold F1).

    python3 scripts/segmenter_joint_f1.py pick STAGE_DIR SYNTH_CALIB_GT SPLITS_DIR
        STAGE_DIR/pick/epochNNN/{synth,NAME-val}/predictions.json (from `harvest segment --conf 0.2`) ->
        STAGE_DIR/epoch_choice.json and STAGE_DIR/weights/joint.pt (a copy of the chosen epochNNN.pt)
"""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import numpy as np

REAL_SETS = ("applebbch81-dev", "applebbch76-dev")
GRID = np.round(np.arange(0.2, 0.951, 0.01), 4)


def _matches(pred: Path, gt_path: Path):
    from harvestcli.core.io.formats.coco import load_coco
    from harvestcli.core.metrics.detection import match_images
    from harvestcli.core.metrics.evaluate import load_predictions

    gt = load_coco(gt_path)
    return match_images(gt, load_predictions(pred, gt=gt, gt_path=gt_path).dataset, iou_thr=0.5)


def joint_curves(pred_dir: Path, synth_gt: Path, splits: Path) -> dict[str, np.ndarray]:
    """Per-image F1 on GRID of pred_dir/synth (the calib frames) and of pred_dir/NAME-val (the photos, pooled),
    and their mean."""
    from harvestcli.core.metrics.detection import conf_curves

    synth = conf_curves(_matches(pred_dir / "synth" / "predictions.json", synth_gt), grid=GRID).f1
    real = conf_curves([m for name in REAL_SETS
                        for m in _matches(pred_dir / f"{name}-val" / "predictions.json", splits / f"{name}-val.json")],
                       grid=GRID).f1
    return {"synth": synth, "real": real, "joint": (synth + real) / 2}


def at(curve: np.ndarray, thr: float) -> float:
    return round(float(curve[int(np.argmin(abs(GRID - thr)))]), 4)


def pick(stage: Path, synth_gt: Path, splits: Path) -> dict:
    rows = []
    for d in sorted((stage / "pick").glob("epoch[0-9][0-9][0-9]")):
        c = joint_curves(d, synth_gt, splits)
        j = int(np.nanargmax(c["joint"]))  # ties to the lower threshold
        thr = float(GRID[j])
        rows.append({"epoch": int(d.name[5:]), "joint_best": at(c["joint"], thr), "conf": thr,
                     "synth": at(c["synth"], thr), "real": at(c["real"], thr),
                     "synth_best": round(float(np.nanmax(c["synth"])), 4),
                     "real_best": round(float(np.nanmax(c["real"])), 4)})
    if not rows:
        sys.exit(f"{stage}/pick holds no epochNNN predictions: run the ft2pick stage")
    best = max(rows, key=lambda r: (r["joint_best"], -r["epoch"]))  # ties to the earlier epoch
    src = stage / "weights" / f"epoch{best['epoch']:03d}.pt"
    tmp = stage / "weights" / "joint.pt.tmp"
    shutil.copyfile(src, tmp)
    tmp.replace(stage / "weights" / "joint.pt")
    choice = {"epoch": best["epoch"], "weights": str(src), "by": "max over the threshold grid of the mean per-image "
              "F1 of the synthetic calib frames and the real validation photos (scripts/segmenter_joint_f1.py)",
              "epochs": rows}
    tmp = stage / "epoch_choice.json.tmp"
    tmp.write_text(json.dumps(choice, indent=1))
    tmp.replace(stage / "epoch_choice.json")
    return choice


if __name__ == "__main__":
    if len(sys.argv) != 5 or sys.argv[1] != "pick":
        sys.exit(__doc__)
    out = pick(Path(sys.argv[2]), Path(sys.argv[3]), Path(sys.argv[4]))
    for r in out["epochs"]:
        print(json.dumps(r))
    print(f"chosen: epoch {out['epoch']} -> {Path(sys.argv[2]) / 'weights' / 'joint.pt'}")
