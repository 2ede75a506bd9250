"""The review list `DIR/review.csv` of `harvest label`: the images most worth a person's correction first.

Per image, the labeller's own doubts, each counted as the label errors it is likely to hide:
- labels near the threshold: candidates scoring within `margin` of it, above (maybe false positives) or below
  (maybe missed apples), half an error each;
- flip disagreement (model method): the image mirrored left-right runs through the network too; a label with no
  box of IoU >= 0.5 among the mirrored view's labels, or a mirrored label with none among the image's, is one error;
- masks that disagree with their box: a mask filling under 40% of its box, half an error;
- (crcnn) ROI-head probabilities near 0.5, half an error each.
The images are ranked by that expected count (ties: the lower mean margin to the threshold first, then source
order), and every row says in words why.
"""

from __future__ import annotations

import csv
import io
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

REVIEW_NAME = "review.csv"
COLUMNS = ("rank", "file_name", "n_labels", "score", "expected_errors", "near_threshold", "flip_disagree",
           "low_mask_fill", "uncertain_head", "reasons")
FLIP_IOU = 0.5
LOW_FILL = 0.4


@dataclass(frozen=True, kw_only=True)
class ImageReview:
    n_labels: int
    score: float | None  # the labels' mean score
    near_threshold: int = 0
    flip_disagree: int = 0
    low_mask_fill: int = 0
    uncertain_head: int = 0
    closeness: float = 0.0  # mean |score - threshold| of the candidates (smaller: more doubtful)
    reasons: str = ""

    @property
    def expected_errors(self) -> float:
        return 0.5 * self.near_threshold + 1.0 * self.flip_disagree + 0.5 * self.low_mask_fill \
            + 0.5 * self.uncertain_head

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ImageReview:
        names = set(cls.__dataclass_fields__)
        return cls(**{k: v for k, v in d.items() if k in names})


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(len(a), len(b)) IoU of xyxy boxes."""
    a, b = np.asarray(a, np.float64).reshape(-1, 4), np.asarray(b, np.float64).reshape(-1, 4)
    x0 = np.maximum(a[:, None, 0], b[None, :, 0])
    y0 = np.maximum(a[:, None, 1], b[None, :, 1])
    x1 = np.minimum(a[:, None, 2], b[None, :, 2])
    y1 = np.minimum(a[:, None, 3], b[None, :, 3])
    inter = np.clip(x1 - x0, 0, None) * np.clip(y1 - y0, 0, None)
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    return inter / np.maximum(area_a[:, None] + area_b[None, :] - inter, 1e-9)


def unmatched(a: np.ndarray, b: np.ndarray, *, iou: float = FLIP_IOU) -> int:
    """Boxes of `a` plus boxes of `b` left over by a greedy one-to-one matching at IoU >= `iou`."""
    a, b = np.asarray(a, np.float64).reshape(-1, 4), np.asarray(b, np.float64).reshape(-1, 4)
    if not len(a) or not len(b):
        return len(a) + len(b)
    m = box_iou(a, b)
    matched = 0
    used_a, used_b = set(), set()
    for i, j in zip(*np.unravel_index(np.argsort(-m, axis=None), m.shape)):
        if m[i, j] < iou:
            break
        if i in used_a or j in used_b:
            continue
        used_a.add(int(i))
        used_b.add(int(j))
        matched += 1
    return len(a) + len(b) - 2 * matched


def _plural(n: int, one: str, many: str) -> str:
    return f"{n} {one if n == 1 else many}"


def review_image(*, boxes: np.ndarray, scores: np.ndarray, threshold: float, margin: float,
                 flip_boxes: np.ndarray | None = None, flip_scores: np.ndarray | None = None,
                 fills: np.ndarray | None = None, probs: np.ndarray | None = None) -> ImageReview:
    """One image's review signals. `boxes`/`scores`: every candidate down to threshold - margin; `flip_*`: the
    mirrored view's (unmirrored) candidates; `fills`: mask area / box area of each label (score >= threshold);
    `probs`: the crcnn ROI head's fruit probability of each label."""
    scores = np.asarray(scores, np.float64).reshape(-1)
    boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
    keep = scores >= threshold
    n_labels = int(keep.sum())
    near_mask = np.abs(scores - threshold) < margin
    near = int(near_mask.sum())
    reasons = []
    if near:
        above = int((near_mask & keep).sum())
        reasons.append(f"{_plural(near, 'label', 'labels')} near the threshold {threshold:.2f} "
                       f"({above} just above, {near - above} just below)")
    flip = 0
    if flip_boxes is not None and flip_scores is not None:
        fb = np.asarray(flip_boxes, np.float64).reshape(-1, 4)[np.asarray(flip_scores) >= threshold]
        flip = unmatched(boxes[keep], fb)
        if flip:
            reasons.append(f"{_plural(flip, 'box differs', 'boxes differ')} in the mirrored view")
    low = 0
    if fills is not None and len(fills):
        low = int((np.asarray(fills) < LOW_FILL).sum())
        if low:
            reasons.append(f"{_plural(low, 'mask fills', 'masks fill')} under {LOW_FILL:.0%} of its box")
    unsure = 0
    if probs is not None and len(probs):
        unsure = int((np.abs(np.asarray(probs, np.float64) - 0.5) < 0.2).sum())
        if unsure:
            reasons.append(f"the fruit check is unsure of {_plural(unsure, 'label', 'labels')}")
    closeness = float(np.abs(scores - threshold).mean()) if len(scores) else float(margin)
    return ImageReview(n_labels=n_labels, score=round(float(scores[keep].mean()), 4) if n_labels else None,
                       near_threshold=near, flip_disagree=flip, low_mask_fill=low, uncertain_head=unsure,
                       closeness=round(closeness, 4), reasons="; ".join(reasons) or "no doubts found")


def ranked(rows: Iterable[tuple[str, ImageReview]]) -> list[tuple[int, str, ImageReview]]:
    """(rank, file_name, review), the most doubtful first (ties: source order kept)."""
    items = list(rows)
    order = sorted(range(len(items)), key=lambda i: (-items[i][1].expected_errors, items[i][1].closeness, i))
    return [(r + 1, items[i][0], items[i][1]) for r, i in enumerate(order)]


def review_csv(rows: Sequence[tuple[str, ImageReview]]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(COLUMNS)
    for rank, name, r in ranked(rows):
        w.writerow([rank, name, r.n_labels, "" if r.score is None else f"{r.score:.4f}", f"{r.expected_errors:g}",
                    r.near_threshold, r.flip_disagree, r.low_mask_fill, r.uncertain_head, r.reasons])
    return buf.getvalue()


def write_review(path: str | Path, rows: Sequence[tuple[str, ImageReview]]) -> Path:
    from harvestcli.core.atomic import write_text

    write_text(Path(path), review_csv(rows))
    return Path(path)


def read_review(path: str | Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


__all__ = ["COLUMNS", "ImageReview", "REVIEW_NAME", "box_iou", "ranked", "read_review", "review_csv",
           "review_image", "unmatched", "write_review"]
