"""`--fit SEED.json`: learn the labeller from a few images with COCO apple boxes.

1. Pixel classes. At every pyramid level, apple samples are pixels near the centre of seed boxes large enough to
   hold the feature window at that level; the other classes come from pixels whose window misses every box:
   with named non-apple categories in the seed (boxes of "leaf", "branch", ...) those are the classes,
   otherwise the outside pixels are clustered by k-means into `n_other` (8) classes. Each class keeps
   `samples_per_class` samples (default 100; the thesis used 50-100) and gets a diagonal Gaussian mixture of
   `n_kernels` kernels in the PCA-reduced feature space.
2. Template: the average foreground map of the seed boxes (see refine.py).
3. ROI head (optional, torch): a small CNN trained on the seed boxes, jittered, vs. the labeller's own misses and
   random background: it drops non-fruit ROIs and regresses each ROI's box onto its fruit (roi_filter.py).
4. Patch band: the thesis keeps patches of 250-2000 px; the finest level's upper bound grows to the seed's
   95th-percentile apple box area when the seed's fruit are larger (photos taken closer, or a larger camera
   resolution), so the finest, sharpest foreground map handles every fruit size the seed shows and the coarser
   levels (bands x4 per level) add the larger ones, merged by NMS. Measured on orchard tiles whose apples are
   30-90 px across: candidates at IoU >= 0.5 with a fruit rise from 27 % to 40 % (benchmarks/label_bench.py).
5. Thresholds: the ROI filter's probability threshold (of `filter_grid`) and the NCC score threshold that
   together maximise the mean per-image F1 (IoU 0.5, by core.metrics) on the seed images. The filter is
   trained on those images, so its threshold is chosen in-sample; measured on held-out orchard tiles the seed
   F1 ranked the filter thresholds 0.3 .. 0.85 in the same order as the held-out F1 (best 0.7 on both).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from harvestcli.core.errors import InputError
from harvestcli.core.label.features import FEATURE_DIM, pyramid_features
from harvestcli.core.label.model import LabellerModel, LabellerParams
from harvestcli.core.label.pixels import PixelModel, fit_mixture, fit_pca
from harvestcli.core.label.refine import build_template
from harvestcli.core.label.scoring import best_threshold, box_iou
from harvestcli.core.records import CATEGORY_IDS


@dataclass(kw_only=True)
class SeedImage:
    key: str
    image: np.ndarray  # (H, W, 3) uint8 RGB
    boxes_xyxy: np.ndarray  # (N, 4) apple boxes in pixels
    other_boxes: dict[str, np.ndarray]  # named non-apple classes' boxes


@dataclass(kw_only=True)
class FitConfig:
    samples_per_class: int = 100
    n_other: int = 8
    n_kernels: int = 3
    pca_dim: int = 16
    train_filter: bool = True
    filter_epochs: int = 30
    threads: int = 2
    seed: int = 0
    learn_patch_band: bool = True  # grow the band's upper bound to the seed's fruit sizes (see the docstring)
    filter_grid: tuple[float, ...] = (0.5, 0.6, 0.7, 0.8, 0.9, 0.95)  # ROI-filter thresholds tried on the seed images


def load_seed(path: str | os.PathLike[str]) -> list[SeedImage]:
    """Images and boxes of a seed COCO file (file names relative to its folder, or its `images/` folder)."""
    from harvestcli.core.io.formats.coco import load_coco
    from harvestcli.core.io.images import read_color

    p = Path(path)
    ds = load_coco(p)
    names = {int(c["id"]): str(c.get("name", "")) for c in ds.categories}
    apple_ids = {cid for cid, name in names.items() if name == "apple"} or {CATEGORY_IDS["apple"]}
    by_image = ds.annotations_by_image()
    index = {id(a): i for i, a in enumerate(ds.annotations)}
    if not any(a.category_id in apple_ids for a in ds.annotations):
        raise InputError(p, "the seed holds no apple boxes: --fit needs a few images with their apples boxed")
    out: list[SeedImage] = []
    for im in ds.images:
        anns = by_image.get(im.id, [])
        if not anns:
            continue
        for a in anns:
            x0, y0, x1, y1 = a.box_xyxy
            if x0 < -1 or y0 < -1 or x1 > im.width + 1 or y1 > im.height + 1 or a.bbox_xywh[2] < 1 or a.bbox_xywh[3] < 1:
                raise InputError(p, f"annotations[{index[id(a)]}]: box {list(a.bbox_xywh)} is empty or outside image "
                                    f"{im.file_name!r} ({im.width}x{im.height})")
        from harvestcli.core.io.formats._common import image_source_path

        image_path = image_source_path(ds, im)  # honours the recorded info.image_root (a labels.json from label)
        if not image_path.is_file():
            raise InputError(p, f"image {im.file_name!r} not found next to the seed file (nor in its images/ folder)")
        image = read_color(image_path)
        if (image.shape[1], image.shape[0]) != (im.width, im.height):
            raise InputError(image_path, f"is {image.shape[1]}x{image.shape[0]} but the seed says {im.width}x{im.height}")
        apples = np.array([a.box_xyxy for a in anns if a.category_id in apple_ids], np.float64).reshape(-1, 4)
        others: dict[str, list] = {}
        for a in anns:
            if a.category_id not in apple_ids:
                others.setdefault(names.get(a.category_id) or f"class{a.category_id}", []).append(a.box_xyxy)
        out.append(SeedImage(key=im.file_name, image=image, boxes_xyxy=apples,
                             other_boxes={k: np.array(v, np.float64) for k, v in others.items()}))
    return out


def _box_mask(shape: tuple[int, int], boxes_xyxy: np.ndarray, *, scale: float, grow_px: float) -> np.ndarray:
    """(h, w) bool: level pixels covered by any box (full-res boxes scaled by 1/scale, grown by grow_px)."""
    mask = np.zeros(shape, bool)
    h, w = shape
    for x0, y0, x1, y1 in boxes_xyxy:
        a0 = max(0, int(np.floor(x0 / scale - grow_px)))
        b0 = max(0, int(np.floor(y0 / scale - grow_px)))
        a1 = min(w, int(np.ceil(x1 / scale + grow_px)))
        b1 = min(h, int(np.ceil(y1 / scale + grow_px)))
        mask[b0:b1, a0:a1] = True
    return mask


def _inner_pixels(boxes_xyxy: np.ndarray, *, scale: float, window_px: int, shape: tuple[int, int],
                  inner: float = 0.35) -> list[tuple[int, int]]:
    """Level pixels near the centres of boxes that can hold the feature window at this level."""
    h, w = shape
    out = []
    for x0, y0, x1, y1 in boxes_xyxy:
        bw, bh = (x1 - x0) / scale, (y1 - y0) / scale
        if min(bw, bh) < 0.8 * window_px:
            continue
        cx, cy = (x0 + x1) / 2 / scale, (y0 + y1) / 2 / scale
        rx, ry = max(0.5, inner * bw / 2), max(0.5, inner * bh / 2)
        for yy in range(int(np.floor(cy - ry)), int(np.ceil(cy + ry)) + 1):
            for xx in range(int(np.floor(cx - rx)), int(np.ceil(cx + rx)) + 1):
                if 0 <= yy < h and 0 <= xx < w:
                    out.append((yy, xx))
    return out


def _pick(rng: np.random.Generator, x: np.ndarray, n: int) -> np.ndarray:
    if len(x) <= n:
        return x
    return x[rng.choice(len(x), n, replace=False)]


def collect_samples(seeds: list[SeedImage], *, params: LabellerParams, config: FitConfig
                    ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Raw feature samples: (apple (n, F), {other class name: (n, F)}) pooled over images and levels."""
    rng = np.random.default_rng(config.seed)
    apple: list[np.ndarray] = []
    named: dict[str, list[np.ndarray]] = {}
    outside: list[np.ndarray] = []
    for seed in seeds:
        feats = pyramid_features(seed.image, window_px=params.window_px, scales=params.scales)
        for f, s in zip(feats, params.scales):
            shape = f.shape[:2]
            px = _inner_pixels(seed.boxes_xyxy, scale=s, window_px=params.window_px, shape=shape)
            if px:
                rows, cols = np.array(px).T
                apple.append(f[rows, cols])
            covered = _box_mask(shape, seed.boxes_xyxy, scale=s, grow_px=params.window_px / 2)
            for name, boxes in seed.other_boxes.items():
                inside = _box_mask(shape, boxes, scale=s, grow_px=0) & ~covered
                named.setdefault(name, []).append(_pick(rng, f[inside], 4 * config.samples_per_class))
                covered |= _box_mask(shape, boxes, scale=s, grow_px=0)
            if not seed.other_boxes:
                free = f[~covered]
                outside.append(_pick(rng, free, max(50, 3 * config.samples_per_class * config.n_other // len(seeds))))
    if not apple:
        raise InputError(None, "no seed box is large enough to sample apple pixels from (boxes under ~5 px)")
    apples = np.concatenate(apple)
    others: dict[str, np.ndarray] = {}
    if named:
        others = {k: np.concatenate(v) for k, v in named.items() if sum(len(x) for x in v)}
    else:
        pool = np.concatenate(outside) if outside else np.zeros((0, FEATURE_DIM), np.float32)
        if len(pool) < config.n_other * 10:
            raise InputError(None, "the seed images leave too little background outside their boxes to sample")
        others = _cluster(pool, k=config.n_other, seed=config.seed)
    return apples, others


def _cluster(pool: np.ndarray, *, k: int, seed: int) -> dict[str, np.ndarray]:
    """Split unnamed background samples into k classes with cv2.kmeans (standardised features)."""
    import cv2

    z = ((pool - pool.mean(0)) / (pool.std(0) + 1e-3)).astype(np.float32)
    cv2.setRNGSeed(seed)
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-3)
    _, assign, _ = cv2.kmeans(z, k, None, crit, 3, cv2.KMEANS_PP_CENTERS)
    assign = assign.ravel()
    return {f"background-{i + 1}": pool[assign == i] for i in range(k) if (assign == i).sum() >= 2}


def fit_pixel_model(apples: np.ndarray, others: dict[str, np.ndarray], *, config: FitConfig) -> PixelModel:
    rng = np.random.default_rng(config.seed)
    classes = {"apple": _pick(rng, apples, config.samples_per_class)}
    for name, x in others.items():
        classes[name] = _pick(rng, x, config.samples_per_class)
    pooled = np.concatenate(list(classes.values()))
    mean, std, proj = fit_pca(pooled, dim=config.pca_dim)
    names = list(classes)
    kc, km, kv = [], [], []
    for c, name in enumerate(names):
        z = ((classes[name] - mean) / std) @ proj
        means, variances = fit_mixture(z, n_kernels=config.n_kernels, seed=config.seed)
        kc += [c] * len(means)
        km.append(means)
        kv.append(variances)
    return PixelModel(class_names=names, feat_mean=mean, feat_std=std, projection=proj,
                      kernel_class=np.array(kc, np.int32), kernel_mean=np.concatenate(km).astype(np.float32),
                      kernel_var=np.concatenate(kv).astype(np.float32))


def _label_boxes(boxes: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(kept boxes, 0/1 labels, deltas to their seed box): a box is fruit when its centre lies in a seed box it
    overlaps by IoU >= 0.25, not fruit when it overlaps every seed box by IoU < 0.2; the boxes between are left
    out."""
    from harvestcli.core.label.roi_filter import box_deltas

    if not len(gt):
        return boxes, np.zeros(len(boxes), np.int64), np.zeros((len(boxes), 4), np.float32)
    iou = box_iou(boxes, gt)
    match, best = iou.argmax(axis=1), iou.max(axis=1)
    g = gt[match]
    cx, cy = (boxes[:, 0] + boxes[:, 2]) / 2, (boxes[:, 1] + boxes[:, 3]) / 2
    on_fruit = (cx >= g[:, 0]) & (cx <= g[:, 2]) & (cy >= g[:, 1]) & (cy <= g[:, 3])
    pos = on_fruit & (best >= 0.25)
    # not fruit below IoU 0.2, even when centred on a fruit: a box that small or large is not that fruit's label
    # (leaving such boxes out of the sample measured worse on held-out tiles: val F1 0.537 vs 0.557)
    keep = pos | (best < 0.2)
    return boxes[keep], pos[keep].astype(np.int64), box_deltas(boxes[keep], g[keep])


def _filter_sampler(seeds: list[SeedImage], labeller: Any, *, seed: int, jitter_per_box: int = 8):
    """`sample(epoch)` for roi_filter.train_filter: per seed box `jitter_per_box` copies shifted up to 0.45 and
    scaled up to e^0.5 times its size, the labeller's own candidates, and half as many random fruit-sized boxes
    as jittered ones; each labelled by _label_boxes and cropped."""
    from harvestcli.core.label.roi_filter import crops

    rng = np.random.default_rng(seed)
    prepared = []
    for s in seeds:
        fg = labeller.foreground_maps(s.image)
        cands = np.array([c.box_xyxy for c in labeller.candidates(s.image, fg)], np.float64).reshape(-1, 4)
        prepared.append((s.image, s.boxes_xyxy, cands))

    def sample(epoch: int):
        xs, ys, ds = [], [], []
        for image, gt, cands in prepared:
            H, W = image.shape[:2]
            boxes = [cands]
            if len(gt):
                side = np.maximum(gt[:, 2] - gt[:, 0], gt[:, 3] - gt[:, 1])
                k = np.repeat(np.arange(len(gt)), jitter_per_box)
                shift = rng.uniform(-0.45, 0.45, (len(k), 2)) * side[k, None]
                scale = np.exp(rng.uniform(-0.5, 0.5, len(k))) * side[k]
                aspect = np.exp(rng.normal(0, 0.1, len(k)))
                cx = (gt[k, 0] + gt[k, 2]) / 2 + shift[:, 0]
                cy = (gt[k, 1] + gt[k, 3]) / 2 + shift[:, 1]
                w, h = scale * aspect, scale / aspect
                boxes.append(np.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], axis=1))
                sizes = np.sqrt((gt[:, 2] - gt[:, 0]) * (gt[:, 3] - gt[:, 1]))
            else:
                sizes = np.array([48.0])
            n_random = max(8, len(gt) * jitter_per_box // 2)
            size = rng.choice(sizes, n_random) * np.exp(rng.normal(0, 0.3, n_random))
            x0 = -0.2 * size + rng.uniform(0, 1, n_random) * np.maximum(W - 0.6 * size, 1.0)
            y0 = -0.2 * size + rng.uniform(0, 1, n_random) * np.maximum(H - 0.6 * size, 1.0)
            boxes.append(np.stack([x0, y0, x0 + size, y0 + size], axis=1))
            kept, labels, deltas = _label_boxes(np.concatenate(boxes), gt)
            xs.append(crops(image, kept))
            ys.append(labels)
            ds.append(deltas)
        return np.concatenate(xs), np.concatenate(ys), np.concatenate(ds)

    return sample


def learned_patch_band(seeds: list[SeedImage], band: tuple[float, float]) -> tuple[float, float]:
    """The patch-area band with its upper bound raised to the seed's 95th-percentile apple box area."""
    boxes = np.concatenate([s.boxes_xyxy for s in seeds]) if seeds else np.zeros((0, 4))
    if not len(boxes):
        return band
    areas = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    return band[0], float(max(band[1], round(float(np.percentile(areas, 95)), -1)))


def fit(seed_path: str | os.PathLike[str], *, params: LabellerParams | None = None,
        config: FitConfig | None = None) -> LabellerModel:
    """Fit a labeller on a seed COCO file."""
    from harvestcli.core.label.pipeline import Labeller

    params = params or LabellerParams()
    config = config or FitConfig()
    seeds = load_seed(seed_path)
    if config.learn_patch_band:
        params = replace(params, patch_area_px=learned_patch_band(seeds, params.patch_area_px))
    try:
        apples, others = collect_samples(seeds, params=params, config=config)
    except InputError as err:
        raise InputError(seed_path, err.problem) from None
    pixels = fit_pixel_model(apples, others, config=config)
    model = LabellerModel(pixels=pixels, template=np.zeros((1, 1), np.float32), params=params)
    labeller = Labeller(model, use_filter=False)
    fine_maps = [labeller.foreground_maps(s.image)[0] for s in seeds]
    model.template = build_template(fine_maps, [s.boxes_xyxy for s in seeds], map_scale=params.scales[0])
    if config.train_filter:
        from harvestcli.core.label.roi_filter import train_filter

        sample = _filter_sampler(seeds, labeller, seed=config.seed)
        model.filter_state = train_filter(sample, epochs=config.filter_epochs, seed=config.seed, threads=config.threads)
    labeller = Labeller(model, use_filter=config.train_filter, threads=config.threads)
    gts = [s.boxes_xyxy for s in seeds]
    sizes = [(s.image.shape[1], s.image.shape[0]) for s in seeds]
    maps = [labeller.foreground_maps(s.image) for s in seeds]
    rois = [labeller.rois(s.image, fg, labeller.candidates(s.image, fg)) for s, fg in zip(seeds, maps)]
    best: tuple[float, float, float] | None = None  # (F1, filter threshold, score threshold)
    for filter_min_prob in (config.filter_grid if config.train_filter else (params.filter_min_prob,)):
        preds = [labeller.finish(r, image_size_wh=wh, filter_min_prob=filter_min_prob) for r, wh in zip(rois, sizes)]
        pb = [np.array([p.box_xyxy for p in ps], np.float64).reshape(-1, 4) for ps in preds]
        sc = [np.array([p.score for p in ps], np.float64) for ps in preds]
        thr, f1 = best_threshold(pb, sc, gts, sizes_wh=sizes)
        if best is None or f1 > best[0] + 1e-9:  # ties keep the lower filter threshold
            best = (f1, filter_min_prob, thr)
    assert best is not None
    fit_f1, filter_min_prob, model.score_threshold = best
    model.params = replace(params, filter_min_prob=filter_min_prob)
    model.info = {
        "seed": str(seed_path), "seed_images": len(seeds), "seed_boxes": int(sum(len(g) for g in gts)),
        "samples_per_class": config.samples_per_class, "n_kernels": config.n_kernels, "pca_dim": pixels.dim,
        "classes": {n: int((pixels.kernel_class == i).sum()) for i, n in enumerate(pixels.class_names)},
        "fit_f1_at_threshold": round(fit_f1, 4), "roi_filter": bool(config.train_filter),
    }
    return model
