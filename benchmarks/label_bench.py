"""Benchmark of `harvest label`: speed on one core against a plain cv2.HoughCircles pass, and F1 on held-out photos.

    python3 benchmarks/label_bench.py split --out /tmp/lb
        splits each dev set (../shared/data/orchard-rgb/applebbch81-dev, applebbch76-dev) BY PHOTO into
        /tmp/lb/SET/seed.json (10 tiles, one from each of 10 photos), /tmp/lb/SET/val.json (every tile of 10 other
        photos: for choosing settings) and /tmp/lb/SET/heldout.json (every tile of the remaining photos: only for
        reporting), each with an images/ link; /tmp/lb/{seed,val,heldout}.json pool both sets.
    python3 benchmarks/label_bench.py speed [--model M] [--images N]
        seconds per 640x640 image on ONE core (cv2 and torch at one thread), stage shares, ratio to the baseline.
    python3 benchmarks/label_bench.py f1 --gt /tmp/lb/applebbch81/heldout.json [--model M] [--out labels.json]
        labels every image and scores them with core.metrics (the figures of `harvest evaluate`): per-image F1 at
        IoU 0.5 with the labels' scores thresholded at the model's fitted threshold (chosen on its seed images),
        pooled precision/recall, box IoU of matched labels; `--out` writes the labels as COCO, so
        `harvest evaluate labels.json --gt /tmp/lb/applebbch81/heldout.json --out DIR` gives the same figures.

The built-in model (harvestcli/data/labeller*) was fitted on /tmp/lb/seed.json, the 20 seed tiles of the first
split pooled over both sets (10 red-fruit tiles of applebbch81, 10 green-fruit tiles of applebbch76), by
    harvest label /tmp/lb/seed.json --fit /tmp/lb/seed.json --out /tmp/lbfit
and copying /tmp/lbfit/labeller{.npz,.json,_filter.pt} into harvestcli/data/. Pooling serves fruit of either
colour: on the held-out tiles, F1 applebbch81 0.595 / applebbch76 0.406, against 0.598 / 0.177 for a model
fitted on the applebbch81 seed alone (the earlier built-in model), at 0.181 vs 0.111 s per image (`speed`;
the pooled model passes more candidates to the ROI head).
The acceptance figure of `--fit` on at most 10 images of one set:
    harvest label /tmp/lb/applebbch81/seed.json --fit /tmp/lb/applebbch81/seed.json --out /tmp/lbfit81
    python3 benchmarks/label_bench.py f1 --gt /tmp/lb/applebbch81/heldout.json --model /tmp/lbfit81
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

# one core: BLAS reads these when numpy is imported, so they are set before the import (a multi-threaded
# OpenBLAS on the labeller's small matrix products is 4x slower on a busy 2-core machine, not faster)
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
DATA = REPO.parent / "shared" / "data" / "orchard-rgb"


SETS = ("applebbch81", "applebbch76")


def _split_one(data: Path, out: Path, *, n_seed: int, n_val: int, seed: int) -> dict[str, dict]:
    """seed (one tile from each of n_seed photos), val (every tile of n_val other photos), heldout (the rest)."""
    d = json.loads((data / "annotations.json").read_text())
    photos = sorted({im["photo"] for im in d["images"]})
    rng = np.random.default_rng(seed)
    seed_photos = set(rng.choice(photos, n_seed, replace=False).tolist())
    rest = [p for p in photos if p not in seed_photos]
    val_photos = set(rng.choice(rest, n_val, replace=False).tolist()) if n_val else set()
    count: dict[int, int] = {}
    for a in d["annotations"]:
        count[a["image_id"]] = count.get(a["image_id"], 0) + 1
    seed_ids = set()
    for ph in sorted(seed_photos):
        tiles = sorted((im for im in d["images"] if im["photo"] == ph), key=lambda im: (-count.get(im["id"], 0), im["file_name"]))
        seed_ids.add(tiles[0]["id"])
    out.mkdir(parents=True, exist_ok=True)
    link = out / "images"
    if not link.exists():
        link.symlink_to((data / "images").resolve())
    parts = {"seed": seed_ids,
             "val": {im["id"] for im in d["images"] if im["photo"] in val_photos},
             "heldout": {im["id"] for im in d["images"] if im["photo"] not in seed_photos | val_photos}}
    result = {}
    for name, ids in parts.items():
        ims = [dict(im, file_name=f"images/{im['file_name']}") for im in d["images"] if im["id"] in ids]
        anns = [a for a in d["annotations"] if a["image_id"] in ids]
        result[name] = {"info": d.get("info", {}), "images": ims, "annotations": anns, "categories": d["categories"]}
        (out / f"{name}.json").write_text(json.dumps(result[name]))
        print(f"{out / name}.json: {len(ims)} images of {len({im['photo'] for im in ims})} photos, {len(anns)} boxes")
    return result


def split(data: Path, out: Path, *, n_seed: int, n_val: int, seed: int) -> None:
    """Each dev set split by photo into out/SET/{seed,val,heldout}.json; out/{seed,val,heldout}.json pool both."""
    per_set = {name: _split_one(data / f"{name}-dev", out / name, n_seed=n_seed, n_val=n_val, seed=seed)
               for name in SETS}
    for part in ("seed", "val", "heldout"):
        images, anns = [], []
        for name in SETS:
            d = per_set[name][part]
            remap = {}
            for im in d["images"]:
                remap[im["id"]] = len(images) + 1
                images.append(dict(im, id=len(images) + 1, file_name=f"{name}/{im['file_name']}"))
            for a in d["annotations"]:
                anns.append(dict(a, id=len(anns) + 1, image_id=remap[a["image_id"]]))
        (out / f"{part}.json").write_text(json.dumps({"images": images, "annotations": anns,
                                                      "categories": per_set[SETS[0]][part]["categories"]}))
        print(f"{out / part}.json: {len(images)} images, {len(anns)} boxes (both sets)")


def _images(gt: Path, limit: int | None) -> tuple[list[dict], dict[int, list], Path]:
    d = json.loads(gt.read_text())
    ims = d["images"][:limit] if limit else d["images"]
    by: dict[int, list] = {im["id"]: [] for im in ims}
    for a in d["annotations"]:
        if a["image_id"] in by:
            x, y, w, h = a["bbox"]
            by[a["image_id"]].append((x, y, x + w, y + h))
    return ims, by, gt.parent


def _read(path: Path) -> np.ndarray:
    import cv2

    return cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)


def _labeller(model: str | None, no_filter: bool):
    from harvestcli.core.label import Labeller, default_model_path, load_model

    m = load_model(model or default_model_path())
    return Labeller(m, use_filter=not no_filter, threads=1)


def run_f1(args: argparse.Namespace) -> None:
    """Label every image of --gt and score the labels with core.metrics (the `harvest evaluate` figures)."""
    import cv2

    from harvestcli.core.label.scoring import detection_metrics

    cv2.setNumThreads(1)
    lab = _labeller(args.model, args.no_filter)
    ims, by, root = _images(Path(args.gt), args.limit)
    preds, scores, gts, sizes = [], [], [], []
    t0 = time.perf_counter()
    for im in ims:
        labels = lab.label(_read(root / im["file_name"]), min_score=0.0)
        preds.append(np.array([l.box_xyxy for l in labels], np.float64).reshape(-1, 4))
        scores.append(np.array([l.score for l in labels], np.float64))
        gts.append(np.array(by[im["id"]], np.float64).reshape(-1, 4))
        sizes.append((im["width"], im["height"]))
    dt = time.perf_counter() - t0
    thr = lab.model.score_threshold if args.conf is None else args.conf
    m = detection_metrics(preds, scores, gts, sizes_wh=sizes, conf_thr=thr)
    print(f"label f1 gt={args.gt} images={len(ims)} model={args.model or 'default'} filter={not args.no_filter} "
          f"score>={thr}: f1={m['f1']:.3f} precision={m['precision_pooled']:.3f} recall={m['recall_pooled']:.3f} "
          f"box_iou={m['iou_box'] or 0:.3f} (per-image P={m['precision'] or 0:.3f} R={m['recall'] or 0:.3f}; "
          f"AP50={m.get('ap50') or 0:.3f}; oracle best_conf={m['best_conf']} f1={m['best_f1'] or 0:.3f}; "
          f"{dt / len(ims):.3f} s/image)")
    if args.out:
        from harvestcli.core.label.scoring import boxes_dataset
        from harvestcli.core.io.formats.coco import save_coco

        ds = boxes_dataset(preds, scores=scores, sizes_wh=sizes, file_names=[im["file_name"] for im in ims])
        save_coco(Path(args.out), ds)


def run_speed(args: argparse.Namespace) -> None:
    import cv2

    cv2.setNumThreads(1)
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:  # pragma: no cover
        pass
    lab = _labeller(args.model, args.no_filter)
    gt = Path(args.gt) if args.gt else DATA / "applebbch81-dev" / "annotations.json"
    d = json.loads(gt.read_text())
    root = gt.parent if (gt.parent / d["images"][0]["file_name"]).is_file() else gt.parent / "images"
    images = [_read(root / im["file_name"]) for im in d["images"][: args.images]]
    assert all(i.shape[:2] == (640, 640) for i in images), "the benchmark wants 640x640 tiles"
    lab.label(images[0])  # warm-up (torch import, allocations)
    lab.times.__init__()

    def baseline(img: np.ndarray) -> int:
        gray = cv2.medianBlur(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY), 5)
        c = cv2.HoughCircles(gray, cv2.HOUGH_GRADIENT, dp=1.5, minDist=20, param1=100, param2=40, minRadius=10,
                             maxRadius=60)
        return 0 if c is None else len(c[0])

    baseline(images[0])
    results = {}
    for name, fn in (("baseline", baseline), ("label", lab.label)):
        best = float("inf")
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            for img in images:
                fn(img)
            best = min(best, (time.perf_counter() - t0) / len(images))
        results[name] = best
    total = sum(lab.times.seconds.values())
    shares = " ".join(f"{k}={v / total:.0%}" for k, v in lab.times.seconds.items())
    print(f"label speed images={len(images)} 640x640 threads=1 filter={not args.no_filter}: "
          f"{results['label']:.4f} s/image; baseline cv2.HoughCircles full image {results['baseline']:.4f} s/image; "
          f"ratio label/baseline = {results['label'] / results['baseline']:.2f}")
    print(f"label stage shares: {shares}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("split")
    s.add_argument("--data", type=Path, default=DATA, help="the folder holding applebbch81-dev and applebbch76-dev")
    s.add_argument("--out", type=Path, required=True)
    s.add_argument("--n-seed", type=int, default=10)
    s.add_argument("--n-val", type=int, default=10)
    s.add_argument("--seed", type=int, default=0)
    for name in ("speed", "f1"):
        p = sub.add_parser(name)
        p.add_argument("--model", default=None)
        p.add_argument("--no-filter", action="store_true")
        p.add_argument("--gt", default=None, required=name == "f1")
        p.add_argument("--limit", type=int, default=None)
        p.add_argument("--images", type=int, default=20)
        p.add_argument("--repeat", type=int, default=2)
        p.add_argument("--conf", type=float, default=None, help="score threshold (default: the model's fitted one)")
        p.add_argument("--out", default=None, help="f1: also write the labels as COCO (for `harvest evaluate`)")
    args = ap.parse_args()
    if args.cmd == "split":
        split(args.data, args.out, n_seed=args.n_seed, n_val=args.n_val, seed=args.seed)
    elif args.cmd == "speed":
        run_speed(args)
    else:
        run_f1(args)


if __name__ == "__main__":
    main()
