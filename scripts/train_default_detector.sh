#!/usr/bin/env bash
# The recipe of the bundled default detector (harvestcli/data/lednet_lwnet.pt): LedNet(LW-net) trained on the
# real orchard tiles of ../shared/data/orchard-rgb/{applebbch81,applebbch76}-dev.
#
#   [SEED=0] [EMA=0] [FINAL=0] [AMP=bf16] scripts/train_default_detector.sh [RUN_DIR] [EPOCHS]
#       [all|split|holdout|final|package]
#
# The defaults are the shipped bundle's recipe (seed 0, bf16, no moving average, the train-only run's best epoch).
# Measured beside it (issue #25): SEED=1/2 EMA=0.999 FINAL=1 AMP= (fp32): the moving average, then a final run on
# the training and validation photos.
#
# Split BY PHOTO (the `photo` field of each tile; tiles overlap by 30%, so tiles of one photo never straddle
# parts), separately per set, split seed 0: 70% of the photos train, 15% validate, 15% are the held-out test
# split, used only for the final figures (the same split as every bundle so far and the segmenter's recipe).
#
# 1. holdout: EPOCHS (34) epochs on the training photos, validated on the validation photos each epoch (with
#    EMA > 0 a moving average of the weights, --ema: what is validated and saved). Its best epoch E (validation
#    F1 at 0.5) and its score calibration (one objectness-logit offset that moves the validation-best threshold to 0.5;
#    monotonic, ranking and AP unchanged) are what the final run takes.
# 2. final: E epochs on the training AND validation photos (--val-fraction 0: no validation), same seed and
#    settings; its last epoch (with EMA its average: no validation picks an epoch here, and the average's
#    late epochs differ 5-7x less than the raw weights' on the validation photos), shifted by the holdout's offset,
#    is the bundle. Nothing of the test photos is used by either run. FINAL=0 leaves this run out and ships the
#    holdout's best epoch, calibrated.
# 3. package: figures of the final weights (and of the holdout's, for comparison) on the test photos of both
#    sets and on a synthetic set; float16 + sidecar.
#
# Validation size 384: the 640 px tiles letterboxed to 384 (fruit at 0.6x) gave the best validation F1 of
# 320/384/448/512 (epoch 13 of the first bundle's run: 0.738/0.760/0.730/0.677); detection reads it from the
# checkpoint (val_imgsz).
# CPU: 1 torch thread + 1 data worker per run (on the shared 2-core machine 1 thread beat 2 by 2-5x); about
# 100 s per epoch with two runs side by side there. AMP=bf16 autocasts (faster only on CPUs with bf16; the first
# bundle was trained so; 5x slower on the AVX2 developer machine).
# The shipped run was launched as 22 epochs validating at 640 (epochs 1-4), then resumed with
# `--resume --val-imgsz 320` (epochs 5-15) and `--resume --epochs 34 --val-imgsz 384` (16-34); best epoch 28.
# Validation never changes the weights' trajectory (resume is bit-exact in the tests and the schedule depends
# only on the epoch), so the weights should equal this script's; only which epoch is picked as best can differ.
set -euo pipefail
RUN=${1:-runs/default-detector}
EPOCHS=${2:-34}
STAGE=${3:-all}
DATA=${HARVEST_SHARED_DATA:-$(cd "$(dirname "$0")/../.." && pwd)/shared/data}/orchard-rgb
SEED=${SEED:-0}
EMA=${EMA:-0}
AMP_OPT=()
AMP=${AMP-bf16}  # AMP= (empty): fp32
[ -n "$AMP" ] && AMP_OPT=(--amp "$AMP")
H=${HARVEST:-harvest}
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
S="$RUN/splits"
# TRAIN_EXTRA: more `harvest train` options for both runs (e.g. --keep-epochs, to compare epochs afterwards)
read -r -a EXTRA <<< "${TRAIN_EXTRA:-}"
COMMON=(--model lednet --backbone lwnet --batch 8 --imgsz 320 --val-imgsz 384 --lr 1e-3 --seed "$SEED"
        --workers 1 --threads 1 --device cpu --init none --ema "$EMA" "${AMP_OPT[@]}" --no-progress "${EXTRA[@]}")
want() { [ "$STAGE" = all ] || [ "$STAGE" = "$1" ]; }

# 1. splits (COCO files with absolute image paths) + the photo lists
if want split && [ ! -f "$S/split.json" ]; then
mkdir -p "$S"
python3 - "$DATA" "$S" 0 <<'PY'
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
fi

# 2. the held-out run: epoch count and calibration (resumes where it stopped)
if want holdout; then
  RESUME=(); [ -f "$RUN/holdout/weights/last.pt" ] && RESUME=(--resume)
  "$H" train "$S/applebbch81-dev-train.json" "$S/applebbch76-dev-train.json" \
    --val "$S/applebbch81-dev-val.json" --val "$S/applebbch76-dev-val.json" \
    --out "$RUN/holdout" --epochs "$EPOCHS" "${COMMON[@]}" "${RESUME[@]}"
