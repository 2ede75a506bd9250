"""`label --fit`'s choices on a few seed images (core/label/fit_model.py): a change of threshold or of weights is
taken only where the seed shows a gain beyond noise."""

from __future__ import annotations

import numpy as np

from harvestcli.core.label.fit_model import calibrate, significantly_better
from harvestcli.core.records import Annotation, Dataset, ImageEntry


def test_significantly_better_needs_a_gain_beyond_its_standard_error():
    base = np.array([0.8, 0.9, 1.0, 0.7, 0.9, 1.0, 0.8, 0.9, 1.0, 0.6])
    assert significantly_better(base + 0.1, base)  # every image gains: no noise at all
    assert not significantly_better(base, base)
    one_image = base.copy()
    one_image[0] += 0.1  # one image of ten gains: the mean gain is within its noise
    assert not significantly_better(one_image, base)
    assert not significantly_better(base - 0.1, base)
    mixed = base + np.array([0.2, -0.1, 0.2, -0.1, 0.2, -0.1, 0.2, -0.1, 0.2, -0.1])
    assert not significantly_better(mixed, base)
    with_nan = np.where(np.arange(10) == 3, np.nan, base + 0.1)
    assert significantly_better(with_nan, base)  # images without apples or labels are left out of the pairs
    assert not significantly_better(np.array([1.0]), np.array([0.0]))  # one image: no error to measure


def _dataset(n: int, scores_per_image):
    images = [ImageEntry(id=i + 1, file_name=f"{i}.png", width=100, height=100) for i in range(n)]
    gt, pred = [], []
    for i, scores in enumerate(scores_per_image):
        gt.append(Annotation(id=len(gt) + 1, image_id=i + 1, category_id=1, bbox_xywh=(10, 10, 20, 20)))
        for k, s in enumerate(scores):
            box = (10, 10, 20, 20) if k == 0 else (60, 60, 20, 20)  # the first is the apple, the others not
            pred.append(Annotation(id=len(pred) + 1, image_id=i + 1, category_id=1, bbox_xywh=box, score=s))
    cats = [{"id": 1, "name": "apple"}]
    return Dataset(images=images, annotations=gt, categories=cats), Dataset(images=images, annotations=pred,
                                                                            categories=cats)


def test_calibrate_keeps_the_start_threshold_unless_another_clearly_wins():
    # every image has a false label scoring 0.55: above 0.6 every image is right, at the start's 0.5 none is
    gt, pred = _dataset(8, [(0.9, 0.55)] * 8)
    t, per_image, figures = calibrate(gt, pred, start=0.5)
    assert 0.55 < t <= 0.9 and figures["f1"] == 1.0 and np.all(per_image == 1.0)
    # one image of eight has the false label: the best threshold gains within noise, the start is kept
    gt, pred = _dataset(8, [(0.9, 0.55)] + [(0.9,)] * 7)
    t, _, figures = calibrate(gt, pred, start=0.5)
    assert t == 0.5 and figures["best_threshold"] > 0.55
