"""The ROI filter: a small CNN that tells fruit from not-fruit on a ROI's colour crop (torch, CPU).

Imported only when the filter is used (`harvest label --no-filter` never loads torch). Trained during
`--fit` on the seed images: positives are the seed boxes (jittered), negatives are the labeller's own candidate
boxes that miss every seed box plus random background boxes of fruit size. Saved as a state dict of tensors
(`torch.save`, loadable with `weights_only=True`).
"""

from __future__ import annotations

from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

import numpy as np
import torch
from torch import nn

from harvestcli.core.errors import InputError

CROP_PX = 32
CONTEXT = 1.2  # the crop is the box grown by this factor (some surroundings help)


class FruitNet(nn.Module):
    """3 conv blocks (16, 32, 64 channels) + global average pool + linear: ~25k parameters."""

    def __init__(self) -> None:
        super().__init__()

        def block(cin: int, cout: int) -> nn.Sequential:
            return nn.Sequential(nn.Conv2d(cin, cout, 3, padding=1, bias=False), nn.BatchNorm2d(cout),
                                 nn.ReLU(inplace=True), nn.MaxPool2d(2))

        self.features = nn.Sequential(block(3, 16), block(16, 32), block(32, 64))
        self.head = nn.Linear(64, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.features(x).mean(dim=(2, 3))).squeeze(1)


@contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """Run with at most n intra-op threads (restored afterwards)."""
    before = torch.get_num_threads()
    torch.set_num_threads(max(1, min(n, before)))
    try:
        yield
    finally:
        torch.set_num_threads(before)


def crops(image_rgb: np.ndarray, boxes_xyxy: np.ndarray) -> np.ndarray:
    """(N, 3, CROP_PX, CROP_PX) float32 crops of the boxes grown by CONTEXT (zero padded at the borders)."""
    import cv2

    out = np.zeros((len(boxes_xyxy), CROP_PX, CROP_PX, 3), np.float32)
    for i, (x0, y0, x1, y1) in enumerate(boxes_xyxy):
        cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
        side = max(x1 - x0, y1 - y0, 2.0) * CONTEXT
        k = CROP_PX / side
        m = np.array([[k, 0, -(cx - side / 2) * k], [0, k, -(cy - side / 2) * k]], np.float32)
        out[i] = cv2.warpAffine(image_rgb, m, (CROP_PX, CROP_PX), flags=cv2.INTER_AREA if k < 1 else cv2.INTER_LINEAR,
                                borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0))
    return (out / 255.0 - 0.5).transpose(0, 3, 1, 2).copy()


def train_filter(samples: np.ndarray, labels: np.ndarray, *, epochs: int = 12, seed: int = 0,
                 threads: int = 2) -> dict[str, torch.Tensor]:
    """Train on (N, 3, CROP_PX, CROP_PX) crops with 0/1 labels; returns the state dict."""
    g = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    with torch_threads(threads):
        net = FruitNet()
        x = torch.from_numpy(samples)
        y = torch.from_numpy(labels.astype(np.float32))
        pos_weight = torch.tensor(float((y == 0).sum()) / max(float((y == 1).sum()), 1.0))
        loss_fn = nn.BCEWithLogitsLoss(pos_weight=pos_weight)
        opt = torch.optim.Adam(net.parameters(), lr=3e-3, weight_decay=1e-4)
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=epochs)
        net.train()
        for _ in range(epochs):
            order = torch.randperm(len(x), generator=g)
            for start in range(0, len(x), 64):
                idx = order[start:start + 64]
                xb = x[idx]
                flip = torch.rand(len(idx), generator=g) < 0.5
                xb = torch.where(flip[:, None, None, None], xb.flip(3), xb)
                gain = 1.0 + 0.2 * (torch.rand(len(idx), 1, 1, 1, generator=g) - 0.5)
                xb = (xb + 0.5) * gain - 0.5
                opt.zero_grad()
                loss = loss_fn(net(xb), y[idx])
                loss.backward()
                opt.step()
            sched.step()
    return {k: v.detach().clone() for k, v in net.state_dict().items()}


class RoiFilter:
    """A trained FruitNet ready for inference."""

    def __init__(self, state: dict[str, torch.Tensor], *, threads: int = 1) -> None:
        self.net = FruitNet()
        self.net.load_state_dict(state)
        self.net.eval()
        self.threads = threads

    @classmethod
    def load(cls, path: Path, *, threads: int = 1) -> "RoiFilter":
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
        except FileNotFoundError:
            raise InputError(path, "no such file (the labeller's ROI filter)") from None
        except Exception as err:  # noqa: BLE001 - torch raises many kinds for a bad file
            raise InputError(path, f"not a labeller ROI-filter state dict: {type(err).__name__}: {err}") from None
        try:
            return cls(state, threads=threads)
        except (RuntimeError, TypeError, AttributeError) as err:
            raise InputError(path, f"ROI-filter weights do not fit this version's network: {err}") from None

    def probabilities(self, image_rgb: np.ndarray, boxes_xyxy: np.ndarray) -> np.ndarray:
        """(N,) fruit probability of each box."""
        if len(boxes_xyxy) == 0:
            return np.zeros(0, np.float32)
        x = torch.from_numpy(crops(image_rgb, np.asarray(boxes_xyxy, np.float64)))
        with torch_threads(self.threads), torch.inference_mode():
            return torch.sigmoid(self.net(x)).numpy().astype(np.float32)


def save_filter(path: Path, state: dict[str, torch.Tensor]) -> None:
    from harvestcli.core.atomic import atomic_path

    with atomic_path(path) as tmp:
        torch.save(state, tmp)
