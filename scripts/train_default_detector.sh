#!/usr/bin/env bash
# The recipe of the bundled default detector (harvestcli/data/lednet_lwnet.pt): LedNet(LW-net) on the real orchard
# tiles of ../shared/data/orchard-rgb/{applebbch81,applebbch76}-dev.
#
#   [START=segmenter|scratch] [SEED=1] scripts/train_default_detector.sh [RUN_DIR] [EPOCHS]
#       [all|split|finetune|holdout|final|package]
#
# START=segmenter (the default; the shipped bundle since issue #25): the bundled segmenter's detection path
# (harvestcli/data/dasnet_v2_lwnet.pt, DaSNet-v2: its LW-net backbone, FPN, ASPP and detection head have the
# LedNet's names and shapes, 415 of 415 tensors) is the start, fine-tuned as a LedNet (ASPP dilations SPEC's 1, 3, 6,
# where DaSNet-v2's are 1, 2, 4) on the training photos' tiles. That segmenter was trained from an earlier bundled
# detector on synthetic frames mixed with the same training tiles (scripts/train_default_segmenter.sh, same split);
# the synthetic frames are what the detector gains: scored as a LedNet at 384 px without any fine-tune, the
# segmenter's weights already gave test-photo F1 0.862 / 0.743 (81 / 76) against the from-scratch bundle's
# 0.871 / 0.694. The sidecar records the sha256 of the file started from.
#   finetune: EPOCHS (12) epochs, lr 2e-4 (x0.9 per epoch), --min-visible 0.1 (the tiles' labels box the apples
#   cut by the tile edge down to about a tenth; the segmenter's last real-tile fine-tune used the same), every
#   epoch kept; the epoch with the highest validation F1 at its best threshold (best_f1: the calibrated
#   objective, since the calibration moves that threshold to 0.5) is shipped.
# START=scratch (the bundles before #25): from random weights, EPOCHS (34) epochs, lr 1e-3; stages holdout (the
#   training photos, validated: best epoch by F1 at 0.5 and the calibration) and, with FINAL=1, final (training +
#   validation photos for the holdout's best epoch count, its last epoch shipped); EMA=DECAY: --ema; AMP=bf16
#   autocast (the first bundles; 5x slower on the AVX2 developer machine: AMP= is fp32). The last from-scratch
#   bundle: `START=scratch SEED=0 AMP=bf16` (34 epochs, best epoch 28).
#
# Split BY PHOTO (the `photo` field of each tile; tiles overlap by 30%, so tiles of one photo never straddle
# parts), separately per set, split seed 0: 70% of the photos train, 15% validate, 15% are the held-out test
# split, used only for the final figures (the same split as every bundle so far and the segmenter's recipe).
#
# package: one objectness-logit offset that moves the validation-best threshold to 0.5 (monotonic: ranking and AP
# unchanged), fitted on the validation photos; figures of the shipped weights on the test photos of both sets
# (never trained on, never used for any choice) and on a synthetic set; float16 + sidecar. DST=PATH packages
# elsewhere than harvestcli/data/lednet_lwnet.pt.
#
# Validation size 384: the 640 px tiles letterboxed to 384 (fruit at 0.6x) gave the best validation F1 of
# 320/384/448/512 (epoch 13 of the first bundle's run: 0.738/0.760/0.730/0.677); detection reads it from the
# checkpoint (val_imgsz).
# CPU: 1 torch thread + 1 data worker per run (on the shared 2-core machine 1 thread beat 2 by 2-5x); about
# 100 s per epoch with two runs side by side there (a 12-epoch fine-tune: about 25 min).
set -euo pipefail
RUN=${1:-runs/default-detector}
START=${START:-segmenter}
case "$START" in segmenter) EPOCHS=${2:-12} ;; scratch) EPOCHS=${2:-34} ;;
  *) echo "START must be segmenter or scratch, not $START" >&2; exit 2 ;; esac
