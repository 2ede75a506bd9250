"""Metrics: every AP figure against plain pycocotools COCOeval on fixtures made here; hand-computed F1/IoU/fruits."""

from __future__ import annotations

import contextlib
import copy
import io
import json
import math
from pathlib import Path

import numpy as np
import pytest

from harvestcli.core.errors import InputError, UsageError
from harvestcli.core.io.formats.coco import dataset_from_dict, rle_from_mask
from harvestcli.core.metrics import detection as det
from harvestcli.core.metrics.evaluate import evaluate, evaluate_detection

AP_KEYS = ("ap", "ap50", "ap75", "ap_small", "ap_medium", "ap_large")
CATS = [{"id": 1, "name": "apple"}, {"id": 2, "name": "branch"}]


# -- fixtures -----------------------------------------------------------------------------------------------------

def _rand_box(rng, w=320, h=240, lo=4, hi=140):
    bw, bh = rng.uniform(lo, hi, 2)
    return [float(rng.uniform(0, w - bw)), float(rng.uniform(0, h - bh)), float(bw), float(bh)]


def _jitter(rng, box, s=0.12):
    x, y, w, h = box
    return [x + rng.normal(0, w * s), y + rng.normal(0, h * s), w * math.exp(rng.normal(0, s)),
            h * math.exp(rng.normal(0, s))]


def _box_mask(box, h=240, w=320):
    m = np.zeros((h, w), dtype=np.uint8)
    x, y, bw, bh = box
    x0, y0 = max(int(round(x)), 0), max(int(round(y)), 0)
    x1, y1 = min(int(round(x + bw)), w), min(int(round(y + bh)), h)
    m[y0:y1, x0:x1] = 1
    # an elliptical "apple" inside its box
    yy, xx = np.mgrid[0:h, 0:w]
    cx, cy, rx, ry = x + bw / 2, y + bh / 2, max(bw / 2, 1), max(bh / 2, 1)
    return (m & (((xx - cx) / rx) ** 2 + ((yy - cy) / ry) ** 2 <= 1)).astype(np.uint8)


def make_fixture(*, seed: int, n_images: int, n_gt: tuple[int, int] = (0, 12), n_random: tuple[int, int] = (0, 10),
                 crowd_p: float = 0.05, masks: bool = False, two_cats: bool = True):
    """GT dict and a results list: jittered copies of GT boxes (some missing, some duplicated) plus random ones."""
    rng = np.random.default_rng(seed)
    images, gts, res = [], [], []
    aid = 1
    for i in range(n_images):
        images.append({"id": 100 + i, "file_name": f"img_{i:03d}.png", "width": 320, "height": 240})
        for _ in range(int(rng.integers(*n_gt)) if n_gt[1] > n_gt[0] else n_gt[0]):
            box = _rand_box(rng)
            cat = int(rng.integers(1, 3)) if two_cats else 1
            crowd = int(rng.random() < crowd_p)
            g = {"id": aid, "image_id": 100 + i, "category_id": cat, "bbox": box, "iscrowd": crowd}
            if masks:
                m = _box_mask(box)
                g["segmentation"] = rle_from_mask(m)
                g["area"] = float(m.sum())
            else:
                g["area"] = box[2] * box[3]
            gts.append(g)
            aid += 1
            for _ in range(int(rng.choice([0, 1, 1, 1, 2]))):
                pbox = _jitter(rng, box)
                r = {"image_id": 100 + i, "category_id": cat if rng.random() > 0.05 else 3 - cat,
                     "bbox": [float(v) for v in pbox], "score": float(np.round(rng.random(), 2))}
                if masks:
                    r["segmentation"] = rle_from_mask(_box_mask(pbox))
                res.append(r)
        for _ in range(int(rng.integers(*n_random)) if n_random[1] > n_random[0] else n_random[0]):
            box = _rand_box(rng)
            r = {"image_id": 100 + i, "category_id": int(rng.integers(1, 3)) if two_cats else 1, "bbox": box,
                 "score": float(rng.random())}
            if masks:
                r["segmentation"] = rle_from_mask(_box_mask(box))
            res.append(r)
    return {"images": images, "annotations": gts, "categories": CATS}, res


def _write(tmp_path: Path, name: str, data) -> Path:
    p = tmp_path / name
    p.write_text(json.dumps(data))
    return p


