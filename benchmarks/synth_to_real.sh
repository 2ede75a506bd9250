#!/usr/bin/env bash
# Does a detector trained on `harvest synth` frames ONLY find apples in real orchard photos better than chance?
#
#   benchmarks/synth_to_real.sh [RUN_DIR] [EPOCHS]        (defaults: /tmp/s2r, 8)
#   LOOK=bright benchmarks/synth_to_real.sh /tmp/s2rb 8   (the experimental `harvest synth --look bright`)
#
# 1. synthetic data: 2 x 320 frames 640x480 (seeds 1001, 1004) to train, 40 (seed 1002) to validate (best epoch)
# 2. LedNet(LW-net) trained on them: imgsz 320, batch 8, Adam 1e-3 (x0.9 per epoch), bf16, 1 torch thread
#    (on the shared 2-core machine: ~65 s per epoch when it is quiet, 3-4 min when loaded)
# 3. scored on the held-out TEST photos of the real tiles (the split of scripts/train_default_detector.sh, by
#    photo, seed 0; never seen by this detector, whose training saw no real image at all): `harvest detect`
#    at --conf 0.01 (so the best threshold can be read off), `harvest evaluate` at --conf 0.5
# 4. chance, scored the same way:
#    - untrained: the same network, random initialisation (torch seed 0), same commands but detect at --conf 0
#      (its objectness scores all lie below 0.01, the head's prior): its 300 top-scoring boxes per image
#    - random boxes: per image as many boxes as the training tiles hold on average, centres uniform over the
#      image, sizes drawn from the training tiles' GT boxes (w, h jointly), uniform random scores (seed 0)
#    and, as the ceiling, the bundled detector trained on the real training photos (harvestcli/data/lednet_lwnet.pt).
# Prints one table: F1 at 0.5 (per-image mean, the thesis's F1), best F1 over thresholds, AP50, for every model.
#
# Measured (shared 2-core machine, load ~9; training stopped at the 25-minute budget: default look 8 epochs,
# bright look 7 epochs; best epoch by synthetic-validation F1 = 7 in both), test photos 123 tiles / 1094 apples
# (applebbch81) and 54 / 539 (applebbch76):
#
#   model                      applebbch81: F1@0.5 best-F1  AP50    applebbch76: F1@0.5 best-F1  AP50
#   synth, --look default                   0.042   0.089  0.022                 0.038   0.069  0.042
#   synth, --look bright                    0.290   0.303  0.230                 0.176   0.194  0.167
#   untrained (top 300 boxes)               0.000   0.024  0.006                 0.000   0.017  0.004
#   random boxes                            0.002   0.009  0.000                 0.006   0.010  0.000
#   bundled, trained on real tiles          0.867   0.868  0.890                 0.724   0.728  0.768
#
# Steps whose output exists are skipped (delete RUN/eval/MODEL-SET to redo one).
# Splits: SPLITS=/tmp/seg/run/splits (made by scripts/train_default_detector.sh step 1, or below if missing).
set -euo pipefail
RUN=${1:-/tmp/s2r}
EPOCHS=${2:-8}
H=${HARVEST:-harvest}
SPLITS=${SPLITS:-/tmp/seg/run/splits}
SYN=${SYN:-$RUN/synth}
LOOK=${LOOK:-default}
export OMP_NUM_THREADS=1 OMP_WAIT_POLICY=PASSIVE
mkdir -p "$RUN"

if [ ! -f "$SPLITS/applebbch81-dev-test.json" ]; then  # the default detector's split, by photo (step 1 only)
  DATA=${HARVEST_SHARED_DATA:-$(cd "$(dirname "$0")/../.." && pwd)/shared/data}/orchard-rgb
  mkdir -p "$SPLITS"
  python3 - "$DATA" "$SPLITS" <<'PY'
import sys
from dataclasses import replace
from pathlib import Path
from harvestcli.core.io.formats.coco import load_coco, save_coco
from harvestcli.core.nn.data.detection import resolve_image_path, split_by_photo
data, out = Path(sys.argv[1]), Path(sys.argv[2])
for name in ("applebbch81-dev", "applebbch76-dev"):
    ds = load_coco(data / name / "annotations.json")
    for part, sub in split_by_photo(ds, fractions={"train": 0.70, "val": 0.15, "test": 0.15}, seed=0).items():
        sub.images = [replace(im, file_name=str(resolve_image_path(ds.root, im.file_name).resolve())) for im in sub.images]
        save_coco(out / f"{name}-{part}.json", sub)
PY
fi

