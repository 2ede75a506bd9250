#!/usr/bin/env bash
# The recipe of the bundled default detector (harvestcli/data/lednet_lwnet.pt): LedNet(LW-net) trained on the
# real orchard tiles of ../shared/data/orchard-rgb/{applebbch81,applebbch76}-dev.
#
# Split BY PHOTO (the `photo` field of each tile; tiles overlap by 30%, so tiles of one photo never straddle
# parts), separately per set, seed 0: 70% of the photos train, 15% validate (best epoch by validation F1),
# 15% are the held-out test split, used only for the final figures.
#
#   scripts/train_default_detector.sh [RUN_DIR] [EPOCHS]
#
# Validation size 384: the 640 px tiles letterboxed to 384 (fruit at 0.6x) gave the best validation F1 of
# 320/384/448/512 (epoch 13: 0.738/0.760/0.730/0.677); detection reads it from the checkpoint (val_imgsz).
# The shipped run was launched as 22 epochs validating at 640 (epochs 1-4), then resumed with
# `--resume --val-imgsz 320` (epochs 5-15) and `--resume --epochs 34 --val-imgsz 384` (16-34). Validation
# never changes the weights' trajectory (resume is bit-exact in the tests and the schedule depends only on the
# epoch), so the weights should equal this script's; only which epoch is picked as best can differ.
# CPU: 1 torch thread + 1 data worker (on the shared 2-core machine 1 thread beat 2 by 2-5x); ~2.5 min per epoch there.
set -euo pipefail
RUN=${1:-runs/default-detector}
EPOCHS=${2:-34}
DATA=${HARVEST_SHARED_DATA:-$(cd "$(dirname "$0")/../.." && pwd)/shared/data}/orchard-rgb
SEED=0
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-2}
mkdir -p "$RUN/splits"

# 1. splits (COCO files with absolute image paths) + the photo lists
python3 - "$DATA" "$RUN/splits" "$SEED" <<'PY'
import json, sys
from dataclasses import replace
from pathlib import Path
from harvestcli.core.io.formats.coco import load_coco, save_coco
from harvestcli.core.nn.data.detection import image_group, resolve_image_path, split_by_photo
data, out, seed = Path(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3])
record = {"seed": seed, "fractions": {"train": 0.70, "val": 0.15, "test": 0.15}, "sets": {}}
for name in ("applebbch81-dev", "applebbch76-dev"):
    ds = load_coco(data / name / "annotations.json")
    parts = split_by_photo(ds, fractions=record["fractions"], seed=seed)
    record["sets"][name] = {}
    for part, sub in parts.items():
        sub.images = [replace(im, file_name=str(resolve_image_path(ds.root, im.file_name).resolve())) for im in sub.images]
        save_coco(out / f"{name}-{part}.json", sub)
        record["sets"][name][part] = {
            "photos": sorted({image_group(dict(im.extra), im.file_name) for im in sub.images}),
            "tiles": len(sub.images), "boxes": len(sub.annotations)}
(out / "split.json").write_text(json.dumps(record, indent=1))
print({n: {p: (len(v["photos"]), v["tiles"]) for p, v in s.items()} for n, s in record["sets"].items()})
PY

# 2. train
S="$RUN/splits"
${HARVEST:-harvest} train "$S/applebbch81-dev-train.json" "$S/applebbch76-dev-train.json" \
  --val "$S/applebbch81-dev-val.json" --val "$S/applebbch76-dev-val.json" \
  --out "$RUN" --model lednet --backbone lwnet --epochs "$EPOCHS" --batch 8 --imgsz 320 --val-imgsz 384 \
  --lr 1e-3 --seed "$SEED" --workers 1 --threads 1 --device cpu --amp bf16 --init none

# 3. score calibration on the validation photos (one objectness-logit offset moving the validation-best
#    threshold to 0.5; a monotonic map: ranking and AP unchanged), figures on the held-out test photos (never
#    trained on, never used for selection or calibration) and on a synthetic set; ship as float16 + sidecar
[ -f "$RUN/synth-test/annotations.json" ] || ${HARVEST:-harvest} synth --out "$RUN/synth-test" --frames 30 --seed 7 --no-progress
python3 - "$RUN" "$(cd "$(dirname "$0")/.." && pwd)/harvestcli/data/lednet_lwnet.pt" <<'PY'
import csv, json, math, sys, torch
from pathlib import Path
from harvestcli.core.nn.release import evaluate_weights, package_weights, shift_objectness
torch.set_num_threads(1)
run, dst = Path(sys.argv[1]), Path(sys.argv[2])
best, cal, s = run / "weights" / "best.pt", run / "weights" / "best_calibrated.pt", run / "splits"
val = [s / "applebbch81-dev-val.json", s / "applebbch76-dev-val.json"]
ev = lambda w, *d: evaluate_weights(w, [str(x) for x in d], imgsz=384, amp="bf16")
raw_val = ev(best, *val)
offset = -math.log(raw_val["best_conf"] / (1 - raw_val["best_conf"]))
shift_objectness(best, cal, offset=offset)
figures = {"val_both_uncalibrated": raw_val, "val_both": ev(cal, *val),
           "val_applebbch81": ev(cal, val[0]), "val_applebbch76": ev(cal, val[1])}
for name in ("applebbch81", "applebbch76"):
    t = s / f"{name}-dev-test.json"
    figures[f"test_{name}"] = ev(cal, t)
    figures[f"test_{name}_uncalibrated"] = ev(best, t)
figures["test_both"] = ev(cal, s / "applebbch81-dev-test.json", s / "applebbch76-dev-test.json")
figures["synthetic_seed7_30frames"] = ev(cal, run / "synth-test")
sidecar = {
    "recipe": "scripts/train_default_detector.sh (seed 0)",
    "args": (run / "args.yaml").read_text(),
    "split": json.loads((s / "split.json").read_text()),
    "training": list(csv.DictReader((run / "metrics.csv").open())),
    "best_epoch": json.loads((run / "metrics.json").read_text())["best_epoch"],
    "score_calibration": {"objectness_logit_offset": offset, "fitted_on": "validation photos (both sets)",
                          "val_best_conf_before": raw_val["best_conf"]},
    "figures": figures,
    "notes": "F1 = thesis per-image F1 at IoU 0.5, score 0.5 (harvestcli.core.metrics); tiles letterboxed to "
             "384 (the validation size, read by detect from the checkpoint); *_uncalibrated: before the offset",
}
info = package_weights(cal, dst, sidecar=sidecar)
print(json.dumps({k: {m: v.get(m) for m in ("f1", "precision", "recall", "ap50", "best_f1", "best_conf")}
                  for k, v in figures.items()}, indent=1))
print(info["file"]["name"], info["file"]["bytes"])
PY
