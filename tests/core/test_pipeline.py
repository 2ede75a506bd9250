"""core.pipeline: every stage's files from one streaming pass, the same as the stage commands' own output, resume,
fused mode, the report; a tiny random DaSNet on a 2-frame 160x120 synthetic RGB-D set."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")

from tests.commands.test_segment import tiny_segmenter  # noqa: E402


@pytest.fixture(scope="module")
def synth(tmp_path_factory) -> Path:
    from harvestcli.core.synth import SynthConfig, run_synth

    out = tmp_path_factory.mktemp("pipe") / "synth"
    run_synth(SynthConfig(frames=2, seed=11, width=160, height=120, distance_m=(0.4, 0.6)), out)
    return out


@pytest.fixture(scope="module")
def weights(tmp_path_factory) -> Path:
    return tiny_segmenter(tmp_path_factory.mktemp("w") / "tiny.pt")


def ground_truth_segmenter(synth: Path, weights: Path, config):
    """The tiny random net still runs (and is timed), but each frame's boxes, masks and semantic map are replaced by
    the synth ground truth, so fruits fit, obstacles exist and approaches get blocked as on real data."""
    import cv2

    from harvestcli.core.io.formats.coco import load_coco, mask_from_rle
    from harvestcli.core.segment.predictor import FrameSegmentation, Segmenter

    ds = load_coco(synth / "annotations.json")
    by_image = ds.annotations_by_image()
    truth = {}
    for im in ds.images:
        anns = [a for a in by_image.get(im.id, []) if a.category_id == 1]
        sem = cv2.imread(str(synth / "semantic" / f"{Path(im.file_name).parent.name}_{Path(im.file_name).stem}.png"),
                         cv2.IMREAD_UNCHANGED)
        truth[Path(im.file_name).name] = (anns, sem)
    real = Segmenter.load(weights, config=config.predict)

    class GroundTruth:  # the loaded segmenter, its stream's results replaced
        def __getattr__(self, name):
            return getattr(real, name)

        def stream(self, frames, *, skip=None):
            for seg in real.stream(frames, skip=skip):
                anns, sem = truth[Path(seg.frame.key).name]
                h, w = seg.frame.height, seg.frame.width
                yield FrameSegmentation(
                    frame=seg.frame, boxes_xyxy=np.array([a.box_xyxy for a in anns], np.float32).reshape(-1, 4),
                    scores=np.linspace(0.95, 0.6, len(anns)).astype(np.float32), category_ids=np.ones(len(anns), np.int64),
                    masks=np.array([mask_from_rle(a.rle) for a in anns], bool).reshape(-1, h, w), semantic=sem)

    return GroundTruth()


def _workspace():
    from harvestcli.core.octree.workspace import WorkspaceConfig

    return WorkspaceConfig(min_points=10)


def _options(d: Path):
    from harvestcli.core.io.sources import SourceOptions

    return SourceOptions(depth_dir=d / "depth", intrinsics_path=d / "camera.yaml")


def _config(**kw):
    from harvestcli.core.detect.predictor import PredictConfig
    from harvestcli.core.pipeline.run import RunConfig

    # min_points 10: 160x120 frames put fewer points in a 5 cm voxel than 640x480 ones
    return RunConfig(predict=PredictConfig(device="cpu"), workspace=_workspace(), **kw)


def _run(synth: Path, weights: Path, out: Path, **kw):
    from harvestcli.core.pipeline.run import run_pipeline

    config = kw.pop("config", None) or _config(fuse=kw.pop("fuse", False))
    return run_pipeline(kw.pop("source", synth / "color"), out_dir=out,
                        segmenter=ground_truth_segmenter(synth, weights, config),
                        robot_path=synth / "robot.yaml", config=config, source_options=_options(synth), **kw)


@pytest.fixture(scope="module")
def run_dir(synth, weights, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("run") / "out"
    _run(synth, weights, out)
    return out


def test_outputs_present_and_schema_valid(run_dir):
    import cv2

    from harvestcli.core.io.formats.coco import load_coco
    from harvestcli.core.octree.workspace import spheres_from_doc
    from harvestcli.core.planning import fruits_from_doc, obstacles_from_doc

    ds = load_coco(run_dir / "predictions.json")
    keys = [im.file_name for im in ds.images]
    assert keys == ["000000.png", "000001.png"]
    assert ds.annotations and all(a.rle is not None and a.score is not None for a in ds.annotations)
    for im in ds.images:
        sem = cv2.imread(str(run_dir / im.extra["semantic_file"]), cv2.IMREAD_UNCHANGED)
        assert sem.shape == (120, 160) and set(np.unique(sem)) <= {0, 1, 2}
    fruits = json.loads((run_dir / "fruits.json").read_text())
    assert [f["key"] for f in fruits["frames"]] == keys
    frames = fruits_from_doc(fruits)  # the plan's own validation
    spheres_from_doc(fruits)  # and build-octree's
    for fr in fruits["frames"]:
        assert set(fr) >= {"key", "stamp_ns", "frame_id", "intrinsics", "fruits"}
        for f in fr["fruits"]:
            assert set(f) >= {"id", "annotation_id", "status", "reason", "center_m", "radius_m", "theta_rad",
                              "phi_rad", "T_camera_fruit", "n_points", "votes"}
    ann_ids = {a.id for a in ds.annotations}
    assert all(f["annotation_id"] in ann_ids for fr in fruits["frames"] for f in fr["fruits"])
    listed = json.loads((run_dir / "octree" / "frames.json").read_text())["frames"]
    assert [f["key"] for f in listed] == keys
    for f in listed:
        d = run_dir / "octree" / f["dir"]
        doc = json.loads((d / "octree.json").read_text())
        assert set(doc) >= {"frame_id", "voxel_size_m", "min_points", "clearance_m", "voxels", "obstacles"}
        obstacles_from_doc(doc)
        assert all((d / n).is_file() for n in ("octree.ply", "cloud.ply", "octree.bt"))
    plan = json.loads((run_dir / "plan.json").read_text())
    assert plan["frame_id"] == "base"
    n_fruits = sum(len(fr.targets) for fr in frames)
    assert len(plan["picks"]) == n_fruits and plan["summary"]["fruits"] == n_fruits
    for p in plan["picks"]:
        assert set(p) >= {"order", "fruit_id", "key", "status", "reason", "T_base_fruit", "T_base_observe",
                          "T_base_approach", "T_base_grasp", "ik_joints_rad", "collision", "blocked_by"}
        assert p["status"] in ("planned", "skipped")
    orders = sorted(p["order"] for p in plan["picks"] if p["status"] == "planned")
    assert orders == list(range(1, len(orders) + 1))
    s = json.loads((run_dir / "summary.json").read_text())
    assert s["counts"]["frames"] == 2 and s["counts"]["apples"] == len(ds.annotations)
    assert set(s["timings"]["stages"]) == {"read", "segment", "fruits", "octree", "plan", "report"}
    assert all(set(f["timings_s"]) == set(s["timings"]["stages"]) for f in s["frames"])
    assert s["plan"] == plan["summary"]
    assert not (run_dir / "run.part.jsonl").exists()
    assert (run_dir / "args.yaml").exists() is False  # only the command writes args.yaml


def test_report_is_self_contained(run_dir):
    page = (run_dir / "report.html").read_text(encoding="utf-8")
    assert page.startswith("<!DOCTYPE html>")
    assert "http://" not in page and "https://" not in page
    srcs = re.findall(r'src="([^"]*)"', page)
    assert len(srcs) == 4  # per frame: its overlay (JPEG) and its workspace view (PNG)
    assert sum(s.startswith("data:image/jpeg;base64,") for s in srcs) == 2
    assert sum(s.startswith("data:image/png;base64,") for s in srcs) == 2
    assert "<link" not in page and "<script" not in page and "url(" not in page
    assert "000000.png" in page and "000001.png" in page and "Time per stage" in page and "Plan" in page


def _check_views(out: Path, page: str, rels: list[str]) -> None:
    """Each workspace view is named in the page, exists, is a sane PNG and is what the page embeds."""
    import base64

    import cv2

    embedded = {base64.b64decode(u) for u in re.findall(r'src="data:image/png;base64,([^"]*)"', page)}
    assert rels and len(embedded) == len(rels)
    for rel in rels:
        assert f"<code>{rel}</code>" in page
        data = (out / rel).read_bytes()
        assert data.startswith(b"\x89PNG") and data in embedded
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        assert img is not None and 800 <= img.shape[1] <= 2000 and 300 <= img.shape[0] <= 1200
        packed = img[..., 0].astype(np.int32) << 16 | img[..., 1].astype(np.int32) << 8 | img[..., 2]
        assert len(np.unique(packed)) > 20  # drawn, not blank


def test_report_shows_workspace_views(run_dir):
    s = json.loads((run_dir / "summary.json").read_text())
    page = (run_dir / "report.html").read_text(encoding="utf-8")
    rels = [f["workspace"] for f in s["frames"]]
    assert rels == ["workspace/frames/000000.png", "workspace/frames/000001.png"]
    _check_views(run_dir, page, rels)
    assert "Workspace: the fused octree" not in page and not (run_dir / "workspace" / "fused.png").exists()
    # beside each view: the command that opens the run's Foxglove scene, which exists and holds the plan
    mcap = (run_dir / "scene.mcap").resolve()
    assert page.count(f"<code>foxglove-studio {mcap}</code>") == 2 and s["files"]["scene"] == "scene.mcap"
    from mcap.reader import make_reader

    with open(mcap, "rb") as fh:
        msgs = list(make_reader(fh).iter_messages())
    assert [ch.topic for _, ch, _ in msgs] == ["/plan/scene"]
    assert s["timings"]["views_s"] > 0


def test_same_files_as_the_stage_commands(run_dir, synth, tmp_path):
    """fruits.json and the per-frame octrees equal model-fruits / build-octree --per-frame on predictions.json;
    a frame's picks equal harvest plan's on that frame's fruits and octree."""
    from harvestcli.core.fruits import FruitConfig
    from harvestcli.core.fruits.run import run_model_fruits
    from harvestcli.core.octree.workspace import run_build_octree
    from harvestcli.core.planning import plan_files

    preds = run_dir / "predictions.json"
    run_model_fruits(synth / "color", predictions_path=preds, out_path=tmp_path / "fruits.json", config=FruitConfig(),
                     source_options=_options(synth))
    alone = json.loads((tmp_path / "fruits.json").read_text())
    assert alone.pop("inputs")["predictions"] == str(preds.resolve())  # what model-fruits --resume checks
    assert alone == json.loads((run_dir / "fruits.json").read_text())
    run_build_octree(source=synth / "color", options=_options(synth), predictions=preds, fruits=tmp_path / "fruits.json",
                     out=tmp_path / "oct", config=_workspace(), per_frame=True)
    for name in ("000000", "000001"):
        for f in ("octree.json", "octree.bt", "cloud.ply"):
            assert (tmp_path / "oct" / "frames" / name / f).read_bytes() == \
                (run_dir / "octree" / "frames" / name / f).read_bytes()
    fruits = json.loads((run_dir / "fruits.json").read_text())
    plan = json.loads((run_dir / "plan.json").read_text())
    assert plan["summary"]["obstacles"] > 0  # the comparison covers the collision checks
    for fr in fruits["frames"]:
        one = tmp_path / "one.json"
        one.write_text(json.dumps({"frames": [fr]}))
        name = Path(fr["key"]).stem
        res = plan_files(fruits=one, robot=synth / "robot.yaml",
                         obstacles=run_dir / "octree" / "frames" / name / "octree.json")
        theirs = {p["fruit_id"]: p for p in res.doc["picks"]}
        mine = {p["fruit_id"]: p for p in plan["picks"] if p["key"] == fr["key"]}
        assert set(mine) == set(theirs)
        drop = ("order", "travel")
        for i in mine:
            assert {k: v for k, v in mine[i].items() if k not in drop} == \
                {k: v for k, v in theirs[i].items() if k not in drop}


