#!/usr/bin/env bash
# The recipe of the bundled default segmenter (harvestcli/data/dasnet_v2_lwnet.pt): DaSNet-v2 with LW-net, trained
# on synthetic frames (`harvest synth`: boxes, apple masks, branch PNGs) mixed with real orchard tiles (boxes
# only; each loss term only where its labels exist).
#
#   [MORE_EPOCHS=N] [FINETUNE=N] [THREADS=1] scripts/train_default_segmenter.sh [RUN_DIR] [EPOCHS] [all|data|train|finetune|calibrate|eval|package]
#
# Data (made once, kept in RUN_DIR): synthetic 640x480 frames, medium occlusion: train seeds 1001 and 1004 (320
# frames each), val seed 1002 (40 frames; best epoch by box F1, and the score calibration), test seed 1003 (200
# frames; final figures only, never seen in training). Real tiles: the default detector's split (by photo, seed 0,
# 70/15/15) of ../shared/data/orchard-rgb/{applebbch81,applebbch76}-dev; all its training tiles (N_TILES, default
# all) join the training set. Real-tile figures on its validation photos (never trained on by either network, but
# the detector this run starts from chose its epoch and fitted its score offset on them) and on its test photos
# (used by neither recipe for anything).
# Start: `--init` from the default detector (DETECTOR, default the bundled lednet_lwnet.pt): its LW-net backbone,
# FPN, ASPP and detection head and its anchors (DaSNet-v2's detection path has the same layers and shapes; its
# ASPP dilations are SPEC's 1, 2, 4 where the detector's are 1, 3, 6, so those kernels start from the detector's
# and adapt); the mask embedding, mask decoder and branch head start from scratch. Backbone frozen for the first 2/3 of the epochs
# (--freeze-epochs default), as the thesis freezes its pretrained one.
# CPU: THREADS torch threads (default 1) + 1 data worker, bf16 autocast (the shared 2-core machine).
# Calibration (as the detector's recipe): one objectness-logit offset that moves the packaged epoch's best
# threshold on the synthetic validation frames to 0.5, so `harvest segment`'s default --conf 0.5 is the validated
# operating point (score = objectness x class probability, the class probability ~1 for a one-class model: the
# ranking, AP and NMS change at most slightly).
# Fine-tuning (FINETUNE=N): N more epochs in RUN/finetune, `--init` from RUN's last epoch (every tensor), lr
# FT_LR (default 2e-4), backbone frozen for the first FT_FREEZE epochs (default N/2); calibrate, eval and package
# then work on RUN/finetune.
# The bundled file: `MORE_EPOCHS=34 FINETUNE=16 FT_FREEZE=4 THREADS=2 PICK=best scripts/train_default_segmenter.sh
# RUN 16` — 16 epochs (backbone frozen for 11), resumed to 34, fine-tuned 16 (backbone frozen 4), the fine-tune's
# BEST epoch by validation F1 packaged (epoch 15; figures in the sidecar; ~65 + 35 min on the 2-core machine).
# DST=PATH packages elsewhere. How it was run: the 34 epochs are the previous bundle's run, trained before the mask
# decoder read the network's own boxes (it decoded in the ground-truth boxes, mask_box_scale 1.0; commit c9578a0);
# the fine-tune then taught it the detected boxes scaled 1.15 (nn/seg_losses.py). Today's `train` stage trains that
# way from the first epoch, so a rerun of the whole recipe is the same method, not bit for bit the same weights
# (check out c9578a0 for the first 34 epochs). The fine-tune ran 8 epochs, then was resumed to 16 (resume is
# bit-exact and the schedule does not depend on the total, so that equals FINETUNE=16 FT_FREEZE=4).
# Mask decoder: the positive pixel's embedding plus the box's input pixels and a 16-channel stride-8 map
# (mask_box_channels 16, what `harvest train --model dasnet-v2` builds; nn/mask_head.py says why).
# Stages: data -> train -> finetune (with FINETUNE) -> calibrate -> eval (synth test at --conf 0.5, real-tile validation photos at 0.5)
# -> package (fp16 weights + sidecar with the eval figures).
set -euo pipefail
RUN=${1:-runs/default-segmenter}
EPOCHS=${2:-15}
STAGE=${3:-all}
PICK=${PICK:-best}
case "$PICK" in best|last) ;; *) echo "PICK must be best or last, got $PICK" >&2; exit 2 ;; esac
HERE=$(cd "$(dirname "$0")/.." && pwd)
DATA=${HARVEST_SHARED_DATA:-$(cd "$HERE/.." && pwd)/shared/data}/orchard-rgb
DETECTOR=${DETECTOR:-$HERE/harvestcli/data/lednet_lwnet.pt}
N_TILES=${N_TILES:-100000}  # per set at most N_TILES/2: all of them by default
SEED=0
HARVEST=${HARVEST:-harvest}
THREADS=${THREADS:-1}
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-$THREADS}
mkdir -p "$RUN/splits" "$RUN/synth"
S="$RUN/splits"
FINETUNE=${FINETUNE:-}
FINAL="$RUN"  # the run whose last/best epoch is calibrated, evaluated and packaged
[ -z "$FINETUNE" ] || FINAL="$RUN/finetune"
case "$STAGE" in calibrate|eval|package)  # stages run one call at a time must all read the same run
  if [ -z "$FINETUNE" ] && [ -f "$RUN/finetune/metrics.json" ]; then
    echo "$RUN/finetune holds a fine-tune: give FINETUNE=N (as for its finetune stage) to $STAGE it, or remove it" >&2; exit 2
  fi ;;
