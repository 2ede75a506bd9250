"""evaluate says what makes its figures differ from a plain reading (issue #28 item 5): GT images with no entry in
the predictions (noted, counted, `--only-predicted` leaves them out) and predictions cut at a score threshold (AP
and the PR curve then see only the cut: noted, with `detect/segment --val` to keep the low scores)."""

import json
from pathlib import Path

SAMPLES = Path(__file__).resolve().parents[2] / "samples" / "orchard"


def _write(path: Path, data) -> Path:
    path.write_text(json.dumps(data))
    return path


def _gt(tmp_path, n=4) -> Path:
    images = [{"id": i, "file_name": f"{i}.jpg", "width": 100, "height": 100} for i in range(1, n + 1)]
    anns = [{"id": i, "image_id": i, "category_id": 1, "bbox": [10, 10, 30, 30], "area": 900, "iscrowd": 0}
            for i in range(1, n + 1)]
    return _write(tmp_path / "gt.json", {"images": images, "annotations": anns,
                                         "categories": [{"id": 1, "name": "apple"}]})


def _pred(tmp_path, names, scores) -> Path:
    images = [{"id": i, "file_name": n, "width": 100, "height": 100} for i, n in enumerate(names, 1)]
    anns = [{"id": i, "image_id": i, "category_id": 1, "bbox": [10, 10, 30, 30], "score": s}
            for i, s in zip(range(1, len(names) + 1), scores)]
    return _write(tmp_path / "pred.json", {"images": images, "annotations": anns,
                                           "categories": [{"id": 1, "name": "apple"}]})


def _metrics(tmp_path, name="E"):
    return json.loads((tmp_path / name / "metrics.json").read_text())


def test_unpredicted_gt_images_are_noted_and_only_predicted_leaves_them_out(run_cli, tmp_path):
    gt = _gt(tmp_path)
    pred = _pred(tmp_path, ["1.jpg"], [0.9])
    code, _, err = run_cli("evaluate", pred, "--gt", gt, "--out", tmp_path / "E", "--no-progress")
    assert code == 0, err
    assert "3 GT images have no predictions" in err
    assert len([ln for ln in err.splitlines() if "GT images" in ln]) == 1
    m = _metrics(tmp_path)
    assert m["n_gt_images_unpredicted"] == 3 and m["recall"] == 0.25 and m["n_images"] == 4
    code, _, err = run_cli("evaluate", pred, "--gt", gt, "--out", tmp_path / "E2", "--only-predicted",
                           "--no-progress")
    assert code == 0, err
    assert "have no predictions" not in err
    m = _metrics(tmp_path, "E2")
    assert m["recall"] == 1.0 and m["precision"] == 1.0 and m["n_images"] == 1 and m["only_predicted"] is True


def test_all_gt_images_predicted_says_nothing(run_cli, tmp_path):
    gt = _gt(tmp_path, n=2)
    pred = _pred(tmp_path, ["1.jpg", "2.jpg"], [0.9, 0.1])
    code, _, err = run_cli("evaluate", pred, "--gt", gt, "--out", tmp_path / "E", "--no-progress")
    assert code == 0, err
    assert "note:" not in err
    m = _metrics(tmp_path)
    assert m["n_gt_images_unpredicted"] == 0 and m["pred_cut_at_conf"] is False and m["pred_min_score"] == 0.1


def test_only_predicted_with_a_results_list(run_cli, tmp_path):
    gt = _gt(tmp_path)
    results = _write(tmp_path / "results.json",
                     [{"image_id": 2, "category_id": 1, "bbox": [10, 10, 30, 30], "score": 0.9}])
    code, _, err = run_cli("evaluate", results, "--gt", gt, "--out", tmp_path / "E", "--only-predicted",
                           "--no-progress")
    assert code == 0, err
    m = _metrics(tmp_path)
    assert m["n_images"] == 1 and m["recall"] == 1.0


def test_predictions_cut_at_the_threshold_are_noted(run_cli, tmp_path):
    gt = _gt(tmp_path, n=2)
    pred = _pred(tmp_path, ["1.jpg", "2.jpg"], [0.9, 0.62])
    code, _, err = run_cli("evaluate", pred, "--gt", gt, "--out", tmp_path / "E", "--no-progress")
    assert code == 0, err
    notes = [ln for ln in err.splitlines() if "cut at" in ln]
    assert len(notes) == 1 and "0.62" in notes[0] and "--val" in notes[0], err
    m = _metrics(tmp_path)
    assert m["pred_cut_at_conf"] is True and m["pred_min_score"] == 0.62


def test_detect_val_keeps_low_scores_and_an_explicit_conf_wins(run_cli, tmp_path):
    img = SAMPLES / "images" / sorted(p.name for p in (SAMPLES / "images").iterdir())[0]
    code, _, err = run_cli("detect", img, "--out", tmp_path / "D", "--val", "--imgsz", "160", "--no-progress")
    assert code == 0, err
    settings = json.loads((tmp_path / "D/predictions.json").read_text())["info"]["settings"]
    assert settings["conf"] == 0.001 and settings["max_det"] == 300
    code, _, err = run_cli("detect", img, "--out", tmp_path / "D2", "--val", "--conf", "0.3", "--imgsz", "160",
                           "--no-progress")
    assert code == 0, err
    settings = json.loads((tmp_path / "D2/predictions.json").read_text())["info"]["settings"]
    assert settings["conf"] == 0.3
    code, _, err = run_cli("detect", img, "--out", tmp_path / "D3", "--imgsz", "160", "--no-progress")
    assert code == 0, err
    assert json.loads((tmp_path / "D3/predictions.json").read_text())["info"]["settings"]["conf"] == 0.5


def test_segment_val_keeps_low_scores(run_cli, tmp_path):
    img = SAMPLES / "images" / sorted(p.name for p in (SAMPLES / "images").iterdir())[0]
    code, _, err = run_cli("segment", img, "--out", tmp_path / "S", "--val", "--imgsz", "160", "--no-progress")
    assert code == 0, err
    settings = json.loads((tmp_path / "S/predictions.json").read_text())["info"]["settings"]
    assert settings["conf"] == 0.001 and settings["max_det"] == 300