def pycocotools_ap(gt_path: Path, res, *, iou_type: str = "bbox", max_dets: int = 300) -> dict:
    """Plain pycocotools: COCO(file) + loadRes(results) + COCOeval, AP read from eval['precision'] at max_dets."""
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    with contextlib.redirect_stdout(io.StringIO()):
        g = COCO(str(gt_path))
        if res:
            d = g.loadRes(copy.deepcopy(res))
        else:  # loadRes cannot take an empty list
            d = COCO()
            d.dataset = {"images": g.dataset["images"], "annotations": [], "categories": g.dataset["categories"]}
            d.createIndex()
        ev = COCOeval(g, d, iou_type)
        ev.params.maxDets = [1, 10, max_dets] if max_dets > 10 else [max_dets]
        ev.evaluate()
        ev.accumulate()
    p = ev.params
    prec = ev.eval["precision"]
    out = {}
    for key, t, area in (("ap", None, "all"), ("ap50", 0.5, "all"), ("ap75", 0.75, "all"), ("ap_small", None, "small"),
                         ("ap_medium", None, "medium"), ("ap_large", None, "large")):
        a = p.areaRngLbl.index(area)
        s = prec[:, :, :, a, -1] if t is None else prec[np.where(np.isclose(p.iouThrs, t))[0], :, :, a, -1]
        v = s[s > -1]
        out[key] = float(np.mean(v)) if v.size else -1.0
    return out


def assert_same_ap(ours: dict, ref: dict, *, suffix: str = "") -> None:
    for k in AP_KEYS:
        mine, theirs = ours[k + suffix], ref[k]
        if theirs == -1.0:
            assert mine is None, (k, mine)
        else:
            assert mine is not None and abs(mine - theirs) <= 1e-9, (k + suffix, mine, theirs)


# -- AP against pycocotools ---------------------------------------------------------------------------------------

@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ap_equals_pycocotools_random(tmp_path, seed):
    gt, res = make_fixture(seed=seed, n_images=25)
    gt_path, res_path = _write(tmp_path, "gt.json", gt), _write(tmp_path, "res.json", res)
    ev = evaluate(res_path, gt_path=gt_path)
    assert_same_ap(ev.metrics, pycocotools_ap(gt_path, res))
    assert ev.metrics["ap50"] is not None and 0 < ev.metrics["ap50"] < 1


@pytest.mark.parametrize("max_dets", [1, 10, 100, 300])
def test_ap_equals_pycocotools_at_each_max_dets(tmp_path, max_dets):
    gt, res = make_fixture(seed=5, n_images=8, n_gt=(20, 40), n_random=(10, 30))
    gt_path = _write(tmp_path, "gt.json", gt)
    ev = evaluate(_write(tmp_path, "res.json", res), gt_path=gt_path, max_dets=max_dets)
    assert_same_ap(ev.metrics, pycocotools_ap(gt_path, res, max_dets=max_dets))
    assert ev.metrics["max_dets"] == max_dets


def test_ap_perfect_predictions(tmp_path):
    gt, _ = make_fixture(seed=3, n_images=10, crowd_p=0.0)
    res = [{"image_id": a["image_id"], "category_id": a["category_id"], "bbox": a["bbox"], "score": 0.9}
           for a in gt["annotations"]]
    gt_path = _write(tmp_path, "gt.json", gt)
    ev = evaluate(_write(tmp_path, "res.json", res), gt_path=gt_path)
    ref = pycocotools_ap(gt_path, res)
    assert_same_ap(ev.metrics, ref)
    assert ev.metrics["ap"] == pytest.approx(1.0) and ev.metrics["ap50"] == pytest.approx(1.0)
    assert ev.metrics["f1"] == 1.0 and ev.metrics["f1_pooled"] == 1.0 and ev.metrics["iou_box"] == pytest.approx(1.0)


def test_ap_empty_cases(tmp_path):
    gt, res = make_fixture(seed=4, n_images=6)
    # no predictions at all
    gt_path = _write(tmp_path, "gt.json", gt)
    ev = evaluate(_write(tmp_path, "none.json", []), gt_path=gt_path)
    assert_same_ap(ev.metrics, pycocotools_ap(gt_path, []))
    assert ev.metrics["ap"] == 0.0 and ev.metrics["recall"] == 0.0 and ev.metrics["precision"] is None
    # images without any ground truth, predictions on them: pycocotools gives -1 → None
    empty_gt = {**gt, "annotations": []}
    egt_path = _write(tmp_path, "empty_gt.json", empty_gt)
    ev = evaluate(_write(tmp_path, "res.json", res), gt_path=egt_path)
    ref = pycocotools_ap(egt_path, res)
    assert all(ref[k] == -1 for k in AP_KEYS)
    assert_same_ap(ev.metrics, ref)
    assert ev.metrics["f1"] == 0.0 and ev.metrics["recall"] is None
    # some images empty in both, some categories without GT
    gt2, res2 = make_fixture(seed=6, n_images=12, n_gt=(0, 3), n_random=(0, 2), two_cats=False)
    g2 = _write(tmp_path, "gt2.json", gt2)
    ev = evaluate(_write(tmp_path, "res2.json", res2), gt_path=g2)
    assert_same_ap(ev.metrics, pycocotools_ap(g2, res2))