def test_poses_match_robot_yaml_keys_by_suffix(run_dir, synth):
    """The folder source's keys (000001.png) find synth's robot.yaml entries (color/000001.png)."""
    import yaml

    robot = yaml.safe_load((synth / "robot.yaml").read_text())
    plan = json.loads((run_dir / "plan.json").read_text())
    for fr in plan["frames"]:
        expect = robot["frames"][f"color/{fr['key']}"]["T_base_ee"]
        assert np.allclose(fr["T_base_ee"], expect, atol=1e-9)
    from harvestcli.core.planning import PoseSource, load_robot

    poses = PoseSource(load_robot(synth / "robot.yaml"))
    assert np.allclose(poses.T_base_ee("000001.png", 0), robot["frames"]["color/000001.png"]["T_base_ee"])
    assert np.allclose(poses.T_base_ee("elsewhere.png", 0), robot["T_base_ee"])  # no entry: the top-level pose


def test_resume_skips_done_frames_and_gives_the_same_files(run_dir, synth, weights, tmp_path, monkeypatch):
    import harvestcli.core.pipeline.stages as pl

    out = tmp_path / "out"
    real = pl._stage_fruits
    calls = []

    def failing(frame, *a, **kw):
        calls.append(frame.key)
        if frame.key == "000001.png":
            raise KeyboardInterrupt  # the run stops after the first frame
        return real(frame, *a, **kw)

    monkeypatch.setattr(pl, "_stage_fruits", failing)
    with pytest.raises(KeyboardInterrupt):
        _run(synth, weights, out)
    part = out / "run.part.jsonl"
    assert part.is_file() and len(part.read_text().splitlines()) == 2  # settings + frame 0
    monkeypatch.setattr(pl, "_stage_fruits", real)
    calls.clear()
    monkeypatch.setattr(pl, "_stage_fruits", lambda frame, *a, **kw: calls.append(frame.key) or real(frame, *a, **kw))
    s = _run(synth, weights, out, resume=True)
    assert calls == ["000001.png"]  # frame 0 was not modelled again
    assert s["counts"]["resumed"] == 1 and s["counts"]["new"] == 1
    assert not part.exists()
    for name in ("predictions.json", "fruits.json", "plan.json", "octree/frames.json"):
        assert (out / name).read_text() == (run_dir / name).read_text(), name
    # a finished run resumes from its summary: nothing is done again
    calls.clear()
    s = _run(synth, weights, out, resume=True)
    assert calls == [] and s["counts"]["resumed"] == 2
    assert (out / "plan.json").read_text() == (run_dir / "plan.json").read_text()


