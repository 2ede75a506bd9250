"""Focal objectness values, target assignment, NMS, decode/encode, anchors."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from harvestcli.core.nn.losses.detection import LossConfig, assign_targets, focal_objectness, giou, yolo_loss
from harvestcli.core.nn.modeling.anchors import anchors_per_level, kmeans_anchors
from harvestcli.core.nn.postprocess import box_iou, decode, decode_level, encode_boxes, nms, postprocess, split_level

ANCHORS = [[[10.0, 10.0], [20.0, 20.0]], [[30.0, 30.0], [45.0, 45.0]], [[60.0, 60.0], [90.0, 90.0]]]
STRIDES = [8, 16, 32]


def _obj(x: float, *, positive: bool, **kw) -> float:
    logits = torch.tensor([x])
    pos = torch.tensor([positive])
    p, n = focal_objectness(logits, positive=pos, negative=~pos, **kw)
    return float(p + n)


def test_focal_objectness_hand_computed():
    lednet = dict(alpha=1.0, beta=0.5, gamma=2.0, neg_form="square")
    # p = 0.5: -1 * 0.5^2 * ln 0.5 = 0.17329; 0.5 * 0.5^2 = 0.125
    assert _obj(0.0, positive=True, **lednet) == pytest.approx(0.25 * math.log(2), abs=1e-6)
    assert _obj(0.0, positive=False, **lednet) == pytest.approx(0.125, abs=1e-6)
    # p = 0.75 (logit ln 3): -(0.25^2) ln 0.75 = 0.017980; negative 0.5 * 0.5625 = 0.28125
    assert _obj(math.log(3), positive=True, **lednet) == pytest.approx(0.0625 * -math.log(0.75), abs=1e-6)
    assert _obj(math.log(3), positive=False, **lednet) == pytest.approx(0.28125, abs=1e-6)
    dasnet = dict(alpha=8.0, beta=0.5, gamma=2.0, neg_form="focal")
    # positive: 8 * 0.0625 * 0.28768 = 0.143841; negative: -0.5 * 0.5625 * ln 0.25 = 0.389923
    assert _obj(math.log(3), positive=True, **dasnet) == pytest.approx(8 * 0.0625 * -math.log(0.75), abs=1e-6)
    assert _obj(math.log(3), positive=False, **dasnet) == pytest.approx(-0.5 * 0.5625 * math.log(0.25), abs=1e-6)
    with pytest.raises(ValueError):
        LossConfig(neg_form="cube")


def test_giou_values():
    a = torch.tensor([[0.0, 0, 10, 10], [0, 0, 10, 10]])
    b = torch.tensor([[0.0, 0, 10, 10], [20, 0, 30, 10]])
    g = giou(a, b)
    assert g[0] == pytest.approx(1.0, abs=1e-5)
    assert g[1] == pytest.approx(0 - (300 - 200) / 300, abs=1e-5)  # hull 30x10, union 200


def test_assignment_picks_best_anchor_level_and_cell():
    # a 30x30 box centred at (100, 52): best anchor is level 1 anchor 0, cell (6, 3) at stride 16
    # a 12x12 box centred at (20, 20): level 0 anchor 0, cell (2, 2)
    targets = torch.tensor([[0, 0, 85.0, 37, 115, 67], [1, 0, 14, 14, 26, 26]])
    asg = assign_targets(targets, anchors=ANCHORS, strides=STRIDES, grid_sizes=[(40, 40), (20, 20), (10, 10)])
    assert asg[1].b.tolist() == [0] and asg[1].a.tolist() == [0]
    assert (asg[1].gy.tolist(), asg[1].gx.tolist()) == ([3], [6])
    assert asg[0].b.tolist() == [1] and asg[0].a.tolist() == [0] and asg[0].gx.tolist() == [2]
    assert len(asg[2].t) == 0


def test_loss_ignores_near_misses_and_is_finite():
    torch.manual_seed(0)
    raw = [torch.randn(2, 12, 40 // 2 ** i, 40 // 2 ** i) for i in range(3)]
    targets = torch.tensor([[0, 0, 85.0, 37, 115, 67], [1, 0, 14, 14, 26, 26]])
    loss, parts = yolo_loss(raw, targets, anchors=ANCHORS, strides=STRIDES, config=LossConfig())
    assert torch.isfinite(loss) and parts["n_pos"] == 2
    empty, parts0 = yolo_loss(raw, torch.zeros((0, 6)), anchors=ANCHORS, strides=STRIDES, config=LossConfig())
    assert parts0["box"] == 0 and parts0["n_pos"] == 0 and torch.isfinite(empty)


def _greedy_reference(boxes: np.ndarray, scores: np.ndarray, thr: float) -> list[int]:
    order = sorted(range(len(scores)), key=lambda i: (-scores[i], i))
    keep: list[int] = []
    for i in order:
        ok = True
        for j in keep:
            iw = max(0.0, min(boxes[i, 2], boxes[j, 2]) - max(boxes[i, 0], boxes[j, 0]))
            ih = max(0.0, min(boxes[i, 3], boxes[j, 3]) - max(boxes[i, 1], boxes[j, 1]))
            inter = iw * ih
            ua = ((boxes[i, 2] - boxes[i, 0]) * (boxes[i, 3] - boxes[i, 1])
                  + (boxes[j, 2] - boxes[j, 0]) * (boxes[j, 3] - boxes[j, 1]) - inter)
            if inter / ua > thr:
                ok = False
                break
        if ok:
            keep.append(i)
    return keep


@pytest.mark.parametrize("seed", range(5))
def test_nms_matches_brute_force(seed):
    rng = np.random.default_rng(seed)
    n = 200
    xy = rng.uniform(0, 100, (n, 2))
    wh = rng.uniform(5, 30, (n, 2))
    boxes = np.concatenate([xy, xy + wh], 1)
    scores = rng.uniform(0, 1, n).round(2)  # ties included
    for thr in (0.3, 0.5, 0.7):
        keep = nms(torch.tensor(boxes), torch.tensor(scores), iou_thr=thr).tolist()
        assert keep == _greedy_reference(boxes, scores, thr)


def test_decode_encode_round_trip():
    rng = np.random.default_rng(0)
    n = 50
    anchor = torch.tensor(rng.uniform(10, 60, (n, 2)), dtype=torch.float64)
    cell = torch.tensor(rng.integers(0, 10, (n, 2)), dtype=torch.float64)
    stride = 16
    cxy = (cell + torch.tensor(rng.uniform(-0.4, 1.4, (n, 2)))) * stride
    wh = anchor * torch.tensor(rng.uniform(0.1, 3.9, (n, 2)))
    boxes = torch.cat([cxy - wh / 2, cxy + wh / 2], 1)
    t = encode_boxes(boxes, anchor_wh=anchor, stride=stride, cell_xy=cell)
    # place each raw vector into a (1, 1, 10, 10, 5) map with its own anchor, decode, compare
    for i in range(n):
        p = torch.zeros(1, 1, 10, 10, 6, dtype=torch.float64)
        p[0, 0, int(cell[i, 1]), int(cell[i, 0]), :4] = t[i]
        out = decode_level(p, anchors=anchor[i:i + 1], stride=stride)[0, 0, int(cell[i, 1]), int(cell[i, 0])]
        assert torch.allclose(out, boxes[i], atol=1e-6)


def test_postprocess_scores_threshold_and_nms():
    raw = [torch.full((1, 12, 4, 4), -10.0), torch.full((1, 12, 2, 2), -10.0), torch.full((1, 12, 1, 1), -10.0)]
    p = split_level(raw[0])  # a view: writing it writes raw[0]
    p[0, :, 1, 2, :4] = 0.0  # box logits 0: centre mid-cell, size = the anchor
    p[0, 0, 1, 2, 4] = 5.0  # one confident object (cell x=2, y=1, anchor 0)
    p[0, 0, 1, 2, 5] = 5.0
    p[0, 1, 1, 2, 4] = 4.0  # a duplicate on anchor 1 of the same cell (suppressed if overlapping)
    p[0, 1, 1, 2, 5] = 5.0
    anchors = [[[10.0, 10.0], [10.0, 10.0]], ANCHORS[1], ANCHORS[2]]
    boxes, scores, labels = decode(raw, anchors=anchors, strides=STRIDES)
    assert boxes.shape == (1, (16 + 4 + 1) * 2, 4)
    (b, s, l), = postprocess(raw, anchors=anchors, strides=STRIDES, conf_thr=0.5, iou_thr=0.45)
    assert len(s) == 1 and s[0] > 0.9 and l.tolist() == [0]
    assert torch.allclose(b[0], torch.tensor([15.0, 7, 25, 17]), atol=1e-3)  # centre (2.5, 1.5) cells x 8


def test_box_iou_matrix():
    a = torch.tensor([[0.0, 0, 10, 10]])
    b = torch.tensor([[5.0, 0, 15, 10], [20, 20, 30, 30]])
    assert box_iou(a, b).tolist() == [[pytest.approx(50 / 150), 0.0]]


def test_kmeans_anchors_recovers_clusters_sorted_by_area():
    rng = np.random.default_rng(0)
    centres = np.array([[10, 12], [20, 18], [30, 30], [45, 40], [70, 70], [110, 100]], float)
    wh = np.concatenate([c * rng.uniform(0.95, 1.05, (200, 2)) for c in centres[::-1]])
    a = kmeans_anchors(wh, k=6, seed=1)
    assert np.allclose(a, centres, rtol=0.06)
    areas = a[:, 0] * a[:, 1]
    assert (np.diff(areas) > 0).all()
    assert np.array_equal(a, kmeans_anchors(wh, k=6, seed=1))
    lv = anchors_per_level(a)
    assert len(lv) == 3 and all(len(x) == 2 for x in lv) and lv[0][0][0] < lv[2][1][0]
