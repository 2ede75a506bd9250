"""The ROI head: a small CNN that tells fruit from not-fruit on a ROI's colour crop and moves the box onto the
fruit (torch, CPU).

Imported only when the filter is used (`harvest label --no-filter` never loads torch). Trained during `--fit`
on the seed images, a fresh sample every epoch: positives are seed boxes jittered widely (centre still on the
fruit, IoU >= 0.25) with the offsets back to the seed box as regression targets; negatives are the labeller's
own candidates that miss every seed box plus random fruit-sized background boxes. Saved as a state dict of
tensors (`torch.save`, loadable with `weights_only=True`).

Why a regression head: measured on held-out orchard tiles (benchmarks/label_bench.py), a third of the
labeller's candidates sit on a fruit but off its box (IoU 0.1-0.5), and the NCC search over the foreground map
cannot move them (the map shows only parts of most fruits); the colour crop shows the whole fruit. The crop
holds the box grown CONTEXT times, so a box half a fruit off still sees all of it. Inference averages the
network's fruit probability over the crop, its mirror image and its transpose (the fruit looks alike in each;
it evens out the probability's noise) after ITERATIONS single-view regression passes, each on the crop of the
previous box.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch
from torch import nn

from harvestcli.core.errors import InputError

CROP_PX = 32
CONTEXT = 2.0  # the crop is the box's longer side grown by this factor, centred on the box
ITERATIONS = 2  # regression passes at inference (each on the crop of the previous pass's box)
MAX_LOG_SCALE = (-2.0, 1.5)  # a pass may shrink a box at most e^2 and grow it at most e^1.5 times

# one epoch's training sample: (N, CROP_PX, CROP_PX, 3) uint8 crops, (N,) 0/1 labels, (N, 4) box deltas
Sample = tuple[np.ndarray, np.ndarray, np.ndarray]


class MaxPool2x2(nn.Module):
    """nn.MaxPool2d(2) with the same output, in inference computed as the elementwise maximum of the four strided
    views: torch's CPU max_pool2d kernel took a fifth of the labeller's time on these small crops, the maximum of
    views is ~6x faster (benchmarks/label_bench.py speed). Training keeps max_pool2d (its gradient goes to one
    element of a tie, so fits stay as they were)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.training:
            return nn.functional.max_pool2d(x, 2)
        h, w = x.shape[-2] // 2 * 2, x.shape[-1] // 2 * 2
        x = x[..., :h, :w]
        return torch.maximum(torch.maximum(x[..., 0::2, 0::2], x[..., 0::2, 1::2]),
                             torch.maximum(x[..., 1::2, 0::2], x[..., 1::2, 1::2]))