STAGE=${3:-all}
ROOT=$(cd "$(dirname "$0")/.." && pwd)
SEGMENTER=${SEGMENTER:-$ROOT/harvestcli/data/dasnet_v2_lwnet.pt}
DST=${DST:-$ROOT/harvestcli/data/lednet_lwnet.pt}
DATA=${HARVEST_SHARED_DATA:-$(cd "$(dirname "$0")/../.." && pwd)/shared/data}/orchard-rgb
SEED=${SEED:-$([ "$START" = segmenter ] && echo 1 || echo 0)}
EMA=${EMA:-0}
AMP_OPT=()
[ "$START" = scratch ] && AMP=${AMP-bf16}  # AMP= (empty): fp32, the fine-tune's
AMP=${AMP:-}
[ -n "$AMP" ] && AMP_OPT=(--amp "$AMP")
H=${HARVEST:-harvest}
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
S="$RUN/splits"
# TRAIN_EXTRA: more `harvest train` options for both runs (e.g. --keep-epochs, to compare epochs afterwards)
read -r -a EXTRA <<< "${TRAIN_EXTRA:-}"
BASE=(--model lednet --backbone lwnet --batch 8 --imgsz 320 --val-imgsz 384 --seed "$SEED"
      --workers 1 --threads 1 --device cpu --ema "$EMA" "${AMP_OPT[@]}" --no-progress "${EXTRA[@]}")
COMMON=("${BASE[@]}" --lr 1e-3 --init none)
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

# 2a. START=segmenter: the fine-tune from the bundled segmenter's detection path (resumes where it stopped)
if [ "$START" = segmenter ] && want finetune; then
  RESUME=(); [ -f "$RUN/finetune/weights/last.pt" ] && RESUME=(--resume)
  "$H" train "$S/applebbch81-dev-train.json" "$S/applebbch76-dev-train.json" \
    --val "$S/applebbch81-dev-val.json" --val "$S/applebbch76-dev-val.json" \
    --out "$RUN/finetune" --epochs "$EPOCHS" "${BASE[@]}" --init "$SEGMENTER" --lr 2e-4 --min-visible 0.1 \
    --keep-epochs "${RESUME[@]}"
fi

# 2b. START=scratch: the held-out run: epoch count and calibration (resumes where it stopped)
if [ "$START" = scratch ] && want holdout; then
  RESUME=(); [ -f "$RUN/holdout/weights/last.pt" ] && RESUME=(--resume)
  "$H" train "$S/applebbch81-dev-train.json" "$S/applebbch76-dev-train.json" \
    --val "$S/applebbch81-dev-val.json" --val "$S/applebbch76-dev-val.json" \
    --out "$RUN/holdout" --epochs "$EPOCHS" "${COMMON[@]}" "${RESUME[@]}"
fi

# 3. the final run: train + validation photos for the holdout's best epoch count
if [ "$START" = scratch ] && want final && [ "${FINAL:-0}" != 0 ]; then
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
python3 - "$RUN" "$DST" "$SEED" "${FINAL:-0}" "$START" "$SEGMENTER" <<'PY'
import csv, hashlib, json, math, sys, torch
from pathlib import Path
from harvestcli.core.nn.release import evaluate_weights, package_weights, shift_objectness
torch.set_num_threads(1)
run, dst, seed, use_final, start, segmenter = (Path(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3]),
                                               sys.argv[4] != "0", sys.argv[5], Path(sys.argv[6]))
