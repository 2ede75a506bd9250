"""`harvest label --fit SEED.json` for `--method model`: adapt a harvest network to a new orchard from a few images.

    info = fit_labeller("seed.json", "runs/labels")   # -> runs/labels/labeller.pt + labeller.pt.json

1. The seed (COCO or any format harvest reads: apple boxes, masks optional) is checked: it must box at least one
   apple, and every image file must be found (InputError naming the file otherwise).
2. k-fold cross-validation across the seed images: for each fold the network is fine-tuned from the start
   weights on the other folds and the fold's images are predicted, so every seed image is predicted by a
   network that never saw it. The start weights predict every seed image too (they never trained on any).
3. A seed of 5-40 images measures F1 coarsely, so each choice keeps the default unless the seed shows a gain
   beyond noise: more than SIGNIFICANCE (2) standard errors of the paired per-image F1 difference.
   - The start weights' threshold: the one maximising mean per-image F1 (IoU 0.5) on the seed, where it beats
     their own operating point (their sidecar's threshold, else 0.5, the bundled models' calibrated point) by
     that much, else their own. The fine-tunes' threshold: the one maximising their held-out F1 (fine-tuning
     moves the scores' calibration, so the start's point is no default for them).
   - The weights: the fine-tuned ones where their held-out F1 beats the start weights' by that much (which also
     covers the fine-tunes' threshold being picked on the same images), else the start weights with theirs. On a seed from an orchard the network already knows, fine-tuning and
     moving the threshold both pull it towards ten images (measured on applebbch81: the start weights score
     0.967 on the ten seed tiles at 0.56 and 0.956 at their own 0.5, the fine-tunes 0.954 cross-validated; on
     the test photos 0.872 at 0.5, 0.856 at 0.56, 0.829 fine-tuned). `ModelFitConfig.keep_start=False` always
     fine-tunes. The images being labelled are never used.
4. Where fine-tuning wins, the network is fine-tuned on every seed image with the same schedule. Either way
   DIR/labeller.pt (a harvest checkpoint, loaded without pickle code) is saved beside DIR/labeller.pt.json: what
   it was fitted on, which weights were kept and why, the threshold, both sets of held-out figures, the schedule.

Training is harvest's own (`core.nn.train.train`): from the bundled DaSNet-v2 (or the --model checkpoint), the
training augmentation (crop at 50-150 %, flips, rotation, colour), each seed image repeated within an epoch, a
small learning rate, the backbone frozen for the first two thirds (DaSNet-v2's default with a warm start), no
validation split (the last epoch is kept). The schedule is chosen for 5-40 images: about
`IMAGE_STEPS` image presentations per training, whatever the number of images.
"""

from __future__ import annotations

import math
import shutil
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from harvestcli.core.errors import InputError
from harvestcli.core.label.model_labeller import (
    DEFAULT_THRESHOLD,
    SIDECAR_NAME,
    WEIGHTS_NAME,
    resolve_model_path,
)

# Image presentations per training (each seed image ~IMAGE_STEPS / n times). Chosen on a new orchard's validation
# photos (a LedNet trained on applebbch81 alone, fitted on 10 applebbch76 training tiles, scored on the 76
# validation photos, never the test ones; 2026-12-23): 480 steps F1 0.515 (threshold 0.33 from the folds, the
# folds' nets too unsure to set the final net's), 960 steps 0.568 (0.40; the photos' best 0.579 at 0.39), lr 1e-3
# instead of 3e-4 0.446 / 0.463. The start net scored 0.363. 960 fits 10 tiles in ~6.5 min on 2 cores.
IMAGE_STEPS = 960
WORK_DIR = ".fit"  # DIR/.fit/: the fold runs, removed when the fit is done


@dataclass(frozen=True, kw_only=True)
class ModelFitConfig:
    epochs: int | None = None  # None: 8 (see schedule)
    repeat: int | None = None  # each seed image this many times per epoch (None: see schedule)
    imgsz: int = 320  # the training crops' size
    infer_imgsz: int | None = None  # labelling size; None: the start model's own (its sidecar's, else the size its
    # checkpoint was validated at, else 2 x imgsz), so the start and the fine-tunes are compared, and then label,
    # at the size the start model works at
    batch: int = 4
    lr: float = 3e-4
    folds: int = 3
    threads: int | None = 2
    seed: int = 0
    device: str = "cpu"
    image_steps: int = IMAGE_STEPS
    keep_start: bool = True  # keep the start weights where fine-tuning does not beat them on the held-out folds

    def schedule(self, n_images: int) -> tuple[int, int]:
        """(epochs, repeat) for `n_images` training images: given epochs are passes over the seed (repeat 1
        unless given); by default 8 epochs, each showing every image about IMAGE_STEPS / n / 8 times."""
        if self.epochs is not None:
            return self.epochs, self.repeat or 1
        epochs = 8
        repeat = self.repeat or max(1, min(20, math.ceil(self.image_steps / max(1, n_images) / epochs)))
        return epochs, repeat


