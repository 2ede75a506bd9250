"""`harvest evaluate`: outputs, JSON summary, every task end to end, and bad input → exit 3 naming file and entry."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest

from harvestcli.core.io.formats.coco import rle_from_mask

CATS = [{"id": 1, "name": "apple"}, {"id": 2, "name": "branch"}]


def _write(path, data):
    path.write_text(json.dumps(data) if not isinstance(data, str) else data)
    return path


def _mask(box, h=60, w=80):
    m = np.zeros((h, w), np.uint8)
    x, y, bw, bh = box
    m[y:y + bh, x:x + bw] = 1
    return m


@pytest.fixture
def files(tmp_path):
    images = [{"id": i, "file_name": f"f{i}.png", "width": 80, "height": 60} for i in (1, 2, 3)]
    boxes = {1: [[0, 0, 10, 10], [30, 30, 20, 20]], 2: [[5, 5, 40, 40]], 3: []}
    gt_anns, _preds = [], []
    k = 1
    for im, bs in boxes.items():
        for b in bs:
            gt_anns.append({"id": k, "image_id": im, "category_id": 1, "bbox": b, "area": b[2] * b[3], "iscrowd": 0,
                            "segmentation": rle_from_mask(_mask(b)), "distance_m": 0.4 + 0.2 * k,
                            "occlusion": 0.1 * k})
            k += 1
    gt = {"images": images, "annotations": gt_anns, "categories": CATS}
    # f1: one hit + one miss (score 0.3); f2: hit; f3: a false positive
    pred_anns = [
        {"id": 1, "image_id": 1, "category_id": 1, "bbox": [0, 0, 10, 10], "score": 0.9,
         "segmentation": rle_from_mask(_mask([0, 0, 10, 10]))},
        {"id": 2, "image_id": 1, "category_id": 1, "bbox": [30, 30, 20, 20], "score": 0.3,
         "segmentation": rle_from_mask(_mask([30, 30, 20, 20]))},
        {"id": 3, "image_id": 2, "category_id": 1, "bbox": [5, 5, 40, 40], "score": 0.8,
         "segmentation": rle_from_mask(_mask([5, 5, 40, 20]))},
        {"id": 4, "image_id": 3, "category_id": 1, "bbox": [60, 40, 10, 10], "score": 0.7,
         "segmentation": rle_from_mask(_mask([60, 40, 10, 10]))},
    ]
    pred = {"images": images, "annotations": pred_anns, "categories": CATS}
    results = [{k2: v for k2, v in a.items() if k2 != "id"} for a in pred_anns]
    return {
        "gt": _write(tmp_path / "gt.json", gt), "pred": _write(tmp_path / "pred.json", pred),
        "results": _write(tmp_path / "results.json", results), "gt_data": gt, "pred_data": pred,
        "results_data": results, "dir": tmp_path,
    }


def test_help_has_example(run_cli):
    code, out, _ = run_cli("evaluate", "--help")
    assert code == 0 and "Example: harvest evaluate" in out and "--max-dets" in out


def test_detect_writes_outputs(run_cli, files):
    out = files["dir"] / "eval"
    code, stdout, err = run_cli("evaluate", files["pred"], "--gt", files["gt"], "--out", out)
    assert code == 0, err
    assert "AP50" in stdout and "F1 (per-image mean)" in stdout
    m = json.loads((out / "metrics.json").read_text())
    for key in ("f1", "f1_pooled", "precision", "recall", "precision_pooled", "recall_pooled", "iou_box", "ap", "ap50",
                "ap75", "ap_small", "ap_medium", "ap_large", "best_conf", "iou_thr", "conf_thr", "max_dets", "task",
                "tp", "fp", "fn", "n_images", "n_gt", "n_pred"):
        assert key in m, key
    assert (m["task"], m["iou_thr"], m["conf_thr"], m["max_dets"]) == ("detect", 0.5, 0.5, 300)
    # f1: TP1 FN1 → F1 2/3; f2: F1 1; f3: FP only → F1 0 → mean 5/9; pooled: TP2 FP1 FN1 → 4/6
    assert m["f1"] == pytest.approx(5 / 9) and m["f1_pooled"] == pytest.approx(2 / 3)
    assert (m["tp"], m["fp"], m["fn"]) == (2, 1, 1)
    rows = list(csv.DictReader((out / "per_image.csv").open()))
    assert [r["file_name"] for r in rows] == ["f1.png", "f2.png", "f3.png"]
    assert rows[2]["recall"] == "" and float(rows[2]["f1"]) == 0.0
    import cv2

    for name in ("pr_curve.png", "f1_conf.png"):
        img = cv2.imread(str(out / name))
        assert img is not None and img.shape[0] > 200 and img.std() > 10
    assert (out / "args.yaml").exists()
    assert not list(out.glob(".*tmp*"))  # atomic writes leave no temporaries


def test_json_summary_is_last_line(run_cli, files):
    code, stdout, _ = run_cli("evaluate", files["results"], "--gt", files["gt"], "--out", files["dir"] / "e",
                              "--json", "--conf", "0.25", "--iou", "0.6", "--max-dets", "50")
    assert code == 0
    summary = json.loads(stdout.strip().splitlines()[-1])
    assert summary["conf_thr"] == 0.25 and summary["iou_thr"] == 0.6 and summary["max_dets"] == 50
    assert summary["f1_pooled"] == pytest.approx(6 / 7)  # TP3 FP1 FN0


def test_results_list_equals_dataset_form(run_cli, files):
    a, b = files["dir"] / "a", files["dir"] / "b"
    assert run_cli("evaluate", files["pred"], "--gt", files["gt"], "--out", a)[0] == 0
    assert run_cli("evaluate", files["results"], "--gt", files["gt"], "--out", b)[0] == 0
    ma, mb = (json.loads((d / "metrics.json").read_text()) for d in (a, b))
    for k in ("f1", "f1_pooled", "ap", "ap50", "iou_box", "best_conf"):
        assert ma[k] == mb[k]


def test_segment_task(run_cli, files):
    out = files["dir"] / "seg"
    code, stdout, err = run_cli("evaluate", files["pred"], "--gt", files["gt"], "--task", "segment", "--out", out)
    assert code == 0, err
    m = json.loads((out / "metrics.json").read_text())
    assert m["iou_mask"] == pytest.approx((1.0 + 0.5) / 2) and "ap_mask" in m and "ap50_mask" in m
    assert "mask IoU" in stdout


def test_by_distance_and_size(run_cli, files):
    out = files["dir"] / "by"
    code, stdout, err = run_cli("evaluate", files["pred"], "--gt", files["gt"], "--by", "distance", "--out", out)
    assert code == 0, err
    m = json.loads((out / "metrics.json").read_text())
    assert m["recall_0.5-0.7m"] == 1.0 and m["recall_>0.7m"] == 0.5
    assert "by distance" in stdout
    code, stdout, _ = run_cli("evaluate", files["pred"], "--gt", files["gt"], "--by", "size", "--out", out,
                              "--overwrite")
    assert code == 0 and "small" in stdout
    code, _, err = run_cli("evaluate", files["pred"], "--gt", files["gt"], "--by", "colour", "--out", out,
                           "--overwrite")
    assert code == 2


def test_missing_gt_image_counts_as_missed_and_extra_image_is_an_error(run_cli, files):
    pred = dict(files["pred_data"])
    pred["images"] = [im for im in pred["images"] if im["id"] != 2]
    pred["annotations"] = [a for a in pred["annotations"] if a["image_id"] != 2]
    p = _write(files["dir"] / "p2.json", pred)
    out = files["dir"] / "m"
    assert run_cli("evaluate", p, "--gt", files["gt"], "--out", out)[0] == 0
    m = json.loads((out / "metrics.json").read_text())
    assert (m["tp"], m["fn"]) == (1, 2)
    extra = dict(files["pred_data"])
    extra["images"] = extra["images"] + [{"id": 9, "file_name": "other.png", "width": 80, "height": 60}]
    extra["annotations"] = extra["annotations"] + [{"id": 9, "image_id": 9, "category_id": 1, "bbox": [0, 0, 5, 5],
                                                    "score": 0.9}]
    p = _write(files["dir"] / "p3.json", extra)
    code, _, err = run_cli("evaluate", p, "--gt", files["gt"], "--out", out, "--overwrite")
    assert code == 3 and "p3.json" in err and "images[3]" in err and "other.png" in err and "--ignore-extra" in err
    code, _, err = run_cli("evaluate", p, "--gt", files["gt"], "--out", out, "--ignore-extra", "--overwrite")
    assert code == 0, err
    assert json.loads((out / "metrics.json").read_text())["n_images_extra_ignored"] == 1
    res = files["results_data"] + [{"image_id": 77, "category_id": 1, "bbox": [0, 0, 5, 5], "score": 0.5}]
    p = _write(files["dir"] / "r3.json", res)
    code, _, err = run_cli("evaluate", p, "--gt", files["gt"], "--out", out, "--overwrite")
    assert code == 3 and "r3.json" in err and "[4]" in err and "image_id 77" in err
    assert run_cli("evaluate", p, "--gt", files["gt"], "--out", out, "--ignore-extra", "--overwrite")[0] == 0


def _bad_pred(files, mutate):
    pred = json.loads(json.dumps(files["pred_data"]))
    mutate(pred)
    return pred


@pytest.mark.parametrize(
    "mutate, expect",
    [
        (lambda p: p["annotations"][1].pop("bbox"), "annotations[1]: missing key 'bbox'"),
        (lambda p: p["annotations"][2].__setitem__("bbox", [0, 0, -3, 4]), "annotations[2]: box has negative size"),
        (lambda p: p["annotations"][0].__setitem__("segmentation", rle_from_mask(np.zeros((5, 5), np.uint8))),
         "annotations[0]: mask size 5x5 differs"),
        (lambda p: p["annotations"][3].__setitem__("category_id", 7), "annotations[3]: category_id 7"),
        (lambda p: p["annotations"][1].pop("score"), "annotations[1]: prediction has no 'score'"),
        (lambda p: (p["images"][2].__setitem__("width", 81), p["annotations"][3].pop("segmentation")),
         "images[2]: 'f3.png' is 81x60 but 80x60 in the ground truth"),
        (lambda p: p.pop("images"), "missing key 'images'"),
    ],
)
def test_bad_predictions_exit_3(run_cli, files, mutate, expect):
    p = _write(files["dir"] / "bad.json", _bad_pred(files, mutate))
    code, _, err = run_cli("evaluate", p, "--gt", files["gt"], "--out", files["dir"] / "o")
    assert code == 3, err
    assert "bad.json" in err and expect in err
    assert "Traceback" not in err


def test_category_not_in_gt_even_if_in_prediction_file(run_cli, files):
    pred = _bad_pred(files, lambda p: p["annotations"][0].__setitem__("category_id", 3))
    pred["categories"] = CATS + [{"id": 3, "name": "leaf"}]
    p = _write(files["dir"] / "cat.json", pred)
    code, _, err = run_cli("evaluate", p, "--gt", files["gt"], "--out", files["dir"] / "o")
    assert code == 3 and "cat.json" in err and "annotations[0]: category_id 3 is not among the ground truth" in err


def test_nan_score_and_malformed_json(run_cli, files):
    text = json.dumps(files["results_data"]).replace('"score": 0.8', '"score": NaN', 1)
    p = _write(files["dir"] / "nan.json", text)
    code, _, err = run_cli("evaluate", p, "--gt", files["gt"], "--out", files["dir"] / "o")
    assert code == 3 and "nan.json" in err and "[2]" in err and "'score' must be a finite number" in err
    p = _write(files["dir"] / "broken.json", '{"images": [')
    code, _, err = run_cli("evaluate", p, "--gt", files["gt"], "--out", files["dir"] / "o")
    assert code == 3 and "broken.json" in err and "malformed JSON at line 1" in err
    code, _, err = run_cli("evaluate", files["pred"], "--gt", files["dir"] / "nope.json", "--out", files["dir"] / "o")
    assert code == 3 and "nope.json" in err and "no such file" in err


def test_segment_needs_masks(run_cli, files):
    pred = _bad_pred(files, lambda p: p["annotations"][2].pop("segmentation"))
    p = _write(files["dir"] / "nomask.json", pred)
    code, _, err = run_cli("evaluate", p, "--gt", files["gt"], "--task", "segment", "--out", files["dir"] / "o")
    assert code == 3 and "nomask.json" in err and "annotations[2]" in err and "segmentation" in err
    res = [dict(r) for r in files["results_data"]]
    res[1].pop("segmentation")
    p = _write(files["dir"] / "nomask_res.json", res)
    code, _, err = run_cli("evaluate", p, "--gt", files["gt"], "--task", "segment", "--out", files["dir"] / "o")
    assert code == 3 and "nomask_res.json" in err and "[1]" in err


def test_semantic_task(run_cli, tmp_path):
    import cv2

    for d in ("gt/semantic", "pred/semantic"):
        (tmp_path / d).mkdir(parents=True)
    g = np.zeros((6, 8), np.uint8)
    g[:2] = 1
    g[4:, :4] = 2
    cv2.imwrite(str(tmp_path / "gt/semantic/a.png"), g)
    cv2.imwrite(str(tmp_path / "pred/semantic/a.png"), g)
    im = {"id": 1, "file_name": "a.png", "width": 8, "height": 6, "semantic_file": "semantic/a.png"}
    gt = _write(tmp_path / "gt/gt.json", {"images": [im], "annotations": [], "categories": CATS})
    pred = _write(tmp_path / "pred/pred.json", {"images": [im], "annotations": [], "categories": CATS})
    out = tmp_path / "out"
    code, stdout, err = run_cli("evaluate", pred, "--gt", gt, "--task", "semantic", "--out", out, "--json")
    assert code == 0, err
    s = json.loads(stdout.strip().splitlines()[-1])
    assert s["iou_apple"] == 1.0 and s["iou_branch"] == 1.0 and s["miou"] == 1.0
    assert "evaluate (scoring): 1 images done in" in err  # the per-image loop's progress, on stderr
    assert (out / "per_image.csv").exists() and not (out / "pr_curve.png").exists()


def _fruit(center, axis_deg=0.0, ann=None):
    r = math.radians(axis_deg)
    z = [math.sin(r), 0.0, math.cos(r)]
    x = [math.cos(r), 0.0, -math.sin(r)]
    T = [[x[0], 0, z[0], center[0]], [x[1], 1, z[1], center[1]], [x[2], 0, z[2], center[2]], [0, 0, 0, 1]]
    return {"id": 1, "annotation_id": ann, "status": "ok", "reason": "", "center_m": center, "radius_m": 0.04,
            "T_camera_fruit": T, "n_points": 100, "votes": 10}


def test_fruits_task(run_cli, tmp_path):
    gt = _write(tmp_path / "fruits_gt.json", {"frames": [{"key": "k", "stamp_ns": 0, "fruits": [
        _fruit([0, 0, 0.4], ann=1), _fruit([0.1, 0, 0.6], ann=2), _fruit([0, 0, 0.9], ann=3)]}]})
    pred = _write(tmp_path / "fruits.json", {"frames": [{"key": "k", "stamp_ns": 0, "fruits": [
        _fruit([0.01, 0, 0.4], 3.0, ann=1), _fruit([0.1, 0, 0.68], 30.0, ann=2)]}]})
    out = tmp_path / "out"
    code, stdout, err = run_cli("evaluate", pred, "--gt", gt, "--task", "fruits", "--out", out)
    assert code == 0, err
    assert "evaluate (matching): 1 frames done in" in err  # the per-frame loop's progress, on stderr
    assert "centre acc (5 cm)" in stdout and "0.3-0.5m" in stdout
    m = json.loads((out / "metrics.json").read_text())
    assert m["centre_acc_5cm"] == pytest.approx(1 / 3) and m["orient_acc_10deg"] == pytest.approx(1 / 3)
    assert m["centre_acc_5cm_0.3-0.5m"] == 1.0 and m["centre_acc_5cm_0.5-0.7m"] == 0.0
    assert m["centre_acc_5cm_>0.7m"] == 0.0
    code, _, err = run_cli("evaluate", pred, "--gt", gt, "--task", "fruits", "--by", "size", "--out", out,
                           "--overwrite")
    assert code == 2
    bad = _write(tmp_path / "bad.json", {"frames": [{"key": "k", "fruits": [{"id": 1, "status": "ok",
                                                                              "center_m": [0, 0, 1]}]}]})
    code, _, err = run_cli("evaluate", bad, "--gt", gt, "--task", "fruits", "--out", out, "--overwrite")
    assert code == 3 and "bad.json" in err and "frames[0].fruits[0]: missing key 'radius_m'" in err


@pytest.mark.parametrize("task, stages", [("detect", ["matching"]), ("segment", ["matching", "mask IoU"])])
def test_progress_on_stderr_and_no_progress(run_cli, files, task, stages):
    out = files["dir"] / "e"
    args = ("evaluate", files["pred"], "--gt", files["gt"], "--task", task, "--out", out, "--json")
    code, shown, err = run_cli(*args)
    assert code == 0, err
    # run_cli's stderr is not a terminal: plain lines, at least the final one of each per-image loop
    for stage in stages:
        assert f"evaluate ({stage}): 3 images done in" in err
    metrics = (out / "metrics.json").read_text()
    code, quiet, err = run_cli(*args, "--no-progress", "--overwrite")
    assert code == 0 and err == ""
    assert quiet == shown and (out / "metrics.json").read_text() == metrics
    assert json.loads(quiet.strip().splitlines()[-1])["n_images"] == 3