s, hold, final, tune = run / "splits", run / "holdout", run / "final", run / "finetune"
val = [s / "applebbch81-dev-val.json", s / "applebbch76-dev-val.json"]
tests = {n: s / f"{n}-dev-test.json" for n in ("applebbch81", "applebbch76")}
ev = lambda w, *d: evaluate_weights(w, [str(x) for x in d], imgsz=384)
figures, extra = {}, {}
if start == "segmenter":
    rows = list(csv.DictReader((tune / "metrics.csv").open()))
    # the calibrated objective: validation F1 at each epoch's best threshold (ties: the earlier epoch)
    pick = max(rows, key=lambda r: (float(r["best_f1"]), -int(r["epoch"])))
    best_epoch = int(pick["epoch"])
    chosen = tune / "weights" / f"epoch{best_epoch:03d}.pt"
    raw_val = ev(chosen, *val)
    offset = -math.log(raw_val["best_conf"] / (1 - raw_val["best_conf"]))
    shipped, cal = chosen, tune / "weights" / "chosen_calibrated.pt"
    shift_objectness(chosen, cal, offset=offset)
    figures["val_both_uncalibrated"], figures["val_both"] = raw_val, ev(cal, *val)
    trained = tune
    extra = {"start": {"file": str(segmenter.name),
                       "sha256": hashlib.sha256(segmenter.read_bytes()).hexdigest()},
             "epoch_choice": "highest validation best_f1 (F1 at the validation-best threshold)"}
    recipe = (f"scripts/train_default_detector.sh (START=segmenter, SEED={seed}): the bundled segmenter's "
              "detection path fine-tuned as a LedNet on the training photos; epoch by validation best_f1, "
              "calibration on the validation photos")
    fitted_on = "validation photos (both sets), the chosen epoch"
else:
    raw_val = ev(hold / "weights" / "best.pt", *val)
    offset = -math.log(raw_val["best_conf"] / (1 - raw_val["best_conf"]))
    shift_objectness(hold / "weights" / "best.pt", hold / "weights" / "best_calibrated.pt", offset=offset)
    cal_hold = hold / "weights" / "best_calibrated.pt"
    if use_final:
        shipped, cal = final / "weights" / "last.pt", final / "weights" / "last_calibrated.pt"
        shift_objectness(shipped, cal, offset=offset)
    else:
        shipped, cal = hold / "weights" / "best.pt", cal_hold
    figures = {"holdout_val_both_uncalibrated": raw_val, "holdout_val_both": ev(cal_hold, *val)}
    if use_final:
        for name, t in tests.items():
            figures[f"holdout_test_{name}"] = ev(cal_hold, t)
    best_epoch = json.loads((hold / "metrics.json").read_text())["best_epoch"]
    trained = final if use_final else hold
    extra = {"holdout_args": (hold / "args.yaml").read_text(),
             "final_training": list(csv.DictReader((final / "metrics.csv").open())) if use_final else None}
    recipe = (f"scripts/train_default_detector.sh (START=scratch, SEED={seed}, FINAL={int(use_final)}): holdout "
              "run (train photos, best epoch and calibration on the validation photos)" + (", final run (train + "
              "validation photos, that many epochs; shipped)" if use_final else "; its best epoch shipped"))
    fitted_on = "validation photos (both sets), holdout run's best epoch"
for name, t in tests.items():
    figures[f"test_{name}"] = ev(cal, t)
    figures[f"test_{name}_uncalibrated"] = ev(shipped, t)
figures["test_both"] = ev(cal, *tests.values())
figures["synthetic_seed7_30frames"] = ev(cal, run / "synth-test")
sidecar = {
    "recipe": recipe,
    "args": (trained / "args.yaml").read_text(),
    "split": json.loads((s / "split.json").read_text()),
    "training": list(csv.DictReader(((tune if start == "segmenter" else hold) / "metrics.csv").open())),
    "best_epoch": best_epoch,
    "score_calibration": {"objectness_logit_offset": offset, "fitted_on": fitted_on,
                          "val_best_conf_before": raw_val["best_conf"]},
    **extra,
    "figures": figures,
    "notes": "F1 = thesis per-image F1 at IoU 0.5, score 0.5 (harvestcli.core.metrics); tiles letterboxed to "
             "384 (the validation size, read by detect from the checkpoint); *_uncalibrated: before the offset; "
             "holdout_*: the from-scratch run that held the validation photos out (its best epoch); the rest: "
             "the shipped weights, before their float16 export",
}
info = package_weights(cal, dst, sidecar=sidecar)
print(json.dumps({k: {m: v.get(m) for m in ("f1", "precision", "recall", "ap50", "best_f1", "best_conf")}
                  for k, v in figures.items()}, indent=1))
print(info["file"]["name"], info["file"]["bytes"])
PY
fi