def load_seed(seed: str | Path):
    """The seed Dataset with absolute image paths; InputError (naming the seed) for no boxes or missing images."""
    from harvestcli.core.io.formats import load_dataset
    from harvestcli.core.train.data import _check_images, merge_datasets

    seed = Path(seed)
    if not seed.exists():
        raise InputError(seed, "no such seed file or folder (--fit wants a few images' apple boxes: COCO, CVAT, "
                         "LabelMe, VOC or YOLO)")
    ds = load_dataset(seed)
    if not ds.images:
        raise InputError(seed, "lists no images")
    apples = [a for a in ds.annotations if a.category_id == 1 and not a.iscrowd]
    if not apples:
        raise InputError(seed, "boxes no apples (the seed needs at least one apple box, category 1)")
    _check_images(ds, str(seed), category_ids=[1])
    return merge_datasets([ds])


def _subset(ds, image_ids: set[int]):
    from harvestcli.core.records import Dataset

    return Dataset(images=[im for im in ds.images if im.id in image_ids],
                   annotations=[a for a in ds.annotations if a.image_id in image_ids],
                   categories=list(ds.categories), root=ds.root)


def _write(ds, path: Path) -> Path:
    from harvestcli.core.io.formats.coco import save_coco

    path.parent.mkdir(parents=True, exist_ok=True)
    save_coco(path, ds)
    return path


def folds_of(n: int, k: int, *, seed: int) -> list[np.ndarray]:
    """k folds (index arrays) of n items, shuffled with `seed`; k is cut to n."""
    order = np.random.default_rng(seed).permutation(n)
    return [f for f in np.array_split(order, max(2, min(k, n))) if len(f)]


def _train_once(data: Path, out: Path, *, init: Path, config: ModelFitConfig, n_images: int,
                on_event: Callable[[dict[str, Any]], None] | None) -> Path:
    """Fine-tune from `init` on `data`; the last epoch's weights."""
    from harvestcli.core.nn.checkpoint import load_checkpoint
    from harvestcli.core.train.detector import TrainConfig, train

    mc = load_checkpoint(init)["model_config"]
    epochs, repeat = config.schedule(n_images)
    tc = TrainConfig(data=[str(data)] * repeat, out=str(out), model=mc.model, backbone=mc.backbone, width=mc.width,
                     init=str(init), epochs=epochs, batch=config.batch, imgsz=config.imgsz, val_imgsz=config.imgsz,
                     lr=config.lr, lr_decay=0.85, seed=config.seed, device=config.device, threads=config.threads,
                     val_fraction=0.0, neck_channels=mc.neck_channels, category_ids=list(mc.category_ids),
                     min_visible=0.25)
    copied: dict[str, int] = {}

    def cb(ev: dict[str, Any]) -> None:
        if ev["event"] == "init":
            copied.update(tensors=ev["tensors"], of=ev["of"])
        if on_event is not None:
            on_event(ev)

    train(tc, callback=cb)
    if copied and copied["tensors"] < copied["of"]:
        raise InputError(init, f"gives only {copied['tensors']} of the {copied['of']} tensors of a "
                         f"{mc.model} to fine-tune (another design than harvest trains)")
    return out / "weights" / "last.pt"


def _predict(weights: Path, ds, *, imgsz: int, device: str):
    """Predictions (a Dataset with `ds`'s image ids, scores down to 0.01) of `weights` on `ds`'s images."""
    import cv2

    from harvestcli.core.detect.predictor import Detector
    from harvestcli.core.io.formats._common import image_source_path
    from harvestcli.core.label.model_labeller import ModelLabeller
    from harvestcli.core.records import Annotation, Dataset

    lab = ModelLabeller.load(weights, threshold=0.01, imgsz=imgsz, device=device, margin=0.0)
    anns = []
    for im in ds.images:
        bgr = cv2.imread(str(image_source_path(ds, im)), cv2.IMREAD_COLOR)
        if bgr is None:
            raise InputError(image_source_path(ds, im), "cannot be read as an image")
        batch, params = lab.detector.preprocess([np.ascontiguousarray(bgr[..., ::-1])])
        raw = Detector.forward(lab.detector, batch)  # boxes only: the detection path alone
        boxes, scores, _ = Detector.postprocess(lab.detector, raw, params=params, sizes_hw=[bgr.shape[:2]])[0]
        for b, s in zip(np.asarray(boxes, np.float64), np.asarray(scores, np.float64)):
            anns.append(Annotation(id=len(anns) + 1, image_id=im.id, category_id=1,
                                   bbox_xywh=(b[0], b[1], b[2] - b[0], b[3] - b[1]), score=float(s)))
    return Dataset(images=list(ds.images), annotations=anns, categories=list(ds.categories), root=ds.root)