def test_ap_crowded_images_beyond_100_detections(tmp_path):
    gt, res = make_fixture(seed=7, n_images=3, n_gt=(120, 160), n_random=(60, 80), crowd_p=0.02)
    assert max(sum(1 for a in gt["annotations"] if a["image_id"] == im["id"]) for im in gt["images"]) > 100
    gt_path, res_path = _write(tmp_path, "gt.json", gt), _write(tmp_path, "res.json", res)
    ev300 = evaluate(res_path, gt_path=gt_path, max_dets=300)
    ref300 = pycocotools_ap(gt_path, res, max_dets=300)
    assert_same_ap(ev300.metrics, ref300)
    ev100 = evaluate(res_path, gt_path=gt_path, max_dets=100)
    assert_same_ap(ev100.metrics, pycocotools_ap(gt_path, res, max_dets=100))
    # the summarize() trap: at 300 detections per image AP is higher than at 100
    assert ev300.metrics["ap50"] > ev100.metrics["ap50"] + 1e-3


def test_mask_ap_equals_pycocotools(tmp_path):
    gt, res = make_fixture(seed=8, n_images=6, n_gt=(2, 8), n_random=(0, 4), masks=True, crowd_p=0.0)
    gt_path, res_path = _write(tmp_path, "gt.json", gt), _write(tmp_path, "res.json", res)
    ev = evaluate(res_path, gt_path=gt_path, task="segment")
    assert_same_ap(ev.metrics, pycocotools_ap(gt_path, res, iou_type="bbox"))
    assert_same_ap(ev.metrics, pycocotools_ap(gt_path, res, iou_type="segm"), suffix="_mask")
    assert 0 < ev.metrics["iou_mask"] <= 1 and ev.metrics["ap50_mask"] is not None


def test_dataset_form_predictions_equal_results_list(tmp_path):
    gt, res = make_fixture(seed=9, n_images=10)
    # the same predictions as a dataset-form file with other image ids, in another order
    images = [{**im, "id": im["id"] * 7 + 1} for im in reversed(gt["images"])]
    id_map = {im["id"]: im["id"] * 7 + 1 for im in gt["images"]}
    anns = [{**r, "id": k + 1, "image_id": id_map[r["image_id"]]} for k, r in enumerate(res)]
    pred = {"images": images, "annotations": anns, "categories": CATS}
    gt_path = _write(tmp_path, "gt.json", gt)
    a = evaluate(_write(tmp_path, "res.json", res), gt_path=gt_path).metrics
    b = evaluate(_write(tmp_path, "pred.json", pred), gt_path=gt_path).metrics
    for k in (*AP_KEYS, "f1", "f1_pooled", "precision", "recall", "iou_box", "best_conf", "tp", "fp", "fn"):
        assert a[k] == b[k], k


# -- hand-computed P/R/F1 and IoU ---------------------------------------------------------------------------------

def _ds(images, anns):
    return dataset_from_dict({"images": images, "annotations": anns, "categories": CATS}, path=Path("x.json"))


def _im(i):
    return {"id": i, "file_name": f"{i}.png", "width": 100, "height": 100}


def _a(i, image, box, score=None, cat=1, crowd=0, **kw):
    d = {"id": i, "image_id": image, "category_id": cat, "bbox": box, "iscrowd": crowd, **kw}
    if score is not None:
        d["score"] = score
    return d


