"""`harvest synth`: outputs, read-back through the sources, determinism, workers, resume, bad options."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

ARGS = ("--frames", "2", "--size", "96x72", "--seed", "3", "--distance", "0.4-0.9", "--no-progress")


def _files(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_folder_output_reads_back(run_cli, tmp_path):
    from harvestcli.core.io.formats.coco import load_coco, mask_from_rle
    from harvestcli.core.io.images import read_depth
    from harvestcli.core.io.sources import SourceOptions, open_source

    out = tmp_path / "s"
    code, stdout, err = run_cli("synth", "--out", out, *ARGS, "--json")
    assert code == 0, err
    summary = json.loads(stdout.strip().splitlines()[-1])
    assert summary["frames"] == 2 and summary["format"] == "folder"
    for name in ("annotations.json", "fruits_gt.json", "occupancy_gt.json", "camera.yaml", "robot.yaml", "args.yaml"):
        assert (out / name).is_file(), name
    frames = list(open_source(out / "color", SourceOptions(depth_dir=out / "depth", intrinsics_path=out / "camera.yaml")).frames())
    assert [f.key for f in frames] == ["000000.png", "000001.png"]
    assert frames[0].depth is not None and frames[0].intrinsics.fx == pytest.approx(615 * 96 / 640)
    ds = load_coco(out / "annotations.json")
    assert [im.file_name for im in ds.images] == ["color/000000.png", "color/000001.png"]
    assert [f.key for f in open_source(out / "annotations.json").frames()] == ["color/000000.png", "color/000001.png"]
    by_image = ds.annotations_by_image()
    fruits = json.loads((out / "fruits_gt.json").read_text())["frames"]
    for im, fr in zip(ds.images, fruits):
        sem = read_depth(out / im.extra["semantic_file"], depth_scale=1.0)  # a single-channel PNG, as stored
        for ann in by_image[im.id]:
            m = mask_from_rle(ann.rle)
            assert np.all(sem[m] == 1)
            assert ann.extra["area"] == m.sum()
        assert fr["key"] == im.file_name and len(fr["fruits"]) == len(by_image[im.id])
        assert all(f["status"] == "ok" and len(f["T_camera_fruit"]) == 4 for f in fr["fruits"])
    import yaml

    robot = yaml.safe_load((out / "robot.yaml").read_text())
    assert set(robot["frames"]) == {"color/000000.png", "color/000001.png"}
    assert np.array(robot["T_base_ee"]).shape == (4, 4) and robot["arm"] == "ur5"


def test_same_seed_same_bytes_and_resume(run_cli, tmp_path):
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    assert run_cli("synth", "--out", a, *ARGS)[0] == 0
    assert run_cli("synth", "--out", b, *ARGS)[0] == 0
    assert _files(a) == _files(b)
    # resume: 2 frames exist, a third is added; the result equals a fresh 3-frame run (but for args.yaml's count)
    args3 = [x if x != "2" else "3" for x in ARGS]
    code, stdout, _ = run_cli("synth", "--out", a, *args3, "--resume", "--json")
    assert code == 0 and json.loads(stdout.splitlines()[-1])["skipped"] == 2
    assert run_cli("synth", "--out", c, *args3)[0] == 0
    assert _files(a) == _files(c)
    code, _, err = run_cli("synth", "--out", a, *args3, "--resume", "--seed", "4")
    assert code == 2 and "seed" in err


def test_worker_count_does_not_change_the_files(run_cli, tmp_path):
    args3 = [x if x != "2" else "3" for x in ARGS]
    made = {}
    for fmt in ("folder", "mcap"):
        for n in (1, 2, 3):
            out = tmp_path / f"{fmt}{n}"
            code, stdout, err = run_cli("synth", "--out", out, *args3, "--format", fmt, "--workers", str(n), "--json")
            assert code == 0, err
            assert json.loads(stdout.splitlines()[-1])["workers"] == n
            assert not (out / ".parts").exists()  # a finished run keeps no resume cache
            made[fmt, n] = _files(out)
        assert made[fmt, 1] == made[fmt, 2] == made[fmt, 3]
    code, _, err = run_cli("synth", "--out", tmp_path / "w0", *ARGS, "--workers", "0")
    assert code == 2


@pytest.mark.parametrize("workers", [1, 2])
def test_interrupted_run_resumes_from_its_parts(tmp_path, workers):
    from harvestcli.core.synth import SynthConfig, run_synth

    config = SynthConfig(frames=4, seed=3, width=96, height=72, distance_m=(0.4, 0.9))

    def stop_after_one(it, total, stage):  # core.progress.ProgressFn
        for k, item in enumerate(it):
            if k == 1:
                raise KeyboardInterrupt
            yield item

    out, fresh = tmp_path / "a", tmp_path / "b"
    with pytest.raises(KeyboardInterrupt):
        run_synth(config, out, workers=workers, progress=stop_after_one)
    assert (out / ".parts" / "000000.json").is_file() and not (out / "annotations.json").exists()
    summary = run_synth(config, out, workers=workers, resume=True)
    assert summary["skipped"] >= 1 and summary["frames"] == 4
    assert not (out / ".parts").exists()
    run_synth(config, fresh, workers=1)
    assert _files(out) == _files(fresh)


def test_finished_recording_resumes_without_rendering(run_cli, tmp_path):
    out = tmp_path / "r"
    assert run_cli("synth", "--out", out, *ARGS, "--format", "ros1")[0] == 0
    before = _files(out)
    code, stdout, _ = run_cli("synth", "--out", out, *ARGS, "--format", "ros1", "--resume", "--json")
    assert code == 0 and json.loads(stdout.splitlines()[-1])["skipped"] == 2
    assert _files(out) == before


@pytest.mark.parametrize("fmt,name", [("ros1", "recording.bag"), ("ros2", "recording"), ("mcap", "recording.mcap")])
def test_recordings_read_back(run_cli, tmp_path, fmt, name):
    from harvestcli.core.io.formats.coco import load_coco
    from harvestcli.core.io.sources import open_source

    out = tmp_path / fmt
    code, _, err = run_cli("synth", "--out", out, *ARGS, "--format", fmt)
    assert code == 0, err
    frames = list(open_source(out / name).frames())
    ds = load_coco(out / "annotations.json")
    assert [f.key for f in frames] == [im.file_name for im in ds.images]
    assert all(f.depth is not None and f.intrinsics is not None for f in frames)
    assert ds.images[0].file_name.startswith("/camera/color/image_raw@")
    assert ds.images[0].extra["source"] == name
    # the recording's pixels are the folder format's pixels
    folder = tmp_path / "folder"
    run_cli("synth", "--out", folder, *ARGS)
    from harvestcli.core.io.images import read_color, read_depth

    assert np.array_equal(frames[0].color, read_color(folder / "color" / "000000.png"))
    assert np.allclose(frames[0].depth, read_depth(folder / "depth" / "000000.png"))
    again = tmp_path / (fmt + "2")
    run_cli("synth", "--out", again, *ARGS, "--format", fmt)
    assert _files(out) == _files(again)


@pytest.mark.parametrize("opt,value", [("--size", "abc"), ("--distance", "2-1"), ("--occlusion", "total"),
                                       ("--format", "avi"), ("--look", "neon")])
def test_bad_options_are_usage_errors(run_cli, tmp_path, opt, value):
    code, _, err = run_cli("synth", "--out", tmp_path / "x", "--frames", "1", opt, value)
    assert code == 2 and "harvest: error" in err


def test_bright_look_is_recorded_and_kept_on_resume(run_cli, tmp_path):
    import yaml

    out = tmp_path / "b"
    assert run_cli("synth", "--out", out, *ARGS, "--look", "bright")[0] == 0
    assert yaml.safe_load((out / "args.yaml").read_text())["look"] == "bright"
    code, _, err = run_cli("synth", "--out", out, *ARGS, "--resume")
    assert code == 2 and "look" in err


def test_committed_sample_is_reproducible(run_cli, tmp_path):
    """samples/synth is exactly what its README command makes (with this version)."""
    from tests.conftest import SAMPLES

    if not (SAMPLES / "synth" / "annotations.json").is_file():
        pytest.skip("samples/synth is not present")
    out = tmp_path / "synth"
    code, _, err = run_cli("synth", "--out", out, "--frames", "4", "--seed", "0", "--size", "320x240",
                           "--distance", "0.4-1.0", "--no-progress")
    assert code == 0, err
    _assert_same_sample(out, SAMPLES / "synth")


def _assert_same_sample(got_root: Path, want_root: Path) -> None:
    """The same files; JSON and YAML byte for byte, images decoded and compared with a tolerance: OpenCV's drawing
    and resampling kernels differ by a level here and there between CPUs (AVX2, SSE) without changing the scene."""
    import cv2
    import numpy as np

    got, want = _files(got_root), _files(want_root)
    assert sorted(got) == sorted(want)
    for name in want:
        if not name.endswith(".png"):
            assert got[name] == want[name], name
            continue
        a = cv2.imdecode(np.frombuffer(got[name], np.uint8), cv2.IMREAD_UNCHANGED)
        b = cv2.imdecode(np.frombuffer(want[name], np.uint8), cv2.IMREAD_UNCHANGED)
        assert a.shape == b.shape and a.dtype == b.dtype, name
        diff = np.abs(a.astype(np.int64) - b.astype(np.int64))
        if name.startswith("color/"):  # 8-bit colour: a few levels on a few pixels
            assert diff.max() <= 16 and (diff > 0).mean() <= 0.01, (name, int(diff.max()), float((diff > 0).mean()))
        else:  # depth (mm) and class masks: the geometry itself, at most a stray pixel
            assert (diff > 0).mean() <= 0.001, (name, float((diff > 0).mean()))
