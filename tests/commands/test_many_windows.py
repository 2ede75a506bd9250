"""--window (issue #26, detect, segment and extract): long recordings cut into half-open time windows, each a work unit of its own, merged into
DIR/<source name>/ with the bytes of a whole-source run. The cut and the merge are checked without Ray (the merge
of windows run one by one with --start/--end); the Ray tests (a worker killed on its first window, a --start/--end
selection) are skipped where the `cluster` extra is not installed. The synthetic recordings hold 4 frames 0.1 s
apart, so --window 0.2 --batch 2 cuts each into two windows of two frames (edges fall on batch starts: float sums
depend on what the network batches together, which the MCAP's unrounded boxes show)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from harvestcli.core.many_windows import WINDOWS_DIR, cut, plan_tasks
from tests.commands.conftest import tree, units
from tests.conftest import as_a_ray_worker

SAMPLES = Path(__file__).resolve().parents[2] / "samples"
FOLDER = SAMPLES / "synth"
ROS1 = SAMPLES / "synth_ros1" / "recording.bag"
ROS2 = SAMPLES / "synth_ros2" / "recording"
OUTPUTS = ("--overlays", "--mcap-out", "detections.mcap")


TIMES = [0, 100_000_000, 200_000_000, 300_000_000]  # the samples' colour log times, ns from the first stamp


def test_windows_are_half_open_on_batch_starts_and_keep_the_runs_own_start_and_end():
    assert cut(TIMES, 0.2, start=None, end=None, batch=2) == [(None, 0.2), (0.2, None)]
    assert cut(TIMES, 0.15, start=None, end=None) == [(None, 0.2), (0.2, 0.3), (0.3, None)]
    assert cut(TIMES, 0.1, start=None, end=None, batch=3) == [(None, 0.3), (0.3, None)]
    assert cut(TIMES[1:], 0.1, start=0.05, end=0.35) == [(0.05, 0.2), (0.2, 0.3), (0.3, 0.35)]
    assert cut(TIMES, 0.2, start=None, end=None, batch=4) == [(None, None)]  # one batch: whole
    assert cut(TIMES, 1e300, start=None, end=None) == [(None, None)]  # longer than any recording: no overflow
    assert cut([0, 0, 0, 0], 0.001, start=None, end=None) == [(None, None)]  # one stamp: no edge between
    times = list(range(0, 7_200 * 10**9, 10**8))  # 2 hours at 10 frames/s: every edge back to the same ns
    edges = cut(times, 0.1, start=None, end=None)
    assert len(edges) == 72_000
    assert all(int(round(s * 1e9)) == k * 100_000_000 for k, (s, _) in enumerate(edges) if s is not None)


def test_image_folders_stay_whole_and_recordings_are_cut(tmp_path):
    from harvestcli.core.many import Unit

    us = [Unit(name="synth", source=str(FOLDER)), Unit(name="recording", source=str(ROS1))]
    tasks = plan_tasks(us, tmp_path, window_s=0.2, options={"batch": 2})
    assert [(t.unit.name, t.window) for t in tasks] == [
        ("synth", None), ("recording", (0, None, 0.2)), ("recording", (1, 0.2, None))]
    assert (tmp_path / WINDOWS_DIR / "recording" / "windows.json").is_file()


def test_resume_keeps_the_parts_of_the_same_cut_only(run_cli, tmp_path):
    from harvestcli.core.many import plan_units

    out = tmp_path / "o"
    assert run_cli("extract", ROS1, FOLDER, "--out", out, "--no-progress", "--limit", "1")[0] == 0  # a manifest
    shutil.rmtree(out / "recording")  # as if the recording had been stopped before its merge
    m = json.loads((out / "manifest.json").read_text())
    m["units"][0]["status"] = "pending"
    (out / "manifest.json").write_text(json.dumps(m))
    todo = [u for u in plan_units([ROS1, FOLDER], out, command="extract", resume=True, overwrite=False)
            if u.status != "done"]
    first = plan_tasks(todo, out, window_s=0.2, options={"batch": 2})
    assert [t.resume for t in first] == [False, False]  # a unit with no folder yet: windows from scratch
    (out / WINDOWS_DIR / "recording" / "0").mkdir()  # window 0 began
    again = plan_units([ROS1, FOLDER], out, command="extract", resume=True, overwrite=False)
    assert again[0].resume and again[1].status == "done"
    assert [t.resume for t in plan_tasks(again[:1], out, window_s=0.2, options={"batch": 2})] == [True, False]
    other = plan_tasks(again[:1], out, window_s=0.1, options={"batch": 1})  # another cut: its parts start afresh
    assert len(other) == 4 and not any(t.resume for t in other)
    assert not (out / WINDOWS_DIR / "recording" / "0").exists()


def broken_merge(**_):
    raise KeyError("images")


def test_a_failed_window_or_merge_fails_its_source_alone(tmp_path):
    from harvestcli.core.many import Unit
    from harvestcli.core.many_windows import Collector, Task, register_merge

    register_merge("broken", f"{__name__}:broken_merge")
    a, b = Unit(name="a", source="a.bag"), Unit(name="b", source="b.bag")
    tasks = [Task(a, (0, None, 1.0)), Task(a, (1, 1.0, None)), Task(b, (0, None, 1.0)), Task(b, (1, 1.0, None))]
    told = []
    collect = Collector(out=tmp_path, command="broken", tasks=tasks,
                        finished=lambda u, r: told.append((u.name, r["status"], r["reason"])) or False)
    ok = {"status": "done", "reason": None, "counts": {"images": 2}, "seconds": 0.1}
    assert not collect.done(tasks[0], {**ok, "status": "failed", "reason": "corrupt data"})
    assert not collect.wanted(tasks[1])  # the source's other windows need not run
    assert told == [("a", "failed", "window 0 (0-1 s): corrupt data")]
    collect.done(tasks[2], ok)
    collect.done(tasks[3], ok)
    assert told[1] == ("b", "failed", "merging the windows: KeyError: 'images'")


def test_window_refuses_what_it_cannot_do(run_cli, tmp_path):
    code, _, err = run_cli("detect", ROS1, ROS2, "--out", tmp_path / "o", "--window", "0.1")
    assert code == 2 and "--engine ray" in err
    code, _, err = run_cli("detect", ROS1, ROS2, "--out", tmp_path / "o", "--window", "0.1", "--engine", "ray",
                           "--every", "2")
    assert code == 2 and "--every or --limit" in err
    code, _, err = run_cli("model-fruits", ROS1, ROS2, "--out", tmp_path / "o", "--window", "0.1")
    assert code == 2  # a frame's fruit ids depend on earlier frames: no windows
    code, _, err = run_cli("label", ROS1, ROS2, "--out", tmp_path / "o", "--window", "0.1", "--engine", "ray",
                           "--fit", ROS1)
    assert code == 2 and "--fit" in err
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("command", ["detect", "segment"])
def test_windows_run_one_by_one_merge_into_the_bytes_of_the_whole_source(run_cli, tmp_path, command):
    from harvestcli.core.many_windows import merge_function

    import_command(command)
    merge_parts = merge_function(command)
    whole = tmp_path / "whole"
    assert run_cli(command, ROS2, "--out", whole, "--no-progress", *OUTPUTS[:1], "--mcap-out",
                   whole / "detections.mcap", "--batch", "2")[0] == 0
    parts = []
    for k, (start, end) in enumerate(cut(TIMES, 0.2, start=None, end=None, batch=2)):
        part = tmp_path / "parts" / str(k)
        window = [*(["--start", str(start)] if start is not None else []),
                  *(["--end", str(end)] if end is not None else [])]
        assert run_cli(command, ROS2, "--out", part, "--no-progress", *OUTPUTS[:1], "--mcap-out",
                       part / "detections.mcap", "--batch", "2", *window)[0] == 0
        assert len(json.loads((part / "predictions.json").read_text())["images"]) == 2
        parts.append(part)
    merged = tmp_path / "merged"
    counts = merge_parts(parts=parts, out=merged, replace={"start": None, "end": None, "resume": False})
    assert counts["images"] == 4
    if command == "segment":
        assert len(list((merged / "semantic").glob("*.png"))) == 4
    got, want = tree(merged), tree(whole)
    got["args.yaml"] = got["args.yaml"].replace(str(merged).encode(), str(whole).encode())
    assert got == want
    # the parts stay whole (files linked, not moved): a merge cut off half-way runs again from them
    again = tmp_path / "again"
    merge_parts(parts=parts, out=again, replace={"start": None, "end": None, "resume": False})
    got = tree(again)
    got["args.yaml"] = got["args.yaml"].replace(str(again).encode(), str(whole).encode())
    assert got == want


def test_extract_windows_merge_into_the_files_of_the_whole_source(run_cli, tmp_path):
    """extract's windows (no network, no batches: edges on any colour frame) joined into the files a whole run
    writes: color/, depth/, camera.yaml, images.json numbered afresh."""
    from harvestcli.core.io.extract import merge_windows

    whole = tmp_path / "whole"
    assert run_cli("extract", ROS1, "--out", whole, "--no-progress")[0] == 0
    parts = []
    for k, (start, end) in enumerate(cut(TIMES, 0.1, start=None, end=None)):
        part = tmp_path / "parts" / str(k)
        window = [*(["--start", str(start)] if start is not None else []),
                  *(["--end", str(end)] if end is not None else [])]
        assert run_cli("extract", ROS1, "--out", part, "--no-progress", *window)[0] == 0
        parts.append(part)
    assert len(parts) == 4
    counts = merge_windows(parts=parts, out=tmp_path / "merged", replace={})
    assert counts["images"] == 4
    assert tree(tmp_path / "merged") == tree(whole)
    assert all((p / "images.json").is_file() and any(p.glob("color/*.png")) for p in parts)  # linked: intact


def import_command(command: str) -> None:
    import importlib

    importlib.import_module(f"harvestcli.commands.{command}")  # registers its merge


def _local(base: Path, *extra: str, code: int = 0, command: str = "detect",
           sources: tuple[Path, ...] = (ROS1, ROS2, FOLDER)) -> Path:
    """--engine local's outputs at base/o (args.yaml names it), on one thread as each Ray worker runs, moved to
    base/local."""
    assert as_a_ray_worker([command, *map(str, sources), "--out", str(base / "o"), "--no-progress", "--json",
                            *OUTPUTS, *extra]) == code
    shutil.move(base / "o", base / "local")
    return base / "local"


def test_a_worker_killed_on_its_first_window_still_gives_the_bytes_of_local(local_ray, run_cli, tmp_path,
                                                                           monkeypatch):
    local = _local(tmp_path, "--batch", "2", sources=(ROS1, ROS2))
    marker = tmp_path / "died"
    monkeypatch.setenv("HARVEST_TEST_RAY_DIE_ONCE", str(marker))
    from harvestcli.core import many_windows

    merged = []
    real = many_windows.merge_function
    monkeypatch.setattr(many_windows, "merge_function", lambda command: merged.append(command) or real(command))
    out = tmp_path / "o"
    code, _, err = run_cli("detect", ROS1, ROS2, "--out", out, "--no-progress", *OUTPUTS, "--engine", "ray",
                           "--ray-workers", "2", "--threads-per-worker", "1", "--window", "0.2", "--batch", "2")
    assert code == 0, err
    assert marker.read_text().strip() == "recording"  # a worker did die, on a window of the first recording
    assert merged == ["detect", "detect"]  # both recordings were cut into windows and merged
    for name in ("recording", "recording_2"):
        assert tree(out / name) == tree(local / name)
    assert units(out) == units(local)
    assert not (out / WINDOWS_DIR).exists() and not (out / ".many").exists()


def test_segment_one_recording_spreads_too_with_a_start_end_selection(local_ray, run_cli, tmp_path):
    # --engine local: the image folder refuses --start/--end (exit 3), the recording is done
    local = _local(tmp_path, "--start", "0.05", "--end", "0.35", "--batch", "1", command="segment",
                   sources=(ROS1, FOLDER), code=3)
    out = tmp_path / "o"
    code, _, err = run_cli("segment", ROS1, "--out", out, "--no-progress", *OUTPUTS, "--engine", "ray",
                           "--ray-workers", "2", "--window", "0.1", "--start", "0.05", "--end", "0.35", "--batch", "1")
    assert code == 0, err  # one source with --window: 3 windows, merged into DIR/recording/ with the manifest
    assert units(out) == units(local)[:1]
    assert tree(out / "recording") == tree(local / "recording")


def test_extract_spreads_a_recording_over_ray_workers_into_the_files_of_local(local_ray, run_cli, tmp_path,
                                                                              monkeypatch):
    from harvestcli.core import many_windows

    local = tmp_path / "local"
    assert run_cli("extract", ROS1, ROS2, "--out", local, "--no-progress", "--json")[0] == 0
    merged = []
    real = many_windows.merge_function
    monkeypatch.setattr(many_windows, "merge_function", lambda command: merged.append(command) or real(command))
    out = tmp_path / "o"
    code, _, err = run_cli("extract", ROS1, ROS2, "--out", out, "--no-progress", "--json", "--engine", "ray",
                           "--ray-workers", "2", "--window", "0.15")
    assert code == 0, err
    assert merged == ["extract", "extract"]  # both recordings were cut into windows and merged
    for name in ("recording", "recording_2"):
        assert tree(out / name) == tree(local / name)
    assert units(out) == units(local)
    assert not (out / WINDOWS_DIR).exists()


def test_label_spreads_a_recording_over_ray_workers_into_the_labels_and_review_of_local(local_ray, run_cli,
                                                                                       tmp_path, monkeypatch):
    from harvestcli.core import many_windows

    extra = ("--overlays", "--format", "yolo", "--workers", "1")
    local = tmp_path / "local"
    assert as_a_ray_worker(["label", str(ROS1), str(ROS2), "--out", str(local / "o"), "--no-progress", "--json",
                            *extra]) == 0
    merged = []
    real = many_windows.merge_function
    monkeypatch.setattr(many_windows, "merge_function", lambda command: merged.append(command) or real(command))
    out = local / "o"  # the same path: args.yaml names it
    shutil.move(out, tmp_path / "want")
    code, _, err = run_cli("label", ROS1, ROS2, "--out", out, "--no-progress", "--json", *extra, "--engine", "ray",
                           "--ray-workers", "2", "--window", "0.15")
    assert code == 0, err
    assert merged == ["label", "label"]  # both recordings were cut into windows and merged
    for name in ("recording", "recording_2"):
        assert tree(out / name) == tree(tmp_path / "want" / name)
    assert units(out) == units(tmp_path / "want")
    assert not (out / WINDOWS_DIR).exists()