def test_per_image_and_pooled_f1_hand_computed():
    images = [_im(1), _im(2), _im(3), _im(4)]
    gt = _ds(images, [_a(1, 1, [0, 0, 10, 10]), _a(2, 1, [50, 50, 10, 10]), _a(3, 2, [0, 0, 20, 20])])
    pred = _ds(images, [
        _a(1, 1, [0, 0, 10, 5], 0.9),  # IoU 0.5 with GT 1: a TP (>= 0.5)
        _a(2, 1, [80, 80, 10, 10], 0.8),  # FP
        _a(3, 1, [0, 0, 10, 10], 0.4),  # below conf: ignored
        _a(4, 3, [30, 30, 5, 5], 0.7),  # image 3 has no GT: FP
    ])
    ev = evaluate_detection(gt, pred, iou_thr=0.5, conf_thr=0.5)
    m = ev.metrics
    rows = {r["image_id"]: r for r in ev.per_image}
    assert (rows[1]["tp"], rows[1]["fp"], rows[1]["fn"]) == (1, 1, 1)
    assert rows[1]["precision"] == 0.5 and rows[1]["recall"] == 0.5 and rows[1]["f1"] == 0.5
    assert rows[2]["precision"] is None and rows[2]["recall"] == 0.0 and rows[2]["f1"] == 0.0
    assert rows[3]["precision"] == 0.0 and rows[3]["recall"] is None and rows[3]["f1"] == 0.0
    assert rows[4]["precision"] is None and rows[4]["recall"] is None and rows[4]["f1"] is None  # skipped
    assert m["f1"] == pytest.approx(0.5 / 3)
    assert m["precision"] == pytest.approx(0.25) and m["recall"] == pytest.approx(0.25)
    assert (m["tp"], m["fp"], m["fn"]) == (1, 2, 2)
    assert m["precision_pooled"] == pytest.approx(1 / 3) and m["recall_pooled"] == pytest.approx(1 / 3)
    assert m["f1_pooled"] == pytest.approx(1 / 3)
    assert m["iou_box"] == pytest.approx(0.5)
    assert m["n_images_f1"] == 3


def test_matching_rules_greedy_category_crowd():
    images = [_im(1)]
    gt = _ds(images, [
        _a(1, 1, [0, 0, 10, 10]),  # G1
        _a(2, 1, [4, 0, 10, 10]),  # G2
        _a(3, 1, [60, 60, 30, 30], crowd=1),  # a crowd region
        _a(4, 1, [30, 0, 10, 10], cat=2),  # a branch box
    ])
    pred = _ds(images, [
        _a(1, 1, [3, 0, 10, 10], 0.9),  # IoU 0.54 with G1, 0.82 with G2 → takes G2 (best IoU)
        _a(2, 1, [4, 0, 10, 10], 0.8),  # IoU 1 with G2 (taken), 0.43 with G1 → FP: greedy, not optimal
        _a(3, 1, [62, 62, 10, 10], 0.95),  # inside the crowd region: ignored
        _a(4, 1, [30, 0, 10, 10], 0.7),  # right box, wrong category → FP, and the branch is missed
    ])
    ev = evaluate_detection(gt, pred, iou_thr=0.5, conf_thr=0.5)
    m = ev.metrics
    assert (m["tp"], m["fp"], m["fn"], m["n_gt"]) == (1, 2, 2, 3)
    assert m["iou_box"] == pytest.approx(90 / 110)


def test_iou_box_and_threshold_equality():
    d = np.array([[0, 0, 10, 5], [5, 0, 10, 10], [20, 20, 1, 1]], dtype=float)
    g = np.array([[0, 0, 10, 10]], dtype=float)
    iou = det.box_iou_xywh(d, g)
    assert iou[:, 0] == pytest.approx([0.5, 50 / 150, 0.0])
    from pycocotools import mask as mask_utils

    assert np.array_equal(iou, mask_utils.iou(d, g, [0]))
    assert np.array_equal(det.box_iou_xywh(d, g, gt_crowd=np.array([True])), mask_utils.iou(d, g, [1]))
    m, mi = det.greedy_match(iou, iou_thr=0.5)
    assert m.tolist() == [0, -1, -1] and mi[0] == 0.5


def test_iou_mask_over_matched_instances():
    images = [{"id": 1, "file_name": "a.png", "width": 20, "height": 20}]
    g_mask = np.zeros((20, 20), np.uint8)
    g_mask[0:10, 0:10] = 1
    p_mask = np.zeros((20, 20), np.uint8)
    p_mask[0:10, 0:5] = 1  # half of it: IoU 0.5
    gt = _ds(images, [_a(1, 1, [0, 0, 10, 10], segmentation=rle_from_mask(g_mask))])
    pred = _ds(images, [_a(1, 1, [0, 0, 10, 10], 0.9, segmentation=rle_from_mask(p_mask))])
    m = evaluate_detection(gt, pred, task="segment").metrics
    assert m["iou_box"] == 1.0 and m["iou_mask"] == pytest.approx(0.5)
    assert m["ap50"] == pytest.approx(1.0) and m["ap50_mask"] == pytest.approx(1.0) and m["ap75_mask"] == 0.0


