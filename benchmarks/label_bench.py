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
        --threads torch threads, the stage shares (pre, forward = the network without its branch head, post =
        decoding + the labels' masks + RLE, flip = the mirrored 3/4-size view for review.csv), and the ratio to
        the bare full forward pass (`harvest segment`'s, branch head included) timed in the same run.
    Measured 2026-12-23, unloaded (load average ~1.5, this script alone): applebbch81 123 test tiles F1 0.872
    (P 0.928 R 0.836), 0.170 s/image at 2 threads, 1.66x the bare full forward (0.103 s); shares forward 56%,
    post 9%, flip 35%. Before the branch head was left out and the mirrored view shrunk (same day, same machine):
    0.256 s/image (forward 48%, flip 44%). The machine's speed drifts by up to 1.4x between runs minutes apart
    (the bare forward measured 0.103-0.157 s); read the ratio.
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

    python3 benchmarks/label_bench.py review --set applebbch81 --out /tmp/rev81
        point 3 of #22: `harvest label` on the test photos (labels.json + review.csv), then a simulated person
        corrects the first 10% of review.csv's images (their labels replaced by the ground truth): the errors
        (false positives + misses at IoU 0.5) that fixes, against 10% random images (mean of 5 draws), and the ratio.
    python3 benchmarks/label_bench.py curve --set applebbch76 --model RUN/weights/best.pt --out /tmp/curve76
        point 2 of #22 (a new orchard): a network trained WITHOUT --set's photos, `harvest label TEST --fit
        seed_N.json` for N = 0, 5, 10, 20, 40 tiles of --set's training photos (one tile per photo, nested draws),
        per-image F1 on --set's test photos, fit seconds; the same for `--method crcnn`; OUT/label_curve.png and
        OUT/label_curve.json. A LedNet trained on applebbch81 alone (the default detector's split and recipe, 81
        only, float32 on this CPU: bf16 autocast is ~5x slower without AVX-512-bf16):
        harvest train SPLITS/applebbch81-dev-train.json --val SPLITS/applebbch81-dev-val.json --out RUN \
            --model lednet --backbone lwnet --epochs 20 --batch 8 --imgsz 320 --val-imgsz 384 --lr 1e-3 --seed 0 \
            --workers 1 --threads 1 --init none
        (SPLITS: step 1 of scripts/train_default_detector.sh.) Then calibrated as the recipe's step 3 does, on the
        81 validation photos alone (objectness offset 0.447): val81 F1 0.779, test81 0.784, test76 0.443.
    Measured 2026-12-23 (that net as RUN/weights/best_calibrated.pt, a quiet 2-core machine, --threads 2):
        method  N=  0  N=  5  N= 10  N= 20  N= 40
        model   0.443  0.443  0.571  0.580  0.601   fit s: 145 361 369 349  (N=5: start kept; others fine-tuned,
                                                                           thresholds 0.42, 0.36, 0.42)
        crcnn       -  0.410  0.451  0.499  0.496   fit s: 45 105 216 465
        (docs/label_curve.png). N = 10 gains +0.128 over N = 0 (target +0.10), fitted in 361 s (target <= 600).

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



def _abs_split(name: str, part: str, out: Path) -> Path:
    """SET's split PART (the bundled models' photo split) as a COCO file with absolute image paths."""
    from dataclasses import replace

    from harvestcli.core.io.formats._common import image_source_path
    from harvestcli.core.io.formats.coco import save_coco
    from harvestcli.core.records import Dataset

    ds = _test_split(name)[part]
    images = [replace(im, file_name=str(image_source_path(ds, im).resolve())) for im in ds.images]
    out.parent.mkdir(parents=True, exist_ok=True)
    save_coco(out, Dataset(images=images, annotations=list(ds.annotations), categories=list(ds.categories)))
    return out


def _harvest(*args: object) -> tuple[float, dict]:
    """Run `harvest ARGS --json` (a subprocess, as a user would); its wall seconds and JSON summary. Exits on
    failure."""
    import subprocess

    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "harvestcli", *map(str, args), "--no-progress", "--json"],
                       capture_output=True, text=True)
    if r.returncode:
        sys.exit(f"harvest {' '.join(map(str, args))} failed ({r.returncode}): {r.stderr.strip()[-800:]}")
    return time.perf_counter() - t0, json.loads(r.stdout.strip().splitlines()[-1])


def _per_image_errors(gt_path: Path, labels_path: Path) -> tuple[dict[str, int], dict]:
    """File name -> false positives + misses (IoU 0.5) of a label folder's labels.json against the GT, and the
    per-image F1 figures (core.metrics, every label in the file: they are already thresholded)."""
    from harvestcli.core.io.formats.coco import load_coco
    from harvestcli.core.metrics.detection import counts_at, match_images, summarise_counts
    from harvestcli.core.records import Dataset

    gt, lab = load_coco(gt_path), load_coco(labels_path)
    by_name = {Path(im.file_name).name: im.id for im in gt.images}
    assert len(by_name) == len(gt.images), "tile names must be unique within a split"
    remap = {im.id: by_name[Path(im.file_name).name] for im in lab.images}
    from dataclasses import replace

    pred = Dataset(images=gt.images, categories=gt.categories,
                   annotations=[replace(a, image_id=remap[a.image_id], score=1.0 if a.score is None else a.score)
                                for a in lab.annotations if a.category_id == 1])
    apples = Dataset(images=gt.images, categories=gt.categories,
                     annotations=[a for a in gt.annotations if a.category_id == 1])
    rows = counts_at(match_images(apples, pred, iou_thr=0.5), conf_thr=0.0)
    names = {im.id: Path(im.file_name).name for im in gt.images}
    errors = {names[r.image_id]: (r.n_pred - r.tp) + (r.n_gt - r.tp) for r in rows}
    return errors, summarise_counts(rows)


def run_review(args: argparse.Namespace) -> None:
    """Issue #22 point 3: a simulated person corrects the first k = --share of review.csv's images (their labels
    replaced by the ground truth); errors fixed (false positives + misses) against k random images (mean of
    --draws draws)."""
    import csv

    out = Path(args.out)
    gt = _abs_split(args.set, "test", out / "test.json")
    labels = out / "labels"
    if not (labels / "labels.json").is_file():
        extra = ["--model", args.model] if args.model else []
        dt, _ = _harvest("label", gt, "--out", labels, *extra, "--workers", args.threads)
        print(f"harvest label {gt.name} ({args.set} test photos): {dt:.0f} s")
    errors, figures = _per_image_errors(gt, labels / "labels.json")
    with (labels / "review.csv").open() as f:
        order = [Path(row["file_name"]).name for row in csv.DictReader(f)]
    assert sorted(order) == sorted(errors), "review.csv must list every labelled image once"
    n = len(order)
    k = max(1, round(args.share * n))
    total = sum(errors.values())
    fixed_review = sum(errors[name] for name in order[:k])
    rng = np.random.default_rng(args.seed)
    draws = [sum(errors[order[i]] for i in rng.choice(n, k, replace=False)) for _ in range(args.draws)]
    fixed_random = float(np.mean(draws))
    ratio = fixed_review / fixed_random if fixed_random else float("inf")
    print(f"label review {args.set} test photos: {n} images, per-image F1 {figures['f1']:.3f}, {total} errors "
          f"(false positives + misses at IoU 0.5)")
    print(f"label review k={k} ({args.share:.0%}): review.csv's first k fix {fixed_review} errors "
          f"({fixed_review / max(1, total):.0%}), random k fix {fixed_random:.1f} (draws {draws}): "
          f"ratio {ratio:.2f} (target >= 1.5)")


def _nested_seeds(name: str, ns: list[int], out: Path, *, seed: int) -> dict[int, Path]:
    """seed_N.json for each N: N tiles, one from each of N training photos of SET, nested (seed_5 within seed_10
    ...), so the curve moves by the added tiles and not by a new draw. The tile of a photo is its most-boxed one."""
    from dataclasses import replace

    from harvestcli.core.io.formats._common import image_source_path
    from harvestcli.core.io.formats.coco import save_coco
    from harvestcli.core.records import Dataset

    train = _test_split(name)["train"]
    count: dict[int, int] = {}
    for a in train.annotations:
        count[a.image_id] = count.get(a.image_id, 0) + 1
    by_photo: dict[str, list] = {}
    for im in train.images:
        by_photo.setdefault(str(im.extra.get("photo", im.file_name)), []).append(im)
    photos = list(np.random.default_rng(seed).permutation(sorted(by_photo)))
    if max(ns) > len(photos):
        sys.exit(f"{name} has {len(photos)} training photos, fewer than N = {max(ns)}")
    picks = [max(by_photo[p], key=lambda im: (count.get(im.id, 0), im.file_name)) for p in photos[: max(ns)]]
    files = {}
    for n in ns:
        ids = {im.id for im in picks[:n]}
        images = [replace(im, file_name=str(image_source_path(train, im).resolve())) for im in picks[:n]]
        files[n] = out / f"seed_{n}.json"
        save_coco(files[n], Dataset(images=images, annotations=[a for a in train.annotations if a.image_id in ids],
                                    categories=list(train.categories)))
    return files


def run_curve(args: argparse.Namespace) -> None:
    """Issue #22 point 2: a model trained without SET, `--fit` on N = --ns seed tiles of SET's training photos,
    labels of SET's test photos scored per image (IoU 0.5); one line per method (model from --model, crcnn from
    its untouched classical fit), printed and drawn as OUT/label_curve.png."""
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    gt = _abs_split(args.set, "test", out / "test.json")
    ns = sorted({int(x) for x in args.ns.split(",")})
    seeds = _nested_seeds(args.set, ns, out, seed=args.seed)
    results: dict[str, list[dict]] = {}
    methods = [m for m in args.methods.split(",") if m]
    for method in methods:
        rows = results.setdefault(method, [])
        # crcnn has no N = 0 of this orchard's own: its built-in model was fitted on seed tiles of both sets
        for n in ([0] if method == "model" else []) + ns:
            d = out / method / f"n{n}"
            extra = ["--method", method]
            if method == "model":
                extra += ["--model", args.model] if args.model else []
            if n:
                extra += ["--fit", seeds[n]]
            side = d / ("labeller.pt.json" if method == "model" else "labeller.json")
            if not (d / "labels.json").is_file():
                wall, summary = _harvest("label", gt, "--out", d, *extra, "--workers", args.threads)
                (d / "bench.json").write_text(json.dumps({"wall_s": wall, "summary": summary}))
                print(f"  {method} N={n}: {wall:.0f} s", flush=True)
            info = json.loads(side.read_text()) if n and side.is_file() else {}
            ran = json.loads((d / "bench.json").read_text()) if (d / "bench.json").is_file() else {}
            fit_s, kept = ran.get("summary", {}).get("fit_s"), info.get("kept")
            _, fig = _per_image_errors(gt, d / "labels.json")
            rows.append({"n": n, "f1": fig["f1"], "precision": fig["precision"], "recall": fig["recall"],
                         "fit_s": fit_s, "kept": kept, "threshold": info.get("threshold")})
    print(f"label curve: {args.set} test photos ({gt}), seeds from its training photos; model="
          f"{args.model or 'bundled'}")
    print("method  " + "  ".join(f"N={n:>3}" for n in [0, *ns]))
    for method, rows in results.items():
        by_n = {r["n"]: r for r in rows}
        print(f"{method:<7} " + "  ".join(f"{by_n[n]['f1']:.3f}" if n in by_n else "    -" for n in [0, *ns])
              + "   fit s: " + " ".join(str(by_n[n]["fit_s"]) for n in ns if n in by_n))
    (out / "label_curve.json").write_text(json.dumps({"set": args.set, "model": args.model, "results": results},
                                                     indent=1))
    _draw_curve(out / "label_curve.png", results, ns=[0, *ns], set_name=args.set)
    print(f"drawn: {out / 'label_curve.png'}")


def _draw_curve(path: Path, results: dict[str, list[dict]], *, ns: list[int], set_name: str) -> None:
    """F1 against N, one line per method (cv2: the project draws its charts without matplotlib)."""
    import cv2

    w, h, left, right, top, bottom = 720, 480, 70, 50, 50, 60
    img = np.full((h, w, 3), 255, np.uint8)
    x_of = lambda n: int(left + (w - left - right) * n / max(ns))  # noqa: E731
    y_of = lambda f: int(h - bottom - (h - top - bottom) * f)  # noqa: E731
    font = cv2.FONT_HERSHEY_SIMPLEX
    for f in np.arange(0, 1.01, 0.2):
        cv2.line(img, (left, y_of(f)), (w - right, y_of(f)), (225, 225, 225), 1)
        cv2.putText(img, f"{f:.1f}", (left - 40, y_of(f) + 5), font, 0.45, (60, 60, 60), 1, cv2.LINE_AA)
    for n in ns:
        cv2.line(img, (x_of(n), h - bottom), (x_of(n), h - bottom + 5), (60, 60, 60), 1)
        cv2.putText(img, str(n), (x_of(n) - 8, h - bottom + 22), font, 0.45, (60, 60, 60), 1, cv2.LINE_AA)
    cv2.rectangle(img, (left, top), (w - right, h - bottom), (60, 60, 60), 1)
    cv2.putText(img, "seed tiles labelled by hand (--fit N)", (left + 150, h - 12), font, 0.5, (0, 0, 0), 1,
                cv2.LINE_AA)
    cv2.putText(img, f"harvest label on a new orchard: per-image F1 on {set_name} test photos", (left, 30), font,
                0.55, (0, 0, 0), 1, cv2.LINE_AA)
    colours = {"model": (180, 100, 30), "crcnn": (40, 120, 230)}
    names = {"model": "--method model (network fine-tuned)", "crcnn": "--method crcnn (thesis)"}
    for k, (method, rows) in enumerate(results.items()):
        c = colours.get(method, (90, 90, 90))
        pts = np.array([(x_of(r["n"]), y_of(r["f1"])) for r in rows], np.int32)
        cv2.polylines(img, [pts], False, c, 2, cv2.LINE_AA)
        for (x, y), r in zip(pts, rows):
            cv2.circle(img, (int(x), int(y)), 4, c, -1, cv2.LINE_AA)
            cv2.putText(img, f"{r['f1']:.2f}", (int(x) + 5, int(y) - 8), font, 0.4, c, 1, cv2.LINE_AA)
        ly = h - bottom - 20 - 22 * k
        cv2.line(img, (w - right - 300, ly), (w - right - 270, ly), c, 2)
        cv2.putText(img, names.get(method, method), (w - right - 262, ly + 5), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.imwrite(str(path), img)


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
    r = sub.add_parser("review")
    r.add_argument("--set", choices=SETS, default="applebbch81")
    r.add_argument("--model", default=None)
    r.add_argument("--out", required=True, help="work folder (labels kept: a rerun only re-scores)")
    r.add_argument("--share", type=float, default=0.10)
    r.add_argument("--draws", type=int, default=5)
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--threads", type=int, default=2)
    c = sub.add_parser("curve")
    c.add_argument("--set", choices=SETS, default="applebbch76")
    c.add_argument("--model", default=None, help="a checkpoint trained WITHOUT --set's photos")
    c.add_argument("--out", required=True, help="work folder (finished points are kept: a rerun continues)")
    c.add_argument("--ns", default="5,10,20,40")
    c.add_argument("--methods", default="model,crcnn")
    c.add_argument("--seed", type=int, default=0)
    c.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    if args.cmd == "review":
        run_review(args)
    elif args.cmd == "curve":
        run_curve(args)
    elif args.cmd == "model":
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
