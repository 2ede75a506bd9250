"""Fixtures for the label-format tests: a small COCO dataset with real image files, written in tmp_path."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from harvestcli.core.io.formats.coco import mask_from_rle, rle_from_mask, save_coco
from harvestcli.core.records import Annotation, Dataset, ImageEntry


def disc(h: int, w: int, cx: float, cy: float, r: float) -> np.ndarray:
    yy, xx = np.mgrid[:h, :w]
    return (xx + 0.5 - cx) ** 2 + (yy + 0.5 - cy) ** 2 <= r * r


def build_dataset(root: Path, *, masks: bool = True, overlap: bool = False, scores: bool = True,
                  holes: bool = True) -> Dataset:
    """3 PNG images (64x48, 40x30, 64x48 in a sub-folder) with apples and a branch; float boxes; masks with a
    hole and a two-piece mask; non-overlapping unless `overlap`."""
    import cv2

    rng = np.random.default_rng(7)
    sizes = [("a.png", 64, 48), ("b.png", 40, 30), ("sub/c.png", 64, 48)]
    images, anns = [], []
    for i, (name, w, h) in enumerate(sizes, start=1):
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(root / name), rng.integers(0, 255, (h, w, 3), dtype=np.uint8))
        images.append(ImageEntry(id=i, file_name=name, width=w, height=h))
        objs = []
        m1 = disc(h, w, 12.3, 11.0, 7.5)
        if holes:
            m1 &= ~disc(h, w, 12.0, 11.0, 2.5)
        m2 = disc(h, w, 30.0, 20.0, 6.0) | disc(h, w, 20.0, 25.0, 3.0)  # two pieces
        if overlap:
            m2 |= disc(h, w, 16.0, 14.0, 5.0)
        objs.append((1, (4.25, 3.5, 16.5, 15.125), m1))
        objs.append((2, None, m2))
        objs.append((1, (1.0, 2.0, 3.0, 4.0), None))
        for k, (cat, box, m) in enumerate(objs):
            if box is None:
                ys, xs = np.nonzero(m)
                box = (float(xs.min()), float(ys.min()), float(xs.max() - xs.min() + 1), float(ys.max() - ys.min() + 1))
            anns.append(Annotation(id=len(anns) + 1, image_id=i, category_id=cat, bbox_xywh=box,
                                   score=(0.25 + 0.125 * k) if scores else None,
                                   rle=rle_from_mask(m) if (masks and m is not None) else None))
    return Dataset(images=images, annotations=anns, root=root)


@pytest.fixture
def coco_file(tmp_path):
    """Factory: write a COCO file with images under tmp_path/src; returns (path, Dataset)."""

    def make(**kwargs):
        root = tmp_path / "src"
        root.mkdir(exist_ok=True)
        ds = build_dataset(root, **kwargs)
        save_coco(root / "gt.json", ds)
        return root / "gt.json", ds

    return make


def by_key(ds: Dataset) -> dict[tuple[str, int], Annotation]:
    """Annotations keyed by (image file name, index within the image)."""
    names = {im.id: im.file_name for im in ds.images}
    out, count = {}, {}
    for a in ds.annotations:
        n = names[a.image_id]
        k = count.get(n, 0)
        count[n] = k + 1
        out[(n, k)] = a
    return out


def assert_same(a: Dataset, b: Dataset, *, boxes: bool = True, masks: bool = True, scores: bool = True) -> None:
    ka, kb = by_key(a), by_key(b)
    assert set(ka) == set(kb)
    for key, x in ka.items():
        y = kb[key]
        assert x.category_id == y.category_id, key
        if boxes:
            assert np.allclose(x.bbox_xywh, y.bbox_xywh, atol=0.01), (key, x.bbox_xywh, y.bbox_xywh)
        if masks:
            assert (x.rle is None) == (y.rle is None), key
            if x.rle is not None:
                assert np.array_equal(mask_from_rle(x.rle), mask_from_rle(y.rle)), key
        if scores:
            assert x.score == y.score, key


@pytest.fixture
def same():
    """assert_same(a, b, boxes=, masks=, scores=): annotations match per (image, index)."""
    return assert_same
