#!/usr/bin/env bash
# The recipe of the bundled default segmenter (harvestcli/data/dasnet_v2_lwnet.pt): DaSNet-v2 with LW-net, trained
# on synthetic frames (`harvest synth`: boxes, apple masks, branch PNGs) mixed with real orchard tiles (boxes
# only; each loss term only where its labels exist).
#
#   [MORE_EPOCHS=N] [FINETUNE=N] [FINETUNE2=N] [MASKFT=N] [THREADS=1] scripts/train_default_segmenter.sh [RUN_DIR]
#       [EPOCHS] [all|data|train|finetune|finetune2|ft2pick|maskft|calibrate|eval|package]
#
# Data (made once, kept in RUN_DIR): synthetic 640x480 frames, medium occlusion: train seeds 1001 and 1004 (320
# frames each), val seed 1002 (40 frames; best epoch by box F1), calib seed 1005 (200 frames; the second
# fine-tune's and the mask fine-tune's best epochs and the score calibration), test seed 1003 (200 frames; final
# figures only, never seen in training or selection). Real tiles: the default detector's split (by photo, seed 0, 70/15/15) of
# ../shared/data/orchard-rgb/{applebbch81,applebbch76}-dev; all its training tiles (N_TILES, default all) join the
# training set. Real-tile figures on its validation photos (never trained on by either network, but the detector
# this run starts from chose its epoch and fitted its score offset on them, and so does this recipe's calibration)
# and on its test photos (used by neither recipe for anything).
# Start: `--init` from the default detector (DETECTOR, default the bundled lednet_lwnet.pt): its LW-net backbone,
# FPN, ASPP and detection head and its anchors (DaSNet-v2's detection path has the same layers and shapes; its
# ASPP dilations are SPEC's 1, 2, 4 where the detector's are 1, 3, 6, so those kernels start from the detector's
# and adapt); the mask embedding, mask decoder and branch head start from scratch. Backbone frozen for the first
# 2/3 of the epochs (--freeze-epochs default), as the thesis freezes its pretrained one.
# The shipped segmenter started from the from-scratch detector of commit 7195acc (`git show
# 7195acc:harvestcli/data/lednet_lwnet.pt > det0.pt`, then DETECTOR=det0.pt to rerun it): since issue #25 the
# bundled detector is itself this segmenter's detection path fine-tuned (scripts/train_default_detector.sh).
# CPU: THREADS torch threads (default 1) + 1 data worker, bf16 autocast (the shared 2-core machine).
# Fine-tuning (FINETUNE=N): N more epochs in RUN/finetune, `--init` from RUN's last epoch (every tensor), lr
# FT_LR (default 2e-4), backbone frozen for the first FT_FREEZE epochs (default N/2).
# Second fine-tune (FINETUNE2=N, with FINETUNE): N epochs in RUN/finetune2, `--init` from the fine-tune's PICK
# epoch, lr FT2_LR (default 1e-4), backbone frozen FT2_FREEZE epochs (default N/3 rounded up), the real tiles
# FT2_TILES times per epoch (default 2), --min-visible FT2_MIN_VISIBLE (default 0.1: a real tile's apple cut by the
# random crop stays a target down to a tenth of its box, as the tiles' own labels box apples cut by the tile edge,
# down to about that share; at train's default 0.4 the crop taught the network that such slivers are background,
# and the photos' edge apples cut below 0.4 were found 26% of the time), validated on the 200 calib frames, every
# epoch's weights kept (--keep-epochs).
# Epoch choice (ft2pick, FT2_PICK=joint, the default): the second fine-tune's epoch whose best threshold gives the
# highest joint validation F1 (scripts/segmenter_joint_f1.py: the mean of the calib frames' and the real validation
# photos' per-image F1, the calibration's own objective) -> RUN/finetune2/weights/joint.pt and epoch_choice.json.
# The training loop's best.pt is the best box F1 at the uncalibrated 0.5, a threshold the calibration then moves:
# session 9's best.pt (epoch 5 of 8) was 7th of the 8 by its own best-threshold F1 on the calib frames (0.837
# against 0.833-0.851). FT2_PICK=best or last starts the mask fine-tune from that file instead. Without MASKFT the
# calibrate, eval and package stages take RUN/finetune2's PICK file as before (ft2pick's choice feeds maskft only).
# Mask fine-tune (MASKFT=N, with FINETUNE2): N epochs in RUN/maskft, `--init` from the second fine-tune's chosen epoch,
# `--mask-only` (the mask embeddings and decoder alone train, so the boxes, scores and branch logits stay bit for
# bit those of the epoch it starts from, and so does the calibration) with `--mask-lovasz MF_LOVASZ` (default 3:
# each mask's Lovasz hinge beside its BCE, a surrogate of the IoU it is judged by; on the calib frames BCE alone
# gained nothing, weight 1 and 3 about the same over 4 epochs, 3 ahead by 0.001), lr MF_LR (default 3e-4), on the
# synthetic frames only (the tiles have no masks), best epoch by mask IoU on the 200 calib frames.
# Calibrate, eval and package work on the last stage given (RUN, RUN/finetune, RUN/finetune2 or RUN/maskft).
# Calibration: one objectness-logit offset that moves the threshold maximising the mean of two validation F1s (the
# synthetic calib frames' and the real tiles' validation photos', both sets pooled) to 0.5, so `harvest segment`'s
# default --conf 0.5 is the operating point validated on both kinds of frame (score = objectness x class
# probability, the class probability ~1 for a one-class model: the ranking, AP and NMS change at most slightly).
# Earlier bundles fitted it on the 40 synthetic validation frames alone, which set the photos' operating point too
# high: applebbch81-dev's validation photos scored F1 0.787 at 0.5 where 0.43 gave 0.816 (a hand run at --conf 0.1).
# So the real validation figures in the sidecar are in-sample for this one scalar; the test photos' are not.
# The bundled file: `MORE_EPOCHS=34 FINETUNE=16 FT_FREEZE=4 FINETUNE2=8 MASKFT=24 THREADS=2 PICK=best
# scripts/train_default_segmenter.sh RUN 16` — 16 epochs (backbone frozen for 11), resumed to 34, fine-tuned 16
# (backbone frozen 4; its best epoch 15), fine-tuned again 8 (backbone frozen 3, real tiles twice, --min-visible
# 0.1, every epoch kept; ft2pick chose epoch 8 by the joint F1), then the mask path alone 24 epochs (Lovasz weight
# 3; its best epoch 24 packaged; figures in the sidecar; ~65 + 35 + 25 + 10 + 25 min on the 2-core machine).
# DST=PATH packages elsewhere.
# How it was run: the 34 epochs are an earlier bundle's run, trained before the mask decoder read the network's
# own boxes (it decoded in the ground-truth boxes, mask_box_scale 1.0; commit c9578a0); the fine-tune then taught
# it the detected boxes scaled 1.15 (nn/seg_losses.py). Today's `train` stage trains that way from the first
# epoch, so a rerun of the whole recipe is the same method, not bit for bit the same weights (check out c9578a0
# for the first 34 epochs). The first fine-tune ran 8 epochs, then was resumed to 16 (resume is bit-exact and the
# schedule does not depend on the total, so that equals FINETUNE=16 FT_FREEZE=4). From that first fine-tune (the
# one of the bundles of commits 530d2ef and f57ccfc) the finetune2, ft2pick, maskft, calibrate, eval and package
# stages ran as this file is (session 10); the finetune2's 8 epochs logged the same figures as session 9's, whose
# bundle (f57ccfc) had started its mask fine-tune from the training loop's best.pt, epoch 5.
# Mask decoder: the positive pixel's embedding plus the box's input pixels and a 16-channel stride-8 map
# (mask_box_channels 16, what `harvest train --model dasnet-v2` builds; nn/mask_head.py says why).
# Stages: data -> train -> finetune (with FINETUNE) -> finetune2 (with FINETUNE2) -> maskft (with MASKFT) ->
# calibrate -> eval (synth test at --conf 0.5, real-tile validation and test photos at 0.5) -> package (fp16
# weights + sidecar with the figures).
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
FINETUNE2=${FINETUNE2:-}
MASKFT=${MASKFT:-}
export FT2_PICK=${FT2_PICK:-joint}  # the second fine-tune's epoch that maskft starts from: joint (ft2pick), best or last
case "$FT2_PICK" in joint) FT2_WEIGHTS=joint ;; best|last) FT2_WEIGHTS=$FT2_PICK ;;
  *) echo "FT2_PICK must be joint, best or last, got $FT2_PICK" >&2; exit 2 ;; esac