def test_conf_curve_agrees_with_direct_counts():
    gt_d, res = make_fixture(seed=11, n_images=20)
    gt = dataset_from_dict(gt_d, path=Path("gt.json"))
    from harvestcli.core.io.formats.coco import results_to_dataset

    pred = results_to_dataset(res, gt=gt, path=Path("r.json"))
    matches = det.match_images(gt, pred, iou_thr=0.5)
    curves = det.conf_curves(matches)
    for j in (0, 13, 37, 50, 71, 99, 100):
        s = det.summarise_counts(det.counts_at(matches, conf_thr=float(curves.conf[j])))
        for key, arr in (("f1", curves.f1), ("precision", curves.precision), ("recall", curves.recall),
                         ("f1_pooled", curves.f1_pooled), ("precision_pooled", curves.precision_pooled)):
            if s[key] is None:
                assert np.isnan(arr[j]), (key, j)
            else:
                assert arr[j] == pytest.approx(s[key], abs=1e-12), (key, j)
    best = curves.best_conf
    assert curves.best_f1 == pytest.approx(det.summarise_counts(det.counts_at(matches, conf_thr=best))["f1"])
    assert curves.best_f1 >= np.nanmax(curves.f1) - 1e-12


def test_by_size_and_distance():
    images = [_im(1)]
    gt = _ds(images, [_a(1, 1, [0, 0, 10, 10], distance_m=0.4), _a(2, 1, [20, 20, 50, 50], distance_m=0.6),
                      _a(3, 1, [0, 80, 5, 5], distance_m=0.9)])
    pred = _ds(images, [_a(1, 1, [0, 0, 10, 10], 0.9), _a(2, 1, [20, 20, 50, 50], 0.9), _a(3, 1, [90, 0, 4, 4], 0.9)])
    ev = evaluate_detection(gt, pred, by="size")
    rows = {r["bin"]: r for r in ev.by_rows}
    assert rows["small"]["n_gt"] == 2 and rows["small"]["tp"] == 1 and rows["small"]["fp"] == 1
    assert rows["medium"]["recall"] == 1.0 and rows["medium"]["precision"] == 1.0
    assert ev.metrics["recall_small"] == 0.5
    ev = evaluate_detection(gt, pred, by="distance")
    rows = {r["bin"]: r for r in ev.by_rows}
    assert rows["0.3-0.5m"]["recall"] == 1.0 and rows[">0.7m"]["recall"] == 0.0
    assert rows["unassigned"]["fp"] == 1 and rows["0.3-0.5m"]["precision"] is None  # FP has no distance
    gt_no = _ds(images, [_a(1, 1, [0, 0, 10, 10])])
    with pytest.raises(InputError, match=r"annotations\[0\]: no 'occlusion'"):
        evaluate_detection(gt_no, pred, by="occlusion", gt_path=Path("gt.json"))


# -- semantic -----------------------------------------------------------------------------------------------------

def test_semantic_iou_hand_computed(tmp_path):
    import cv2

    (tmp_path / "gt" / "semantic").mkdir(parents=True)
    (tmp_path / "pred" / "semantic").mkdir(parents=True)
    g = np.zeros((4, 4), np.uint8)
    g[0, :] = 1  # 4 apple px
    g[1, :2] = 2  # 2 branch px
    p = np.zeros((4, 4), np.uint8)
    p[0, :3] = 1  # 3 of the apple
    p[1, :] = 2  # 2 right branch + 2 wrong
    cv2.imwrite(str(tmp_path / "gt" / "semantic" / "a.png"), g)
    cv2.imwrite(str(tmp_path / "pred" / "semantic" / "a.png"), p)
    im = {"id": 1, "file_name": "a.png", "width": 4, "height": 4, "semantic_file": "semantic/a.png"}
    _write(tmp_path / "gt", "gt.json", {"images": [im, {**im, "id": 2, "file_name": "b.png"}], "annotations": []})
    _write(tmp_path / "pred", "pred.json", {"images": [im], "annotations": []})
    ev = evaluate(tmp_path / "pred" / "pred.json", gt_path=tmp_path / "gt" / "gt.json", task="semantic")
    m = ev.metrics
    # two images: b.png has the same GT but no prediction (all background)
    # apple: tp 3, fp 0, fn 1+4 → 3/8; branch: tp 2, fp 2, fn 2 → 2/6; background: tp 8+10, fp 1+4+2, fn 2 → 18/27
    assert m["iou_apple"] == pytest.approx(3 / 8)
    assert m["iou_branch"] == pytest.approx(2 / 6)
    assert m["iou_background"] == pytest.approx(18 / 27)
    assert m["miou"] == pytest.approx((3 / 8 + 2 / 6 + 18 / 27) / 3)
    assert ev.per_image[0]["iou_apple"] == pytest.approx(0.75) and ev.per_image[1]["predicted"] is False


