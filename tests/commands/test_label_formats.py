"""`harvest label --format F` with --method model: every format that can hold instance masks carries them (YOLO-seg
polygons, LabelMe mask shapes, CVAT masks, VOC SegmentationObject), and reads back with the same masks."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tests.conftest import SAMPLES


@pytest.fixture(scope="module")
def labelled(tmp_path_factory):
    from harvestcli.cli import main

    tiles = SAMPLES / "orchard" / "images"
    if not tiles.is_dir():
        pytest.skip("samples/orchard is absent")
    out = tmp_path_factory.mktemp("label") / "o"
    assert main(["label", str(tiles), "--out", str(out), "--limit", "1", "--workers", "1", "--no-progress",
                 "--json"]) == 0
    return out


@pytest.mark.parametrize("fmt", ["yolo", "labelme", "cvat", "voc"])
def test_model_labels_carry_their_masks_into_every_format(labelled, tmp_path, fmt):
    from harvestcli.cli import main
    from harvestcli.core.io.formats import load_dataset
    from harvestcli.core.io.formats.coco import load_coco
    from harvestcli.core.io.formats.masks import mask_of

    coco = load_coco(labelled / "labels.json")
    assert coco.annotations and all(a.rle is not None for a in coco.annotations)
    assert main(["convert", str(labelled / "labels.json"), "--to", fmt, "--out", str(tmp_path / fmt)]) == 0
    back = load_dataset(tmp_path / fmt)
    assert len(back.annotations) == len(coco.annotations)
    assert all(a.rle is not None for a in back.annotations)
    union = np.logical_or.reduce([mask_of(a) for a in coco.annotations])
    assert np.array_equal(np.logical_or.reduce([mask_of(a) for a in back.annotations]), union)
    if fmt != "voc":  # VOC's one object per pixel gives overlapping pixels to the later object (its notes say so)
        pixels = sorted(int(mask_of(a).sum()) for a in coco.annotations)
        assert sorted(int(mask_of(a).sum()) for a in back.annotations) == pixels


def test_label_format_option_writes_the_masks_beside(labelled, tmp_path):
    from harvestcli.cli import main

    out = tmp_path / "o"
    assert main(["label", str(SAMPLES / "orchard" / "images"), "--out", str(out), "--limit", "1", "--workers", "1",
                 "--format", "yolo", "--no-progress", "--json"]) == 0
    lines = [ln.split() for f in (out / "yolo").rglob("*.txt") if f.parent.name == "labels"
             for ln in f.read_text().splitlines()]
    n = len(json.loads((out / "labels.json").read_text())["annotations"])
    assert len(lines) == n and all(len(ln) > 9 and len(ln) % 2 == 1 for ln in lines)  # polygons, not boxes
    assert np.all([0 <= float(v) <= 1 for ln in lines for v in ln[1:]])