SIGNIFICANCE = 2.0  # standard errors of the paired per-image F1 difference a change must gain to be taken


def _matches(gt, pred):
    from harvestcli.core.metrics.detection import match_images

    return match_images(replace(gt, annotations=[a for a in gt.annotations if a.category_id == 1]), pred,
                        iou_thr=0.5)


def _figures(matches, threshold: float) -> tuple[np.ndarray, dict[str, Any]]:
    """Per-image F1 (NaN where an image has neither apples nor labels) and the summary figures at `threshold`."""
    from harvestcli.core.metrics.detection import counts_at, summarise_counts

    rows = counts_at(matches, conf_thr=float(threshold))
    s = summarise_counts(rows)
    per_image = np.array([np.nan if r.f1 is None else r.f1 for r in rows], np.float64)
    return per_image, {k: s.get(k) for k in ("f1", "precision", "recall", "f1_pooled")}


def significantly_better(a: np.ndarray, b: np.ndarray, *, k: float = SIGNIFICANCE) -> bool:
    """Whether per-image scores `a` beat `b` on the same images by more than k standard errors of their paired
    difference (a seed of a few images measures F1 coarsely: a change that gains less is noise)."""
    d = (a - b)[~(np.isnan(a) | np.isnan(b))]
    if len(d) < 2 or d.mean() <= 0:
        return False
    return bool(d.mean() > k * d.std(ddof=1) / np.sqrt(len(d)))


def best_threshold(gt, pred, *, grid: np.ndarray | None = None) -> tuple[float, dict[str, Any]]:
    """The score threshold maximising mean per-image F1 (IoU 0.5) of `pred` against `gt`, and its figures."""
    grid = np.round(np.arange(0.05, 0.951, 0.01), 2) if grid is None else grid
    matches = _matches(gt, pred)
    best_t, best = 0.5, None
    for t in grid:
        _, f = _figures(matches, float(t))
        if f.get("f1") is not None and (best is None or f["f1"] > best["f1"] + 1e-12):
            best_t, best = float(t), f
    return best_t, best or {k: None for k in ("f1", "precision", "recall", "f1_pooled")}


def calibrate(gt, pred, *, start: float) -> tuple[float, np.ndarray, dict[str, Any]]:
    """The threshold for `pred` on held-out `gt`: the best one where it beats `start` significantly (see
    significantly_better), else `start` (the network's own operating point, set on far more images than a seed).
    Returns (threshold, per-image F1, figures with `best_threshold`)."""
    matches = _matches(gt, pred)
    best_t, _ = best_threshold(gt, pred)
    at_start, _ = _figures(matches, start)
    at_best, _ = _figures(matches, best_t)
    t = best_t if significantly_better(at_best, at_start) else float(start)
    per_image, figures = _figures(matches, t)
    return t, per_image, {**figures, "best_threshold": best_t}