FINAL="$RUN"  # the run whose last/best epoch is calibrated, evaluated and packaged
[ -z "$FINETUNE" ] || FINAL="$RUN/finetune"
if [ -n "$FINETUNE2" ]; then
  [ -n "$FINETUNE" ] || { echo "FINETUNE2 continues the first fine-tune: give FINETUNE=N too" >&2; exit 2; }
  FINAL="$RUN/finetune2"
fi
if [ -n "$MASKFT" ]; then
  [ -n "$FINETUNE2" ] || { echo "MASKFT continues the second fine-tune: give FINETUNE=N FINETUNE2=N too" >&2; exit 2; }
  FINAL="$RUN/maskft"
fi
case "$STAGE" in calibrate|eval|package)  # stages run one call at a time must all read the same run
  if [ -z "$FINETUNE" ] && [ -f "$RUN/finetune/metrics.json" ]; then
    echo "$RUN/finetune holds a fine-tune: give FINETUNE=N (as for its finetune stage) to $STAGE it, or remove it" >&2; exit 2
  fi
  if [ -z "$FINETUNE2" ] && [ -f "$RUN/finetune2/metrics.json" ]; then
    echo "$RUN/finetune2 holds a second fine-tune: give FINETUNE2=N too to $STAGE it, or remove it" >&2; exit 2
  fi
  if [ -z "$MASKFT" ] && [ -f "$RUN/maskft/metrics.json" ]; then
    echo "$RUN/maskft holds a mask fine-tune: give MASKFT=N too to $STAGE it, or remove it" >&2; exit 2
  fi ;;
