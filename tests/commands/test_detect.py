"""harvest detect: predictions.json schema, overlays, Foxglove MCAP, resume, bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from tests.conftest import SAMPLES  # noqa: E402


def tiny_checkpoint(path: Path, *, seed: int = 0) -> Path:
    """A tiny random LedNet whose stride-32 level fires everywhere (so NMS leaves a grid of boxes)."""
    from harvestcli.core.nn.checkpoint import save_checkpoint
    from harvestcli.core.nn.modeling.model import ModelConfig, build_model

    torch.manual_seed(seed)
    cfg = ModelConfig(width=0.25)
    model = build_model(cfg)
    with torch.no_grad():
        pred = model.head.preds[2]
        pred.weight.normal_(0, 0.05)
        b = pred.bias.view(2, -1)
        b[1, 4] = 3.0
        b[1, 5] = 3.0
    save_checkpoint(path, model_config=cfg, model_state=model.state_dict())
    return path


@pytest.fixture(scope="module")
def weights(tmp_path_factory) -> Path:
    return tiny_checkpoint(tmp_path_factory.mktemp("w") / "tiny.pt")


@pytest.fixture
def folder(tmp_path) -> Path:
    import cv2

    d = tmp_path / "frames"
    (d / "sub").mkdir(parents=True)
    rng = np.random.default_rng(0)
    for i, (h, w) in enumerate([(120, 160), (120, 160), (96, 96)]):
        cv2.imwrite(str(d / f"im{i}.png"), rng.integers(0, 256, (h, w, 3), dtype=np.uint8))
    return d


def _run(run_cli, *args):
    code, out, err = run_cli("detect", *args, "--imgsz", "160", "--device", "cpu", "--no-progress", "--json")
    summary = json.loads(out.strip().splitlines()[-1]) if code == 0 else None
    return code, summary, err


def test_predictions_schema_and_summary(run_cli, weights, folder, tmp_path):
    out = tmp_path / "det"
    code, s, err = _run(run_cli, folder, "--weights", weights, "--out", out, "--batch", "2")
    assert code == 0, err
    assert s["command"] == "detect" and s["images"] == 3 and s["annotations"] > 0
    data = json.loads((out / "predictions.json").read_text())
    assert [im["file_name"] for im in data["images"]] == ["im0.png", "im1.png", "im2.png"]
    assert [(im["width"], im["height"]) for im in data["images"]] == [(160, 120), (160, 120), (96, 96)]
    assert [im["id"] for im in data["images"]] == [1, 2, 3]
    assert data["categories"][0] == {"id": 1, "name": "apple", "supercategory": "fruit"}
    ids = {im["id"]: im for im in data["images"]}
    for a in data["annotations"]:
        assert set(a) >= {"id", "image_id", "category_id", "bbox", "score", "area", "iscrowd"}
        assert a["category_id"] == 1 and 0.5 <= a["score"] <= 1
        x, y, w, h = a["bbox"]
        im = ids[a["image_id"]]
        assert 0 <= x <= x + w <= im["width"] and 0 <= y <= y + h <= im["height"]
    assert len(data["annotations"]) == s["total_annotations"]
    assert not (out / "predictions.part.jsonl").exists()
    assert (out / "args.yaml").is_file()
    # the file evaluates against itself as ground truth
    from harvestcli.core.io.formats.coco import load_coco

    assert len(load_coco(out / "predictions.json").annotations) == s["annotations"]


def test_overlays_and_mcap_out(run_cli, weights, folder, tmp_path):
    import cv2
    from mcap.reader import make_reader

    out = tmp_path / "det"
    mcap_path = tmp_path / "log" / "det.mcap"
    code, s, err = _run(run_cli, folder, "--weights", weights, "--out", out, "--overlays", "--mcap-out", mcap_path)
    assert code == 0, err
    names = sorted(p.name for p in (out / "overlays").iterdir())
    assert names == ["im0.jpg", "im1.jpg", "im2.jpg"]
    assert cv2.imread(str(out / "overlays" / "im0.jpg")).shape == (120, 160, 3)
    with open(mcap_path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        by_topic = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
        assert by_topic == {"/camera/image": "foxglove.CompressedImage",
                            "/camera/image/annotations": "foxglove.ImageAnnotations"}
        assert all(c.message_encoding == "json" for c in summary.channels.values())
        stamps: dict[str, list[int]] = {}
        n_points = 0
        for schema, channel, msg in reader.iter_messages():
            stamps.setdefault(channel.topic, []).append(msg.log_time)
            body = json.loads(msg.data)
            if schema.name == "foxglove.ImageAnnotations":
                n_points += len(body["points"])
                assert len(body["texts"]) == len(body["points"])
            else:
                assert body["format"] == "jpeg" and body["timestamp"]["sec"] * 10**9 + body["timestamp"]["nsec"] == msg.log_time
    assert stamps["/camera/image"] == stamps["/camera/image/annotations"] == [0, 100_000_000, 200_000_000]
    assert n_points == s["annotations"]
    # the log reads back as a SOURCE
    from harvestcli.core.io.sources import open_source

    frames = list(open_source(mcap_path).frames())
    assert [f.color.shape for f in frames] == [(120, 160, 3), (120, 160, 3), (96, 96, 3)]


def test_recording_source_keys_and_stamps(run_cli, weights, tmp_path):
    out = tmp_path / "bag"
    mcap_path = tmp_path / "bag.mcap"
    code, s, err = _run(run_cli, SAMPLES / "synth_ros1" / "recording.bag", "--weights", weights, "--out", out,
                        "--limit", "2", "--mcap-out", mcap_path, "--mcap-images", "raw")
    assert code == 0, err
    data = json.loads((out / "predictions.json").read_text())
    im = data["images"][0]
    assert im["topic"] == "/camera/color/image_raw" and im["file_name"] == f"/camera/color/image_raw@{im['stamp_ns']}"
    assert im["source"].endswith("recording.bag") and (im["width"], im["height"]) == (320, 240)
    from mcap.reader import make_reader

    with open(mcap_path, "rb") as fh:
        msgs = [(sch.name, m.log_time) for sch, _, m in make_reader(fh).iter_messages()]
    stamps = [im["stamp_ns"] for im in data["images"]]
    assert sorted(msgs) == sorted([("foxglove.RawImage", t) for t in stamps] + [("foxglove.ImageAnnotations", t) for t in stamps])


def test_resume_skips_done_frames_and_equals_a_full_run(run_cli, weights, folder, tmp_path):
    full = tmp_path / "full"
    assert _run(run_cli, folder, "--weights", weights, "--out", full)[0] == 0
    part = tmp_path / "part"
    code, s1, _ = _run(run_cli, folder, "--weights", weights, "--out", part, "--limit", "2")
    assert code == 0 and s1["images"] == 2
    code, s2, err = _run(run_cli, folder, "--weights", weights, "--out", part, "--resume", "--overlays")
    assert code == 0, err
    assert s2["images"] == 1 and s2["skipped"] == 2 and s2["total_images"] == 3
    a = json.loads((full / "predictions.json").read_text())
    b = json.loads((part / "predictions.json").read_text())
    assert a["images"] == b["images"] and a["annotations"] == b["annotations"]
    assert len(list((part / "overlays").iterdir())) == 3
    # other settings on resume are refused
    code, _, err = _run(run_cli, folder, "--weights", weights, "--out", part, "--resume", "--conf", "0.3")
    assert code == 2 and "conf" in err
    # and so is another source: its frames would be mixed with the earlier source's under one summary
    other = tmp_path / "other"
    other.mkdir()
    for f in sorted(folder.iterdir())[:1]:
        (other / f.name).write_bytes(f.read_bytes())
    code, _, err = _run(run_cli, other, "--weights", weights, "--out", part, "--resume")
    assert code == 2 and "source" in err
    assert json.loads((part / "predictions.json").read_text()) == b


def test_bad_weights_and_missing_source_exit_3(run_cli, weights, folder, tmp_path, monkeypatch):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    code, _, err = _run(run_cli, folder, "--weights", bad, "--out", tmp_path / "o")
    assert code == 3 and "bad.pt" in err and "not a harvestcli checkpoint" in err
    torch.save({"conv.weight": torch.zeros(1)}, tmp_path / "other.pt")
    code, _, err = _run(run_cli, folder, "--weights", tmp_path / "other.pt", "--out", tmp_path / "o")
    assert code == 3 and "other.pt" in err
    code, _, err = _run(run_cli, tmp_path / "nope", "--weights", weights, "--out", tmp_path / "o")
    assert code == 3 and "nope" in err
    from harvestcli.commands import detect as detect_cmd

    monkeypatch.setattr(detect_cmd, "default_weights", lambda: tmp_path / "absent.pt")
    code, _, err = _run(run_cli, folder, "--out", tmp_path / "o")
    assert code == 3 and "absent.pt" in err and "--weights" in err
    assert not (tmp_path / "o").exists()


def test_a_run_failing_on_a_corrupt_frame_keeps_the_earlier_runs_args(run_cli, weights, folder, tmp_path):
    """args.yaml is written with the outputs: a rerun into the same folder (--resume: a plain rerun is refused)
    that stops on bad input leaves the earlier run's args.yaml beside the earlier run's predictions.json."""
    import yaml

    out = tmp_path / "det"
    code, _, err = _run(run_cli, folder, "--weights", weights, "--out", out)
    assert code == 0, err
    before = (out / "args.yaml").read_text(), (out / "predictions.json").read_text()
    (folder / "zz.jpg").write_bytes(b"not a jpeg")
    code, _, err = _run(run_cli, folder, "--weights", weights, "--out", out, "--resume")
    assert code == 3 and "zz.jpg" in err
    assert ((out / "args.yaml").read_text(), (out / "predictions.json").read_text()) == before
    assert yaml.safe_load(before[0])["source"] == str(folder)


def test_help_has_an_example(run_cli):
    code, out, _ = run_cli("detect", "--help")
    assert code == 0 and "harvest detect" in out and "--mcap-out" in out


BUNDLED = Path(__file__).resolve().parents[2] / "harvestcli" / "data" / "lednet_lwnet.pt"


@pytest.mark.parametrize(
    "source, extra, n_frames",
    [
        ("orchard/images", [], 8),
        ("orchard/annotations.json", [], 8),
        ("synth/color", [], 4),
        ("synth_ros1/recording.bag", [], 4),
        ("synth_ros2/recording", [], 4),
    ],
)
def test_bundled_detector_on_every_sample_source_kind(run_cli, tmp_path, source, extra, n_frames):
    """The default weights run on each kind of source in samples/ and find apples on the real tiles."""
    if not BUNDLED.is_file():
        pytest.skip("the bundled detector is not in this checkout")
    code, out, err = run_cli("detect", SAMPLES / source, *extra, "--out", tmp_path / "d", "--device", "cpu",
                             "--no-progress", "--json")
    assert code == 0, err
    pred = json.loads((tmp_path / "d" / "predictions.json").read_text())
    assert len(pred["images"]) == n_frames
    if source.startswith("orchard"):
        # 74 labelled apples on these 8 tiles: the bundled detector must find a fair share of them
        assert len(pred["annotations"]) >= 30
