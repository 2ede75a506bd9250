#!/usr/bin/env bash
# The recipe of the bundled default segmenter (harvestcli/data/dasnet_v2_lwnet.pt): DaSNet-v2 with LW-net, trained
# on synthetic frames (`harvest synth`: boxes, apple masks, branch PNGs) mixed with real orchard tiles (boxes
# only; each loss term only where its labels exist).
#
#   [MORE_EPOCHS=N] scripts/train_default_segmenter.sh [RUN_DIR] [EPOCHS] [all|data|train|eval|package]
#
# Data (made once, kept in RUN_DIR): synthetic 640x480 frames, medium occlusion: train seeds 1001 and 1004 (320
# frames each), val seed 1002 (40 frames; best epoch by box F1), test seed 1003 (200 frames; final figures only, never seen in
# training). Real tiles: the default detector's split (by photo, seed 0, 70/15/15) of
# ../shared/data/orchard-rgb/{applebbch81,applebbch76}-dev; N_TILES (200) of the training tiles join the
# training set; the validation photos give the real-tile figure.
# Backbone: LW-net taken from the default detector (DETECTOR, default the bundled lednet_lwnet.pt), frozen for the
# first 2/3 of the epochs (--freeze-epochs default with --pretrained), as the thesis freezes its pretrained one.
# CPU: 1 torch thread + 1 data worker, bf16 autocast (the shared 2-core machine).
# The bundled file: `MORE_EPOCHS=23 PICK=last scripts/train_default_segmenter.sh RUN 15` — 15 epochs (backbone
# frozen for 10), resumed to 23, the LAST epoch packaged (PICK=last): validation F1 at 0.5 alone picked epoch 15,
# whose branch IoU and best-threshold F1 trail the final epoch (val metrics.csv; figures in the sidecar).
# DST=PATH packages elsewhere.
# Mask decoder: the positive pixel's embedding plus the box's input pixels and a 16-channel stride-8 map
# (mask_box_channels 16, what `harvest train --model dasnet-v2` builds; nn/mask_head.py says why).
# Stages: data -> train -> eval (synth test at --conf 0.5 and at the validation-best conf, real-tile validation
# photos at 0.5) -> package (fp16 weights + sidecar with the eval figures). No warm start: the backbone comes from
# the detector, everything else is trained from scratch.
set -euo pipefail
RUN=${1:-runs/default-segmenter}
EPOCHS=${2:-15}
STAGE=${3:-all}
HERE=$(cd "$(dirname "$0")/.." && pwd)
DATA=${HARVEST_SHARED_DATA:-$(cd "$HERE/.." && pwd)/shared/data}/orchard-rgb
DETECTOR=${DETECTOR:-$HERE/harvestcli/data/lednet_lwnet.pt}
N_TILES=${N_TILES:-200}
SEED=0
HARVEST=${HARVEST:-harvest}
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
mkdir -p "$RUN/splits" "$RUN/synth"
S="$RUN/splits"

data() {
  for spec in "train 1001 320" "train-b 1004 320" "val 1002 40" "test 1003 200"; do
    set -- $spec
    if [ ! -f "$RUN/synth/$1/annotations.json" ]; then
      $HARVEST synth --out "$RUN/synth/$1" --frames "$3" --seed "$2" --occlusion medium --size 640x480 --workers 1 --no-progress
    fi
  done
  python3 - "$DATA" "$S" "$SEED" "$N_TILES" "$DETECTOR" <<'PY'
import json, sys
from dataclasses import replace
from pathlib import Path
import numpy as np
import torch
from harvestcli.core.io.formats.coco import load_coco, save_coco
from harvestcli.core.nn.checkpoint import load_checkpoint
from harvestcli.core.nn.data import resolve_image_path, split_by_photo
from harvestcli.core.records import Dataset
data, out, seed, n_tiles, detector = Path(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]), sys.argv[5]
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
# the detector's LW-net backbone as a plain state dict (what --pretrained takes)
ck = load_checkpoint(detector)
bb = {k[len("backbone."):]: v.float() for k, v in ck["model"].items() if k.startswith("backbone.")}
torch.save(bb, out / "backbone_lwnet.pt")
print(f"tiles-train.json: {len(images)} tiles, {len(anns)} boxes; backbone from {detector}: {len(bb)} tensors")
PY
}