fi

# 3. the final run: train + validation photos for the holdout's best epoch count
if want final && [ "${FINAL:-0}" != 0 ]; then
  E=$(python3 -c "import json,sys; print(json.load(open(sys.argv[1]))['best_epoch'])" "$RUN/holdout/metrics.json")
  RESUME=(); [ -f "$RUN/final/weights/last.pt" ] && RESUME=(--resume)
  "$H" train "$S/applebbch81-dev-train.json" "$S/applebbch76-dev-train.json" \
    "$S/applebbch81-dev-val.json" "$S/applebbch76-dev-val.json" --val-fraction 0 \
    --out "$RUN/final" --epochs "$E" "${COMMON[@]}" "${RESUME[@]}"
fi

# 4. calibration (the holdout's), figures on the test photos (never trained on, never used for selection or
#    calibration) and on a synthetic set; ship as float16 + sidecar
if want package; then
[ -f "$RUN/synth-test/annotations.json" ] || "$H" synth --out "$RUN/synth-test" --frames 30 --seed 7 --no-progress
python3 - "$RUN" "$(cd "$(dirname "$0")/.." && pwd)/harvestcli/data/lednet_lwnet.pt" "$SEED" "${FINAL:-0}" <<'PY'
import csv, json, math, sys, torch
from pathlib import Path
from harvestcli.core.nn.release import evaluate_weights, package_weights, shift_objectness
torch.set_num_threads(1)
run, dst, seed, use_final = Path(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3]), sys.argv[4] != "0"
s, hold, final = run / "splits", run / "holdout", run / "final"
val = [s / "applebbch81-dev-val.json", s / "applebbch76-dev-val.json"]
tests = {n: s / f"{n}-dev-test.json" for n in ("applebbch81", "applebbch76")}
ev = lambda w, *d: evaluate_weights(w, [str(x) for x in d], imgsz=384)
raw_val = ev(hold / "weights" / "best.pt", *val)
offset = -math.log(raw_val["best_conf"] / (1 - raw_val["best_conf"]))
shift_objectness(hold / "weights" / "best.pt", hold / "weights" / "best_calibrated.pt", offset=offset)
cal_hold = hold / "weights" / "best_calibrated.pt"
if use_final:
    shipped, cal_final = final / "weights" / "last.pt", final / "weights" / "last_calibrated.pt"
    shift_objectness(shipped, cal_final, offset=offset)
else:
    shipped, cal_final = hold / "weights" / "best.pt", cal_hold
figures = {"holdout_val_both_uncalibrated": raw_val, "holdout_val_both": ev(cal_hold, *val)}
for name, t in tests.items():
    figures[f"test_{name}"] = ev(cal_final, t)
    figures[f"test_{name}_uncalibrated"] = ev(shipped, t)
    if use_final:
        figures[f"holdout_test_{name}"] = ev(cal_hold, t)
figures["test_both"] = ev(cal_final, *tests.values())
figures["synthetic_seed7_30frames"] = ev(cal_final, run / "synth-test")
hold_metrics = json.loads((hold / "metrics.json").read_text())
sidecar = {
    "recipe": f"scripts/train_default_detector.sh (SEED={seed}, FINAL={int(use_final)}): holdout run (train "
              "photos, best epoch and calibration on the validation photos)" + (", final run (train + validation "
              "photos, that many epochs; shipped)" if use_final else "; its best epoch shipped"),
    "args": ((final if use_final else hold) / "args.yaml").read_text(),
    "holdout_args": (hold / "args.yaml").read_text(),
    "split": json.loads((s / "split.json").read_text()),
    "training": list(csv.DictReader((hold / "metrics.csv").open())),
    "final_training": list(csv.DictReader((final / "metrics.csv").open())) if use_final else None,
    "best_epoch": hold_metrics["best_epoch"],
    "score_calibration": {"objectness_logit_offset": offset, "fitted_on": "validation photos (both sets), "
                          "holdout run's best epoch", "val_best_conf_before": raw_val["best_conf"]},
    "figures": figures,
    "notes": "F1 = thesis per-image F1 at IoU 0.5, score 0.5 (harvestcli.core.metrics); tiles letterboxed to "
             "384 (the validation size, read by detect from the checkpoint); *_uncalibrated: before the offset; "
             "holdout_*: the run that held the validation photos out (its best epoch); the rest: the shipped "
             "weights (the moving average of the weights: the final run's last epoch, or with FINAL=0 the "
             "holdout's best)",
}
info = package_weights(cal_final, dst, sidecar=sidecar)
print(json.dumps({k: {m: v.get(m) for m in ("f1", "precision", "recall", "ap50", "best_f1", "best_conf")}
                  for k, v in figures.items()}, indent=1))
print(info["file"]["name"], info["file"]["bytes"])
PY
fi
