"""Issue #28 item 6: the small things a user hits between commands (CVAT source, label --overlays, export's
install hint, report frame titles, a depth topic read as colour, info's option topics)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import SAMPLES

REALSENSE = "bags/ros1/librealsense_single_depth_color_640x480.bag"


# -- a. CVAT keeps `source="auto"` ----------------------------------------------------------------------------------

def test_cvat_writes_and_reads_auto_source():
    from harvestcli.core.io.formats.cvat import cvat_xml_to_dataset, dataset_to_cvat_xml
    from harvestcli.core.records import Annotation, Dataset, ImageEntry

    m = np.zeros((8, 10), bool)
    m[2:5, 3:7] = True
    from harvestcli.core.io.formats.coco import rle_from_mask

    ds = Dataset(images=[ImageEntry(id=1, file_name="a.png", width=10, height=8)],
                 annotations=[Annotation(id=1, image_id=1, category_id=1, bbox_xywh=(1, 1, 3, 3), score=0.8,
                                         extra={"source": "auto"}),
                              Annotation(id=2, image_id=1, category_id=1, bbox_xywh=(3, 2, 4, 3), rle=rle_from_mask(m),
                                         extra={"source": "auto"}),
                              Annotation(id=3, image_id=1, category_id=1, bbox_xywh=(0, 0, 2, 2))],
                 categories=[{"id": 1, "name": "apple"}])
    xml = dataset_to_cvat_xml(ds)
    assert xml.count('source="auto"') == 3 and xml.count('source="manual"') == 1  # box, box + mask, manual box
    back = cvat_xml_to_dataset(xml, source="annotations.xml")
    assert [a.extra.get("source") for a in back.annotations] == ["auto", "auto", None]


# -- c. export's install hint names the extra -----------------------------------------------------------------------

@pytest.mark.parametrize("missing", [("onnx", "onnxruntime"), ("onnxruntime",)])
def test_export_hint_names_the_extra(run_cli, tmp_path, monkeypatch, missing):
    pytest.importorskip("torch")
    import sys

    from tests.commands.test_detect import tiny_checkpoint

    weights = tiny_checkpoint(tmp_path / "tiny.pt")
    for name in missing:
        monkeypatch.setitem(sys.modules, name, None)  # importlib.util.find_spec then reports it absent
    code, out, err = run_cli("export", "--weights", weights, "--out", tmp_path / "tiny.onnx", "--imgsz", "64")
    hint = "pip install 'harvestcli[export]'"
    if "onnx" in missing:
        assert code == 4 and out == "" and len(err.strip().splitlines()) == 1
        assert "needs the onnx package" in err and hint in err and "pip install -e '.[export]'" in err
        assert not (tmp_path / "tiny.onnx").exists()
    else:
        assert code == 0, err
        assert "parity check skipped: onnxruntime is not installed" in out and hint in out


def test_export_help_keeps_the_extra(run_cli):
    code, out, _ = run_cli("export", "--help")
    text = " ".join(out.replace("│", " ").split())
    assert code == 0 and "pip install 'harvestcli[export]'" in text


# -- b. label --overlays ---------------------------------------------------------------------------------------------

def test_label_overlays_drawn_and_named_as_detect(run_cli, tmp_path):
    import cv2

    from harvestcli.core.names import FrameNames
    from tests.commands.test_label import DISCS, _write_disc_folder

    _write_disc_folder(tmp_path / "imgs", DISCS)
    out = tmp_path / "out"
    code, stdout, err = run_cli("label", tmp_path / "imgs", "--out", out, "--no-filter", "--overlays", "--json",
                                "--no-progress", "--workers", "1")
    assert code == 0, err
    summary = json.loads(stdout.strip().splitlines()[-1])
    assert summary["overlays"] == str(out / "overlays")
    labels = json.loads((out / "labels.json").read_text())
    names = FrameNames()
    expected = {f"{names.stem(im['file_name'])}.jpg": im for im in labels["images"]}
    assert sorted(p.name for p in (out / "overlays").iterdir()) == sorted(expected) == ["img_0.jpg", "img_1.jpg"]
    for name, im in expected.items():
        drawn = cv2.imread(str(out / "overlays" / name))[..., ::-1].astype(int)
        plain = cv2.imread(str(tmp_path / "imgs" / im["file_name"]))[..., ::-1].astype(int)
        boxes = [a["bbox"] for a in labels["annotations"] if a["image_id"] == im["id"]]
        assert boxes
        for x, y, _w, h in boxes:  # each label's outline is drawn: the box's left edge differs from the photo
            col = int(round(x))
            rows = slice(int(y + h * 0.3), int(y + h * 0.7))
            assert np.abs(drawn[rows, col] - plain[rows, col]).mean() > 40
    # --resume redraws a missing overlay of a frame the earlier run labelled
    (out / "overlays" / "img_1.jpg").unlink()
    code, stdout, err = run_cli("label", tmp_path / "imgs", "--out", out, "--no-filter", "--overlays", "--resume",
                                "--no-progress", "--workers", "1")
    assert code == 0, err
    assert "overlays → " in stdout and (out / "overlays" / "img_1.jpg").is_file()


# -- d. report frame titles: seconds from the recording's start and the key ---------------------------------------

def _report_page(frames, **summary_extra):
    from harvestcli.core.pipeline.report import render_report

    summary = {"source": "rec.bag", "weights": "w.pt", "octree_mode": "per_frame", "model": {},
               "counts": {"frames": len(frames), "resumed": 0, "apples": 0, "fruits_ok": 0, "fruits_rejected": 0,
                          "obstacles": 0, "occupied_voxels": 0, "picks_planned": 0, "picks_skipped": 0},
               "timings": {"stages": {}, "per_frame_s": 0.1, "plan_finish_s": 0.0}, "files": {}, **summary_extra}
    plan = {"summary": {"fruits": 0, "planned": 0, "skipped": 0, "arm": "ur5"}, "picks": []}
    return render_report(summary=summary, plan=plan, frames=frames, out_dir=Path("."), max_images=0)


def _report_frame(key, stamp_ns):
    return {"key": key, "stamp_ns": stamp_ns, "overlay": "overlays/x.jpg", "apples": 0, "octree": {}, "planned": 0,
            "timings_s": {}, "fruits": []}


def test_report_frame_titles_show_seconds_and_key():
    import re

    t0 = 1_700_000_000_000_000_000
    frames = [_report_frame(f"/cam/color@{t0 + k * 625_000_000}", t0 + k * 625_000_000) for k in range(3)]
    titles = re.findall(r"<h3>(.*?)</h3>", _report_page(frames, source_start_ns=t0))
    assert titles == ["frame 1 · t = 0.000 s · /cam/color@1700000000000000000",
                      "frame 2 · t = 0.625 s · /cam/color@1700000000625000000",
                      "frame 3 · t = 1.250 s · /cam/color@1700000001250000000"]
    # without the recording's start (an older summary): from the first frame; image folders have no stamps
    assert re.findall(r"<h3>(.*?)</h3>", _report_page(frames[1:]))[1] == \
        "frame 2 · t = 0.625 s · /cam/color@1700000001250000000"
    assert re.findall(r"<h3>(.*?)</h3>", _report_page([_report_frame("a.png", 0)])) == ["frame 1 · a.png"]


# -- e. a depth topic read as colour: one warning, from the command -------------------------------------------------

SYNTH_BAG = SAMPLES / "synth_ros1" / "recording.bag"
DEPTH_TOPIC = "/camera/aligned_depth_to_color/image_raw"


def test_depth_topic_as_colour_is_noted_by_the_source_not_printed(capsys):
    from harvestcli.core.io.sources import SourceOptions, open_source

    src = open_source(SYNTH_BAG, SourceOptions(color_topic=DEPTH_TOPIC, depth_topic="none"))
    assert src.notes == [f"{DEPTH_TOPIC} holds depth (16UC1), not colour; detections on it are unlikely to mean "
                         "anything"]
    assert next(iter(src.frames())).color.shape == (240, 320, 3)  # and it still reads
    assert open_source(SYNTH_BAG, SourceOptions(color_topic="/camera/color/image_raw", depth_topic="none")).notes == []
    assert open_source(SYNTH_BAG, SourceOptions()).notes == []
    assert capsys.readouterr() == ("", "")  # core prints nothing


def test_detect_on_a_depth_topic_warns_once_and_goes_on(run_cli, tmp_path):
    pytest.importorskip("torch")
    from tests.commands.test_detect import tiny_checkpoint

    weights = tiny_checkpoint(tmp_path / "tiny.pt")
    code, out, err = run_cli("detect", SYNTH_BAG, "--out", tmp_path / "det", "--weights", weights, "--color-topic",
                             DEPTH_TOPIC, "--limit", "1", "--imgsz", "64", "--no-progress")
    assert code == 0, err
    warnings = [line for line in err.splitlines() if "warning" in line]
    assert warnings == [f"warning: {DEPTH_TOPIC} holds depth (16UC1), not colour; detections on it are unlikely to "
                        "mean anything"]
    assert (tmp_path / "det" / "predictions.json").is_file()


# -- f. info: option topics grouped, --all-topics, --images-only ----------------------------------------------------

def _table_topics(out: str) -> list[str]:
    return [line.split("│")[0].strip() for line in out.splitlines() if "│" in line]


def test_info_groups_option_topics(run_cli, shared_data):
    bag = shared_data / REALSENSE
    code, out, err = run_cli("info", bag)
    assert code == 0, err
    rows = _table_topics(out)
    assert len(rows) == 16 and "70 topics" in out
    assert "/device_0/sensor_0/option/* (26 topics)" in rows and "/device_0/sensor_1/option/* (30 topics)" in rows
    assert "std_msgs/Float32|String" in out and "(56 topics in 2 rows ending in /*; --all-topics lists each)" in out
    assert "/device_0/sensor_0/Depth_0/image/metadata" in rows and "/file_version" in rows  # next to images: kept
    code, out, _ = run_cli("info", bag, "--all-topics")
    assert code == 0 and len(_table_topics(out)) == 70 and "/*" not in out
    code, out, _ = run_cli("info", bag, "--images-only")
    assert code == 0 and _table_topics(out) == [
        "/device_0/sensor_0/Depth_0/image/data", "/device_0/sensor_0/Depth_0/info/camera_info",
        "/device_0/sensor_1/Color_0/image/data", "/device_0/sensor_1/Color_0/info/camera_info"]
    assert "66 other topics not listed" in out and "RGB-D: colour" in out
    code, out, _ = run_cli("info", bag, "--json")
    assert code == 0 and len(json.loads(out.strip().splitlines()[-1])["topics"]) == 70


def test_group_topics_rule():
    from harvestcli.commands.info import group_topics

    def row(topic, role="other", type_="std_msgs/String", count=1):
        return {"topic": topic, "type": type_, "count": count, "role": role}

    rows = ([row(f"/dev/opt/o{i}/value", type_="std_msgs/Float32", count=2) for i in range(5)]
            + [row(f"/dev/opt/o{i}/description") for i in range(5)]
            + [row("/dev/cam/image", "color", "sensor_msgs/Image")] + [row(f"/dev/cam/meta{i}") for i in range(9)]
            + [row(f"/few/t{i}") for i in range(7)] + [row("/tf"), row("/rosout")])
    out = group_topics(rows)
    grouped = [r for r in out if "group" in r]
    assert [(r["topic"], r["type"], r["count"]) for r in grouped] == [
        ("/dev/opt/* (10 topics)", "std_msgs/Float32|String", 15)]
    # beside an image topic nothing is grouped, and fewer than 8 under a prefix stay rows of their own
    assert len(out) == 1 + 10 + 7 + 2