def fit_labeller(seed: str | Path, out: str | Path, *, init: str | Path | None = None,
                 config: ModelFitConfig | None = None, progress: bool | Callable[[float, str], None] = False,
                 ) -> dict[str, Any]:
    """Fit DIR/labeller.pt (+ sidecar) from `seed`, starting from `init` (None: the bundled segmenter; a folder
    or file as --model takes). `progress`: a function (fraction done, stage) or True for none here (the command
    renders it). Returns the sidecar's content plus `weights`."""
    from harvestcli.core.atomic import write_json
    from harvestcli.core.nn.checkpoint import load_checkpoint

    config = config or ModelFitConfig()
    out = Path(out)
    init_path, init_sidecar = resolve_model_path(init)
    ckpt = load_checkpoint(init_path)  # not a harvest checkpoint (or code in a pickle): refused before any work
    from harvestcli.core.detect.predictor import checkpoint_imgsz

    infer_imgsz = int(config.infer_imgsz or (init_sidecar or {}).get("imgsz") or checkpoint_imgsz(ckpt)
                      or config.imgsz * 2)
    ds = load_seed(seed)
    n = len(ds.images)
    work = out / WORK_DIR
    if work.exists():
        shutil.rmtree(work)
    folds = folds_of(n, config.folds, seed=config.seed) if n >= 2 else []
    runs = len(folds) + 1
    epochs, _ = config.schedule(n)
    report = progress if callable(progress) else None
    t0 = time.perf_counter()

    def tracker(run: int, stage: str) -> Callable[[dict[str, Any]], None]:
        def on_event(ev: dict[str, Any]) -> None:
            if report is not None and ev["event"] == "batch":
                done = (run + (ev["epoch"] - 1 + ev["batch"] / max(1, ev["batches"])) / epochs) / runs
                report(min(1.0, done), stage)
        return on_event

    ids = [im.id for im in ds.images]
    held_preds, held_ids = [], []
    for k, fold in enumerate(folds):
        test_ids = {ids[i] for i in fold}
        train_ds = _subset(ds, set(ids) - test_ids)
        data = _write(train_ds, work / f"fold{k + 1}" / "seed.json")
        w = _train_once(data, work / f"fold{k + 1}" / "run", init=init_path, config=config,
                        n_images=len(train_ds.images), on_event=tracker(k, f"cross-validation {k + 1}/{len(folds)}"))
        held_preds.append(_predict(w, _subset(ds, test_ids), imgsz=infer_imgsz, device=config.device))
        held_ids.append(test_ids)
    start = float((init_sidecar or {}).get("threshold", DEFAULT_THRESHOLD))
    if folds:
        from harvestcli.core.records import Dataset

        anns = [a for p in held_preds for a in p.annotations]
        pred = Dataset(images=list(ds.images), annotations=[replace(a, id=i + 1) for i, a in enumerate(anns)],
                       categories=list(ds.categories), root=ds.root)
        # the fine-tunes' scores are calibrated anew by the fine-tuning (their best threshold on the 76 seed moved
        # to 0.78): the start's operating point means nothing to them, so they take their best one
        threshold, cv = best_threshold(ds, pred)
        per_tuned, _ = _figures(_matches(ds, pred), threshold)
        start_threshold, per_start, cv_start = calibrate(
            ds, _predict(init_path, ds, imgsz=infer_imgsz, device=config.device), start=start)
        tuned_wins = significantly_better(per_tuned, per_start)
    else:
        threshold, cv = start, {"f1": None, "precision": None, "recall": None, "f1_pooled": None}
        start_threshold, cv_start, tuned_wins = start, dict(cv), True
    keep_start = config.keep_start and not tuned_wins
    if keep_start:
        w, threshold = init_path, start_threshold
        kept = (f"start weights: on the held-out seed folds fine-tuning scores per-image F1 {cv['f1']:.3f}, the "
                f"start weights {cv_start['f1']:.3f} (fine-tuning must gain {SIGNIFICANCE:g} standard errors)")
    else:
        data = _write(ds, work / "all" / "seed.json")
        w = _train_once(data, work / "all" / "run", init=init_path, config=config, n_images=n,
                        on_event=tracker(len(folds), "fit"))
        kept = ("fine-tuned weights: no held-out folds to compare with the start weights" if cv["f1"] is None else
                f"fine-tuned weights: per-image F1 {cv['f1']:.3f} on the held-out seed folds, the start weights "
                f"{cv_start['f1']:.3f}")
    out.mkdir(parents=True, exist_ok=True)
    weights = out / WEIGHTS_NAME
    from harvestcli.core.atomic import atomic_path

    with atomic_path(weights) as tmp:
        shutil.copyfile(w, tmp)
    schedule_epochs, repeat = config.schedule(n)
    info = {
        "format": "harvestcli-labeller", "version": 1, "method": "model",
        "seed": str(Path(seed).resolve()), "seed_images": n,
        "seed_boxes": sum(1 for a in ds.annotations if a.category_id == 1 and not a.iscrowd),
        "seed_masks": sum(1 for a in ds.annotations if a.category_id == 1 and a.rle is not None),
        "seed_files": [im.file_name for im in ds.images],
        "init": str(init_path), "init_threshold": (init_sidecar or {}).get("threshold"),
        "threshold": threshold, "imgsz": infer_imgsz,
        "kept": "start" if keep_start else "fine-tuned", "kept_why": kept,
        "cv": {"folds": len(folds), "iou": 0.5, **cv},
        "cv_start": {"threshold": start_threshold, **cv_start},
        "schedule": {**{k: v for k, v in asdict(config).items() if k not in ("device",)}, "epochs": schedule_epochs,
                     "repeat": repeat},
        "fit_s": round(time.perf_counter() - t0, 1),
    }
    write_json(out / SIDECAR_NAME, info, indent=2)
    shutil.rmtree(work, ignore_errors=True)
    if report is not None:
        report(1.0, "fit")
    return {**info, "weights": str(weights)}


__all__ = ["ModelFitConfig", "best_threshold", "calibrate", "fit_labeller", "folds_of", "load_seed",
           "significantly_better"]
