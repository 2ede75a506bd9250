"""`harvest label --method model` (the default): boxes + masks from the bundled DaSNet-v2, review.csv, bad input."""

from __future__ import annotations

import csv
import json
import pickle
from dataclasses import replace

import numpy as np
import pytest

from tests.commands.test_label import DISCS, _write_disc_folder
from tests.conftest import SAMPLES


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
    assert not (tmp_path / "o").exists()


def test_model_conf_outside_0_1_is_usage_error(run_cli, tmp_path):
    _write_disc_folder(tmp_path / "imgs", DISCS[:1])
    code, _, err = run_cli("label", tmp_path / "imgs", "--out", tmp_path / "o", "--conf", "-0.5")
    assert code == 2 and "--conf" in err


# -- --fit (method model) -------------------------------------------------------------------------------------------

def _blue_discs(folder, n: int, seed0: int, size: int = 128):
    """Blue 'apples' on green noise (the bundled segmenter finds none) + their COCO file."""
    import cv2

    folder.mkdir(parents=True, exist_ok=True)
    images, anns = [], []
    yy, xx = np.mgrid[:size, :size]
    for i in range(n):
        rng = np.random.default_rng(seed0 + i)
        img = np.zeros((size, size, 3), np.float32)
        img[..., 1] = 110 + 50 * rng.random((size, size))
        img[..., 0] = 40 + 30 * rng.random((size, size))
        img[..., 2] = 30 + 30 * rng.random((size, size))
        img = cv2.GaussianBlur(img, (0, 0), 2.0)
        for _ in range(3):
            r = int(rng.integers(10, 18))
            cx, cy = (int(v) for v in rng.integers(r, size - r, 2))
            d2 = ((xx - cx) ** 2 + (yy - cy) ** 2) / float(r * r)
            inside = d2 <= 1
            img[inside] = np.stack([40 * (1 - .3 * d2), 60 * (1 - .3 * d2), 210 * (1 - .3 * d2)], -1)[inside]
            anns.append({"id": len(anns) + 1, "image_id": i + 1, "category_id": 1,
                         "bbox": [cx - r, cy - r, 2 * r, 2 * r]})
        name = f"img_{i}.png"
        cv2.imwrite(str(folder / name), cv2.cvtColor(np.clip(img, 0, 255).astype(np.uint8), cv2.COLOR_RGB2BGR))
        images.append({"id": i + 1, "file_name": name, "width": size, "height": size})
    seed = folder / "seed.json"
    seed.write_text(json.dumps({"images": images, "annotations": anns, "categories": [{"id": 1, "name": "apple"}]}))
    return seed


def _f1(labeller, gt_json) -> float:
    import cv2

    from harvestcli.core.io.formats import load_dataset
    from harvestcli.core.metrics.detection import counts_at, match_images, summarise_counts
    from harvestcli.core.records import Annotation, Dataset

    gt = load_dataset(gt_json)
    anns = []
    for im in gt.images:
        img = np.ascontiguousarray(cv2.imread(str(gt_json.parent / im.file_name))[..., ::-1])
        for lab in labeller.label(img).labels:
            x0, y0, x1, y1 = lab.box_xyxy
            anns.append(Annotation(id=len(anns) + 1, image_id=im.id, category_id=1,
                                   bbox_xywh=(x0, y0, x1 - x0, y1 - y0), score=lab.score))
    matches = match_images(gt, Dataset(images=gt.images, annotations=anns, categories=gt.categories), iou_thr=0.5)
    return summarise_counts(counts_at(matches, conf_thr=0.0))["f1"]


def test_fit_raises_f1_on_held_back_images(tmp_path):
    """Fine-tuned on 4 seed images, the labeller finds the held-back images' blue apples the bundled one misses;
    the threshold it saves is the cross-validated one."""
    from harvestcli.core.label.fit_model import ModelFitConfig, fit_labeller
    from harvestcli.core.label.model_labeller import ModelLabeller

    seed = _blue_discs(tmp_path / "seed", 4, 0)
    held = _blue_discs(tmp_path / "held", 3, 100)
    before = _f1(ModelLabeller.load(None, imgsz=128), held)
    info = fit_labeller(seed, tmp_path / "out", config=ModelFitConfig(epochs=1, repeat=4, imgsz=96, folds=2,
                                                                       lr=2e-3, infer_imgsz=192))
    sidecar = json.loads((tmp_path / "out" / "labeller.pt.json").read_text())
    assert sidecar["threshold"] == info["threshold"] and sidecar["cv"]["folds"] == 2 and sidecar["seed_images"] == 4
    fitted = ModelLabeller.load(tmp_path / "out", imgsz=128)
    assert fitted.threshold == sidecar["threshold"]
    after = _f1(fitted, held)
    assert after >= before + 0.1, (before, after)
    assert not (tmp_path / "out" / ".fit").exists()