esac

data() {
  for spec in "train 1001 320" "train-b 1004 320" "val 1002 40" "calib 1005 200" "test 1003 200"; do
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
from harvestcli.core.nn.data.detection import resolve_image_path, split_by_photo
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
    $HARVEST train --out "$RUN" --resume --epochs "$MORE_EPOCHS" --workers 1 --threads "$THREADS" --device cpu
  fi
}

finetune() {
  local n=$FINETUNE
  [ -n "$n" ] || { echo "the finetune stage needs FINETUNE=N (epochs)" >&2; exit 2; }
  $HARVEST train "$RUN/synth/train/annotations.json" "$RUN/synth/train-b/annotations.json" "$S/tiles-train.json" --val "$RUN/synth/val/annotations.json" \
    --out "$RUN/finetune" --model dasnet-v2 --backbone lwnet --init "$RUN/weights/last.pt" --epochs "$n" --freeze-epochs "${FT_FREEZE:-$((n / 2))}" \
    --batch 8 --imgsz 320 --val-imgsz 640 --lr "${FT_LR:-2e-4}" --seed "$SEED" --workers 1 --threads "$THREADS" --device cpu --amp bf16
}

finetune2() {  # a second, gentler fine-tune from the first one's $PICK epoch: the real tiles FT2_TILES times in each
  # epoch (default 2: the photos' recall at the synthetic frames' operating point was short), validated on the 200
  # calib frames
  local n=$FINETUNE2 tiles=()
  [ -n "$n" ] || { echo "the finetune2 stage needs FINETUNE2=N (epochs)" >&2; exit 2; }
  [[ ${FT2_TILES:-2} =~ ^[0-9]+$ ]] || { echo "FT2_TILES must be a whole number, got ${FT2_TILES}" >&2; exit 2; }
  for _ in $(seq "${FT2_TILES:-2}"); do tiles+=("$S/tiles-train.json"); done
  $HARVEST train "$RUN/synth/train/annotations.json" "$RUN/synth/train-b/annotations.json" "${tiles[@]}" --val "$RUN/synth/calib/annotations.json" \
    --out "$RUN/finetune2" --model dasnet-v2 --backbone lwnet --init "$RUN/finetune/weights/$PICK.pt" --epochs "$n" --freeze-epochs "${FT2_FREEZE:-$(((n + 2) / 3))}" \
    --batch 8 --imgsz 320 --val-imgsz 640 --lr "${FT2_LR:-1e-4}" --min-visible "${FT2_MIN_VISIBLE:-0.1}" --keep-epochs \
    --seed "$SEED" --workers 1 --threads "$THREADS" --device cpu --amp bf16
}