class FruitNet(nn.Module):
    """4 conv blocks (16, 32, 64, 64 channels) on a 32 px crop, one hidden layer, a fruit logit and 4 box deltas
    (~130k parameters)."""

    def __init__(self) -> None:
        super().__init__()

        def block(cin: int, cout: int) -> nn.Sequential:
            return nn.Sequential(nn.Conv2d(cin, cout, 3, padding=1, bias=False), nn.BatchNorm2d(cout),
                                 nn.ReLU(inplace=True), MaxPool2x2())

        self.features = nn.Sequential(block(3, 16), block(16, 32), block(32, 64), block(64, 64))
        self.hidden = nn.Sequential(nn.Flatten(), nn.Linear(64 * (CROP_PX // 16) ** 2, 128), nn.ReLU(inplace=True))
        self.cls = nn.Linear(128, 1)
        self.reg = nn.Linear(128, 4)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = self.hidden(self.features(x))
        return self.cls(h).squeeze(1), self.reg(h)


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
    """(N, CROP_PX, CROP_PX, 3) uint8 crops: each box's longer side grown CONTEXT times, zero padded at borders.

    The warp maps pixel centres onto pixel centres, so a mirrored crop equals the crop of the mirrored image
    (mirror augmentation and test-time averaging agree). It samples bilinearly without low-passing large boxes
    first: crops cut from a cv2.pyrDown level (anti-aliased) measured worse on held-out orchard tiles (val F1
    0.557 vs 0.571; benchmarks/label_bench.py), the fruit's texture seems to count.
    """
    import cv2

    out = np.zeros((len(boxes_xyxy), CROP_PX, CROP_PX, 3), np.uint8)
    for i, (x0, y0, x1, y1) in enumerate(boxes_xyxy):
        side = max(x1 - x0, y1 - y0, 2.0) * CONTEXT
        k = CROP_PX / side
        left, top = (x0 + x1) / 2 - side / 2, (y0 + y1) / 2 - side / 2
        m = np.array([[k, 0, 0.5 * k - 0.5 - left * k], [0, k, 0.5 * k - 0.5 - top * k]], np.float32)
        out[i] = cv2.warpAffine(image_rgb, m, (CROP_PX, CROP_PX), flags=cv2.INTER_LINEAR,
                                borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0))
    return out


def to_tensor(crops_u8: np.ndarray) -> torch.Tensor:
    """uint8 (N, H, W, 3) crops → float (N, 3, H, W) in [-0.5, 0.5]."""
    return torch.from_numpy((crops_u8.astype(np.float32) / 255.0 - 0.5).transpose(0, 3, 1, 2).copy())


def box_deltas(boxes_xyxy: np.ndarray, targets_xyxy: np.ndarray) -> np.ndarray:
    """(N, 4) regression targets: centre offset and log width/height of the target, in units of the box's longer
    side (the side the crop is scaled by, so the deltas are what the crop shows)."""
    b = np.asarray(boxes_xyxy, np.float64).reshape(-1, 4)
    t = np.asarray(targets_xyxy, np.float64).reshape(-1, 4)
    side = np.maximum(np.maximum(b[:, 2] - b[:, 0], b[:, 3] - b[:, 1]), 1e-6)
    return np.stack([((t[:, 0] + t[:, 2]) - (b[:, 0] + b[:, 2])) / 2 / side,
                     ((t[:, 1] + t[:, 3]) - (b[:, 1] + b[:, 3])) / 2 / side,
                     np.log(np.maximum(t[:, 2] - t[:, 0], 1e-6) / side),
                     np.log(np.maximum(t[:, 3] - t[:, 1], 1e-6) / side)], axis=1).astype(np.float32)


def apply_deltas(boxes_xyxy: np.ndarray, deltas: np.ndarray) -> np.ndarray:
    """The inverse of box_deltas (log sizes clipped to MAX_LOG_SCALE)."""
    b = np.asarray(boxes_xyxy, np.float64).reshape(-1, 4)
    d = np.asarray(deltas, np.float64).reshape(-1, 4)
    side = np.maximum(b[:, 2] - b[:, 0], b[:, 3] - b[:, 1])
    cx = (b[:, 0] + b[:, 2]) / 2 + d[:, 0] * side
    cy = (b[:, 1] + b[:, 3]) / 2 + d[:, 1] * side
    w = side * np.exp(np.clip(d[:, 2], *MAX_LOG_SCALE))
    h = side * np.exp(np.clip(d[:, 3], *MAX_LOG_SCALE))
    return np.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], axis=1)