def test_fit_keeps_the_start_weights_when_fine_tuning_does_not_beat_them_on_the_held_out_folds(tmp_path):
    """A seed of apples the bundled network already finds, and a schedule that wrecks it (a huge learning rate):
    the held-out folds say so, and labeller.pt is the start weights with the threshold calibrated on the seed."""
    import torch

    from harvestcli.core.io.formats.coco import load_coco, save_coco
    from harvestcli.core.label.fit_model import ModelFitConfig, fit_labeller
    from harvestcli.core.label.model_labeller import resolve_model_path
    from harvestcli.core.nn.checkpoint import load_checkpoint

    ds = load_coco(SAMPLES / "orchard" / "annotations.json")
    ids = {im.id for im in ds.images[:4]}
    seed = tmp_path / "seed.json"
    save_coco(seed, replace(ds, images=[replace(im, file_name=str((SAMPLES / "orchard" / im.file_name).resolve()))
                                        for im in ds.images if im.id in ids],
                            annotations=[a for a in ds.annotations if a.image_id in ids], root=None))
    info = fit_labeller(seed, tmp_path / "out", config=ModelFitConfig(epochs=1, repeat=1, imgsz=160, folds=2,
                                                                       lr=50.0, infer_imgsz=320))
    assert info["imgsz"] == 320
    assert info["kept"] == "start", info["kept_why"]
    assert info["cv_start"]["f1"] >= info["cv"]["f1"] and info["cv_start"]["f1"] > 0.5
    assert info["threshold"] == info["cv_start"]["threshold"]
    assert "start weights" in info["kept_why"]
    start = load_checkpoint(resolve_model_path(None)[0])["model"]
    kept = load_checkpoint(tmp_path / "out" / "labeller.pt")["model"]
    assert all(torch.equal(start[k], kept[k]) for k in start)
    assert not (tmp_path / "out" / ".fit").exists()


def test_fit_from_the_command_and_reuse_uses_the_sidecar_threshold(run_cli, tmp_path):
    seed = _blue_discs(tmp_path / "imgs", 2, 0)
    out = tmp_path / "out"
    code, stdout, err = run_cli("label", tmp_path / "imgs", "--out", out, "--fit", seed, "--epochs", "1",
                                "--fit-imgsz", "64", "--no-progress")
    assert code == 0, err
    sidecar = json.loads((out / "labeller.pt.json").read_text())
    assert "fitted the labeller on 2 images" in stdout and f"score threshold {sidecar['threshold']:.2f}" in stdout
    args = json.loads(json.dumps(__import__("yaml").safe_load((out / "args.yaml").read_text())))
    assert args["method"] == "model" and args["conf"] == sidecar["threshold"]
    assert (out / "labeller.pt").is_file() and sidecar["schedule"]["epochs"] == 1
    # reuse with --model DIR: the sidecar's threshold decides which labels are kept
    sidecar["threshold"] = 0.9
    (out / "labeller.pt.json").write_text(json.dumps(sidecar))
    code, stdout, err = run_cli("label", tmp_path / "imgs", "--out", tmp_path / "again", "--model", out, "--json",
                                "--no-progress")
    assert code == 0, err
    s = _summary(stdout)
    assert s["conf"] == 0.9 and s["threshold_from"] == "fit"
    labels = json.loads((tmp_path / "again" / "labels.json").read_text())
    assert all(a["score"] >= 0.9 for a in labels["annotations"])


