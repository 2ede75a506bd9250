"""harvest segment: predictions.json with RLE masks and semantic files, semantic PNGs, overlays, Foxglove MCAP,
resume, every sample source kind, bad weights."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from tests.conftest import SAMPLES  # noqa: E402


def tiny_segmenter(path: Path, *, model: str = "dasnet-v2", seed: int = 0) -> Path:
    """A tiny random DaSNet whose stride-32 level fires everywhere (a grid of boxes, each with a mask)."""
    from harvestcli.core.nn.checkpoint import save_checkpoint
    from harvestcli.core.nn.modeling.model import ModelConfig, build_model

    torch.manual_seed(seed)
    extra = {"aspp_dilations": [1, 2, 4]} if model == "dasnet-v2" else {"variant": "B", "aspp_branch_channels": 64}
    cfg = ModelConfig(model=model, width=0.25, **extra)
    net = build_model(cfg)
    with torch.no_grad():
        pred = net.head.preds[2]
        pred.weight.normal_(0, 0.05)
        b = pred.bias.view(2, -1)
        b[1, 4] = 3.0
        b[1, 5] = 3.0
        if model == "dasnet-v2":
            net.mask_decoder.out.bias.fill_(0.5)
    save_checkpoint(path, model_config=cfg, model_state=net.state_dict(),
                    extra={"train_config": json.dumps({"val_imgsz": 160})})
    return path


@pytest.fixture(scope="module")
def weights(tmp_path_factory) -> Path:
    return tiny_segmenter(tmp_path_factory.mktemp("w") / "tiny.pt")


def _run(run_cli, *args):
    code, out, err = run_cli("segment", *args, "--device", "cpu", "--no-progress", "--json")
    summary = json.loads(out.strip().splitlines()[-1]) if code == 0 else None
    return code, summary, err


def _check_predictions(out: Path) -> dict:
    import cv2

    from harvestcli.core.io.formats.coco import load_coco, mask_from_rle

    data = json.loads((out / "predictions.json").read_text())
    ids = {im["id"]: im for im in data["images"]}
    for im in data["images"]:
        rel = im["semantic_file"]
        assert rel.startswith("semantic/") and rel.endswith(".png") and "@" not in rel
        sem = cv2.imread(str(out / rel), cv2.IMREAD_UNCHANGED)
        assert sem.dtype == np.uint8 and sem.shape == (im["height"], im["width"])
        assert set(np.unique(sem)) <= {0, 1, 2}
    for a in data["annotations"]:
        assert set(a) >= {"id", "image_id", "category_id", "bbox", "score", "segmentation", "area"}
        im = ids[a["image_id"]]
        seg = a["segmentation"]
        assert seg["size"] == [im["height"], im["width"]] and isinstance(seg["counts"], str)
        m = mask_from_rle(seg)
        x, y, w, h = a["bbox"]
        ys, xs = np.nonzero(m)
        if len(xs):  # the mask lies in its box
            assert xs.min() >= np.floor(x) and xs.max() <= np.ceil(x + w) and ys.min() >= np.floor(y)
    assert len(load_coco(out / "predictions.json").annotations) == len(data["annotations"])
    return data


def test_schema_semantic_files_overlays_and_mcap(run_cli, weights, tmp_path):
    from mcap.reader import make_reader

    out = tmp_path / "seg"
    src = SAMPLES / "synth" / "annotations.json"
    code, s, err = _run(run_cli, src, "--weights", weights, "--out", out, "--overlays", "--mcap-out",
                        tmp_path / "seg.mcap", "--limit", "2")
    assert code == 0, err
    assert s["command"] == "segment" and s["images"] == 2 and s["annotations"] > 0 and s["model"] == "dasnet-v2"
    import yaml

    assert "omp_wait_policy" in yaml.safe_load((out / "args.yaml").read_text())  # as harvest detect records it
    data = _check_predictions(out)
    assert [im["file_name"] for im in data["images"]] == ["color/000000.png", "color/000001.png"]
    assert sorted(p.name for p in (out / "semantic").iterdir()) == ["color_000000.png", "color_000001.png"]
    overlays = sorted((out / "overlays").glob("*.jpg"))
    assert [p.name for p in overlays] == ["color_000000.jpg", "color_000001.jpg"]
    with open(tmp_path / "seg.mcap", "rb") as fh:
        msgs = [(sch.name, ch.topic, json.loads(m.data)) for sch, ch, m in make_reader(fh).iter_messages()]
    ann = [m for name, _, m in msgs if name == "foxglove.ImageAnnotations"]
    assert len(ann) == 2 and len(ann[0]["points"]) >= 1 and all(p["type"] == 2 for p in ann[0]["points"])
    assert {t for _, t, _ in msgs} == {"/camera/image", "/camera/image/annotations"}
    # the file evaluates as a segmentation against the synth ground truth
    code, out_e, err = run_cli("evaluate", out / "predictions.json", "--gt", src, "--task", "semantic", "--out",
                               tmp_path / "ev", "--ignore-extra", "--json")
    assert code == 0, err
    assert "iou_branch" in json.loads(out_e.strip().splitlines()[-1])


def test_resume_skips_done_frames_and_redoes_missing_pngs(run_cli, weights, tmp_path):
    out = tmp_path / "seg"
    src = SAMPLES / "synth" / "annotations.json"
    code, s1, err = _run(run_cli, src, "--weights", weights, "--out", out, "--limit", "2")
    assert code == 0, err
    first = json.loads((out / "predictions.json").read_text())
    (out / "semantic" / "color_000001.png").unlink()
    code, s2, err = _run(run_cli, src, "--weights", weights, "--out", out, "--limit", "3", "--resume")
    assert code == 0, err
    assert s2["skipped"] == 1 and s2["images"] == 2 and s2["total_images"] == 3
    again = _check_predictions(out)
    assert again["images"][0] == first["images"][0]
    n0 = sum(a["image_id"] == 1 for a in first["annotations"])
    assert sum(a["image_id"] == 1 for a in again["annotations"]) == n0
    code, _, err = _run(run_cli, src, "--weights", weights, "--out", out, "--conf", "0.9", "--resume")
    assert code == 2 and "conf" in err


@pytest.mark.parametrize("source", ["synth_ros1/recording.bag", "synth_ros2/recording", "synth/color"])
def test_every_sample_source_kind(run_cli, weights, tmp_path, source):
    out = tmp_path / "seg"
    code, s, err = _run(run_cli, SAMPLES / source, "--weights", weights, "--out", out, "--limit", "1")
    assert code == 0, err
    data = _check_predictions(out)
    im = data["images"][0]
    if source.startswith("synth_ros"):
        assert "@" in im["file_name"] and im["topic"] and im["stamp_ns"] > 0


def test_dasnet_v1_weights(run_cli, tmp_path):
    w = tiny_segmenter(tmp_path / "v1.pt", model="dasnet-v1")
    out = tmp_path / "seg"
    code, s, err = _run(run_cli, SAMPLES / "synth" / "annotations.json", "--weights", w, "--out", out, "--limit", "1")
    assert code == 0, err
    assert s["model"] == "dasnet-v1"
    _check_predictions(out)


def test_bad_weights_exit_3(run_cli, tmp_path):
    from tests.commands.test_detect import tiny_checkpoint

    src = SAMPLES / "synth" / "annotations.json"
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not torch")
    code, _, err = _run(run_cli, src, "--weights", bad, "--out", tmp_path / "o")
    assert code == 3 and "bad.pt" in err and "not a harvestcli checkpoint" in err
    code, _, err = _run(run_cli, src, "--weights", tmp_path / "missing.pt", "--out", tmp_path / "o")
    assert code == 3 and "missing.pt" in err
    det = tiny_checkpoint(tmp_path / "lednet.pt")
    code, _, err = _run(run_cli, src, "--weights", det, "--out", tmp_path / "o")
    assert code == 3 and "lednet" in err and "harvest detect" in err


def test_help_has_an_example(run_cli):
    code, out, _ = run_cli("segment", "--help")
    assert code == 0 and "Example" in out and "--mcap-out" in out


def test_detect_takes_dasnet_weights_for_boxes(run_cli, weights, tmp_path):
    code, out, err = run_cli("detect", SAMPLES / "synth" / "color", "--weights", weights, "--out", tmp_path / "d",
                             "--limit", "1", "--device", "cpu", "--no-progress", "--json")
    assert code == 0, err
    assert json.loads(out.strip().splitlines()[-1])["annotations"] > 0


def test_export_refuses_dasnet_clearly(run_cli, weights, tmp_path):
    code, _, err = run_cli("export", "--weights", weights, "--format", "onnx", "--out", tmp_path / "m.onnx")
    assert code == 2 and "dasnet-v2" in err and "not exportable" in err


def test_frames_whose_keys_share_a_stem_get_their_own_files(run_cli, weights, tmp_path):
    """x.png and x.jpg (and sub/y.png beside sub_y.png) make the same file-safe stem: each frame keeps its own
    semantic PNG and overlay, also across --resume."""
    import cv2

    src = tmp_path / "in"
    (src / "sub").mkdir(parents=True)
    rng = np.random.default_rng(0)
    sizes = {"x.png": (32, 48), "x.jpg": (64, 96), "sub/y.png": (40, 40), "sub_y.png": (48, 32)}
    for name, (h, w) in sizes.items():
        cv2.imwrite(str(src / name), rng.integers(0, 255, (h, w, 3), dtype=np.uint8))
    out = tmp_path / "seg"
    code, _, err = _run(run_cli, src, "--recursive", "--weights", weights, "--out", out, "--overlays", "--limit", "2")
    assert code == 0, err
    code, s, err = _run(run_cli, src, "--recursive", "--weights", weights, "--out", out, "--overlays", "--resume")
    assert code == 0, err
    assert s["skipped"] == 2 and s["images"] == 2
    data = _check_predictions(out)  # each semantic PNG has its own frame's size
    rels = [im["semantic_file"] for im in data["images"]]
    assert len(set(rels)) == 4
    assert len(list((out / "semantic").glob("*.png"))) == 4
    assert len(list((out / "overlays").glob("*.jpg"))) == 4
    code, out_e, err = run_cli("evaluate", out / "predictions.json", "--gt", out / "predictions.json", "--task",
                               "semantic", "--out", tmp_path / "ev")
    assert code == 0, err