train() {
  $HARVEST train "$RUN/synth/train/annotations.json" "$RUN/synth/train-b/annotations.json" "$S/tiles-train.json" --val "$RUN/synth/val/annotations.json" \
    --out "$RUN" --model dasnet-v2 --backbone lwnet --pretrained "$S/backbone_lwnet.pt" --epochs "$EPOCHS" \
    --batch 8 --imgsz 320 --val-imgsz 640 --lr 1e-3 --seed "$SEED" --workers 1 --threads 1 --device cpu --amp bf16
  if [ -n "${MORE_EPOCHS:-}" ]; then  # then continue to MORE_EPOCHS (same schedule: backbone frozen 2/3 of EPOCHS)
    $HARVEST train "$RUN/synth/train/annotations.json" --out "$RUN" --resume --epochs "$MORE_EPOCHS" --workers 1 --threads 1 --device cpu
  fi
}

package() {
  python3 - "$RUN" "${DST:-$HERE/harvestcli/data/dasnet_v2_lwnet.pt}" "$EPOCHS" "${MORE_EPOCHS:-}" "${PICK:-best}" <<'PY'
import json, sys
from pathlib import Path
from harvestcli.core.nn.release import package_weights
run, dst, epochs, more, pick = Path(sys.argv[1]), sys.argv[2], sys.argv[3], sys.argv[4], sys.argv[5]
import csv
metrics = json.loads((run / "metrics.json").read_text())
recipe = f"scripts/train_default_segmenter.sh RUN {epochs}" + (f", then MORE_EPOCHS={more} (--resume)" if more else "")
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
for d in sorted(run.glob("eval-test-conf*")):
    conf = d.name.removeprefix("eval-test-conf")
    test[f"conf_{conf}"] = {"segment": read(d / "segment" / "metrics.json"), "semantic": read(d / "semantic" / "metrics.json")}
if test:
    sidecar["test_synth_seed1003_200_frames"] = test
real = {name: read(run / f"eval-real-{name}" / "metrics.json") for name in ("applebbch81-dev", "applebbch76-dev")}
if any(real.values()):
    sidecar["real_val_photos_conf_0.5"] = real
info = package_weights(run / "weights" / f"{pick}.pt", dst, sidecar=sidecar)
print(json.dumps(info["file"]["bytes"]), "bytes")
PY
}

evaluate() {
  W=${WEIGHTS:-$RUN/weights/${PICK:-best}.pt}
  T="$RUN/synth/test"
  # the packaged epoch's validation-best threshold (metrics.json holds the best epoch's, metrics.csv every epoch's)
  BEST=$(python3 - "$RUN" "${PICK:-best}" <<'PY'
import csv, json, sys
from pathlib import Path
run, pick = Path(sys.argv[1]), sys.argv[2]
row = list(csv.DictReader(open(run / "metrics.csv")))[-1] if pick == "last" else json.loads((run / "metrics.json").read_text())
print(round(float(row["best_conf"]), 2))
PY
)
  for conf in 0.5 "$BEST"; do
    E="$RUN/eval-test-conf$conf"
    $HARVEST segment "$T/annotations.json" --weights "$W" --out "$E/seg" --conf "$conf" --imgsz 640 --no-progress --json | tail -1
    $HARVEST evaluate "$E/seg/predictions.json" --gt "$T/annotations.json" --task segment --conf "$conf" --out "$E/segment" --json | tail -1
    $HARVEST evaluate "$E/seg/predictions.json" --gt "$T/annotations.json" --task semantic --out "$E/semantic" --json | tail -1
  done
  for name in applebbch81-dev applebbch76-dev; do
    $HARVEST segment "$S/$name-val.json" --weights "$W" --out "$RUN/real-$name" --imgsz 640 --no-progress --json | tail -1
    $HARVEST evaluate "$RUN/real-$name/predictions.json" --gt "$S/$name-val.json" --task detect --out "$RUN/eval-real-$name" --json | tail -1
  done
}

case "$STAGE" in
  all) data; train; evaluate; package ;;
  data) data ;;
  train) train ;;
  package) package ;;
  eval) evaluate ;;
  *) echo "unknown stage $STAGE (all|data|train|eval|package)" >&2; exit 2 ;;
esac
