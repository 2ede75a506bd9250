"""Benchmark: how much a few labelled tiles teach `harvest train`, from the bundled weights (the default,
`--init bundled`) against from scratch (`--init none`), for the same number of optimizer steps (issue #28).

Data: one dev set of real orchard tiles (default ../shared/data/orchard-rgb/applebbch76-dev, green fruit,
640 px tiles cut with 30% overlap from whole photos, so tiles are split by their image entry's `photo` key and
no photo ever has tiles on two sides). The photos come from the split the bundled detector recorded in
harvestcli/data/lednet_lwnet.json (`split.sets[<set>]`, seed 0, by photo; recipe
scripts/train_default_detector.sh):

- The bundled detector trained on the set's 42 `train` photos, chose its best epoch and its score offset on
  the 9 `val` photos and never saw the 9 `test` photos. So the few-shot tiles come from the `val` photos
  (never trained on, by either side) and the scores from the `test` photos (seen by no model here, for
  training, selection or calibration).
- `val` photos in a seeded order (--seed): the shortest run of them holding max(--sizes) tiles is the
  training pool; the N-tile subset is its first N tiles (photo by photo, tiles in file order: the subsets are
  nested). The val photos left over pick the best epoch (`--val`) for every run.
- applebbch76-dev, seed 0, --sizes 10 20 40 (val photos: 50 tiles; test photos: 54 tiles): pool =
  DSC_1271_17kv36r3k, DSC_1339_17kv3r39k, DSC_1144_17kv12r3k (2 tiles), DSC_1342_17kv3r42k, DSC_1259_17kv1r38k,
  DSC_1379_17kv4r33k, DSC_1349_17kv39r22k, DSC_1082_17kv10r39k (6 tiles each but the third); N=10 is the first
  photo and 4 tiles of the second (48 boxes), N=20 the first four photos, N=40 the first seven and 2 tiles of
  the eighth; the best epoch is picked on DSC_1135_17kv11r43k (6 tiles, 128 boxes); scores on all 9 test
  photos: DSC_1079_17kv10r36k, DSC_1151_17kv12r10k, DSC_1157_17kv12r16k, DSC_1231_17kv1r10k,
  DSC_1243_17kv1r22k, DSC_1249_17kv1r28k, DSC_1332_17kv3r25k, DSC_1345_17kv3r45k, DSC_1373_17kv4r27k (54
  tiles, 539 boxes). The script prints the lists and writes them, with the counts, to OUT/few_shot.json.

Budget: `harvest train` has no time limit, so every run gets the same number of optimizer steps:
epochs = ceil(--steps / (N // --batch)), train taking N // --batch full batches per epoch (so every run sees
the same --steps x --batch images; N=10 runs more, shorter epochs than N=40 and validates more often, which
the seconds include; the learning rate falls x0.9 per epoch, so a small N ends at a lower rate in the same
steps). Each run is the real CLI, by subprocess:

    harvest train OUT/splits/train-N.json --val OUT/splits/select.json --epochs E --batch B --imgsz 320
                  --init bundled|none --seed S --threads T --workers W --out OUT/N-INIT --overwrite
    harvest detect OUT/splits/test.json --weights OUT/N-INIT/weights/best.pt --val --out OUT/N-INIT/detect
    harvest evaluate OUT/N-INIT/detect/predictions.json --gt OUT/splits/test.json --out OUT/N-INIT/eval

(`detect --val` keeps low scores so AP50 is right; F1 is at score 0.5, IoU 0.5, evaluate's defaults; detect
runs at the checkpoint's validation size: 384 for the bundled detector, --imgsz for the runs here). Row N=0
is the bundled detector as shipped (no training). Prints the table (N, init, epochs, steps, best epoch,
seconds of `train`, F1@0.5, best F1 over thresholds, AP50) and writes it to OUT/few_shot.json.

    python3 benchmarks/few_shot_train.py [--data DIR] [--out runs/few-shot] [--sizes 10 20 40]
                                         [--steps 40] [--batch 8] [--imgsz 320] [--seed 0] [--threads 1]
                                         [--device cpu]

Result (2026-12-23, defaults: 40 steps of 8 tiles at 320 px, seed 0; shared 2-core CPU machine with other
agents' jobs running (load 5-8), so the seconds are only indicative; the whole run took 16 min):

      N  init     epochs steps best seconds  F1@0.5 bestF1   AP50
      0  bundled       0     0    -       0   0.694  0.708  0.762
     10  bundled      40    40    1     123   0.646  0.697  0.741
     10  none         40    40    1     175   0.000  0.014  0.002
     20  bundled      20    40    1     173   0.651  0.724  0.758
     20  none         20    40    1     170   0.000  0.022  0.005
     40  bundled       8    40    3     116   0.677  0.690  0.683
     40  none          8    40    1      96   0.000  0.019  0.004

Read with care: applebbch76-dev is not new to the bundled detector (its train photos are in the bundled
recipe, like every set in ../shared/data), so this measures new photos of a known orchard. There, 40 steps from
the bundled weights keep it working (F1 0.65-0.68, best F1 over thresholds 0.69-0.72) but do not beat it as
shipped (0.694, whose score threshold was calibrated to 0.5); the same 40 steps from scratch find no apple at
0.5. `best` is the epoch `train` picked on the one selection photo: 1 (or 3), i.e. the first epochs' weights,
since validation F1 falls once the learning rate reaches its 1e-3 peak.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SIDECAR = ROOT / "harvestcli" / "data" / "lednet_lwnet.json"


def default_data() -> Path:
    shared = Path(os.environ.get("HARVEST_SHARED_DATA", ROOT.parent / "shared" / "data"))
    return shared / "orchard-rgb" / "applebbch76-dev"


def write_subset(coco: dict, images: list[dict], path: Path) -> int:
    """A COCO file of `images` (absolute file names) and their annotations; returns the box count."""
    ids = {im["id"] for im in images}
    anns = [a for a in coco["annotations"] if a["image_id"] in ids]
    path.write_text(json.dumps({"images": images, "annotations": anns, "categories": coco["categories"]}))
    return len(anns)


def make_splits(data: Path, out: Path, sizes: list[int], seed: int) -> dict:
    split = json.loads(SIDECAR.read_text())["split"]["sets"].get(data.name)
    if split is None:
        sys.exit(f"{SIDECAR}: no recorded split for set {data.name!r}")
    coco = json.loads((data / "annotations.json").read_text())
    root = (data / "images") if (data / "images").is_dir() else data
    by_photo: dict[str, list[dict]] = {}
    for im in sorted(coco["images"], key=lambda im: im["file_name"]):
        by_photo.setdefault(im.get("photo") or Path(im["file_name"]).stem, []).append(
            dict(im, file_name=str((root / im["file_name"]).resolve())))
    val_photos = sorted(split["val"]["photos"])
    order = [val_photos[i] for i in np.random.default_rng(seed).permutation(len(val_photos))]
    pool, tiles = [], []
    for p in order:
        if len(tiles) >= max(sizes):
            break
        pool.append(p)
        tiles += by_photo[p]
    select = [p for p in order if p not in pool]
    if len(tiles) < max(sizes) or not select:
        sys.exit(f"{data.name}: its {len(val_photos)} val photos hold {sum(len(by_photo[p]) for p in order)} tiles,"
                 f" too few for {max(sizes)} training tiles and a photo to select the best epoch")
    test = [im for p in sorted(split["test"]["photos"]) for im in by_photo[p]]
    assert not {im["photo"] for im in test} & set(order), "val and test photos overlap"
    sp = out / "splits"
    sp.mkdir(parents=True, exist_ok=True)
    info = {"set": data.name, "seed": seed, "pool_photos": pool,
            "select_photos": select, "test_photos": sorted(split["test"]["photos"]),
            "select_tiles": sum(len(by_photo[p]) for p in select),
            "select_boxes": write_subset(coco, [im for p in select for im in by_photo[p]], sp / "select.json"),
            "test_tiles": len(test), "test_boxes": write_subset(coco, test, sp / "test.json"), "train": {}}
    for n in sizes:
        sub = tiles[:n]
        info["train"][n] = {"photos": sorted({im["photo"] for im in sub}), "tiles": n,
                            "boxes": write_subset(coco, sub, sp / f"train-{n}.json")}
    return info


def run(cmd: list[str]) -> float:
    t0 = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if r.returncode != 0:
        sys.exit(f"exit {r.returncode}: {' '.join(cmd)}\n{r.stderr.strip()[-2000:]}")
    return time.perf_counter() - t0


def score(harvest: list[str], test: Path, weights: Path | None, out: Path) -> dict:
    det = ["detect", str(test), "--val", "--out", str(out / "detect"), "--overwrite", "--no-progress"]
    run(harvest + det + (["--weights", str(weights)] if weights else []))
    run(harvest + ["evaluate", str(out / "detect" / "predictions.json"), "--gt", str(test),
                   "--out", str(out / "eval"), "--overwrite", "--no-progress"])
    m = json.loads((out / "eval" / "metrics.json").read_text())
    return {"f1": m.get("f1"), "best_f1": m.get("best_f1"), "best_conf": m.get("best_conf"), "ap50": m.get("ap50"),
            "precision": m.get("precision"), "recall": m.get("recall")}


def fmt(v: float | None, spec: str = ".3f") -> str:
    return "-" if v is None else format(v, spec)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, default=default_data())
    ap.add_argument("--out", type=Path, default=Path("runs/few-shot"))
    ap.add_argument("--sizes", type=int, nargs="+", default=[10, 20, 40])
    ap.add_argument("--inits", nargs="+", default=["bundled", "none"])
    ap.add_argument("--steps", type=int, default=40, help="optimizer steps per run (the fixed budget)")
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--imgsz", type=int, default=320)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (1 beat 2 on the shared 2-core machine)")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--device", default="cpu", help="train's --device (cpu, cuda, auto)")
    ap.add_argument("--harvest", default=f"{sys.executable} -m harvestcli", help="how to call the CLI")
    a = ap.parse_args()
    harvest = a.harvest.split()
    info = make_splits(a.data, a.out, a.sizes, a.seed)
    print(f"{info['set']}: pool {info['pool_photos']}; best epoch on {info['select_photos']} "
          f"({info['select_tiles']} tiles); test {info['test_photos']} ({info['test_tiles']} tiles, "
          f"{info['test_boxes']} boxes)", flush=True)
    sp = a.out / "splits"
    rows = [{"n": 0, "init": "bundled", "epochs": 0, "steps": 0, "seconds": 0.0,
             **score(harvest, sp / "test.json", None, a.out / "0-bundled")}]
    print(f"N=0 bundled as shipped: F1 {fmt(rows[0]['f1'])} AP50 {fmt(rows[0]['ap50'])}", flush=True)
    for n in a.sizes:
        per_epoch = max(1, n // a.batch)  # train's full batches per epoch
        epochs = math.ceil(a.steps / per_epoch)
        for init in a.inits:
            run_dir = a.out / f"{n}-{init}"
            secs = run(harvest + ["train", str(sp / f"train-{n}.json"), "--val", str(sp / "select.json"),
                                  "--out", str(run_dir), "--epochs", str(epochs), "--batch", str(a.batch),
                                  "--imgsz", str(a.imgsz), "--init", init, "--seed", str(a.seed),
                                  "--threads", str(a.threads), "--workers", str(a.workers), "--device", a.device,
                                  "--overwrite", "--no-progress"])
            best = json.loads((run_dir / "metrics.json").read_text()).get("best_epoch")
            row = {"n": n, "init": init, "epochs": epochs, "steps": epochs * per_epoch,
                   "best_epoch": best, "seconds": round(secs, 1),
                   **score(harvest, sp / "test.json", run_dir / "weights" / "best.pt", run_dir)}
            rows.append(row)
            print(f"N={n} {init}: {epochs} epochs, {secs:.0f} s, F1 {fmt(row['f1'])} AP50 {fmt(row['ap50'])}",
                  flush=True)
    head = f"{'N':>3}  {'init':<8} {'epochs':>6} {'steps':>5} {'best':>4} {'seconds':>7}  {'F1@0.5':>6} " \
           f"{'bestF1':>6} {'AP50':>6}"
    print(head)
    for r in rows:
        print(f"{r['n']:>3}  {r['init']:<8} {r['epochs']:>6} {r['steps']:>5} {r.get('best_epoch') or '-':>4} "
              f"{r['seconds']:>7.0f}  {fmt(r['f1']):>6} {fmt(r['best_f1']):>6} {fmt(r['ap50']):>6}")
    result = {"settings": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(a).items()},
              "splits": info, "rows": rows}
    tmp = a.out / "few_shot.json.tmp"
    tmp.write_text(json.dumps(result, indent=1))
    tmp.replace(a.out / "few_shot.json")
    print(f"wrote {a.out / 'few_shot.json'}")


if __name__ == "__main__":
    main()