ft2pick() {  # the second fine-tune's epoch with the best joint validation F1 (scripts/segmenter_joint_f1.py): each
  # kept epoch's predictions at --conf 0.2 on the calib frames and the real validation photos -> finetune2/
  # epoch_choice.json, weights/joint.pt
  local d="$RUN/finetune2" w o
  compgen -G "$d/weights/epoch[0-9][0-9][0-9].pt" >/dev/null || {
    echo "$d/weights holds no epochNNN.pt: run the finetune2 stage (it keeps every epoch)" >&2; exit 2; }
  for w in "$d"/weights/epoch[0-9][0-9][0-9].pt; do
    o="$d/pick/$(basename "$w" .pt)"
    if [ ! -f "$o/done" ] || [ "$w" -nt "$o/done" ]; then  # predictions of an earlier run's epoch are made again
      rm -rf "$o"
      $HARVEST segment "$RUN/synth/calib/annotations.json" --weights "$w" --out "$o/synth" --conf 0.2 --imgsz 640 --no-progress --json | tail -1
      for name in applebbch81-dev applebbch76-dev; do
        $HARVEST segment "$S/$name-val.json" --weights "$w" --out "$o/$name-val" --conf 0.2 --imgsz 640 --no-progress --json | tail -1
      done
      touch "$o/done"
    fi
  done
  python3 "$HERE/scripts/segmenter_joint_f1.py" pick "$d" "$RUN/synth/calib/annotations.json" "$S"
}

maskft() {  # the mask path alone, from the second fine-tune's chosen epoch (detection and branches stay as they are)
  local n=$MASKFT
  [ -n "$n" ] || { echo "the maskft stage needs MASKFT=N (epochs)" >&2; exit 2; }
  $HARVEST train "$RUN/synth/train/annotations.json" "$RUN/synth/train-b/annotations.json" --val "$RUN/synth/calib/annotations.json" \
    --out "$RUN/maskft" --model dasnet-v2 --backbone lwnet --init "$RUN/finetune2/weights/$FT2_WEIGHTS.pt" --epochs "$n" \
    --mask-only --mask-lovasz "${MF_LOVASZ:-3}" \
    --batch 8 --imgsz 320 --val-imgsz 640 --lr "${MF_LR:-3e-4}" --seed "$SEED" --workers 1 --threads "$THREADS" --device cpu --amp bf16
}

