"""core.predict: batching and letterbox geometry, parity with the training code's inference, the resumable
predictions file; core.io.foxglove messages; core.render overlays."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from harvestcli.core.errors import InputError, UsageError  # noqa: E402
from harvestcli.core.records import Frame  # noqa: E402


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
        b[1, 4] = 3.0  # objectness of the large anchor
        b[1, 5] = 3.0  # its class logit
    save_checkpoint(path, model_config=cfg, model_state=model.state_dict())
    return path


@pytest.fixture(scope="module")
def weights(tmp_path_factory) -> Path:
    return tiny_checkpoint(tmp_path_factory.mktemp("w") / "tiny.pt")


def _detector(weights: Path, **kw):
    from harvestcli.core.detect.predictor import Detector, PredictConfig

    kw.setdefault("imgsz", 160)
    kw.setdefault("device", "cpu")
    return Detector.load(weights, config=PredictConfig(**kw))


def _image(h: int, w: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def test_square_image_matches_training_inference(weights):
    """Detect and the training code's validation path see the same pixels and give the same boxes."""
    from harvestcli.core.nn.checkpoint import load_model
    from harvestcli.core.nn.inference import predict_image

    img = _image(200, 200, 1)
    det = _detector(weights, prefetch=False)
    (boxes, scores, cats), = det.detect([img])
    model, cfg = load_model(weights)
    ref_b, ref_s, ref_l = predict_image(model, img, config=cfg, imgsz=160, conf_thr=0.5, iou_thr=0.45)
    assert len(boxes) > 0
    np.testing.assert_allclose(boxes, ref_b, atol=1e-3)
    np.testing.assert_allclose(scores, ref_s, atol=1e-5)
    assert set(cats.tolist()) == {1}


def test_rectangular_letterbox_maps_boxes_back(weights):
    det = _detector(weights, prefetch=False)
    assert det.input_shape(480, 640) == (128, 160)  # longer side imgsz, shorter padded to a multiple of 32
    img = _image(300, 400, 2)
    batch, params = det.preprocess([img])
    assert batch.shape == (1, 128, 160, 3) and batch.dtype == np.uint8
    k, px, py = params[0]
    assert k == pytest.approx(0.4) and px == 0 and py == pytest.approx(round((128 - 120) / 2))
    (boxes, scores, _), = det.detect([img])
    assert len(boxes) and (boxes[:, 0::2] <= 400).all() and (boxes[:, 1::2] <= 300).all() and (boxes >= 0).all()
    # the same boxes by hand: raw -> postprocess -> (x - pad) / k
    from harvestcli.core.nn.postprocess import postprocess

    raw = det.forward(batch)
    (b, s, _), = postprocess(raw, anchors=det.model_config.anchors, strides=det.model_config.strides,
                             conf_thr=0.5, iou_thr=0.45)
    manual = ((b.numpy() - [px, py, px, py]) / k).clip(0, [400, 300, 400, 300])
    np.testing.assert_allclose(boxes, manual, atol=1e-3)


def test_stream_batches_by_shape_keeps_order_and_matches_one_by_one(weights):
    sizes = [(120, 160), (120, 160), (160, 160), (120, 160), (90, 120)]
    frames = [Frame(key=f"f{i}.png", stamp_ns=0, color=_image(h, w, i)) for i, (h, w) in enumerate(sizes)]
    batched = list(_detector(weights, batch=3).stream(iter(frames)))
    single = _detector(weights, batch=1, prefetch=False)
    assert [d.frame.key for d in batched] == [f.key for f in frames]
    for d, f in zip(batched, frames):
        (b, s, c), = single.detect([f.color])
        np.testing.assert_allclose(d.boxes_xyxy, b, atol=1e-3)
        np.testing.assert_allclose(d.scores, s, atol=1e-5)
        assert d.boxes_xyxy.dtype == np.float32 and d.category_ids.dtype == np.int64


def test_stream_skip_passes_stored_frames_through(weights):
    from harvestcli.core.detect.predictor import FrameDetections

    frames = [Frame(key=f"f{i}.png", stamp_ns=0, color=_image(96, 128, i)) for i in range(4)]
    stored = FrameDetections(frame=frames[1], boxes_xyxy=np.zeros((0, 4), np.float32),
                             scores=np.zeros(0, np.float32), category_ids=np.zeros(0, np.int64))
    det = _detector(weights, batch=4)
    out = list(det.stream(frames, skip=lambda f: stored if f.key == "f1.png" else None))
    assert [d.frame.key for d in out] == ["f0.png", "f1.png", "f2.png", "f3.png"]
    assert out[1] is stored and det.timings.frames == 3


def test_stream_reraises_source_errors_from_the_prefetch_thread(weights):
    def frames():
        yield Frame(key="a.png", stamp_ns=0, color=_image(64, 64, 0))
        raise InputError("bag.mcap", "message 2: truncated")

    with pytest.raises(InputError, match="truncated"):
        list(_detector(weights).stream(frames()))