def test_resume_with_other_settings_is_refused(run_dir, synth, weights, tmp_path):
    import shutil

    from harvestcli.core.errors import UsageError

    out = tmp_path / "copy"
    shutil.copytree(run_dir, out)
    with pytest.raises(UsageError, match="fuse"):
        _run(synth, weights, out, resume=True, fuse=True)


def test_fused_octree_equals_build_octree_with_poses(synth, weights, tmp_path):
    from harvestcli.core.octree.workspace import run_build_octree

    out = tmp_path / "fused"
    s = _run(synth, weights, out, fuse=True)
    assert s["octree_mode"] == "fused"
    doc = json.loads((out / "octree" / "octree.json").read_text())
    assert doc["frame_id"] == "base" and len(doc["frames"]) == 2
    run_build_octree(source=synth / "color", options=_options(synth), predictions=out / "predictions.json",
                     fruits=out / "fruits.json", out=tmp_path / "oct", config=_workspace(),
                     poses=str(synth / "robot.yaml"))
    assert json.loads((tmp_path / "oct" / "octree.json").read_text()) == doc
    plan = json.loads((out / "plan.json").read_text())
    assert plan["summary"]["obstacles"] == len(doc["obstacles"])
    page = (out / "report.html").read_text(encoding="utf-8")
    assert "Workspace: the fused octree" in page
    _check_views(out, page, [f["workspace"] for f in s["frames"]] + ["workspace/fused.png"])


