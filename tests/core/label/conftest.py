"""Small constructed images for the labeller's tests: red discs on green noise."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest


def disc_image(discs: list[tuple[int, int, int]], *, size: int = 320, seed: int = 0) -> np.ndarray:
    """(size, size, 3) uint8 RGB: green leafy noise with red shaded discs (cx, cy, r)."""
    import cv2

    rng = np.random.default_rng(seed)
    base = np.zeros((size, size, 3), np.float32)
    base[..., 1] = 110 + 50 * rng.random((size, size))
    base[..., 0] = 40 + 30 * rng.random((size, size))
    base[..., 2] = 30 + 30 * rng.random((size, size))
    base = cv2.GaussianBlur(base, (0, 0), 2.0)
    yy, xx = np.mgrid[:size, :size]
    for cx, cy, r in discs:
        d2 = ((xx - cx) ** 2 + (yy - cy) ** 2) / float(r * r)
        inside = d2 <= 1.0
        shade = 1.0 - 0.35 * d2
        base[inside, 0] = (200 * shade)[inside]
        base[inside, 1] = (35 * shade)[inside]
        base[inside, 2] = (40 * shade)[inside]
    return np.clip(base, 0, 255).astype(np.uint8)


SEED_DISCS = [
    [(60, 70, 24), (200, 90, 30), (120, 230, 20), (260, 250, 26)],
    [(80, 200, 28), (230, 60, 22), (250, 200, 32), (100, 60, 18)],
    [(160, 160, 34), (50, 260, 22), (270, 40, 20)],
]


def write_seed(folder: Path, discs_per_image=SEED_DISCS, *, boxes: bool = True) -> Path:
    import cv2

    folder.mkdir(parents=True, exist_ok=True)
    images, anns = [], []
    for i, discs in enumerate(discs_per_image):
        name = f"seed_{i}.png"
        cv2.imwrite(str(folder / name), cv2.cvtColor(disc_image(discs, seed=i), cv2.COLOR_RGB2BGR))
        images.append({"id": i + 1, "file_name": name, "width": 320, "height": 320})
        if boxes:
            for cx, cy, r in discs:
                anns.append({"id": len(anns) + 1, "image_id": i + 1, "category_id": 1,
                             "bbox": [cx - r, cy - r, 2 * r, 2 * r]})
    path = folder / "seed.json"
    path.write_text(json.dumps({"images": images, "annotations": anns,
                                "categories": [{"id": 1, "name": "apple"}]}))
    return path


@pytest.fixture(scope="session")
def fitted_model(tmp_path_factory):
    """A labeller fitted on the constructed seed, without the CNN filter (fast)."""
    from harvestcli.core.label import FitConfig, fit

    folder = tmp_path_factory.mktemp("seed")
    seed = write_seed(folder)
    return fit(seed, config=FitConfig(train_filter=False, n_other=3))