def test_half_runs_bf16_on_cpu(weights):
    det = _detector(weights, half=True, prefetch=False)
    (b, s, _), = det.detect([_image(128, 128, 3)])
    assert det.amp_dtype == torch.bfloat16 and b.dtype == np.float32 and np.isfinite(b).all()


def test_config_rejects_bad_values():
    from harvestcli.core.detect.predictor import PredictConfig

    for kw in ({"conf_thr": 1.5}, {"iou_thr": 0}, {"imgsz": 100}, {"batch": 0}, {"device": "tpu"}):
        with pytest.raises(UsageError):
            PredictConfig(**kw)


# -- predictions file ---------------------------------------------------------------------------------------------

def _fd(key: str, n: int, *, topic: str = ""):
    from harvestcli.core.detect.predictor import FrameDetections

    boxes = np.array([[10 * i, 5, 10 * i + 8, 20] for i in range(n)], np.float32).reshape(-1, 4)
    frame = Frame(key=key, stamp_ns=123 if topic else 0, color=np.zeros((40, 60, 3), np.uint8), topic=topic,
                  source="rec.bag" if topic else "")
    return FrameDetections(frame=frame, boxes_xyxy=boxes, scores=np.linspace(0.9, 0.6, n).astype(np.float32),
                           category_ids=np.ones(n, np.int64))


def test_writer_writes_coco_dataset_form(tmp_path):
    from harvestcli.core.detect.writer import PredictionsWriter
    from harvestcli.core.io.formats.coco import load_coco

    w = PredictionsWriter(tmp_path, settings={"conf": 0.5})
    w.add(_fd("a.png", 2))
    w.add(_fd("/cam@123", 1, topic="/cam"))
    assert (tmp_path / "predictions.part.jsonl").is_file()
    counts = w.finish()
    assert counts == {"images": 2, "annotations": 3}
    assert not (tmp_path / "predictions.part.jsonl").exists()
    ds = load_coco(tmp_path / "predictions.json")
    assert [im.file_name for im in ds.images] == ["a.png", "/cam@123"]
    assert dict(ds.images[1].extra) == {"source": "rec.bag", "topic": "/cam", "stamp_ns": 123}
    assert ds.images[0].width == 60 and ds.images[0].height == 40
    a = ds.annotations[1]
    assert a.bbox_xywh == (10.0, 5.0, 8.0, 15.0) and a.category_id == 1 and a.score == pytest.approx(0.6)
    assert [c["id"] for c in ds.categories] == [1, 2]


def test_writer_resumes_from_a_crashed_part_file(tmp_path):
    from harvestcli.core.detect.writer import PredictionsWriter

    w = PredictionsWriter(tmp_path, settings={"conf": 0.5})
    w.add(_fd("a.png", 2))
    w.add(_fd("b.png", 0))
    w.close()
    with open(tmp_path / "predictions.part.jsonl", "a") as fh:
        fh.write('{"image": {"file_na')  # the line in flight when the process died
    w2 = PredictionsWriter(tmp_path, settings={"conf": 0.5}, resume=True)
    assert w2.done == {"a.png", "b.png"} and w2.resumed == 2
    prev = w2.previous(_fd("a.png", 0).frame)
    np.testing.assert_allclose(prev.boxes_xyxy, _fd("a.png", 2).boxes_xyxy)
    assert w2.previous(_fd("c.png", 0).frame) is None
    w2.add(_fd("c.png", 1))
    w2.finish()
    # resuming a finished run reads predictions.json
    w3 = PredictionsWriter(tmp_path, settings={"conf": 0.5}, resume=True)
    assert w3.done == {"a.png", "b.png", "c.png"}
    data = w3.dataset_dict()
    assert [im["id"] for im in data["images"]] == [1, 2, 3] and len(data["annotations"]) == 3
    w3.close()
    with pytest.raises(UsageError, match="conf"):
        PredictionsWriter(tmp_path, settings={"conf": 0.3}, resume=True)


def test_writer_rejects_a_corrupt_part_file(tmp_path):
    from harvestcli.core.detect.writer import PredictionsWriter

    (tmp_path / "predictions.part.jsonl").write_text('garbage\n{"image": {}, "dets": []}\n')
    with pytest.raises(InputError, match="line 1"):
        PredictionsWriter(tmp_path, settings={}, resume=True)


# -- Foxglove messages and overlays -------------------------------------------------------------------------------

def _check_required(schema: dict, value, where: str = "msg") -> None:
    """A small JSON-Schema walk: required keys present, arrays' items and objects' properties recursively."""
    if "properties" in schema:
        assert isinstance(value, dict), where
        for key in schema.get("required", []):
            assert key in value, f"{where}: missing {key}"
        for key, sub in schema["properties"].items():
            if key in value:
                _check_required(sub, value[key], f"{where}.{key}")
    elif schema.get("type") == "array":
        assert isinstance(value, list), where
        for i, item in enumerate(value):
            _check_required(schema["items"], item, f"{where}[{i}]")
    elif schema.get("type") == "number":
        assert isinstance(value, (int, float)) and math.isfinite(value), where
    elif schema.get("type") == "integer":
        assert isinstance(value, int), where
    elif schema.get("type") == "string":
        assert isinstance(value, str), where