def test_source_without_depth_is_an_input_error(synth, weights, tmp_path):
    from harvestcli.core.errors import InputError
    from harvestcli.core.io.sources import SourceOptions
    from harvestcli.core.pipeline.run import run_pipeline
    from harvestcli.core.segment.predictor import Segmenter

    config = _config()
    with pytest.raises(InputError) as err:
        run_pipeline(synth / "color", out_dir=tmp_path / "o", segmenter=Segmenter.load(weights, config=config.predict),
                     robot_path=synth / "robot.yaml", config=config, source_options=SourceOptions())
    assert "color" in str(err.value) and "depth" in str(err.value)
    assert not (tmp_path / "o" / "predictions.json").exists()


def test_overlay_and_report_render_from_plain_records(tmp_path):
    from harvestcli.core.pipeline.report import draw_overlay, render_report, write_overlay_jpeg

    img = np.full((60, 80, 3), 90, np.uint8)
    masks = np.zeros((2, 60, 80), bool)
    masks[0, 10:20, 10:20] = True
    masks[1, 30:45, 40:60] = True
    sem = np.zeros((60, 80), np.uint8)
    sem[:, 70:75] = 2
    out = draw_overlay(img, masks=masks, semantic=sem, fruit_ids=[1, 2], statuses=["ok", "rejected"], width=160)
    assert out.shape == (120, 160, 3) and out.dtype == np.uint8
    assert not np.array_equal(out[20:40, 20:40], np.full((20, 20, 3), 90))  # the first mask is tinted
    write_overlay_jpeg(tmp_path / "overlays" / "a.jpg", out)
    stages = {k: {"total_s": 0.1, "mean_ms": 100.0, "max_ms": 100.0} for k in ("read", "segment")}
    summary = {"source": "x/<frames>", "weights": "w.pt", "octree_mode": "per_frame", "model": {},
               "counts": {"frames": 1, "resumed": 0, "apples": 2, "fruits_ok": 1, "fruits_rejected": 1, "obstacles": 0,
                          "occupied_voxels": 0, "picks_planned": 1, "picks_skipped": 1},
               "timings": {"stages": stages, "per_frame_s": 0.2, "plan_finish_s": 0.01}, "files": {"plan": "plan.json"}}
    plan = {"summary": {"fruits": 2, "planned": 1, "skipped": 1, "by_reason": {"rejected": 1}, "arm": "ur5"}, "picks": []}
    frames = [{"key": "a<b>.png", "overlay": "overlays/a.jpg", "apples": 2, "octree": {}, "planned": 1,
               "timings_s": {"read": 0.1, "segment": 0.1},
               "fruits": [{"id": 1, "score": 0.9, "center_m": [0.0, 0.1, 0.5], "radius_m": 0.04, "distance_m": 0.51,
                           "status": "ok", "reason": "", "plan_status": "planned", "plan_reason": "", "order": 1},
                          {"id": 2, "score": 0.8, "center_m": None, "radius_m": None, "distance_m": None,
                           "status": "rejected", "reason": "too few points", "plan_status": "skipped",
                           "plan_reason": "rejected", "order": None}]}]
    page = render_report(summary=summary, plan=plan, frames=frames, out_dir=tmp_path)
    assert "a&lt;b&gt;.png" in page and "x/&lt;frames&gt;" in page  # escaped
    assert page.count('src="data:image/jpeg;base64,') == 1 and "too few points" in page
    page = render_report(summary=summary, plan=plan, frames=frames, out_dir=tmp_path, max_images=0)
    assert "data:image" not in page and "not embedded" in page