def test_semantic_bad_inputs(tmp_path):
    import cv2

    (tmp_path / "semantic").mkdir()
    cv2.imwrite(str(tmp_path / "semantic" / "a.png"), np.full((4, 4), 7, np.uint8))
    cv2.imwrite(str(tmp_path / "semantic" / "small.png"), np.zeros((3, 4), np.uint8))
    im = {"id": 1, "file_name": "a.png", "width": 4, "height": 4, "semantic_file": "semantic/a.png"}
    gt = _write(tmp_path, "gt.json", {"images": [im], "annotations": []})
    with pytest.raises(InputError, match=r"a\.png: holds class value\(s\) \[7\]"):
        evaluate(gt, gt_path=gt, task="semantic")
    bad = _write(tmp_path, "gt2.json", {"images": [{**im, "semantic_file": "semantic/small.png"}], "annotations": []})
    with pytest.raises(InputError, match=r"small\.png: semantic mask is 4x3 but its image is 4x4"):
        evaluate(bad, gt_path=bad, task="semantic")
    none = _write(tmp_path, "gt3.json", {"images": [{k: v for k, v in im.items() if k != "semantic_file"}]})
    with pytest.raises(InputError, match=r"gt3\.json: images\[0\]: no 'semantic_file'"):
        evaluate(none, gt_path=none, task="semantic")
    with pytest.raises(UsageError):
        evaluate(gt, gt_path=gt, task="semantic", by="size")


# -- fruits -------------------------------------------------------------------------------------------------------