esac

data() {
  for spec in "train 1001 320" "train-b 1004 320" "val 1002 40" "test 1003 200"; do
    set -- $spec
    if [ ! -f "$RUN/synth/$1/annotations.json" ]; then
      $HARVEST synth --out "$RUN/synth/$1" --frames "$3" --seed "$2" --occlusion medium --size 640x480 --workers 1 --no-progress
    fi
  done
  python3 - "$DATA" "$S" "$SEED" "$N_TILES" <<'PY'
import json, sys
from dataclasses import replace
from pathlib import Path
import numpy as np
from harvestcli.core.io.formats.coco import load_coco, save_coco
from harvestcli.core.nn.data import resolve_image_path, split_by_photo
from harvestcli.core.records import Dataset
data, out, seed, n_tiles = Path(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
fractions = {"train": 0.70, "val": 0.15, "test": 0.15}  # = scripts/train_default_detector.sh
train_parts = []
for name in ("applebbch81-dev", "applebbch76-dev"):
    ds = load_coco(data / name / "annotations.json")
    for part, sub in split_by_photo(ds, fractions=fractions, seed=seed).items():
        sub.images = [replace(im, file_name=str(resolve_image_path(ds.root, im.file_name).resolve())) for im in sub.images]
        save_coco(out / f"{name}-{part}.json", sub)
        if part == "train":
            train_parts.append(sub)
# N_TILES real training tiles (boxes only), drawn evenly from both sets
rng = np.random.default_rng(seed)
images, anns = [], []
for sub in train_parts:
    pick = sorted(rng.choice(len(sub.images), size=min(n_tiles // len(train_parts), len(sub.images)), replace=False))
    by_img = sub.annotations_by_image()
    for i in pick:
        im = sub.images[i]
        new = len(images) + 1
        images.append(replace(im, id=new))
        anns += [replace(a, id=len(anns) + 1 + k, image_id=new) for k, a in enumerate(by_img.get(im.id, []))]
save_coco(out / "tiles-train.json", Dataset(images=images, annotations=anns, categories=list(train_parts[0].categories)))
print(f"tiles-train.json: {len(images)} tiles, {len(anns)} boxes")
PY
}

train() {
  $HARVEST train "$RUN/synth/train/annotations.json" "$RUN/synth/train-b/annotations.json" "$S/tiles-train.json" --val "$RUN/synth/val/annotations.json" \
    --out "$RUN" --model dasnet-v2 --backbone lwnet --init "$DETECTOR" --epochs "$EPOCHS" \
    --batch 8 --imgsz 320 --val-imgsz 640 --lr 1e-3 --seed "$SEED" --workers 1 --threads "$THREADS" --device cpu --amp bf16
  if [ -n "${MORE_EPOCHS:-}" ]; then  # then continue to MORE_EPOCHS (same schedule: backbone frozen 2/3 of EPOCHS)
    $HARVEST train "$RUN/synth/train/annotations.json" --out "$RUN" --resume --epochs "$MORE_EPOCHS" --workers 1 --threads "$THREADS" --device cpu
  fi
}

finetune() {
  local n=$FINETUNE
  [ -n "$n" ] || { echo "the finetune stage needs FINETUNE=N (epochs)" >&2; exit 2; }
  $HARVEST train "$RUN/synth/train/annotations.json" "$RUN/synth/train-b/annotations.json" "$S/tiles-train.json" --val "$RUN/synth/val/annotations.json" \
    --out "$FINAL" --model dasnet-v2 --backbone lwnet --init "$RUN/weights/last.pt" --epochs "$n" --freeze-epochs "${FT_FREEZE:-$((n / 2))}" \
    --batch 8 --imgsz 320 --val-imgsz 640 --lr "${FT_LR:-2e-4}" --seed "$SEED" --workers 1 --threads "$THREADS" --device cpu --amp bf16
}

package() {
  python3 - "$FINAL" "${DST:-$HERE/harvestcli/data/dasnet_v2_lwnet.pt}" "$EPOCHS" "${MORE_EPOCHS:-}" "$PICK" "$FINETUNE" "${FT_LR:-2e-4}" "${FT_FREEZE:-$(( ${FINETUNE:-0} / 2 ))}" <<'PY'
import json, sys
from pathlib import Path
from harvestcli.core.nn.release import package_weights
run, dst, epochs, more, pick, ft, ft_lr, ft_freeze = Path(sys.argv[1]), *sys.argv[2:9]
import csv
metrics = json.loads((run / "metrics.json").read_text())
recipe = f"scripts/train_default_segmenter.sh RUN {epochs}" + (f", then MORE_EPOCHS={more} (--resume)" if more else "")
if ft:
    recipe += f", then FINETUNE={ft} (--init the last epoch, lr {ft_lr}, backbone frozen {ft_freeze})"
if pick == "last":
    last = list(csv.DictReader(open(run / "metrics.csv")))[-1]
    metrics = {k: (float(v) if k != "epoch" else int(v)) for k, v in last.items() if v not in ("", None)}
    chosen = f"last epoch {metrics['epoch']} (PICK=last)"
else:
    chosen = f"best epoch {metrics.get('best_epoch')} by validation F1"
sidecar = {"model": "DaSNet-v2 (LW-net)", "recipe": f"{recipe}; {chosen}", "training_metrics": metrics}
def read(p):
    return json.loads(p.read_text()) if p.is_file() else None
test = {}
for name, key in (("eval-test-conf0.5", "conf_0.5"), ("eval-test-uncalibrated-conf0.5", "uncalibrated_conf_0.5")):
    d = run / name
    if d.is_dir():
        test[key] = {"segment": read(d / "segment" / "metrics.json"), "semantic": read(d / "semantic" / "metrics.json")}
if not test:
    sys.exit(f"{run} holds no eval-test-* figures: run the eval stage (with the same FINETUNE) first")
sidecar["test_synth_seed1003_200_frames"] = test
for part in ("val", "test"):
    real = {name: read(run / f"eval-real-{name}-{part}" / "metrics.json") for name in ("applebbch81-dev", "applebbch76-dev")}
    if any(real.values()):
        sidecar[f"real_{part}_photos_conf_0.5"] = real
cal = json.loads((run / "calibration.json").read_text())
if cal["pick"] != pick or cal["epoch"] != (metrics["epoch"] if pick == "last" else metrics.get("best_epoch")):
    sys.exit(f"calibration.json is of {cal['pick']} epoch {cal['epoch']}, not the {pick} epoch: run the calibrate stage again")
sidecar["score_calibration"] = cal
info = package_weights(run / "weights" / "calibrated.pt", dst, sidecar=sidecar)
print(json.dumps(info["file"]["bytes"]), "bytes")
PY
}

calibrate() {
  # the packaged epoch's best threshold on the synthetic validation frames (metrics.csv: every epoch's row,
  # metrics.json: the best epoch's) -> one objectness-logit offset moving it to 0.5 -> weights/calibrated.pt
  python3 - "$FINAL" "$PICK" <<'PY'
import csv, json, math, sys
import torch
from pathlib import Path
from harvestcli.core.nn.release import shift_objectness
run, pick = Path(sys.argv[1]), sys.argv[2]
src = run / "weights" / f"{pick}.pt"
epoch = int(torch.load(src, map_location="cpu", weights_only=True)["epoch"])
row = next(r for r in csv.DictReader(open(run / "metrics.csv")) if int(r["epoch"]) == epoch)
best = min(max(float(row["best_conf"]), 0.01), 0.99)
offset = -math.log(best / (1 - best))
shift_objectness(src, run / "weights" / "calibrated.pt", offset=offset)
(run / "calibration.json").write_text(json.dumps({"objectness_logit_offset": offset, "val_best_conf_before": best,
                                                  "pick": pick, "epoch": epoch,
                                                  "fitted_on": "synthetic validation frames (seed 1002)"}))
print(f"calibration: validation-best threshold {best} -> 0.5 (objectness logit offset {offset:+.3f})")
PY
}

eval_synth_test() {  # NAME WEIGHTS: harvest segment at --conf 0.5 on the synthetic test set, then its metrics
  local e="$FINAL/$1"
  $HARVEST segment "$RUN/synth/test/annotations.json" --weights "$2" --out "$e/seg" --conf 0.5 --imgsz 640 --no-progress --json | tail -1
  $HARVEST evaluate "$e/seg/predictions.json" --gt "$RUN/synth/test/annotations.json" --task segment --conf 0.5 --out "$e/segment" --json | tail -1
  $HARVEST evaluate "$e/seg/predictions.json" --gt "$RUN/synth/test/annotations.json" --task semantic --out "$e/semantic" --json | tail -1
}

evaluate() {
  local w="${WEIGHTS:-$FINAL/weights/calibrated.pt}"
  rm -rf "$FINAL"/eval-test-* "$FINAL"/eval-real-*  # no stale figures from an earlier recipe in the sidecar
  eval_synth_test eval-test-conf0.5 "$w"
  [ -n "${WEIGHTS:-}" ] || eval_synth_test eval-test-uncalibrated-conf0.5 "$FINAL/weights/$PICK.pt"
  for name in applebbch81-dev applebbch76-dev; do
    for part in val test; do
      $HARVEST segment "$S/$name-$part.json" --weights "$w" --out "$FINAL/real-$name-$part" --imgsz 640 --no-progress --json | tail -1
      $HARVEST evaluate "$FINAL/real-$name-$part/predictions.json" --gt "$S/$name-$part.json" --task detect --out "$FINAL/eval-real-$name-$part" --json | tail -1
    done
  done
}

case "$STAGE" in
  all) data; train; [ -z "$FINETUNE" ] || finetune; calibrate; evaluate; package ;;
  data) data ;;
  train) train ;;
  finetune) finetune ;;
  calibrate) calibrate ;;
  package) package ;;
  eval) evaluate ;;
  *) echo "unknown stage $STAGE (all|data|train|finetune|calibrate|eval|package)" >&2; exit 2 ;;
esac
