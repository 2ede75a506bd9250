"""`harvest label --method model` (the default): boxes + masks from the bundled DaSNet-v2, review.csv, bad input."""

from __future__ import annotations

import csv
import json
import pickle

import numpy as np
import pytest

from tests.commands.test_label import DISCS, _write_disc_folder


def _summary(stdout: str) -> dict:
    return json.loads(stdout.strip().splitlines()[-1])


def _review(path) -> list[dict]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def test_default_method_writes_boxes_masks_and_review(run_cli, tmp_path):
    _write_disc_folder(tmp_path / "imgs", DISCS)
    out = tmp_path / "out"
    code, stdout, err = run_cli("label", tmp_path / "imgs", "--out", out, "--json", "--no-progress")
    assert code == 0, err
    s = _summary(stdout)
    assert s["method"] == "model" and s["images"] == 2 and s["annotations"] >= 6
    labels = json.loads((out / "labels.json").read_text())
    for a in labels["annotations"]:
        assert a["source"] == "auto" and s["conf"] <= a["score"] <= 1
        assert a["segmentation"]["size"] == [320, 320] and isinstance(a["segmentation"]["counts"], str)
    rows = _review(out / "review.csv")
    assert [r["rank"] for r in rows] == ["1", "2"] and {r["file_name"] for r in rows} == {"img_0.png", "img_1.png"}
    assert all(r["reasons"] for r in rows)
    # --resume: nothing new, the review list still has every image
    code, stdout, err = run_cli("label", tmp_path / "imgs", "--out", out, "--resume", "--json", "--no-progress")
    assert code == 0, err
    assert _summary(stdout)["skipped"] == 2 and len(_review(out / "review.csv")) == 2


def test_review_ranks_the_image_whose_views_disagree_first():
    """One image's mirrored view misses one of its labels and has a box elsewhere: it heads the list."""
    from harvestcli.core.label.review import ranked, review_csv, review_image

    boxes = np.array([[10, 10, 50, 50], [100, 100, 140, 150], [200, 40, 240, 80]], float)
    scores = np.array([0.9, 0.85, 0.95])
    good = review_image(boxes=boxes, scores=scores, threshold=0.5, margin=0.15, flip_boxes=boxes + 1,
                        flip_scores=scores, fills=np.array([0.8, 0.75, 0.8]))
    broken = review_image(boxes=boxes, scores=scores, threshold=0.5, margin=0.15,
                          flip_boxes=np.array([[10, 10, 50, 50], [300, 300, 330, 330]], float),
                          flip_scores=np.array([0.9, 0.8]), fills=np.array([0.8, 0.1, 0.8]))
    near = review_image(boxes=boxes, scores=np.array([0.9, 0.55, 0.45]), threshold=0.5, margin=0.15,
                        flip_boxes=boxes[:2], flip_scores=np.array([0.9, 0.55]), fills=np.array([0.8, 0.8]))
    order = ranked([("good.png", good), ("near.png", near), ("broken.png", broken)])
    assert [name for _, name, _ in order] == ["broken.png", "near.png", "good.png"]
    assert broken.flip_disagree == 3 and broken.low_mask_fill == 1 and good.expected_errors == 0
    assert "mirrored view" in broken.reasons and "under 40%" in broken.reasons
    assert "near the threshold 0.50 (1 just above, 1 just below)" in near.reasons
    text = review_csv([("good.png", good), ("broken.png", broken)])
    assert text.splitlines()[1].startswith("1,broken.png,3,")


def test_crcnn_runs_end_to_end_with_a_review(run_cli, tmp_path):
    seed = _write_disc_folder(tmp_path / "imgs", DISCS)
    out = tmp_path / "out"
    code, stdout, err = run_cli("label", tmp_path / "imgs", "--out", out, "--method", "crcnn", "--fit", seed,
                                "--no-filter", "--json", "--no-progress", "--workers", "1")
    assert code == 0, err
    s = _summary(stdout)
    assert s["method"] == "crcnn" and s["annotations"] >= 4
    assert (out / "labeller.npz").is_file()
    labels = json.loads((out / "labels.json").read_text())
    assert all("segmentation" not in a for a in labels["annotations"])
    rows = _review(out / "review.csv")
    assert len(rows) == 2 and all(r["reasons"] for r in rows)


def _one_line_exit_3(code, err, name):
    assert code == 3, err
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and "harvest: error:" in lines[0] and name in lines[0], err


class _Boom:
    def __reduce__(self):
        return (print, ("this pickle ran code",))


@pytest.mark.parametrize("kind", ["pickle_with_code", "not_weights", "folder_without_labeller"])
def test_model_that_is_not_a_harvest_checkpoint_is_exit_3(run_cli, tmp_path, capsys, kind):
    _write_disc_folder(tmp_path / "imgs", DISCS[:1])
    if kind == "pickle_with_code":
        model = tmp_path / "evil.pt"
        model.write_bytes(pickle.dumps({"format": "harvestcli-detector", "x": _Boom()}))
    elif kind == "not_weights":
        model = tmp_path / "notes.pt"
        model.write_text("not weights")
    else:
        model = tmp_path / "empty"
        model.mkdir()
    code, stdout, err = run_cli("label", tmp_path / "imgs", "--out", tmp_path / "o", "--model", model,
                                "--no-progress")
    _one_line_exit_3(code, err, model.name)
    assert "this pickle ran code" not in stdout + err + capsys.readouterr().out


def test_model_conf_outside_0_1_is_usage_error(run_cli, tmp_path):
    _write_disc_folder(tmp_path / "imgs", DISCS[:1])
    code, _, err = run_cli("label", tmp_path / "imgs", "--out", tmp_path / "o", "--conf", "-0.5")
    assert code == 2 and "--conf" in err