def test_image_annotations_follow_the_foxglove_schema():
    from harvestcli.core.io.writers import foxglove as fx

    boxes = np.array([[1, 2, 11, 22], [5, 5, 6, 6]], np.float32)
    msg = fx.detection_annotations(boxes, np.array([0.9, 0.55], np.float32), stamp_ns=1_500_000_001)
    data = json.loads(fx.to_json_bytes(msg))
    _check_required(fx.JSON_SCHEMAS["foxglove.ImageAnnotations"], data)
    p = data["points"][0]
    assert p["type"] == fx.LINE_LOOP and [(q["x"], q["y"]) for q in p["points"]] == [(1, 2), (11, 2), (11, 22), (1, 22)]
    assert p["timestamp"] == {"sec": 1, "nsec": 500_000_001}
    assert [t["text"] for t in data["texts"]] == ["0.90", "0.55"]
    img = json.loads(fx.to_json_bytes(fx.compressed_image(np.zeros((8, 8, 3), np.uint8), stamp_ns=5, frame_id="c")))
    _check_required(fx.JSON_SCHEMAS["foxglove.CompressedImage"], img)
    assert img["format"] == "jpeg"


def test_schema_registry():
    from harvestcli.core.io.writers import foxglove as fx

    assert {"foxglove.ImageAnnotations", "foxglove.CompressedImage", "foxglove.RawImage"} <= set(fx.JSON_SCHEMAS)
    fx.register_schema("test.Thing", {"type": "object", "properties": {}})
    assert fx.json_schema("test.Thing")["type"] == "object"
    del fx.JSON_SCHEMAS["test.Thing"]
    with pytest.raises(UsageError, match="no Foxglove JSON schema"):
        fx.json_schema("test.Thing")


def test_draw_detections_outlines_boxes_on_a_copy():
    from harvestcli.core.render import draw_detections, overlay_name

    img = np.zeros((100, 120, 3), np.uint8)
    out = draw_detections(img, np.array([[20, 30, 60, 80]], np.float32), np.array([0.87], np.float32))
    assert img.max() == 0 and out.shape == img.shape
    assert (out[55, 20] > 0).any() and (out[55, 60] > 0).any() and out[55, 40].max() == 0  # edges drawn, inside not
    assert overlay_name("/camera/color/image_raw@123") == "camera_color_image_raw_123.jpg"
    assert overlay_name("color/000001.png") == "color_000001.jpg"


# -- tiles --------------------------------------------------------------------------------------------------------

def test_tile_windows_cover_the_image_with_overlap():
    from harvestcli.core.detect.tiling import tile_windows

    wins = tile_windows(2000, 3008, tile=640, overlap=0.25)
    assert len(wins) == 24 and all(x1 - x0 == 640 and y1 - y0 == 640 for x0, y0, x1, y1 in wins)
    xs = sorted({x0 for x0, *_ in wins})
    assert xs[0] == 0 and xs[-1] == 3008 - 640 and all(b - a <= 640 * 0.75 for a, b in zip(xs, xs[1:]))
    assert tile_windows(480, 640, tile=640, overlap=0.25) == [(0, 0, 640, 480)]


def test_merge_tiles_drops_cut_boxes_and_duplicates():
    from harvestcli.core.detect.tiling import merge_tiles

    f32 = lambda *rows: np.array(rows, np.float32).reshape(-1, 4)  # noqa: E731
    windows = [(0, 0, 100, 100), (60, 0, 160, 100)]
    dets = [  # tile 0: an apple cut by its right edge (x 90..100) and one whole in the overlap (70..85)
        (f32([90, 10, 100, 30], [70, 50, 85, 65]), np.array([0.9, 0.8], np.float32), np.array([1, 1])),
        # tile 1 (origin x 60): the first apple whole (x 90..110), the overlap apple again
        (f32([30, 10, 50, 30], [10, 50, 25, 65]), np.array([0.7, 0.75], np.float32), np.array([1, 1])),
    ]
    b, s, c = merge_tiles(dets, windows=windows, size_hw=(100, 160), iou_thr=0.45, max_det=10)
    np.testing.assert_allclose(b, [[70, 50, 85, 65], [90, 10, 110, 30]])
    np.testing.assert_allclose(s, [0.8, 0.7])


def test_detect_tiles_large_frames(weights):
    from harvestcli.core.detect.predictor import Detector, PredictConfig

    det = Detector.load(weights, config=PredictConfig(imgsz=160, tile=160, device="cpu"))
    frames = [Frame(key="big.png", stamp_ns=0, color=_image(300, 400, 5)),
              Frame(key="small.png", stamp_ns=0, color=_image(96, 128, 6))]
    out = list(det.stream(frames))
    assert [d.frame.key for d in out] == ["big.png", "small.png"]
    b = out[0].boxes_xyxy
    assert len(b) and (b[:, 2] <= 400).all() and (b[:, 3] <= 300).all() and b.min() >= 0
    assert out[0].scores.tolist() == sorted(out[0].scores.tolist(), reverse=True)
