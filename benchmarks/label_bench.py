"""Benchmark of `harvest label`: speed on one core against a plain cv2.HoughCircles pass, and F1 on held-out photos.

    python3 benchmarks/label_bench.py split --data ../shared/data/orchard-rgb/applebbch81-dev --out /tmp/lb81
        writes /tmp/lb81/seed.json (10 tiles, one from each of 10 photos) and /tmp/lb81/heldout.json (every tile
        of the other photos), with an images/ link to the dataset's images.
    python3 benchmarks/label_bench.py speed [--model M] [--images N]
        seconds per 640x640 image on ONE core (cv2 and torch at one thread), stage shares, ratio to the baseline.
    python3 benchmarks/label_bench.py f1 --gt /tmp/lb81/heldout.json [--model M] [--limit N]
        per-image F1 at IoU 0.5 of the labels (scores thresholded at the model's fitted threshold) and box IoU of
        matched labels.

The split is by photo (tiles of one photo overlap by 30 %), never by tile.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
DATA = REPO.parent / "shared" / "data" / "orchard-rgb"


def split(data: Path, out: Path, *, n_seed: int, seed: int) -> None:
    d = json.loads((data / "annotations.json").read_text())
    photos = sorted({im["photo"] for im in d["images"]})
    rng = np.random.default_rng(seed)
    seed_photos = set(rng.choice(photos, n_seed, replace=False).tolist())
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

    def subset(ids: set[int], name: str) -> None:
        ims = [dict(im, file_name=f"images/{im['file_name']}") for im in d["images"] if im["id"] in ids]
        anns = [a for a in d["annotations"] if a["image_id"] in ids]
        (out / name).write_text(json.dumps({"info": d.get("info", {}), "images": ims, "annotations": anns,
                                            "categories": d["categories"]}))
        print(f"{name}: {len(ims)} images, {len(anns)} boxes")

    held = {im["id"] for im in d["images"] if im["photo"] not in seed_photos}
    subset(seed_ids, "seed.json")
    subset(held, "heldout.json")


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


def f1_local(pred: list[np.ndarray], gt: list[np.ndarray], iou_thr: float = 0.5) -> tuple[float, float, float, float]:
    """(mean per-image F1, pooled precision, pooled recall, mean IoU of matched boxes); preds sorted by score."""
    from harvestcli.core.label.fit import box_iou

    f1s, tp_all, np_all, ng_all, ious = [], 0, 0, 0, []
    for pb, gb in zip(pred, gt):
        tp = 0
        if len(pb) and len(gb):
            m = box_iou(pb, gb)
            used = np.zeros(len(gb), bool)
            for row in m:
                row = np.where(used, -1.0, row)
                j = int(row.argmax())
                if row[j] >= iou_thr:
                    used[j] = True
                    tp += 1
                    ious.append(row[j])
        f1s.append(1.0 if len(pb) + len(gb) == 0 else 2 * tp / (len(pb) + len(gb)))
        tp_all, np_all, ng_all = tp_all + tp, np_all + len(pb), ng_all + len(gb)
    return float(np.mean(f1s)), tp_all / max(np_all, 1), tp_all / max(ng_all, 1), float(np.mean(ious)) if ious else 0.0


def run_f1(args: argparse.Namespace) -> None:
    import cv2

    cv2.setNumThreads(1)
    lab = _labeller(args.model, args.no_filter)
    ims, by, root = _images(Path(args.gt), args.limit)
    preds, gts = [], []
    t0 = time.perf_counter()
    for im in ims:
        labels = lab.label(_read(root / im["file_name"]))
        preds.append(np.array([l.box_xyxy for l in labels], np.float64).reshape(-1, 4))
        gts.append(np.array(by[im["id"]], np.float64).reshape(-1, 4))
    dt = time.perf_counter() - t0
    f1, p, r, iou = f1_local(preds, gts)
    print(f"label f1 gt={args.gt} images={len(ims)} model={args.model or 'default'} filter={not args.no_filter} "
          f"score>={lab.model.score_threshold}: f1={f1:.3f} precision={p:.3f} recall={r:.3f} box_iou={iou:.3f} "
          f"({dt / len(ims):.3f} s/image)")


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
    s.add_argument("--data", type=Path, default=DATA / "applebbch81-dev")
    s.add_argument("--out", type=Path, required=True)
    s.add_argument("--n-seed", type=int, default=10)
    s.add_argument("--seed", type=int, default=0)
    for name in ("speed", "f1"):
        p = sub.add_parser(name)
        p.add_argument("--model", default=None)
        p.add_argument("--no-filter", action="store_true")
        p.add_argument("--gt", default=None, required=name == "f1")
        p.add_argument("--limit", type=int, default=None)
        p.add_argument("--images", type=int, default=20)
        p.add_argument("--repeat", type=int, default=2)
    args = ap.parse_args()
    if args.cmd == "split":
        split(args.data, args.out, n_seed=args.n_seed, seed=args.seed)
    elif args.cmd == "speed":
        run_speed(args)
    else:
        run_f1(args)


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    main()