@pytest.mark.parametrize("case", ["no_boxes", "images_missing", "missing_seed", "evil_model"])
def test_fit_bad_input_is_exit_3_one_line(run_cli, tmp_path, capsys, case):
    seed = _blue_discs(tmp_path / "imgs", 1, 0)
    extra = []
    name = seed.name
    if case == "no_boxes":
        data = json.loads(seed.read_text())
        data["annotations"] = []
        seed.write_text(json.dumps(data))
    elif case == "images_missing":
        (tmp_path / "imgs" / "img_0.png").rename(tmp_path / "elsewhere.png")
        (tmp_path / "imgs" / "other.png").write_bytes((tmp_path / "elsewhere.png").read_bytes())
    elif case == "missing_seed":
        seed = tmp_path / "nope.json"
        name = seed.name
    else:
        evil = tmp_path / "evil.pt"
        evil.write_bytes(pickle.dumps({"format": "harvestcli-detector", "x": _Boom()}))
        extra, name = ["--model", evil], evil.name
    code, stdout, err = run_cli("label", tmp_path / "imgs", "--out", tmp_path / "o", "--fit", seed, *extra,
                                "--epochs", "1", "--fit-imgsz", "64", "--no-progress")
    _one_line_exit_3(code, err, name)
    assert "this pickle ran code" not in stdout + err + capsys.readouterr().out
    assert not (tmp_path / "o").exists()


def test_fit_labels_at_the_start_models_own_size(tmp_path):
    """The fitted labeller (and its cross-validation) works at the size the start checkpoint was validated at, not
    at a size tied to the training crops: a LedNet validated at 384 is compared and reused at 384."""
    from harvestcli.core.label.fit_model import ModelFitConfig, fit_labeller
    from harvestcli.core.label.model_labeller import ModelLabeller
    from harvestcli.core.nn.checkpoint import bundled_weights

    seed = _blue_discs(tmp_path / "seed", 2, 0, size=96)
    lednet = bundled_weights("lednet_lwnet.pt")
    info = fit_labeller(seed, tmp_path / "out", init=lednet, config=ModelFitConfig(epochs=1, imgsz=64, folds=2))
    assert info["imgsz"] == 384 == ModelLabeller.load(lednet).detector.imgsz
    assert ModelLabeller.load(tmp_path / "out").detector.imgsz == 384


def test_corrections_exported_from_a_labelling_tool_go_back_in_as_fit_data(run_cli, tmp_path):
    """The labelling team's loop: labels corrected in LabelMe (a folder of per-image JSON) are a --fit seed as they
    are; the classical method, which reads COCO seeds only, says so in one line."""
    seed = _blue_discs(tmp_path / "imgs", 2, 0)
    code, _, err = run_cli("convert", seed, "--to", "labelme", "--out", tmp_path / "corrected")
    assert code == 0, err
    code, stdout, err = run_cli("label", tmp_path / "imgs", "--out", tmp_path / "out", "--fit", tmp_path / "corrected",
                                "--epochs", "1", "--fit-imgsz", "64", "--no-progress")
    assert code == 0, err
    sidecar = json.loads((tmp_path / "out" / "labeller.pt.json").read_text())
    assert sidecar["seed_images"] == 2 and sidecar["seed_boxes"] == 6
    code, _, err = run_cli("label", tmp_path / "imgs", "--out", tmp_path / "crcnn", "--method", "crcnn", "--fit",
                           tmp_path / "corrected", "--no-filter", "--no-progress")
    assert code == 3 and len([ln for ln in err.splitlines() if ln.strip()]) == 1, err


def test_labels_are_the_segmenters_own_boxes_and_masks(tmp_path):
    """The labeller runs DaSNet-v2 without its branch head and decodes masks for its labels alone (speed); the
    labels are what the full forward and `harvest segment`'s decoding give, mask for mask."""
    import cv2

    from harvestcli.core.label.model_labeller import ModelLabeller
    from harvestcli.core.segment.rle import rles_from_masks

    lab = ModelLabeller.load(None, imgsz=320)
    _write_disc_folder(tmp_path / "imgs", DISCS)
    image = np.ascontiguousarray(cv2.imread(str(tmp_path / "imgs" / "img_0.png"))[:, :, ::-1])
    got = lab.label(image).labels
    det = lab.detector
    batch, params = det.preprocess([image])
    boxes, scores, _, masks, semantic = det.postprocess(det.forward(batch), params=params,
                                                        sizes_hw=[image.shape[:2]])[0]
    keep = np.flatnonzero(scores >= lab.threshold)
    assert semantic is not None and len(got) == len(keep) >= 3
    assert [g.score for g in got] == [float(scores[i]) for i in keep]
    assert [g.box_xyxy for g in got] == [tuple(float(v) for v in boxes[i]) for i in keep]
    assert [g.rle for g in got] == rles_from_masks(masks[keep])

