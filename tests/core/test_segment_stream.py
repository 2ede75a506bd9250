"""core.segment: the split decoding (torch part, numpy part) gives what the one-piece decoding gave; RLEs from the
pasted regions equal RLEs of the whole masks; the pipelined stream gives the same frames, in order, with resume."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from harvestcli.core.records import Frame  # noqa: E402


@pytest.fixture(scope="module")
def weights(tmp_path_factory) -> Path:
    from tests.commands.test_segment import tiny_segmenter

    return tiny_segmenter(tmp_path_factory.mktemp("w") / "tiny.pt")


def _segmenter(weights: Path, **kw):
    from harvestcli.core.detect.predictor import PredictConfig
    from harvestcli.core.segment.predictor import Segmenter

    kw.setdefault("imgsz", 160)
    kw.setdefault("device", "cpu")
    return Segmenter.load(weights, config=PredictConfig(**kw))


def _frames(sizes) -> list[Frame]:
    rng = np.random.default_rng(0)
    return [Frame(key=f"f{i}.png", stamp_ns=0, color=rng.integers(0, 256, (h, w, 3), dtype=np.uint8))
            for i, (h, w) in enumerate(sizes)]


def test_gathered_embeddings_equal_the_flat_order():
    from harvestcli.core.segment.decode import _gather_embeddings

    torch.manual_seed(0)
    a, d = 2, 5
    maps = [torch.randn(2, a * d, h, w).contiguous(memory_format=torch.channels_last) for h, w in ((8, 6), (4, 3), (2, 2))]
    flat = torch.cat([e.view(2, a, d, *e.shape[-2:]).permute(0, 1, 3, 4, 2).reshape(2, -1, d) for e in maps], 1)
    idx = torch.tensor([0, 95, 96, 119, 120, 127, 3, 100])
    for image in (0, 1):
        got = _gather_embeddings(maps, image=image, flat_index=idx, num_anchors=a)
        assert torch.equal(got, flat[image][idx])
    assert _gather_embeddings(maps, image=0, flat_index=idx[:0], num_anchors=a).shape == (0, d)


def test_paste_into_regions_bound_the_masks_and_give_the_same_rles():
    from harvestcli.core.io.formats.coco import rle_from_mask
    from harvestcli.core.nn.modeling.mask_head import empty_masks, paste_masks, paste_masks_into
    from harvestcli.core.segment.rle import rles_from_masks

    rng = np.random.default_rng(1)
    h, w = 60, 80
    probs = rng.random((6, 28, 28)).astype(np.float32)
    boxes = np.array([[10.3, 5.7, 30.2, 40.9], [-8.0, -3.0, 12.5, 9.0], [70.1, 50.2, 95.0, 70.0],
                      [20.0, 20.0, 20.2, 20.4], [5.0, 5.0, 4.0, 9.0], [0.0, 0.0, 80.0, 60.0]])
    out = empty_masks(8, height=h, width=w)
    rows = [0, 2, 3, 4, 5, 7]
    regions = paste_masks_into(out, probs, boxes, rows=rows)
    ref = paste_masks(probs, boxes, height=h, width=w)
    for k, (row, r) in enumerate(zip(rows, regions)):
        assert (out[row] == ref[k]).all()
        if r is None:
            assert not out[row].any()
            continue
        x0, y0, x1, y1 = r
        inside = np.zeros((h, w), bool)
        inside[y0:y1, x0:x1] = True
        assert not (out[row] & ~inside).any()
    assert regions[4] is None  # x1 < x0
    assert not out[1].any() and not out[6].any()
    full = [None] * 8
    for row, r in zip(rows, regions):
        full[row] = r
    assert rles_from_masks(out, regions=full) == rles_from_masks(out) == [rle_from_mask(m) for m in out]


def test_split_decoding_equals_decode_outputs(weights):
    from harvestcli.core.segment.decode import decode_host, decode_outputs

    seg = _segmenter(weights, prefetch=False)
    imgs = [f.color for f in _frames([(120, 160), (120, 160)])]
    batch, params = seg.preprocess(imgs)
    raw = seg.forward(batch)
    sizes = [im.shape[:2] for im in imgs]
    one = decode_outputs(raw, model=seg.model, model_config=seg.model_config, params=params, sizes_hw=sizes,
                         conf_thr=0.5, iou_thr=0.45, max_det=50)
    net = seg.postprocess_network(raw, params=params, sizes_hw=sizes)
    assert sum(len(d.scores) for d in net) > 0
    for a, d, hw in zip(one, net, sizes):
        b = decode_host(d, size_hw=hw)
        for x, y in zip(a, b[:5]):
            np.testing.assert_array_equal(x, y)


@pytest.mark.parametrize("batch", [1, 3])
def test_pipelined_stream_gives_the_same_frames_in_order(weights, batch):
    from harvestcli.core.io.formats.coco import rle_from_mask

    frames = _frames([(120, 160), (120, 160), (160, 160), (120, 160), (90, 120), (120, 160)])
    serial = list(_segmenter(weights, batch=batch, pipeline=False, prefetch=False).stream(iter(frames)))
    seg = _segmenter(weights, batch=batch, pipeline=True)
    piped = list(seg.stream(iter(frames)))
    assert [r.frame.key for r in piped] == [f.key for f in frames] == [r.frame.key for r in serial]
    assert seg.timings.frames == len(frames) and seg.timings.forward > 0 and seg.timings.post > 0
    for a, b in zip(serial, piped):
        for name in ("boxes_xyxy", "scores", "category_ids", "masks", "semantic"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
        assert a.rles == b.rles == [rle_from_mask(m) for m in b.masks]
    assert sum(len(r) for r in piped) > 0


def test_pipelined_stream_passes_resumed_frames_through_and_reraises(weights):
    from harvestcli.core.detect.predictor import FrameDetections
    from harvestcli.core.errors import InputError

    frames = _frames([(96, 128)] * 5)
    stored = FrameDetections(frame=frames[2], boxes_xyxy=np.zeros((0, 4), np.float32),
                             scores=np.zeros(0, np.float32), category_ids=np.zeros(0, np.int64))
    seg = _segmenter(weights, batch=2, pipeline=True)
    out = list(seg.stream(frames, skip=lambda f: stored if f.key == "f2.png" else None))
    assert [r.frame.key for r in out] == [f.key for f in frames]
    assert out[2] is stored and seg.timings.frames == 4

    def failing():
        yield frames[0]
        yield frames[1]
        raise InputError("bag.mcap", "message 3: truncated")

    with pytest.raises(InputError, match="truncated"):
        list(_segmenter(weights, batch=1, pipeline=True).stream(failing()))
    # a consumer that stops early closes the threads without hanging
    it = _segmenter(weights, batch=1, pipeline=True).stream(iter(frames))
    next(it)
    it.close()


def test_writer_uses_the_streamed_rles(weights, tmp_path):
    from harvestcli.core.segment.writer import SegmentationWriter

    seg = _segmenter(weights, batch=2, pipeline=True)
    frames = _frames([(120, 160)] * 2)
    results = list(seg.stream(iter(frames)))
    w1 = SegmentationWriter(tmp_path / "a", settings={})
    w2 = SegmentationWriter(tmp_path / "b", settings={})
    for r in results:
        w1.add(r)
        w2.add(dataclasses.replace(r, rles=None))  # the writer encodes the masks itself
    w1.finish()
    w2.finish()
    a = json.loads((tmp_path / "a" / "predictions.json").read_text())
    b = json.loads((tmp_path / "b" / "predictions.json").read_text())
    assert a == b and len(a["annotations"]) > 0
