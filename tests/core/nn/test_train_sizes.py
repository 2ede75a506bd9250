"""Every training size the CLI accepts crops and augments without error (issue #28 item 3: --imgsz 160, the
crop minimum, crashed with `high - low < 0`: the repeated crop's side rounded past the first crop's)."""

from __future__ import annotations

import numpy as np

from harvestcli.core.nn.data.detection import AugmentConfig, _crop_window, augment

SIZES = range(64, 1025, 32)


def test_crop_window_stays_inside_at_every_size():
    aug = AugmentConfig(crop_p=1.0, crop_repeat_p=1.0)
    rng = np.random.default_rng(0)
    for imgsz in SIZES:
        for h, w in ((480, 640), (64, 64), (100, 300)):
            for _ in range(300):
                x0, y0, s = _crop_window(h, w, rng=rng, aug=aug, imgsz=imgsz)
                assert 0 < s <= min(h, w) and -1e-9 <= x0 <= w - s + 1e-9 and -1e-9 <= y0 <= h - s + 1e-9, imgsz


def test_augment_at_every_size():
    aug = AugmentConfig(crop_p=1.0, crop_repeat_p=1.0)
    rng = np.random.default_rng(1)
    image = np.full((120, 160, 3), 90, np.uint8)
    boxes = np.array([[40.0, 30.0, 80.0, 70.0]], np.float32)
    for imgsz in SIZES:
        for _ in range(2):
            out, b, c = augment(image, boxes, np.zeros(1, np.int64), rng=rng, imgsz=imgsz, aug=aug)
            assert out.shape == (imgsz, imgsz, 3) and len(b) == len(c) and (b >= 0).all() and (b <= imgsz).all()