package() {
  python3 - "$FINAL" "${DST:-$HERE/harvestcli/data/dasnet_v2_lwnet.pt}" "$EPOCHS" "${MORE_EPOCHS:-}" "$PICK" "$FINETUNE" "$FINETUNE2" "$RUN" "$MASKFT" <<'PY'
import json, os, sys
from pathlib import Path
import yaml
from harvestcli.core.nn.release import package_weights
sidecar_extra = {}
run, dst, epochs, more, pick, ft, ft2, root, mft = Path(sys.argv[1]), *sys.argv[2:10]
import csv
metrics = json.loads((run / "metrics.json").read_text())
def trained(stage):  # what a fine-tune stage ran with (its args.yaml), not what this call's environment says
    a = yaml.safe_load((Path(root) / stage / "args.yaml").read_text())
    tiles = sum(Path(d).name == "tiles-train.json" for d in a["data"])
    return a["lr"], a["freeze_epochs"], tiles, a.get("mask_lovasz", 0.0), a.get("min_visible", 0.4)
recipe = f"scripts/train_default_segmenter.sh RUN {epochs}" + (f", then MORE_EPOCHS={more} (--resume)" if more else "")
if ft:
    lr, freeze, _, _, _ = trained("finetune")
    recipe += f", then FINETUNE={ft} (--init the last epoch, lr {lr:g}, backbone frozen {freeze})"
if ft2:
    lr, freeze, tiles, _, min_visible = trained("finetune2")
    recipe += (f", then FINETUNE2={ft2} (--init the fine-tune's {pick} epoch, lr {lr:g}, backbone frozen {freeze}, "
               f"the real tiles {tiles}x per epoch, --min-visible {min_visible:g}, validated on the calib frames)")
if mft:
    lr, _, _, lovasz, _ = trained("maskft")
    ft2_pick = os.environ.get("FT2_PICK", "joint")
    if ft2_pick == "joint":
        choice = json.loads((Path(root) / "finetune2" / "epoch_choice.json").read_text())
        ft2_epoch = f"epoch {choice['epoch']} (the best joint validation F1 of its epochs, ft2pick)"
        sidecar_extra["finetune2_epoch_choice"] = choice
    else:
        ft2_epoch = f"{ft2_pick} epoch"
    recipe += (f", then MASKFT={mft} (--init the second fine-tune's {ft2_epoch}, --mask-only --mask-lovasz {lovasz:g}, "
               f"lr {lr:g}, synthetic frames only, validated on the calib frames)")
if pick == "last":
    last = list(csv.DictReader(open(run / "metrics.csv")))[-1]
    metrics = {k: (float(v) if k != "epoch" else int(v)) for k, v in last.items() if v not in ("", None)}
    chosen = f"last epoch {metrics['epoch']} (PICK=last)"
else:
    chosen = f"best epoch {metrics.get('best_epoch')} by validation " + ("mask IoU" if mft else "F1")
sidecar = {"model": "DaSNet-v2 (LW-net)", "recipe": f"{recipe}; {chosen}", "training_metrics": metrics, **sidecar_extra}
def read(p):
    return json.loads(p.read_text()) if p.is_file() else None
test = {}
for name, key in (("eval-test-conf0.5", "conf_0.5"), ("eval-test-uncalibrated-conf0.5", "uncalibrated_conf_0.5")):
    d = run / name
    if d.is_dir():
        test[key] = {"segment": read(d / "segment" / "metrics.json"), "semantic": read(d / "semantic" / "metrics.json")}
if not test:
    sys.exit(f"{run} holds no eval-test-* figures: run the eval stage (with the same FINETUNE / FINETUNE2 / MASKFT) first")
sidecar["test_synth_seed1003_200_frames"] = test
for part in ("val", "test"):
    real = {name: read(run / f"eval-real-{name}-{part}" / "metrics.json") for name in ("applebbch81-dev", "applebbch76-dev")}
    if any(real.values()):
        sidecar[f"real_{part}_photos_conf_0.5"] = real
        if part == "val":  # the calibration's threshold was fitted on these photos (with the calib frames)
            sidecar["real_val_photos_conf_0.5_note"] = "in-sample for the score calibration"
cal = json.loads((run / "calibration.json").read_text())
import hashlib
if (cal["pick"] != pick or cal["epoch"] != (metrics["epoch"] if pick == "last" else metrics.get("best_epoch"))
        or "joint_best_conf_before" not in cal
        or cal.get("source_sha256") != hashlib.sha256((run / "weights" / f"{pick}.pt").read_bytes()).hexdigest()):
    sys.exit(f"calibration.json ({cal['pick']} epoch {cal['epoch']}) was not made from this run's weights/{pick}.pt by "
             "today's calibrate stage: run the calibrate and eval stages again")
sidecar["score_calibration"] = cal
if mft:  # the mask stage must have started from this finetune2 (not a stale one) and changed the mask path only
    import torch
    ft2_file = "joint" if os.environ.get("FT2_PICK", "joint") == "joint" else os.environ["FT2_PICK"]
    start = Path(root) / "finetune2" / "weights" / f"{ft2_file}.pt"
    a = torch.load(start, map_location="cpu", weights_only=True)["model"]
    b = torch.load(run / "weights" / f"{pick}.pt", map_location="cpu", weights_only=True)["model"]
    moved = sorted(k for k in a if not torch.equal(a[k], b[k]) and not k.startswith(("mask_embed.", "mask_decoder.", "mask_proj.")))
    if a.keys() != b.keys() or moved:
        sys.exit(f"{run} does not continue {start} in its mask path alone ({(moved or ['other tensors'])[0]} differs): "
                 "run the maskft stage again")
    before = json.loads((Path(root) / "finetune2" / "metrics.json").read_text()).get("iou_mask")
    sidecar["mask_finetune"] = {"calib_iou_mask_before": before, "calib_iou_mask_after": metrics.get("iou_mask")}
info = package_weights(run / "weights" / "calibrated.pt", dst, sidecar=sidecar)
print(json.dumps(info["file"]["bytes"]), "bytes")
PY
}

