"""Augmentation determinism and box bookkeeping; photo splits; letterbox."""

from __future__ import annotations

import numpy as np
import pytest

from harvestcli.core.io.formats import load_dataset
from harvestcli.core.nn.data.detection import (
    AugmentConfig,
    TrainDataset,
    augment,
    epoch_order,
    inference_shape,
    letterbox,
    mosaic,
    samples_from_dataset,
    split_by_photo,
)


def _image_with_box():
    img = np.full((200, 300, 3), 40, np.uint8)
    img[50:100, 120:170] = (220, 30, 30)  # a 50x50 red square
    return img, np.array([[120.0, 50, 170, 100]], np.float32), np.array([0])


def test_augment_is_deterministic_per_seed_epoch_index(tiny_dataset):
    ds = load_dataset(tiny_dataset)
    samples = samples_from_dataset(ds, category_ids=[1])
    a = TrainDataset(samples, imgsz=64, seed=3)
    b = TrainDataset(samples, imgsz=64, seed=3)
    for epoch in (0, 1):
        a.set_epoch(epoch)
        b.set_epoch(epoch)
        for i in range(len(samples)):
            (ia, ta), (ib, tb) = a[i], b[i]
            assert np.array_equal(ia.numpy(), ib.numpy()) and np.array_equal(ta.numpy(), tb.numpy())
    a.set_epoch(0)
    b.set_epoch(5)
    assert any(not np.array_equal(a[i][0].numpy(), b[i][0].numpy()) for i in range(len(samples)))
    assert epoch_order(10, seed=1, epoch=2) == epoch_order(10, seed=1, epoch=2) != epoch_order(10, seed=1, epoch=3)


def test_augment_boxes_follow_the_object():
    img, boxes, cls = _image_with_box()
    aug = AugmentConfig(brightness=0, contrast=0, saturation=0)
    for seed in range(20):
        out, b, c = augment(img, boxes, cls, rng=np.random.default_rng(seed), imgsz=128, aug=aug)
        assert out.shape == (128, 128, 3) and out.dtype == np.uint8
        assert (b >= 0).all() and (b <= 128).all() and len(b) == len(c)
        for x1, y1, x2, y2 in b:
            # the box centre lies on red pixels, and the box is mostly red
            cx, cy = int((x1 + x2) / 2), int((y1 + y2) / 2)
            assert out[min(cy, 127), min(cx, 127), 0] > 150
            patch = out[int(y1) + 1:int(y2) - 1, int(x1) + 1:int(x2) - 1]
            if patch.size:
                assert (patch[..., 0] > 150).mean() > 0.7


def test_mosaic_boxes_follow_the_objects():
    # four images, each with one red square: every box the mosaic keeps lies on red pixels
    parts = [_image_with_box() for _ in range(4)]
    aug = AugmentConfig(brightness=0, contrast=0, saturation=0, rotate_p=0)
    kept = 0
    for seed in range(20):
        out, b, c = mosaic(parts, rng=np.random.default_rng(seed), imgsz=128, aug=aug)
        assert out.shape == (128, 128, 3) and out.dtype == np.uint8
        assert (b >= 0).all() and (b <= 128).all() and len(b) == len(c)
        kept += len(b)
        for x1, y1, x2, y2 in b:
            patch = out[int(y1) + 1:int(y2) - 1, int(x1) + 1:int(x2) - 1]
            if patch.size:
                assert (patch[..., 0] > 150).mean() > 0.7
    assert kept > 20  # more than one square per mosaic on average


def test_mosaic_only_when_asked_and_before_its_last_epochs(tiny_dataset):
    ds = load_dataset(tiny_dataset)
    samples = samples_from_dataset(ds, category_ids=[1])
    plain = TrainDataset(samples, imgsz=64, seed=3)
    off = TrainDataset(samples, imgsz=64, seed=3, aug=AugmentConfig(mosaic_p=0.0))
    on = TrainDataset(samples, imgsz=64, seed=3, aug=AugmentConfig(mosaic_p=1.0, mosaic_epochs=2))
    for epoch in (0, 2):
        for d in (plain, off, on):
            d.set_epoch(epoch)
        same_on = all(np.array_equal(plain[i][0].numpy(), on[i][0].numpy()) for i in range(len(samples)))
        # mosaic_p 0 draws nothing from the RNG: the same images as before the option existed
        assert all(np.array_equal(plain[i][0].numpy(), off[i][0].numpy()) for i in range(len(samples)))
        assert same_on == (epoch >= 2)  # epoch 2 is past mosaic_epochs: single images again
    on.set_epoch(0)
    again = TrainDataset(samples, imgsz=64, seed=3, aug=AugmentConfig(mosaic_p=1.0, mosaic_epochs=2))
    assert all(np.array_equal(on[i][1].numpy(), again[i][1].numpy()) for i in range(len(samples)))


def test_crop_amplifies_scale():
    img, boxes, cls = _image_with_box()
    aug = AugmentConfig(crop_p=1.0, crop_repeat_p=0.0, crop_min=100, crop_max=100, rotate_p=0, flip_p=0,
                        brightness=0, contrast=0, saturation=0, min_visible=0.0)
    sizes = []
    for seed in range(10):
        _, b, _ = augment(img, boxes, cls, rng=np.random.default_rng(seed), imgsz=100, aug=aug)
        sizes += [(x2 - x1) for x1, _, x2, _ in b if x1 > 0 and x2 < 100]
    assert sizes and np.allclose(sizes, 50, atol=0.5)  # a 100 px patch resized to 100: scale 1


def test_split_by_photo_keeps_photos_whole(tiny_dataset):
    ds = load_dataset(tiny_dataset)
    for im in ds.images:  # two tiles per photo
        im.extra["photo"] = f"photo{im.id // 2}"  # type: ignore[index]
    parts = split_by_photo(ds, fractions={"train": 0.5, "val": 0.25, "test": 0.25}, seed=0)
    photos = {n: {im.extra["photo"] for im in p.images} for n, p in parts.items()}
    assert sum(len(p.images) for p in parts.values()) == len(ds.images)
    assert not (photos["train"] & photos["val"]) and not (photos["train"] & photos["test"])
    assert parts == split_by_photo(ds, fractions={"train": 0.5, "val": 0.25, "test": 0.25}, seed=0)


def test_letterbox_and_inference_shape():
    img = np.zeros((480, 640, 3), np.uint8)
    out, k, (px, py) = letterbox(img, size_hw=(320, 320))
    assert out.shape == (320, 320, 3) and k == pytest.approx(0.5) and (px, py) == (0.0, 40.0)
    assert inference_shape(480, 640, imgsz=640) == (480, 640)
    assert inference_shape(500, 640, imgsz=320) == (256, 320)


@pytest.mark.parametrize("hw", [(20, 20000), (20000, 20), (1, 1)])
def test_letterbox_of_an_extreme_aspect_keeps_at_least_one_pixel_row(hw):
    img = np.full((*hw, 3), 200, np.uint8)
    out, k, (px, py) = letterbox(img, size_hw=(384, 384))
    assert out.shape == (384, 384, 3) and k == pytest.approx(384 / max(hw))
    assert (out == 200).any()  # the image is there, not only padding
