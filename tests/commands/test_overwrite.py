"""An output that already holds results is never replaced silently (SPEC §3): --resume continues it, --overwrite
replaces it (removing the earlier run's outputs, and only those), otherwise the command refuses with exit 2."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

from harvestcli.core.errors import UsageError

WRITERS = ("extract", "convert", "synth", "label", "train", "detect", "segment", "evaluate", "export", "model-fruits",
           "build-octree", "plan", "run", "demo")


def test_claim_output_dir_refuses_results_and_overwrite_removes_only_them(tmp_path):
    from harvestcli.core.paths import claim_output_dir

    out = tmp_path / "seg"
    assert claim_output_dir(out, "segment") == out  # missing: fine
    out.mkdir()
    claim_output_dir(out, "segment")  # empty: no results
    (out / "notes.txt").write_text("mine")
    (out / "args.yaml").write_text("command: detect\n")  # another command's args.yaml alone is no result
    claim_output_dir(out, "segment")
    (out / "semantic").mkdir()
    (out / "semantic" / "old.png").write_bytes(b"png")
    (out / "predictions.json").write_text("{}")
    with pytest.raises(UsageError, match=r"--resume to continue it, --overwrite to replace it") as err:
        claim_output_dir(out, "segment", resumable=True)
    assert "predictions.json" in str(err.value) and "semantic/" in str(err.value)
    with pytest.raises(UsageError) as err:
        claim_output_dir(out, "segment")
    assert "--resume" not in str(err.value) and "--overwrite" in str(err.value)
    assert claim_output_dir(out, "segment", resume=True) == out and (out / "semantic" / "old.png").is_file()
    with pytest.raises(UsageError, match="contradict"):
        claim_output_dir(out, "segment", resume=True, overwrite=True)
    claim_output_dir(out, "segment", overwrite=True)
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]


def test_claim_output_file_refuses_a_file_with_content(tmp_path):
    from harvestcli.core.paths import claim_output_file

    f = tmp_path / "plan.json"
    claim_output_file(f)
    f.write_bytes(b"")
    claim_output_file(f)  # an empty file holds nothing
    f.write_text("{}")
    with pytest.raises(UsageError, match="plan.json already exists: pass --overwrite"):
        claim_output_file(f)
    assert claim_output_file(f, overwrite=True) == f and f.read_text() == "{}"  # replaced by the atomic write
    claim_output_file(f, resume=True, resumable=True)
    with pytest.raises(UsageError, match="--mcap-out"):
        claim_output_file(f, option="--mcap-out")


def _cases(tmp_path: Path) -> dict[str, tuple[list, Path, bool]]:
    """command -> (its arguments, the earlier result they must leave alone, whether it resumes)."""
    d = tmp_path / "out"
    d.mkdir()
    f = tmp_path / "out.file"
    f.write_text("earlier")
    coco = tmp_path / "in.json"
    coco.write_text(json.dumps({"images": [], "annotations": [], "categories": [{"id": 1, "name": "apple"}]}))
    (d / "weights").mkdir()
    marks = {"extract": d / "images.json", "convert": d / "data.yaml", "synth": d / "annotations.json",
             "label": d / "labels.json", "train": d / "weights" / "last.pt", "detect": d / "predictions.json",
             "segment": d / "semantic", "evaluate": d / "metrics.json", "build-octree": d / "octree.json",
             "run": d / "plan.json", "demo": d / "report.html"}
    for p in marks.values():
        p.write_text("earlier") if p.suffix else p.mkdir(exist_ok=True)
    src, w = tmp_path / "frames", tmp_path / "w.pt"
    return {
        "extract": (["extract", src, "--out", d], marks["extract"], True),
        "convert": (["convert", coco, "--to", "yolo", "--out", d], marks["convert"], False),
        "synth": (["synth", "--out", d], marks["synth"], True),
        "label": (["label", src, "--out", d], marks["label"], True),
        "train": (["train", coco, "--out", d], marks["train"], True),
        "detect": (["detect", src, "--out", d], marks["detect"], True),
        "segment": (["segment", src, "--out", d], marks["segment"], True),
        "evaluate": (["evaluate", coco, "--gt", coco, "--out", d], marks["evaluate"], False),
        "export": (["export", "--weights", w, "--out", f], f, False),
        "model-fruits": (["model-fruits", src, "--predictions", coco, "--out", f], f, True),
        "build-octree": (["build-octree", src, "--predictions", coco, "--out", d], marks["build-octree"], False),
        "plan": (["plan", "--fruits", coco, "--robot", coco, "--out", f], f, False),
        "run": (["run", src, "--robot", coco, "--out", d], marks["run"], True),
        "demo": (["demo", "--out", d, "--weights", w], marks["demo"], False),
    }


@pytest.mark.parametrize("command", WRITERS)
def test_every_writing_command_refuses_an_output_holding_results(run_cli, tmp_path, command):
    args, earlier, resumable = _cases(tmp_path)[command]
    before = sorted(str(p) for p in (tmp_path / "out").rglob("*")), earlier.is_dir() or earlier.read_text()
    code, _, err = run_cli(*args)
    assert code == 2, err
    assert "--overwrite" in err and ("--resume" in err) == resumable and "Traceback" not in err
    assert (sorted(str(p) for p in (tmp_path / "out").rglob("*")), earlier.is_dir() or earlier.read_text()) == before
    code, out, err = run_cli(command, "--overwrite", "--help")  # every one of them takes --overwrite
    assert code == 0 and "--overwrite" in out, err


def test_mcap_out_and_ply_outputs_are_claimed_too(run_cli, tmp_path):
    mcap = tmp_path / "log.mcap"
    mcap.write_bytes(b"earlier")
    code, _, err = run_cli("detect", tmp_path / "frames", "--out", tmp_path / "det", "--mcap-out", mcap)
    assert code == 2 and "log.mcap already exists" in err and "--mcap-out" in err
    ply = tmp_path / "ply"
    ply.mkdir()
    (ply / "frame.ply").write_text("ply")
    (tmp_path / "p.json").write_text("{}")
    code, _, err = run_cli("model-fruits", tmp_path / "frames", "--predictions", tmp_path / "p.json", "--out",
                           tmp_path / "fruits.json", "--ply", ply)
    assert code == 2 and "frame.ply" in err and "--ply" in err


needs_torch = pytest.mark.skipif(importlib.util.find_spec("torch") is None, reason="torch is not installed")


@needs_torch
def test_detect_rerun_refuses_and_overwrite_replaces_the_earlier_outputs(run_cli, tmp_path):
    import cv2
    import numpy as np

    from tests.commands.test_detect import tiny_checkpoint

    weights = tiny_checkpoint(tmp_path / "tiny.pt")
    frames = tmp_path / "frames"
    frames.mkdir()
    rng = np.random.default_rng(0)
    for i in range(3):
        cv2.imwrite(str(frames / f"im{i}.png"), rng.integers(0, 256, (96, 128, 3), dtype=np.uint8))
    out = tmp_path / "det"
    common = ("--weights", weights, "--imgsz", "128", "--device", "cpu", "--no-progress")
    code, _, err = run_cli("detect", frames, "--out", out, "--overlays", *common)
    assert code == 0, err
    (out / "mine.txt").write_text("not harvest's")
    first = (out / "predictions.json").read_text()
    assert len(list((out / "overlays").iterdir())) == 3
    code, _, err = run_cli("detect", frames, "--out", out, "--limit", "1", *common)
    assert code == 2 and "already holds" in err and "--overwrite" in err and "--resume" in err
    assert (out / "predictions.json").read_text() == first
    code, _, err = run_cli("detect", frames, "--out", out, "--limit", "1", "--overwrite", *common)
    assert code == 0, err
    assert len(json.loads((out / "predictions.json").read_text())["images"]) == 1
    assert not (out / "overlays").exists()  # the earlier run's overlays would be stale
    assert (out / "mine.txt").read_text() == "not harvest's"


@needs_torch
def test_segment_overwrite_leaves_no_stale_semantic_masks(run_cli, tmp_path):
    from tests.commands.test_segment import tiny_segmenter
    from tests.conftest import SAMPLES

    weights = tiny_segmenter(tmp_path / "tiny.pt")
    src = SAMPLES / "synth" / "annotations.json"
    out = tmp_path / "seg"
    common = ("--weights", weights, "--device", "cpu", "--no-progress")
    code, _, err = run_cli("segment", src, "--out", out, "--limit", "2", *common)
    assert code == 0, err
    assert len(list((out / "semantic").glob("*.png"))) == 2
    code, _, err = run_cli("segment", src, "--out", out, "--limit", "1", *common)
    assert code == 2 and "--overwrite" in err
    code, _, err = run_cli("segment", src, "--out", out, "--limit", "1", "--overwrite", *common)
    assert code == 0, err
    assert len(list((out / "semantic").glob("*.png"))) == 1


@needs_torch
def test_demo_twice_refuses_then_overwrite_replaces(run_cli, tmp_path, monkeypatch):
    import shutil

    from harvestcli.core.synth import SynthConfig, run_synth
    from tests.commands.test_segment import tiny_segmenter

    root = tmp_path / "samples"
    run_synth(SynthConfig(frames=1, seed=4, width=160, height=120, distance_m=(0.4, 0.6)), root / "synth")
    shutil.copy(root / "synth" / "robot.yaml", root / "robot.yaml")
    weights = tiny_segmenter(tmp_path / "tiny.pt")
    monkeypatch.setattr("harvestcli.commands.demo.samples_dir", lambda: root)
    monkeypatch.setattr("harvestcli.commands.segment.default_weights", lambda: weights)
    out = tmp_path / "demo"
    code, _, err = run_cli("demo", "--out", out, "--no-progress", "--device", "cpu")
    assert code == 0, err
    code, _, err = run_cli("demo", "--out", out, "--no-progress", "--device", "cpu")
    assert code == 2 and "--overwrite" in err and "--resume" not in err
    code, _, err = run_cli("demo", "--out", out, "--no-progress", "--device", "cpu", "--overwrite")
    assert code == 0, err
    assert (out / "report.html").is_file()


@pytest.mark.parametrize("command", [c for c in WRITERS if c != "synth"])  # synth needs no input: it would succeed
def test_an_overwrite_that_fails_on_bad_input_keeps_the_earlier_results(run_cli, tmp_path, command):
    """--overwrite moves the earlier outputs aside (DIR/.replaced/) and puts them back when the run fails."""
    args, earlier, _ = _cases(tmp_path)[command]
    out = tmp_path / "out"
    if command in ("convert", "evaluate"):  # their case's empty data set is good input
        (tmp_path / "bad.json").write_text('{"images": [')
        args = [tmp_path / "bad.json" if a == tmp_path / "in.json" and i == 1 else a for i, a in enumerate(args)]

    def state():
        return (sorted((str(p), p.is_dir() or p.read_text()) for p in out.rglob("*")),
                earlier.is_dir() or earlier.read_text())

    before = state()
    code, _, err = run_cli(*args, "--overwrite")
    assert code not in (0, 1), err  # bad input, not a bug
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert state() == before
    assert not (out / ".replaced").exists()


def test_replacing_outputs_removes_the_held_results_on_success_and_keeps_the_new_run_after_ctrl_c(tmp_path):
    from harvestcli.core.errors import InputError
    from harvestcli.core.paths import claim_output_dir, replacing_outputs

    out = tmp_path / "det"
    out.mkdir()

    def earlier():
        (out / "predictions.json").write_text("old")
        (out / "overlays").mkdir(exist_ok=True)
        (out / "overlays" / "a.jpg").write_text("old")
        (out / "notes.txt").write_text("mine")

    earlier()
    (out / ".replaced").mkdir()  # left by a replacement that was killed
    (out / ".replaced" / "stale").write_text("x")
    with pytest.raises(InputError):
        with replacing_outputs():
            claim_output_dir(out, "detect", overwrite=True)
            assert sorted(p.name for p in out.iterdir()) == [".replaced", "notes.txt"]
            (out / "predictions.part.jsonl").write_text("new, half")
            raise InputError(tmp_path / "x.jpg", "truncated")
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt", "overlays", "predictions.json"]
    assert (out / "predictions.json").read_text() == "old" and (out / "overlays" / "a.jpg").is_file()
    with replacing_outputs():
        claim_output_dir(out, "detect", overwrite=True)
        (out / "predictions.json").write_text("new")
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt", "predictions.json"]
    assert (out / "predictions.json").read_text() == "new"
    earlier()
    with pytest.raises(KeyboardInterrupt):
        with replacing_outputs():
            claim_output_dir(out, "detect", overwrite=True)
            (out / "predictions.part.jsonl").write_text("new, half")
            raise KeyboardInterrupt
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt", "predictions.part.jsonl"]  # --resume goes on


def test_a_many_source_overwrite_keeps_the_earlier_outputs_of_a_source_that_now_fails(run_cli, tmp_path):
    import shutil

    samples = Path(__file__).resolve().parents[2] / "samples"
    folder, bag = samples / "synth", tmp_path / "b.bag"
    shutil.copyfile(samples / "synth_ros1" / "recording.bag", bag)
    out = tmp_path / "o"
    assert run_cli("extract", folder, bag, "--out", out, "--no-progress", "--limit", "1")[0] == 0
    kept = (out / "b" / "images.json").read_text()
    bag.write_bytes(b"#ROSBAG V2.0\n" + b"\x00" * 64)  # the bag is broken since
    code, _, err = run_cli("extract", folder, bag, "--out", out, "--no-progress", "--limit", "2", "--overwrite")
    assert code == 3, err
    assert (out / "b" / "images.json").read_text() == kept and not (out / "b" / ".replaced").exists()
    m = json.loads((out / "manifest.json").read_text())
    assert [u["status"] for u in m["units"]] == ["done", "failed"] and m["units"][0]["counts"]["frames"] == 2


def test_nested_replacements_each_keep_their_own_outputs(tmp_path):
    """A many-source run: the command's frame around one frame per source; a source that fails gets its own
    outputs back, and what the outer frame holds is released by the outer frame alone."""
    from harvestcli.core.errors import InputError
    from harvestcli.core.paths import _FRAMES, claim_output_dir, replacing_outputs

    a, b = tmp_path / "a", tmp_path / "b"
    for d in (a, b):
        d.mkdir()
        (d / "predictions.json").write_text("old")
    with replacing_outputs():
        with pytest.raises(InputError):
            with replacing_outputs():  # holds nothing: an empty frame, equal to the outer one as a list
                raise InputError(a, "bad")
        with replacing_outputs():
            claim_output_dir(b, "detect", overwrite=True)
            (b / "predictions.json").write_text("new")
        with pytest.raises(InputError):
            with replacing_outputs():
                claim_output_dir(a / ".." / "a", "detect", overwrite=True)  # another spelling of a
                claim_output_dir(a, "detect", overwrite=True)
                raise InputError(a, "bad")
    assert (a / "predictions.json").read_text() == "old" and (b / "predictions.json").read_text() == "new"
    assert not (a / ".replaced").exists() and not (b / ".replaced").exists() and not _FRAMES
