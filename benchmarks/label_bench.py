"""Benchmark of `harvest label`: --method model (the default) on the bundled segmenter's test photos, and the
classical --method crcnn (speed on one core against a plain cv2.HoughCircles pass, and F1 on held-out photos).

--method model (issue #22):
    python3 benchmarks/label_bench.py model --set applebbch81 [--model M] [--limit N] [--threads 2]
    python3 benchmarks/label_bench.py model --set applebbch76
        labels the TEST photos of the bundled segmenter's real-tile split (scripts/train_default_segmenter.sh:
        split_by_photo of SET-dev/annotations.json, 70/15/15, seed 0: photos no bundled model was trained or
        selected on) with core/label/model_labeller.py as `harvest label` does (both views, masks, at the
        labeller's threshold: 0.5 for the bundled model, a --fit folder's calibrated one) and prints per-image F1
        at IoU 0.5 (core.metrics, the figures of `harvest evaluate`), pooled P/R, seconds per 640x640 image on
        --threads torch threads, the stage shares (pre, forward, post = decoding + masks + RLE, flip = the
        mirrored view for review.csv), and the ratio to the bare forward pass timed in the same run.
    Measured 2026-12-23 (bundled DaSNet-v2, threshold 0.5, no --fit; a 2-core machine shared with other jobs,
    load average ~7, so only the ratio is meaningful): applebbch81 123 test tiles per-image F1 0.872 (P 0.928,
    R 0.836); applebbch76 54 test tiles F1 0.734 (P 0.797, R 0.756); 4.4 s/image at 2 threads under that load,
    1.95x the bare forward pass timed in the same run (forward 46%, mirrored view 48%, decoding 6%).
    Unloaded (load average < 1, same day): 0.217-0.266 s/image, 2.3-2.5x the bare forward (0.087-0.115 s).
    --fit on 10 tiles of other (training-split) photos of one set, then measured the same way (2026-12-23:
    fit 174 s unloaded / 886 s at load ~7, threshold 0.59, cross-validated seed F1 0.954; applebbch81 test F1
    0.829 (P 0.873, R 0.820): LOWER than the unfitted 0.872, the schedule needs tuning for a same-orchard seed):
    python3 benchmarks/label_bench.py model-seed --set applebbch81 --out /tmp/lbm81/seed.json
    harvest label /tmp/lbm81/seed.json --fit /tmp/lbm81/seed.json --out /tmp/lbm81/fit
    python3 benchmarks/label_bench.py model --set applebbch81 --model /tmp/lbm81/fit

--method crcnn:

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
        from harvestcli.core.io.formats.coco import save_coco
        from harvestcli.core.label.scoring import boxes_dataset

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


def _test_split(name: str):
    """The bundled segmenter's real-tile split of SET-dev (by photo, 70/15/15, seed 0), parts as Datasets."""
    from harvestcli.core.io.formats.coco import load_coco
    from harvestcli.core.nn.data.detection import split_by_photo

    ds = load_coco(DATA / f"{name}-dev" / "annotations.json")
    return split_by_photo(ds, fractions={"train": 0.70, "val": 0.15, "test": 0.15}, seed=0)


def run_model_seed(args: argparse.Namespace) -> None:
    """seed.json: --n tiles, one from each of --n photos of the TRAIN part of the split (never the test photos)."""
    from dataclasses import replace

    from harvestcli.core.io.formats._common import image_source_path
    from harvestcli.core.io.formats.coco import save_coco
    from harvestcli.core.records import Dataset

    train = _test_split(args.set)["train"]
    rng = np.random.default_rng(args.seed)
    by_photo: dict[str, list] = {}
    for im in train.images:
        by_photo.setdefault(str(im.extra.get("photo", im.file_name)), []).append(im)
    photos = sorted(by_photo)
    pick = [by_photo[p][int(rng.integers(len(by_photo[p])))] for p in rng.choice(photos, args.n, replace=False)]
    ids = {im.id for im in pick}
    images = [replace(im, file_name=str(image_source_path(train, im).resolve())) for im in pick]
    anns = [a for a in train.annotations if a.image_id in ids]
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    save_coco(Path(args.out), Dataset(images=images, annotations=anns, categories=list(train.categories)))
    print(f"{args.out}: {len(images)} tiles of {len(images)} training photos of {args.set}, {len(anns)} boxes")