def _augment(x: torch.Tensor, d: torch.Tensor, g: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """Mirror, transpose (targets follow) and brightness / colour / saturation jitter of a batch."""
    n = len(x)
    d = d.clone()
    flip = torch.rand(n, generator=g) < 0.5
    x = torch.where(flip[:, None, None, None], x.flip(3), x)
    d[flip, 0] = -d[flip, 0]
    swap = torch.rand(n, generator=g) < 0.5
    x = torch.where(swap[:, None, None, None], x.transpose(2, 3), x)
    d = torch.where(swap[:, None], d[:, [1, 0, 3, 2]], d)
    x = x + 0.5
    gain = 1.0 + 0.3 * (torch.rand(n, 1, 1, 1, generator=g) - 0.5)
    tint = 1.0 + 0.15 * (torch.rand(n, 3, 1, 1, generator=g) - 0.5)
    sat = 1.0 + 0.3 * (torch.rand(n, 1, 1, 1, generator=g) - 0.5)
    grey = x.mean(1, keepdim=True)
    return (grey + (x - grey) * sat) * gain * tint - 0.5, d


def train_filter(sample: Callable[[int], Sample], *, epochs: int = 40, seed: int = 0,
                 threads: int = 2) -> dict[str, torch.Tensor]:
    """Train on `sample(epoch)` (a fresh jittered sample each epoch); returns the state dict."""
    g = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    batch = 64
    with torch_threads(threads):
        net = FruitNet()
        data = sample(0)
        steps = max(1, epochs * ((len(data[0]) + batch - 1) // batch))
        opt = torch.optim.AdamW(net.parameters(), lr=2e-3, weight_decay=1e-3)
        # the per-epoch samples differ a little in size: the schedule gets some slack and stops at its end
        sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=3e-3, total_steps=int(steps * 1.1) + 1)
        net.train()
        for epoch in range(epochs):
            if epoch:
                data = sample(epoch)
            x = to_tensor(data[0])
            y = torch.from_numpy(data[1].astype(np.float32))
            d = torch.from_numpy(data[2])
            pos_weight = (y == 0).sum() / y.sum().clamp(min=1.0)
            order = torch.randperm(len(x), generator=g)
            for start in range(0, len(x), batch):
                idx = order[start:start + batch]
                xb, db = _augment(x[idx], d[idx], g)
                yb = y[idx]
                logit, delta = net(xb)
                loss = nn.functional.binary_cross_entropy_with_logits(logit, yb, pos_weight=pos_weight)
                if bool((yb > 0).any()):
                    loss = loss + 2.0 * nn.functional.smooth_l1_loss(delta[yb > 0], db[yb > 0], beta=0.05)
                opt.zero_grad()
                loss.backward()
                opt.step()
                if sched.last_epoch < sched.total_steps - 1:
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
    def load(cls, path: Path, *, threads: int = 1) -> RoiFilter:
        try:
            import warnings

            with warnings.catch_warnings():  # torch's pickle-protocol warning: the message below says what matters
                warnings.simplefilter("ignore")
                state = torch.load(path, map_location="cpu", weights_only=True)
        except FileNotFoundError:
            raise InputError(path, "no such file (the labeller's ROI filter)") from None
        except Exception as err:  # noqa: BLE001 - torch raises many kinds for a bad file
            from harvestcli.core.nn.checkpoint import would_run_code

            if would_run_code(path, err):  # torch's own message advises weights_only=False: never
                raise InputError(path, "not a labeller ROI-filter state dict (refused: it would run code)") from None
            raise InputError(path, f"not a labeller ROI-filter state dict: {type(err).__name__}: {err}") from None
        try:
            return cls(state, threads=threads)
        except (RuntimeError, TypeError, AttributeError) as err:
            raise InputError(path, f"ROI-filter weights do not fit this version's network: {err}") from None

    def _views(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Logits and deltas averaged over the crop, its mirror image and its transpose."""
        logit, delta = self.net(x)
        logit_m, delta_m = self.net(x.flip(3))
        logit_t, delta_t = self.net(x.transpose(2, 3))
        delta_m = delta_m * torch.tensor([-1.0, 1.0, 1.0, 1.0])
        return (logit + logit_m + logit_t) / 3, (delta + delta_m + delta_t[:, [1, 0, 3, 2]]) / 3

    def predict(self, image_rgb: np.ndarray, boxes_xyxy: np.ndarray, *,
                iterations: int = ITERATIONS) -> tuple[np.ndarray, np.ndarray]:
        """((N,) fruit probability, (N, 4) regressed boxes) of each box: `iterations` regression passes on the
        crop alone, then the final box's probability averaged over crop, mirror and transpose.
        Averaging the views in every pass too measured no better on held-out orchard tiles (val F1 0.567 vs
        0.575 this way) at 1.4x the time per image."""
        boxes = np.asarray(boxes_xyxy, np.float64).reshape(-1, 4)
        if len(boxes) == 0:
            return np.zeros(0, np.float32), boxes
        with torch_threads(self.threads), torch.inference_mode():
            for _ in range(iterations):
                _, delta = self.net(to_tensor(crops(image_rgb, boxes)))
                boxes = apply_deltas(boxes, delta.numpy())
            logit, _ = self._views(to_tensor(crops(image_rgb, boxes)))
        return torch.sigmoid(logit).numpy().astype(np.float32), boxes


def save_filter(path: Path, state: dict[str, torch.Tensor]) -> None:
    from harvestcli.core.atomic import atomic_path

    with atomic_path(path) as tmp:
        torch.save(state, tmp)
