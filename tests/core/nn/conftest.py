from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest


def make_tiny_dataset(root: Path, *, n: int = 6, size: int = 96, seed: int = 0, name: str = "labels.json") -> Path:
    """n images (size x size) of red discs ("apples") on a noisy green background, with a COCO file."""
    import cv2

    rng = np.random.default_rng(seed)
    root.mkdir(parents=True, exist_ok=True)
    images, anns = [], []
    for i in range(n):
        img = np.clip(rng.normal([60, 120, 50], 12, (size, size, 3)), 0, 255).astype(np.uint8)
        for _ in range(int(rng.integers(1, 4))):
            r = float(rng.uniform(size * 0.08, size * 0.16))
            cx, cy = rng.uniform(r, size - r, 2)
            cv2.circle(img, (int(round(cx)), int(round(cy))), int(round(r)), (200, 30, 40), -1)
            anns.append({"id": len(anns) + 1, "image_id": i + 1, "category_id": 1,
                         "bbox": [round(cx - r, 2), round(cy - r, 2), round(2 * r, 2), round(2 * r, 2)],
                         "area": 4 * r * r, "iscrowd": 0})
        fname = f"img_{i:03d}.png"
        cv2.imwrite(str(root / fname), img[..., ::-1])
        images.append({"id": i + 1, "file_name": fname, "width": size, "height": size, "photo": f"p{i}"})
    path = root / name
    path.write_text(json.dumps({"images": images, "annotations": anns,
                                "categories": [{"id": 1, "name": "apple"}, {"id": 2, "name": "branch"}]}))
    return path


@pytest.fixture
def tiny_dataset(tmp_path: Path) -> Path:
    return make_tiny_dataset(tmp_path / "tiny")


@pytest.fixture(autouse=True)
def _one_thread(one_torch_thread):
    """Every test here runs torch on one thread (tests/conftest.py: one_torch_thread)."""


@pytest.fixture
def make_dataset():
    return make_tiny_dataset