def run_model(args: argparse.Namespace) -> None:
    import torch

    from harvestcli.core.io.formats._common import image_source_path
    from harvestcli.core.label.model_labeller import ModelLabeller
    from harvestcli.core.metrics.detection import counts_at, match_images, summarise_counts
    from harvestcli.core.records import Annotation, Dataset

    torch.set_num_threads(args.threads)
    test = _test_split(args.set)["test"]
    images = test.images[: args.limit] if args.limit else test.images
    test = Dataset(images=images, annotations=[a for a in test.annotations if a.image_id in {i.id for i in images}],
                   categories=test.categories, root=test.root, info=test.info)
    lab = ModelLabeller.load(args.model, threshold=args.conf)
    pixels = [_read(image_source_path(test, im)) for im in images]
    lab.label(pixels[0])  # warm-up
    lab.times.__init__()
    anns = []
    t0 = time.perf_counter()
    for im, img in zip(images, pixels):
        for label in lab.label(img).labels:
            x0, y0, x1, y1 = label.box_xyxy
            anns.append(Annotation(id=len(anns) + 1, image_id=im.id, category_id=1,
                                   bbox_xywh=(x0, y0, x1 - x0, y1 - y0), score=label.score))
    per_image = (time.perf_counter() - t0) / len(images)
    batch, _ = lab.detector.preprocess([pixels[0]])
    t1 = time.perf_counter()
    for img in pixels[: min(10, len(pixels))]:
        lab.detector.forward(lab.detector.preprocess([img])[0])
    forward = (time.perf_counter() - t1) / min(10, len(pixels))
    gt = Dataset(images=test.images, annotations=[a for a in test.annotations if a.category_id == 1],
                 categories=test.categories)
    m = summarise_counts(counts_at(match_images(gt, Dataset(images=test.images, annotations=anns,
                                                            categories=test.categories), iou_thr=0.5),
                                   conf_thr=lab.threshold))
    total = sum(lab.times.seconds.values())
    shares = " ".join(f"{k}={v / total:.0%}" for k, v in lab.times.seconds.items())
    sizes = {img.shape[:2] for img in pixels}
    print(f"label model {args.set} test photos ({len(images)} tiles, {sorted(sizes)}) model={lab.weights.name} "
          f"threshold={lab.threshold:.2f}: per-image F1 {m['f1']:.3f} (P {m['precision']:.3f} R {m['recall']:.3f}; "
          f"pooled P {m['precision_pooled']:.3f} R {m['recall_pooled']:.3f})")
    print(f"label model speed threads={args.threads}: {per_image:.4f} s/image; bare forward {forward:.4f} s/image; "
          f"ratio label/forward = {per_image / forward:.2f}; stage shares: {shares}")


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
    m = sub.add_parser("model")
    m.add_argument("--set", choices=SETS, default="applebbch81")
    m.add_argument("--model", default=None, help="a harvest checkpoint or a `label --fit` folder (default: bundled)")
    m.add_argument("--conf", type=float, default=None)
    m.add_argument("--limit", type=int, default=None)
    m.add_argument("--threads", type=int, default=2)
    m = sub.add_parser("model-seed")
    m.add_argument("--set", choices=SETS, default="applebbch81")
    m.add_argument("--out", required=True)
    m.add_argument("--n", type=int, default=10)
    m.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    if args.cmd == "model":
        run_model(args)
    elif args.cmd == "model-seed":
        run_model_seed(args)
    elif args.cmd == "split":
        split(args.data, args.out, n_seed=args.n_seed, n_val=args.n_val, seed=args.seed)
    elif args.cmd == "speed":
        run_speed(args)
    else:
        run_f1(args)


if __name__ == "__main__":
    main()