calibrate() {
  # one objectness-logit offset moving the threshold that maximises the mean of two validation F1s, the synthetic
  # calibration frames' (seed 1005) and the real tiles' validation photos' (both sets, pooled), to 0.5: the default
  # --conf serves both kinds of frame (each alone would pick a different threshold: the synthetic frames ~0.66,
  # the ripe photos ~0.6, the green ones higher); the packaged epoch's predictions at --conf 0.2, per-image F1 at
  # IoU 0.5 on a 0.01 grid (core.metrics, as harvest evaluate), ties to the lower threshold -> weights/calibrated.pt
  local src="$FINAL/weights/$PICK.pt" c="$FINAL/calib"
  $HARVEST segment "$RUN/synth/calib/annotations.json" --weights "$src" --out "$c/synth" --conf 0.2 --imgsz 640 --no-progress --json | tail -1
  for name in applebbch81-dev applebbch76-dev; do
    $HARVEST segment "$S/$name-val.json" --weights "$src" --out "$c/$name-val" --conf 0.2 --imgsz 640 --no-progress --json | tail -1
  done
  python3 - "$FINAL" "$PICK" "$RUN/synth/calib/annotations.json" "$S" "$HERE/scripts" <<'PY'
import json, math, sys
from pathlib import Path
import numpy as np
import torch
from harvestcli.core.nn.release import shift_objectness
run, pick, synth_gt, splits = Path(sys.argv[1]), sys.argv[2], Path(sys.argv[3]), Path(sys.argv[4])
sys.path.insert(0, sys.argv[5])
from segmenter_joint_f1 import GRID as grid, at, joint_curves
src = run / "weights" / f"{pick}.pt"
epoch = int(torch.load(src, map_location="cpu", weights_only=True)["epoch"])
c = joint_curves(run / "calib", synth_gt, splits)
synth, real, joint = c["synth"], c["real"], c["joint"]
j = int(np.nanargmax(joint))
best = float(grid[j])
offset = -math.log(best / (1 - best))
shift_objectness(src, run / "weights" / "calibrated.pt", offset=offset)
import hashlib, shutil
for stale in list(run.glob("eval-test-*")) + list(run.glob("eval-real-*")):  # figures of an earlier calibrated.pt
    shutil.rmtree(stale)
(run / "calibration.json").write_text(json.dumps({
    "objectness_logit_offset": offset, "joint_best_conf_before": best, "pick": pick, "epoch": epoch,
    "source_sha256": hashlib.sha256(src.read_bytes()).hexdigest(),
    "f1_at_joint_best": {"synth": at(synth, best), "real": at(real, best), "mean": at(joint, best)},
    "synth_only_best_conf_before": float(grid[int(np.nanargmax(synth))]),
    "real_only_best_conf_before": float(grid[int(np.nanargmax(real))]),
    "fitted_on": "synthetic calibration frames (seed 1005, 200) and the real tiles' validation photos "
                 "(applebbch81-dev, applebbch76-dev): the mean of their per-image F1 at IoU 0.5"}, indent=1))
print(f"calibration: joint best threshold {best} (synth F1 {at(synth, best)}, real val F1 {at(real, best)}) -> 0.5 "
      f"(objectness logit offset {offset:+.3f})")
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
  all) data; train; [ -z "$FINETUNE" ] || finetune; [ -z "$FINETUNE2" ] || finetune2
       [ -z "$FINETUNE2" ] || [ "$FT2_PICK" != joint ] || ft2pick; [ -z "$MASKFT" ] || maskft
       calibrate; evaluate; package ;;
  data) data ;;
  train) train ;;
  finetune) finetune ;;
  finetune2) finetune2 ;;
  ft2pick) ft2pick ;;
  maskft) maskft ;;
  calibrate) calibrate ;;
  package) package ;;
  eval) evaluate ;;
  *) echo "unknown stage $STAGE (all|data|train|finetune|finetune2|ft2pick|maskft|calibrate|eval|package)" >&2; exit 2 ;;
esac
