from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import SAMPLES


def _write_disc_folder(folder: Path, discs_per_image: list[list[tuple[int, int, int]]], *, boxes: bool = True) -> Path:
    """Images of red discs on green noise + a COCO seed file listing their boxes."""
    import cv2

    folder.mkdir(parents=True, exist_ok=True)
    yy, xx = np.mgrid[:320, :320]
    images, anns = [], []
    for i, discs in enumerate(discs_per_image):
        rng = np.random.default_rng(i)
        img = np.zeros((320, 320, 3), np.float32)
        img[..., 1] = 110 + 50 * rng.random((320, 320))
        img[..., 0] = 40 + 30 * rng.random((320, 320))
        img[..., 2] = 30 + 30 * rng.random((320, 320))
        img = cv2.GaussianBlur(img, (0, 0), 2.0)
        for cx, cy, r in discs:
            d2 = ((xx - cx) ** 2 + (yy - cy) ** 2) / float(r * r)
            inside = d2 <= 1
            img[inside] = np.stack([200 * (1 - 0.35 * d2), 35 * (1 - 0.35 * d2), 40 * (1 - 0.35 * d2)], -1)[inside]
            anns.append({"id": len(anns) + 1, "image_id": i + 1, "category_id": 1, "bbox": [cx - r, cy - r, 2 * r, 2 * r]})
        name = f"img_{i}.png"
        cv2.imwrite(str(folder / name), cv2.cvtColor(np.clip(img, 0, 255).astype(np.uint8), cv2.COLOR_RGB2BGR))
        images.append({"id": i + 1, "file_name": name, "width": 320, "height": 320})
    seed = folder / "seed.json"
    seed.write_text(json.dumps({"images": images, "annotations": anns if boxes else [],
                                "categories": [{"id": 1, "name": "apple"}]}))
    return seed


DISCS = [[(60, 70, 24), (200, 90, 30), (120, 230, 20), (260, 250, 26)],
         [(80, 200, 28), (230, 60, 22), (250, 200, 32), (100, 60, 18)]]


def test_fit_label_reuse_and_resume(run_cli, tmp_path):
    seed = _write_disc_folder(tmp_path / "imgs", DISCS)
    out = tmp_path / "out"
    code, stdout, err = run_cli("label", tmp_path / "imgs", "--out", out, "--method", "crcnn", "--fit", seed, "--no-filter", "--json",
                                "--no-progress")
    assert code == 0, err
    summary = json.loads(stdout.strip().splitlines()[-1])
    assert summary["images"] == 2 and summary["annotations"] >= 4
    assert (out / "labeller.npz").is_file() and (out / "labeller.json").is_file() and (out / "args.yaml").is_file()
    labels = json.loads((out / "labels.json").read_text())
    assert {im["file_name"] for im in labels["images"]} == {"img_0.png", "img_1.png"}
    assert all({"width", "height", "id"} <= im.keys() for im in labels["images"])
    assert labels["categories"][0]["name"] == "apple"
    for a in labels["annotations"]:
        assert a["category_id"] == 1 and len(a["bbox"]) == 4 and -1 <= a["score"] <= 1 and a["source"] == "auto"
    # reuse the fitted model; resume skips what is there
    code, stdout, err = run_cli("label", tmp_path / "imgs", "--out", out, "--method", "crcnn", "--model", out, "--no-filter", "--resume",
                                "--json", "--no-progress")
    assert code == 0, err
    again = json.loads(stdout.strip().splitlines()[-1])
    assert again["images"] == 0 and again["skipped"] == 2 and again["total_annotations"] == summary["annotations"]


def test_other_format_written_beside(run_cli, tmp_path):
    seed = _write_disc_folder(tmp_path / "imgs", DISCS[:1])
    code, _, err = run_cli("label", tmp_path / "imgs", "--out", tmp_path / "o", "--method", "crcnn", "--fit", seed,
                           "--no-filter", "--format", "yolo", "--no-progress")
    assert code == 0, err
    assert any((tmp_path / "o" / "yolo").rglob("*.txt"))


def test_default_model_on_sample_tiles(run_cli, tmp_path):
    tiles = SAMPLES / "orchard" / "images"
    if not tiles.is_dir():
        pytest.skip("samples/orchard is absent")
    code, stdout, err = run_cli("label", tiles, "--out", tmp_path / "o", "--method", "crcnn", "--limit", "2", "--no-filter", "--json",
                                "--no-progress")
    assert code == 0, err
    assert json.loads(stdout.strip().splitlines()[-1])["images"] == 2


def test_workers_give_the_same_labels(run_cli, tmp_path):
    """--workers 2 (processes, the ROI filter on, the model read from its file) writes the same labels.json as
    labelling in-process, and resumes the same way."""
    tiles = SAMPLES / "orchard" / "images"
    if not tiles.is_dir():
        pytest.skip("samples/orchard is absent")
    outs = []
    for workers in ("1", "2"):
        out = tmp_path / f"w{workers}"
        code, stdout, err = run_cli("label", tiles, "--out", out, "--method", "crcnn", "--limit", "4", "--workers", workers, "--json",
                                    "--no-progress")
        assert code == 0, err
        assert json.loads(stdout.strip().splitlines()[-1])["workers"] == int(workers)
        outs.append((out / "labels.json").read_bytes())
    assert outs[0] == outs[1]
    code, stdout, err = run_cli("label", tiles, "--out", tmp_path / "w2", "--method", "crcnn", "--limit", "6", "--workers", "2",
                                "--resume", "--json", "--no-progress")
    assert code == 0, err
    again = json.loads(stdout.strip().splitlines()[-1])
    assert again["skipped"] == 4 and again["images"] == 2


@pytest.mark.parametrize("case", ["missing", "no_boxes", "outside"])
def test_bad_seed_is_exit_3(run_cli, tmp_path, case):
    seed = _write_disc_folder(tmp_path / "imgs", DISCS[:1], boxes=case != "no_boxes")
    if case == "missing":
        seed = tmp_path / "nope.json"
    if case == "outside":
        data = json.loads(seed.read_text())
        data["annotations"][0]["bbox"] = [400, 10, 30, 30]
        seed.write_text(json.dumps(data))
    code, _, err = run_cli("label", tmp_path / "imgs", "--out", tmp_path / "o", "--method", "crcnn", "--fit", seed,
                           "--no-progress")
    assert code == 3, err
    assert "harvest: error:" in err and ("nope.json" in err or "seed.json" in err)


def test_fit_and_model_together_is_usage_error(run_cli, tmp_path):
    seed = _write_disc_folder(tmp_path / "imgs", DISCS[:1])
    code, _, _ = run_cli("label", tmp_path / "imgs", "--out", tmp_path / "o", "--method", "crcnn", "--fit", seed, "--model",
                        tmp_path)
    assert code == 2


def test_conf_outside_the_ncc_range_is_usage_error(run_cli, tmp_path):
    """The score is an NCC value: a threshold outside [-1, 1] would silently keep nothing or everything."""
    for conf in ("2", "-1.5"):
        code, _, err = run_cli("label", SAMPLES / "orchard" / "images", "--out", tmp_path / "o", "--method", "crcnn",
                            "--conf", conf)
        assert code == 2 and "--conf" in err