def _T(center, axis):
    """A T_camera_fruit whose third column is `axis`."""
    z = np.asarray(axis, float) / np.linalg.norm(axis)
    x = np.cross([0, 1, 0], z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, center
    return T.tolist()


def _fruit(i, center, radius, axis, ann=None, status="ok"):
    return {"id": i, "annotation_id": ann, "status": status, "reason": "", "center_m": list(center),
            "radius_m": radius, "T_camera_fruit": _T(center, axis)}


def _tilt(deg):
    r = math.radians(deg)
    return [math.sin(r), 0.0, math.cos(r)]


def test_fruit_metrics_hand_computed(tmp_path):
    gt = {"frames": [
        {"key": "k1", "fruits": [_fruit(1, [0, 0, 0.4], 0.04, [0, 0, 1], ann=11),
                                 _fruit(2, [0.1, 0, 0.6], 0.045, [0, 0, 1], ann=12),
                                 _fruit(3, [0, 0.1, 0.8], 0.04, [0, 0, 1], ann=13)]},
        {"key": "k2", "fruits": [_fruit(4, [0, 0, 0.45], 0.04, [0, 0, 1], ann=14)]},
    ]}
    pred = {"frames": [
        {"key": "k1", "fruits": [
            _fruit(1, [0.03, 0, 0.4], 0.05, _tilt(5), ann=11),  # by id: centre 3 cm, radius +1 cm, 5°: both right
            _fruit(2, [0.1, 0.06, 0.6], 0.045, _tilt(20)),  # nearest centre: 6 cm and 20°: both wrong
            {"id": 3, "annotation_id": 13, "status": "rejected", "reason": "too few points"},  # GT 3 wrong
        ]},
    ]}  # k2 missing: GT 4 wrong
    gt_p, pred_p = _write(tmp_path, "fruits_gt.json", gt), _write(tmp_path, "fruits.json", pred)
    m = evaluate(pred_p, gt_path=gt_p, task="fruits").metrics
    assert m["n_fruits"] == 4 and m["n_matched"] == 2
    assert m["centre_acc_5cm"] == 0.25 and m["orient_acc_10deg"] == 0.25
    assert m["centre_err_mean_m"] == pytest.approx(0.045)
    assert m["centre_err_sd_m"] == pytest.approx(math.sqrt(2 * 0.015**2))
    assert m["radius_err_mean_m"] == pytest.approx(0.005) and m["radius_err_sd_m"] == pytest.approx(math.sqrt(2 * 0.005**2))
    assert m["orient_err_mean_deg"] == pytest.approx(12.5) and m["orient_err_sd_deg"] == pytest.approx(math.sqrt(2 * 7.5**2))
    assert m["centre_acc_5cm_0.3-0.5m"] == 0.5 and m["orient_acc_10deg_0.3-0.5m"] == 0.5
    assert m["n_fruits_0.3-0.5m"] == 2 and m["centre_err_sd_m_0.3-0.5m"] is None  # one matched fruit there
    assert m["centre_acc_5cm_0.5-0.7m"] == 0.0 and m["centre_acc_5cm_>0.7m"] == 0.0
    assert m["n_rejected"] == 1 and "n_fruits_<0.3m" not in m


def test_fruit_angles_and_bad_input(tmp_path):
    from harvestcli.core.metrics.fruits import approach_axis_from_angles

    assert np.allclose(approach_axis_from_angles(0.0, 0.0), [0, 0, 1])
    assert np.allclose(approach_axis_from_angles(math.pi / 2, math.pi / 6), [0, 0.5, math.sqrt(3) / 2])
    gt = _write(tmp_path, "gt.json", {"frames": [{"key": "k", "fruits": [
        {"id": 1, "center_m": [0, 0, 0.5], "radius_m": 0.04, "theta_rad": 0.0, "phi_rad": 0.0}]}]})
    cases = [
        ({"frames": [{"key": "k", "fruits": [{"id": 1, "center_m": [0, 0], "radius_m": 0.04,
                                               "theta_rad": 0, "phi_rad": 0}]}]}, r"frames\[0\]\.fruits\[0\]: 'center_m'"),
        ({"frames": [{"key": "k", "fruits": [{"id": 1, "center_m": [0, 0, 1], "radius_m": 0.04}]}]},
         r"frames\[0\]\.fruits\[0\]: needs 'T_camera_fruit'"),
        ({"frames": [{"key": "x", "fruits": []}]}, r"frames\[0\]: key 'x' is not in the ground truth"),
        ({"frames": [{"fruits": []}]}, r"frames\[0\]: missing key 'key'"),
        ({"nope": 1}, "not a fruits file"),
    ]
    for k, (data, match) in enumerate(cases):
        p = _write(tmp_path, f"bad{k}.json", data)
        with pytest.raises(InputError, match=match) as info:
            evaluate(p, gt_path=gt, task="fruits")
        assert str(p) in str(info.value)
    extra = _write(tmp_path, "extra.json", {"frames": [{"key": "x", "fruits": []}]})
    m = evaluate(extra, gt_path=gt, task="fruits", ignore_extra=True).metrics
    assert m["centre_acc_5cm"] == 0.0 and m["n_frames_extra_ignored"] == 1


# -- frame keys written from another folder level ------------------------------------------------------------------

def test_align_keys_by_unique_path_suffix():
    from harvestcli.core.metrics.keys import align_keys

    gt = ["color/000000.png", "color/000001.png", "x.png"]
    m = align_keys(["000000.png", "color/000001.png", "a/b/x.png", "zzz.png"], gt, pred_path="p.json", gt_path="g.json")
    assert m == {"000000.png": "color/000000.png", "color/000001.png": "color/000001.png", "a/b/x.png": "x.png"}
    assert align_keys(["S/color/000000.png"], gt, pred_path="p", gt_path="g") == {"S/color/000000.png": "color/000000.png"}
    assert align_keys(["lor/000000.png"], gt, pred_path="p", gt_path="g") == {}  # path components, not characters
    with pytest.raises(InputError, match=r"'000000\.png' matches several keys of g\.json") as info:
        align_keys(["000000.png"], ["a/000000.png", "b/000000.png"], pred_path="p.json", gt_path="g.json")
    assert "p.json" in str(info.value)
    with pytest.raises(InputError, match=r"'a/x\.png' and 'b/x\.png' both match 'x\.png' of g\.json"):
        align_keys(["a/x.png", "b/x.png"], ["x.png"], pred_path="p.json", gt_path="g.json")
    with pytest.raises(InputError, match="both match"):
        align_keys(["color/000000.png", "000000.png"], gt, pred_path="p.json", gt_path="g.json")
    # no pairing by elimination: 'x.png' fits both GT keys even though one is taken by an exact match
    with pytest.raises(InputError, match="matches several keys"):
        align_keys(["a/x.png", "x.png"], ["a/x.png", "b/x.png"], pred_path="p.json", gt_path="g.json")


def test_evaluate_matches_folder_keys_to_prefixed_gt_keys(tmp_path):
    gt, res = make_fixture(seed=3, n_images=6)
    gt = copy.deepcopy(gt)
    for im in gt["images"]:
        im["file_name"] = "color/" + im["file_name"]
    gt_path = _write(tmp_path, "gt.json", gt)
    images = [{**im, "file_name": im["file_name"].split("/", 1)[1]} for im in gt["images"]]
    pred = {"images": images, "annotations": [{**r, "id": k + 1} for k, r in enumerate(res)], "categories": CATS}
    b = evaluate(_write(tmp_path, "pred.json", pred), gt_path=gt_path).metrics
    a = evaluate(_write(tmp_path, "res.json", res), gt_path=gt_path).metrics
    for k in (*AP_KEYS, "f1", "f1_pooled", "precision", "recall", "iou_box", "tp", "fp", "fn"):
        assert a[k] == b[k], k
    fgt = _write(tmp_path, "fruits_gt.json", {"frames": [{"key": "color/000000.png", "fruits": [
        _fruit(1, [0, 0, 0.4], 0.04, [0, 0, 1])]}]})
    fpred = _write(tmp_path, "fruits.json", {"frames": [{"key": "000000.png", "fruits": [
        _fruit(1, [0.01, 0, 0.4], 0.04, [0, 0, 1])]}]})
    assert evaluate(fpred, gt_path=fgt, task="fruits").metrics["centre_acc_5cm"] == 1.0


def test_fruit_orientation_within_the_cone_beside_all_fruits(tmp_path):
    # GT axes tilted 0°, 30°, 70° (outside the 60° cone), 80° (outside); predictions clamped at 60°
    gt = {"frames": [{"key": "k", "fruits": [
        _fruit(1, [0, 0, 0.4], 0.04, _tilt(0)), _fruit(2, [0.2, 0, 0.4], 0.04, _tilt(30)),
        _fruit(3, [0, 0.2, 0.6], 0.04, _tilt(70)), _fruit(4, [0.2, 0.2, 0.6], 0.04, _tilt(80))]}]}
    pred = {"frames": [{"key": "k", "fruits": [
        _fruit(1, [0, 0, 0.4], 0.04, _tilt(4)), _fruit(2, [0.2, 0, 0.4], 0.04, _tilt(50)),
        _fruit(3, [0, 0.2, 0.6], 0.04, _tilt(62)), _fruit(4, [0.2, 0.2, 0.6], 0.04, _tilt(60))]}]}
    m = evaluate(_write(tmp_path, "p.json", pred), gt_path=_write(tmp_path, "g.json", gt), task="fruits").metrics
    assert m["orient_acc_10deg"] == 0.5 and m["n_fruits"] == 4  # 4° and 8° right; 20°, 20° wrong
    assert m["n_fruits_in_cone"] == 2 and m["orient_acc_10deg_in_cone"] == 0.5
    assert m["orient_err_mean_deg_in_cone"] == pytest.approx(12.0)
    assert m["n_fruits_in_cone_0.3-0.5m"] == 2 and m["orient_acc_10deg_in_cone_0.3-0.5m"] == 0.5
    assert m["n_fruits_in_cone_0.5-0.7m"] == 0 and m["orient_acc_10deg_in_cone_0.5-0.7m"] is None
    assert m["orient_acc_10deg_0.5-0.7m"] == 0.5


def test_fruit_annotation_ids_of_another_numbering_do_not_match(tmp_path):
    # a segmenter's instance ids are its own: GT id 1 lies where the prediction id 2 is, and the reverse
    gt = {"frames": [{"key": "k", "fruits": [_fruit(1, [0, 0, 0.4], 0.04, [0, 0, 1], ann=1),
                                             _fruit(2, [0.3, 0, 0.5], 0.04, [0, 0, 1], ann=2)]}]}
    pred = {"frames": [{"key": "k", "fruits": [_fruit(1, [0.3, 0.01, 0.5], 0.04, [0, 0, 1], ann=1),
                                               _fruit(2, [0.01, 0, 0.4], 0.04, [0, 0, 1], ann=2)]}]}
    m = evaluate(_write(tmp_path, "p.json", pred), gt_path=_write(tmp_path, "g.json", gt), task="fruits").metrics
    assert m["n_matched"] == 2 and m["centre_acc_5cm"] == 1.0 and m["centre_err_mean_m"] == pytest.approx(0.01)