# 1. synthetic frames
for spec in train:1001:320 train-b:1004:320 val:1002:40; do
  IFS=: read -r name seed n <<<"$spec"
  [ -f "$SYN/$name/annotations.json" ] || $H synth --out "$SYN/$name" --frames "$n" --seed "$seed" --look "$LOOK" --no-progress
done

# 2. train on synthetic frames only
if [ ! -f "$RUN/run/weights/best.pt" ]; then
  $H train "$SYN/train/annotations.json" "$SYN/train-b/annotations.json" --val "$SYN/val/annotations.json" \
    --out "$RUN/run" --model lednet --backbone lwnet --epochs "$EPOCHS" --batch 8 --imgsz 320 --val-imgsz 320 \
    --lr 1e-3 --seed 0 --workers 1 --threads 1 --device cpu --amp bf16 --no-progress
fi

# 3./4. the models to score: trained on synth, untrained (random init), the bundled real-trained detector
python3 - "$RUN/run/weights/best.pt" "$RUN/untrained.pt" <<'PY'
import sys, torch
from harvestcli.core.nn.checkpoint import load_checkpoint, save_checkpoint
from harvestcli.core.nn.modeling.model import build_model
ck = load_checkpoint(sys.argv[1])
torch.manual_seed(0)
model = build_model(ck["model_config"])
save_checkpoint(sys.argv[2], model_config=ck["model_config"], model_state=model.state_dict())
PY
BUNDLED=$(python3 -c "import pathlib, harvestcli; print(pathlib.Path(harvestcli.__file__).parent / 'data' / 'lednet_lwnet.pt')")
declare -A WEIGHTS=([synth]="$RUN/run/weights/best.pt" [untrained]="$RUN/untrained.pt" [real]="$BUNDLED")
for set in applebbch81 applebbch76; do
  GT="$SPLITS/$set-dev-test.json"
  for m in synth untrained real; do
    out="$RUN/eval/$m-$set"
    conf=0.01; [ "$m" = untrained ] && conf=0  # its scores all lie below 0.01: keep its top 300 boxes per image
    [ -f "$out/detect/predictions.json" ] || \
      $H detect "$GT" --weights "${WEIGHTS[$m]}" --out "$out/detect" --conf "$conf" --imgsz 320 --no-progress >/dev/null
    $H evaluate "$out/detect/predictions.json" --gt "$GT" --out "$out" --conf 0.5 >/dev/null
  done
  # random boxes: the training tiles' box count and sizes, uniform positions and scores
  out="$RUN/eval/random-$set"
  mkdir -p "$out"
  python3 - "$SPLITS/$set-dev-train.json" "$GT" "$out/predictions.json" <<'PY'
import json, sys
import numpy as np
train, gt = (json.load(open(p)) for p in sys.argv[1:3])
dst = sys.argv[3]
rng = np.random.default_rng(0)
wh = np.array([a["bbox"][2:] for a in train["annotations"]], dtype=float)
per_image = len(train["annotations"]) / len(train["images"])
res = []
for im in gt["images"]:
    n = rng.poisson(per_image)
    pick = wh[rng.integers(0, len(wh), n)]
    x = rng.uniform(0, 1, n) * (im["width"] - pick[:, 0])
    y = rng.uniform(0, 1, n) * (im["height"] - pick[:, 1])
    res += [{"image_id": im["id"], "category_id": 1, "bbox": [float(x[i]), float(y[i]), *map(float, pick[i])],
             "score": float(s)} for i, s in enumerate(rng.uniform(0, 1, n))]
json.dump(res, open(dst, "w"))
PY
  $H evaluate "$out/predictions.json" --gt "$GT" --out "$out" --conf 0.5 >/dev/null
done

python3 - "$RUN/eval" <<'PY'
import json, sys
from pathlib import Path
root = Path(sys.argv[1])
print(f"{'model':<11}{'test set':<13}{'F1@0.5':>8}{'P@0.5':>7}{'R@0.5':>7}{'best F1':>9}{'@conf':>7}{'AP50':>7}")
for set_ in ("applebbch81", "applebbch76"):
    for m in ("synth", "untrained", "random", "real"):
        k = json.loads((root / f"{m}-{set_}" / "metrics.json").read_text())
        v = {x: ("-" if k.get(x) is None else f"{k[x]:.{2 if x == 'best_conf' else 3}f}")
             for x in ("f1", "precision", "recall", "best_f1", "best_conf", "ap50")}
        print(f"{m:<11}{set_:<13}{v['f1']:>8}{v['precision']:>7}{v['recall']:>7}{v['best_f1']:>9}{v['best_conf']:>7}"
              f"{v['ap50']:>7}")
PY
