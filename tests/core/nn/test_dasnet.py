"""DaSNet-v1/v2: shapes, mask decoder and paste-into-box, losses masked by label availability, M2 / backbone
freezing, semantic decoding, mixed-label training data, a tiny model overfitting a few frames."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from harvestcli.core.nn.modeling.model import ModelConfig, build_model  # noqa: E402

ANCHORS = [[[6, 6], [9, 9]], [[12, 12], [16, 16]], [[24, 24], [32, 32]]]


def _cfg(model: str, **kw) -> ModelConfig:
    extra = {"aspp_dilations": [1, 2, 4]} if model == "dasnet-v2" else {"aspp_branch_channels": 64}
    return ModelConfig(model=model, width=kw.pop("width", 0.25), anchors=kw.pop("anchors", ANCHORS), **extra, **kw)


def make_seg_dataset(root: Path, *, n: int = 4, size: int = 64, seed: int = 0, with_masks: bool = True) -> Path:
    """n frames of red discs (apples, with RLE masks) and brown bars (branches) on green, plus semantic PNGs;
    `with_masks=False`: the same kind of images with boxes only (a real-tile-like set)."""
    import cv2

    from harvestcli.core.io.formats.coco import rle_from_mask

    rng = np.random.default_rng(seed)
    (root / "semantic").mkdir(parents=True, exist_ok=True)
    images, anns = [], []
    for i in range(n):
        img = np.clip(rng.normal([60, 120, 50], 10, (size, size, 3)), 0, 255).astype(np.uint8)
        sem = np.zeros((size, size), np.uint8)
        x = int(rng.integers(size // 4, 3 * size // 4))
        cv2.rectangle(img, (x, 0), (x + 4, size - 1), (110, 70, 30), -1)
        sem[:, x:x + 5] = 2
        placed = []
        for _ in range(int(rng.integers(1, 3))):
            r = float(rng.uniform(size * 0.1, size * 0.16))
            for _try in range(20):
                cx, cy = rng.uniform(r + 1, size - r - 1, 2)
                if all(np.hypot(cx - px, cy - py) > r + pr + 2 for px, py, pr in placed):
                    break
            placed.append((cx, cy, r))
            m = np.zeros((size, size), np.uint8)
            cv2.circle(m, (int(round(cx)), int(round(cy))), int(round(r)), 1, -1)
            img[m > 0] = (200, 30, 40)
            sem[m > 0] = 1
            ys, xs = np.nonzero(m)
            ann = {"id": len(anns) + 1, "image_id": i + 1, "category_id": 1,
                   "bbox": [float(xs.min()), float(ys.min()), float(xs.max() - xs.min() + 1), float(ys.max() - ys.min() + 1)],
                   "area": float(m.sum()), "iscrowd": 0}
            if with_masks:
                ann["segmentation"] = rle_from_mask(m)
            anns.append(ann)
        fname = f"img_{i:03d}.png"
        cv2.imwrite(str(root / fname), img[..., ::-1])
        entry = {"id": i + 1, "file_name": fname, "width": size, "height": size}
        if with_masks:
            cv2.imwrite(str(root / "semantic" / f"img_{i:03d}.png"), sem)
            entry["semantic_file"] = f"semantic/img_{i:03d}.png"
        images.append(entry)
    path = root / "annotations.json"
    path.write_text(json.dumps({"images": images, "annotations": anns,
                                "categories": [{"id": 1, "name": "apple"}, {"id": 2, "name": "branch"}]}))
    return path


# -- shapes ---------------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("hw", [(320, 320), (480, 640)])
@pytest.mark.parametrize("model,variant", [("dasnet-v1", "A"), ("dasnet-v1", "B"), ("dasnet-v1", "C"), ("dasnet-v2", "")])
def test_output_shapes(model, variant, hw):
    torch.manual_seed(0)
    net = build_model(_cfg(model, variant=variant)).eval()
    h, w = hw
    with torch.no_grad():
        out = net(torch.rand(1, 3, h, w) * 255)
    assert [tuple(r.shape) for r in out.det] == [(1, 12, h // s, w // s) for s in (8, 16, 32)]
    if model == "dasnet-v2":
        assert [tuple(e.shape) for e in out.mask_embed] == [(1, 2 * 32, h // s, w // s) for s in (8, 16, 32)]
        assert tuple(out.semantic.shape) == (1, 2, h, w)
    else:
        assert out.mask_embed == []
        assert tuple(out.semantic.shape) == (1, 3, h, w)



@pytest.mark.parametrize("model,variant", [("dasnet-v1", "A"), ("dasnet-v1", "C"), ("dasnet-v2", "")])
def test_detect_is_the_detection_levels_of_forward(model, variant):
    """`detect` (box-only callers: `harvest detect` with DaSNet weights, the labeller's mirrored view) runs the
    detection path alone and gives forward's `det` bit for bit."""
    torch.manual_seed(0)
    net = build_model(_cfg(model, variant=variant)).eval()
    x = torch.rand(1, 3, 64, 96) * 255
    with torch.inference_mode():
        full, alone = net(x).det, net.detect(x)
    assert len(full) == len(alone) and all(torch.equal(a, b) for a, b in zip(full, alone))

def test_instances_is_forward_without_the_branch_head():
    """`instances` (the labeller: apples alone) gives forward's detection levels, mask embeddings and mask maps
    bit for bit, and no semantic logits."""
    torch.manual_seed(0)
    net = build_model(_cfg("dasnet-v2")).eval()
    x = torch.rand(1, 3, 64, 96) * 255
    with torch.inference_mode():
        full, inst = net(x), net.instances(x)
    assert inst.semantic is None
    for a, b in ((full.det, inst.det), (full.mask_embed, inst.mask_embed), (full.mask_maps, inst.mask_maps)):
        assert len(a) == len(b) and all(torch.equal(u, v) for u, v in zip(a, b))


def test_variants_share_what_they_say():
    nets = {v: build_model(_cfg("dasnet-v1", variant=v)) for v in "ABC"}
    assert nets["A"].seg_fpn is None and nets["A"].seg_aspp is None
    assert nets["B"].seg_fpn is None and nets["B"].seg_aspp is not None
    assert nets["C"].seg_fpn is not None and nets["C"].seg_aspp is not None
    n = {v: sum(p.numel() for p in m.parameters()) for v, m in nets.items()}
    assert n["A"] < n["B"] < n["C"]
    # the gated FPN's gates are sigmoid-weighted learnable parameters
    g = nets["B"].det_fpn
    assert g.gate_lateral.shape == (3, g.out_channels[0]) and g.gate_lateral.requires_grad


# -- mask decoder and paste -----------------------------------------------------------------------------------------

def test_mask_decoder_shape():
    from harvestcli.core.nn.modeling.mask_head import MaskDecoder

    dec = MaskDecoder(16, size=28)
    assert tuple(dec(torch.randn(5, 16)).shape) == (5, 28, 28)
    assert tuple(dec(torch.randn(0, 16)).shape) == (0, 28, 28)


def test_box_reading_decoder_shape_and_needs_maps():
    from harvestcli.core.nn.modeling.mask_head import MaskDecoder

    dec = MaskDecoder(16, size=28, box_channels=4)
    assert tuple(dec(torch.randn(3, 16), torch.randn(3, 7, 28, 28)).shape) == (3, 28, 28)
    with pytest.raises(ValueError):
        dec(torch.randn(3, 16))


def test_sample_in_boxes_uses_the_box_convention():
    """A map holding each input pixel's centre x (y) is sampled at exactly x0 + (u + 0.5) (x1 - x0) / m, whatever
    the map's stride; and a disc's mask sampled in its box agrees with `box_mask_targets`."""
    import cv2
    import torch.nn.functional as F

    from harvestcli.core.nn.modeling.mask_head import box_mask_targets, sample_in_boxes

    h, w = 64, 96
    ys, xs = torch.meshgrid(torch.arange(h) + 0.5, torch.arange(w) + 0.5, indexing="ij")
    full = torch.stack([xs, ys])[None].repeat(2, 1, 1, 1)  # (2, 2, H, W), two images
    coarse = F.avg_pool2d(full, 8)  # stride 8: still the centre coordinates (linear in x, y)
    boxes = torch.tensor([[10.0, 8.0, 50.0, 40.0], [20.5, 12.0, 60.0, 52.5]])
    s = sample_in_boxes((full, coarse), image_index=torch.tensor([1, 0]), boxes=boxes, size=8, input_hw=(h, w))
    assert s.shape == (2, 4, 8, 8)
    u = (torch.arange(8) + 0.5) / 8
    for i, (x0, y0, x1, y1) in enumerate(boxes.tolist()):
        ex, ey = x0 + u * (x1 - x0), y0 + u * (y1 - y0)
        for c in (0, 2):
            assert torch.allclose(s[i, c], ex[None].expand(8, 8), atol=1e-3)
            assert torch.allclose(s[i, c + 1], ey[:, None].expand(8, 8), atol=1e-3)
    disc = np.zeros((h, w), np.uint8)
    cv2.circle(disc, (40, 30), 18, 1, -1)
    box = np.array([[22.0, 12.0, 59.0, 49.0]])
    t = box_mask_targets(disc[None].astype(bool), box, size=28)[0] > 0.5
    smp = sample_in_boxes((torch.from_numpy(disc).float()[None, None],), image_index=torch.tensor([0]),
                          boxes=torch.from_numpy(box), size=28, input_hw=(h, w))[0, 0].numpy() > 0.5
    assert (t & smp).sum() / (t | smp).sum() > 0.95


def test_box_targets_and_paste_round_trip():
    import cv2

    from harvestcli.core.nn.modeling.mask_head import box_mask_targets, paste_masks

    h, w = 120, 160
    disc = np.zeros((h, w), np.uint8)
    cv2.circle(disc, (70, 50), 21, 1, -1)
    ys, xs = np.nonzero(disc)
    box = np.array([[xs.min(), ys.min(), xs.max() + 1, ys.max() + 1]], np.float64)
    t = box_mask_targets(disc[None].astype(bool), box, size=28)
    assert t.shape == (1, 28, 28) and 0 <= t.min() and t.max() <= 1
    assert t[0, 14, 14] > 0.99 and t[0, 0, 0] < 0.05  # centre in, corner out
    back = paste_masks(t, box, height=h, width=w)[0]
    iou = (back & (disc > 0)).sum() / (back | (disc > 0)).sum()
    assert iou > 0.95


def test_mask_boxes_scale_about_the_centre():
    from harvestcli.core.nn.modeling.mask_head import mask_boxes

    b = torch.tensor([[10.0, 20.0, 30.0, 60.0]])
    assert mask_boxes(b, scale=1.0) is b
    assert torch.allclose(mask_boxes(b, scale=1.5), torch.tensor([[5.0, 10.0, 35.0, 70.0]]))


@pytest.mark.parametrize("bad", [0.9, float("nan"), None])
def test_mask_box_scale_is_checked(bad):
    with pytest.raises(ValueError, match="mask_box_scale"):
        _cfg("dasnet-v2", mask_box_scale=bad)


def test_runs_before_mask_box_scale_keep_ground_truth_boxes(monkeypatch):
    """SegTask.loss: a model at scale 1.0 (made before the field) trains its decoder on the ground-truth boxes,
    one made since on its own boxes, whatever the loss config says."""
    from types import SimpleNamespace

    from harvestcli.core.nn.losses.segmentation import SegLossConfig
    from harvestcli.core.train import segmenter as seg_train

    seen = []
    monkeypatch.setattr(seg_train, "dasnet_loss", lambda *a, config, **k: seen.append(config.mask_on_predicted_boxes))
    task = seg_train.SegTask.__new__(seg_train.SegTask)
    task.detection_on = task.segmentation_on = task.semantics_on = True
    model = SimpleNamespace(mask_decoder=None)
    for scale in (1.0, seg_train.MASK_BOX_SCALE):
        task.loss(None, {}, model=model, model_config=_cfg("dasnet-v2", mask_box_scale=scale), loss_config=SegLossConfig())
    assert seen == [False, True]


def test_resampled_targets_land_on_the_same_pixels():
    """A disc's target in its tight box, resampled into a larger, shifted box and pasted with that box, is the
    disc again; resampling into the same box changes nothing."""
    import cv2

    from harvestcli.core.nn.modeling.mask_head import box_mask_targets, mask_boxes, paste_masks, resample_box_masks

    h, w = 120, 160
    disc = np.zeros((h, w), np.uint8)
    cv2.circle(disc, (70, 50), 21, 1, -1)
    ys, xs = np.nonzero(disc)
    gt = np.array([[xs.min(), ys.min(), xs.max() + 1, ys.max() + 1]], np.float64)
    t = torch.from_numpy(box_mask_targets(disc[None].astype(bool), gt, size=28))
    same = resample_box_masks(t, src_boxes=torch.from_numpy(gt), dst_boxes=torch.from_numpy(gt))
    assert torch.allclose(same, t, atol=1e-5)
    dst = mask_boxes(torch.from_numpy(gt) + torch.tensor([[4.0, -3.0, 4.0, -3.0]]), scale=1.15)
    moved = resample_box_masks(t, src_boxes=torch.from_numpy(gt), dst_boxes=dst)
    back = paste_masks(moved.numpy(), dst.numpy(), height=h, width=w)[0]
    iou = (back & (disc > 0)).sum() / (back | (disc > 0)).sum()
    assert iou > 0.93
    assert moved[0, :2].max() < 0.05  # the top rows of the larger, raised box lie above the disc's box: zero


def test_decode_cells_is_decode_level_at_those_cells():
    from harvestcli.core.nn.postprocess import decode_cells, decode_level, split_level

    torch.manual_seed(0)
    raw = torch.randn(2, 2 * 6, 5, 7)
    anchors = torch.tensor([[10.0, 12.0], [20.0, 18.0]])
    p = split_level(raw, num_anchors=2)
    full = decode_level(p, anchors=anchors, stride=16)
    b, a, gy, gx = torch.tensor([0, 1, 1]), torch.tensor([1, 0, 1]), torch.tensor([0, 4, 2]), torch.tensor([6, 0, 3])
    cells = decode_cells(p[b, a, gy, gx], gx=gx, gy=gy, anchor_wh=anchors[a], stride=16)
    assert torch.allclose(cells, full[b, a, gy, gx])


@pytest.mark.parametrize("predicted", [True, False])
def test_mask_loss_decodes_in_the_networks_own_box(monkeypatch, predicted):
    """The decoder reads the box the network predicts at the positive cell (scaled by its box_scale) and the
    target is resampled into it; a predicted box overlapping the ground truth less than 0.5 is not used."""
    from harvestcli.core.nn.losses import segmentation as seg_losses
    from harvestcli.core.nn.losses.detection import assign_targets
    from harvestcli.core.nn.postprocess import encode_boxes

    cfg = _cfg("dasnet-v2", mask_box_channels=8, mask_box_scale=1.2)
    net = build_model(cfg)
    assert net.mask_decoder.box_scale == 1.2
    with torch.no_grad():
        out = net(torch.rand(1, 3, 64, 64) * 255)
    gt = torch.tensor([[10.0, 10.0, 24.0, 26.0], [30.0, 30.0, 44.0, 46.0]])
    labels = {"targets": torch.cat([torch.zeros(2, 2), gt], 1), "masks": torch.ones(2, 28, 28),
              "mask_valid": torch.ones(2, dtype=torch.bool)}
    small = torch.tensor([37.0 - 2.5, 38.0 - 2.5, 37.0 + 2.5, 38.0 + 2.5])  # inside the second box: IoU 0.11
    wanted = [gt[0] + torch.tensor([2.0, 1.0, 2.0, 1.0]), small]  # the first: IoU 0.7
    grids = [(r.shape[2], r.shape[3]) for r in out.det]
    det = [r.clone() for r in out.det]
    rows = []
    for lvl, asg in enumerate(assign_targets(labels["targets"], anchors=cfg.anchors, strides=cfg.strides,
                                             grid_sizes=grids)):
        for b, a, gy, gx, t in zip(asg.b, asg.a, asg.gy, asg.gx, asg.t):
            enc = encode_boxes(wanted[int(t)][None], anchor_wh=torch.tensor([cfg.anchors[lvl][int(a)]]),
                               stride=cfg.strides[lvl], cell_xy=torch.tensor([[gx, gy]]).float())
            assert torch.isfinite(enc).all()
            det[lvl].view(1, 2, 6, *grids[lvl])[b, a, :4, gy, gx] = enc[0]
            rows.append(int(t))
    seen = {}

    def spy(decoder, z, *, mask_maps, image_index, boxes):
        seen["boxes"] = boxes.clone()
        return torch.zeros(len(z), 28, 28)

    monkeypatch.setattr(seg_losses, "decode_masks", spy)
    out = out._replace(det=det)
    seg_losses.mask_loss(out, labels, decoder=net.mask_decoder, anchors=cfg.anchors, strides=cfg.strides,
                         predicted_boxes=predicted)
    got = dict(zip(rows, seen["boxes"]))
    c, half = (gt[1, :2] + gt[1, 2:]) / 2, (gt[1, 2:] - gt[1, :2]) * 0.6
    assert torch.allclose(got[1], torch.cat([c - half, c + half]), atol=1e-3)  # too far off: the ground truth's
    first = wanted[0] if predicted else gt[0]
    c, half = (first[:2] + first[2:]) / 2, (first[2:] - first[:2]) * 0.6
    assert torch.allclose(got[0], torch.cat([c - half, c + half]), atol=1e-3)


def test_rles_from_masks_equal_pycocotools_per_mask():
    import cv2

    from harvestcli.core.io.formats.coco import mask_from_rle, rle_from_mask
    from harvestcli.core.nn.modeling.mask_head import empty_masks
    from harvestcli.core.segment.rle import rles_from_masks

    h, w = 48, 64
    rng = np.random.default_rng(0)
    masks = empty_masks(9, height=h, width=w)
    for i in range(4):
        disc = np.zeros((h, w), np.uint8)
        cv2.circle(disc, (int(rng.integers(0, w)), int(rng.integers(0, h))), int(rng.integers(2, 20)), 1, -1)
        masks[i] = disc > 0
    masks[4] = True
    masks[5, :, 0] = True
    masks[6, :, -1] = True
    masks[7, 0, :] = True
    masks[7, -1, -1] = True  # masks[8] stays empty
    for m in (masks, np.ascontiguousarray(masks)):
        got = rles_from_masks(m)
        assert got == [rle_from_mask(x) for x in m]
        assert all((mask_from_rle(r) == x).all() for r, x in zip(got, m))
    assert masks[0].flags.f_contiguous  # pasted masks are column-major: what RLE reads


def test_paste_stays_in_box_and_image():
    from harvestcli.core.nn.modeling.mask_head import paste_masks

    ones = np.ones((2, 28, 28), np.float32)
    boxes = np.array([[10.0, 20.0, 30.0, 25.0], [-5.0, 90.0, 20.0, 130.0]])
    out = paste_masks(ones, boxes, height=100, width=50)
    assert out.shape == (2, 100, 50)
    ys, xs = np.nonzero(out[0])
    assert (xs.min(), xs.max(), ys.min(), ys.max()) == (10, 29, 20, 24)  # pixel centres inside [x0, x1] x [y0, y1]
    ys, xs = np.nonzero(out[1])
    assert xs.min() == 0 and ys.max() == 99 and ys.min() == 90  # clipped to the image
    empty = paste_masks(np.zeros((1, 28, 28), np.float32), boxes[:1], height=100, width=50)
    assert not empty.any()


# -- data -----------------------------------------------------------------------------------------------------------

def test_training_examples_carry_label_flags(tmp_path):
    from harvestcli.core.io.formats import load_dataset
    from harvestcli.core.nn.data.segmentation import SegTrainDataset, seg_collate, seg_samples_from_dataset

    synth = seg_samples_from_dataset(load_dataset(make_seg_dataset(tmp_path / "s", n=2)), category_ids=[1])
    tiles = seg_samples_from_dataset(load_dataset(make_seg_dataset(tmp_path / "t", n=2, seed=5, with_masks=False)),
                                     category_ids=[1])
    assert synth[0].has_masks and synth[0].semantic_path is not None
    assert not tiles[0].has_masks and tiles[0].semantic_path is None
    ds = SegTrainDataset(synth + tiles, imgsz=64, seed=0, augment_images=False)
    ex = ds[0]
    assert ex["has_semantic"] and ex["mask_valid"].all() and ex["masks"].shape[1:] == (28, 28)
    assert set(np.unique(ex["semantic"])) <= {0, 1, 2}
    # un-augmented, the mask targets are the discs: their centres on, corners off
    assert (ex["masks"][:, 14, 14] > 0.9).all() and (ex["masks"][:, 0, 0] < 0.1).all()
    ex_t = ds[2]
    assert not ex_t["has_semantic"] and not ex_t["mask_valid"].any() and (ex_t["semantic"] == 255).all()
    images, labels = seg_collate([ds[i] for i in range(4)])
    assert images.shape == (4, 3, 64, 64)
    n_syn = len(ex["targets"]) + len(ds[1]["targets"])
    assert labels["mask_valid"].tolist() == [True] * n_syn + [False] * (len(labels["targets"]) - n_syn)
    assert labels["has_semantic"].tolist() == [True, True, False, False]
    # augmented: masks and boxes move together (every target's mask is non-empty at its box)
    aug = SegTrainDataset(synth, imgsz=64, seed=3)
    for epoch in range(3):
        aug.set_epoch(epoch)
        e = aug[0]
        if len(e["targets"]):
            assert (e["masks"][e["mask_valid"]].reshape(len(e["targets"]), -1).max(1) > 0.5).all()


# -- losses ---------------------------------------------------------------------------------------------------------

def _labels(bsz: int, *, masks: bool, semantic: bool, size: int = 64) -> dict:
    targets = torch.tensor([[0, 0, 10, 10, 30, 30], [bsz - 1, 0, 30, 20, 50, 44]], dtype=torch.float32)
    return {"targets": targets, "masks": torch.rand(2, 28, 28), "mask_valid": torch.tensor([masks, masks]),
            "semantic": torch.randint(0, 3, (bsz, size, size)), "has_semantic": torch.tensor([semantic] * bsz)}


@pytest.mark.parametrize("model", ["dasnet-v1", "dasnet-v2"])
def test_losses_only_where_labels_exist(model):
    from harvestcli.core.nn.losses.segmentation import SegLossConfig, dasnet_loss

    torch.manual_seed(0)
    cfg = _cfg(model)
    net = build_model(cfg)
    x = torch.rand(2, 3, 64, 64) * 255
    dec = getattr(net, "mask_decoder", None)
    sem_head = net.branch_head if model == "dasnet-v2" else net.semantic_head

    def run(**kw):
        net.zero_grad()
        loss, parts = dasnet_loss(net(x), _labels(2, **kw), decoder=dec, anchors=cfg.anchors, strides=cfg.strides,
                                  config=SegLossConfig(branch_only=model == "dasnet-v2"))
        loss.backward()
        grads = [p.grad for p in sem_head.cls.parameters()]
        return parts, any(g is not None and g.abs().sum() > 0 for g in grads)

    parts, sem_grad = run(masks=False, semantic=False)
    assert parts["box"] > 0 and parts["obj"] > 0
    assert parts["mask"] == 0 and parts["n_mask"] == 0 and parts["sem"] == 0 and not sem_grad
    parts, sem_grad = run(masks=True, semantic=True)
    assert parts["sem"] > 0 and sem_grad
    if model == "dasnet-v2":
        assert parts["mask"] > 0 and parts["n_mask"] == 2
    else:
        assert parts["n_mask"] == 0  # v1 has no mask decoder: its masks come from the semantic map


def test_v2_detection_loss_is_the_focal_form():
    from harvestcli.core.train.config import TrainConfig
    from harvestcli.core.train.segmenter import SegTask

    c = SegTask(TrainConfig(data=["x.json"], out="o", model="dasnet-v2")).loss_config()
    assert (c.det.alpha, c.det.beta, c.det.gamma, c.det.neg_form) == (8.0, 0.5, 2.0, "focal") and c.branch_only
    c1 = SegTask(TrainConfig(data=["x.json"], out="o", model="dasnet-v1")).loss_config()
    assert c1.det.neg_form == "square" and not c1.branch_only


def test_branch_only_targets():
    from harvestcli.core.nn.losses.segmentation import semantic_targets

    s = torch.tensor([[0, 1, 2, 255]])
    assert semantic_targets(s, branch_only=True).tolist() == [[0, 0, 1, 255]]
    assert semantic_targets(s, branch_only=False).tolist() == [[0, 1, 2, 255]]


# -- freezing -------------------------------------------------------------------------------------------------------

def _trainable(modules) -> bool:
    return all(p.requires_grad for m in modules for p in m.parameters())


def _frozen(modules) -> bool:
    return not any(p.requires_grad for m in modules for p in m.parameters())


def test_m2_schedule_freezes_in_two_phases():
    from harvestcli.core.train.config import TrainConfig
    from harvestcli.core.train.segmenter import SegTask

    net = build_model(_cfg("dasnet-v1", variant="B"))
    task = SegTask(TrainConfig(data=["x.json"], out="o", model="dasnet-v1", schedule="M2", epochs=3, freeze_epochs=2))
    task.begin_epoch(net, 0)
    assert task.detection_on and not task.segmentation_on
    assert _trainable([net.backbone, *net.detection_modules()]) and _frozen(net.segmentation_modules())
    task.begin_epoch(net, 2)
    assert task.segmentation_on and not task.detection_on
    assert _frozen([net.backbone, *net.detection_modules()]) and _trainable(net.segmentation_modules())
    assert not net.backbone.training and net.semantic_head.training  # frozen batch norms keep their statistics
    # M1: everything trains, both tasks
    m1 = SegTask(TrainConfig(data=["x.json"], out="o", model="dasnet-v1", schedule="M1", epochs=3))
    m1.begin_epoch(net, 2)
    assert m1.detection_on and m1.segmentation_on and _trainable([net])


def test_v2_backbone_frozen_for_the_first_epochs():
    from harvestcli.core.train.config import TrainConfig
    from harvestcli.core.train.segmenter import SegTask

    net = build_model(_cfg("dasnet-v2"))
    cfg = TrainConfig(data=["x.json"], out="o", model="dasnet-v2", epochs=6, pretrained="bb.pt")
    task = SegTask(cfg)
    assert task.freeze_epochs == 4 and cfg.freeze_epochs == 4  # 2/3 of the epochs with a pretrained backbone
    from dataclasses import asdict

    resumed = TrainConfig.from_dict({**asdict(cfg), "epochs": 9})  # resume with more epochs: same schedule
    assert SegTask(resumed).freeze_epochs == 4
    task.begin_epoch(net, 3)
    assert _frozen([net.backbone]) and _trainable([net.head, net.mask_decoder, net.branch_head])
    assert task.detection_on and task.segmentation_on
    task.begin_epoch(net, 4)
    assert _trainable([net])
    assert SegTask(TrainConfig(data=["x.json"], out="o", model="dasnet-v2", epochs=6)).freeze_epochs == 0


def test_bad_dasnet_options():
    from harvestcli.core.errors import UsageError
    from harvestcli.core.train.config import TrainConfig

    with pytest.raises(UsageError, match="variant"):
        TrainConfig(data=["x"], out="o", model="dasnet-v1", variant="D")
    with pytest.raises(UsageError, match="M2"):
        TrainConfig(data=["x"], out="o", model="dasnet-v2", schedule="M2")
    with pytest.raises(UsageError, match="freeze-epochs"):
        TrainConfig(data=["x"], out="o", model="dasnet-v2", epochs=2, freeze_epochs=3)


# -- semantic decoding ----------------------------------------------------------------------------------------------

def test_semantic_decode_undoes_the_letterbox():
    from harvestcli.core.segment.decode import semantic_from_logits, v1_instance_masks

    # a 40x80 image letterboxed into 64x64 at scale 0.8: rows 16..48 hold it
    logits = torch.zeros(3, 64, 64)
    logits[0] = 1.0
    logits[2, 16:48, 32:] = 5.0  # branch: the image's right half
    sem = semantic_from_logits(logits, params=(0.8, 0.0, 16.0), size_hw=(40, 80))
    assert sem.shape == (40, 80) and sem.dtype == np.uint8
    assert (sem[:, :38] == 0).all() and (sem[:, 42:] == 2).all()
    apple = np.zeros((20, 20), np.uint8)
    apple[2:8, 2:8] = 1
    apple[10:16, 10:16] = 1
    m = v1_instance_masks(apple, np.array([[0, 0, 9, 9], [0, 0, 20, 20]], float))
    assert m[0].sum() == 36 and m[1].sum() == 36 and not (m[0] & m[1]).any()  # first claim wins


def test_v2_semantic_composes_branches_and_apple_masks():
    from harvestcli.core.nn.modeling.dasnet import DaSNetOutput
    from harvestcli.core.segment.decode import decode_outputs

    torch.manual_seed(0)
    cfg = _cfg("dasnet-v2")
    net = build_model(cfg).eval()
    with torch.no_grad():
        out = net(torch.rand(1, 3, 64, 64) * 255)
    # one confident box at the stride-32 level, cell (1, 1), anchor 1; branch head says branch on the left
    det = [torch.full_like(r, -10.0) for r in out.det]
    det[2].view(1, 2, 6, 2, 2)[0, 1, :4, 1, 1] = 0.0
    det[2].view(1, 2, 6, 2, 2)[0, 1, 4:, 1, 1] = 10.0
    sem = torch.zeros(1, 2, 64, 64)
    sem[0, 1, :, :8] = 5.0
    raw = DaSNetOutput(det=det, mask_embed=out.mask_embed, semantic=sem)
    with torch.no_grad():
        net.mask_decoder.out.bias.fill_(20.0)  # the decoder says "all mask"
    (b, s, lab, masks, semantic), = decode_outputs(raw, model=net, model_config=cfg, params=np.array([[1.0, 0, 0]]),
                                                   sizes_hw=[(64, 64)], conf_thr=0.5, iou_thr=0.45, max_det=10)
    assert len(s) == 1 and masks.shape == (1, 64, 64) and masks[0].sum() > 0
    assert (semantic[masks[0]] == 1).all()
    assert (semantic[:, :8][~masks[0][:, :8]] == 2).all()
    assert set(np.unique(semantic)) <= {0, 1, 2}


def test_v2_mask_covers_the_scaled_box():
    """With mask_box_scale > 1 the mask is decoded in, and pasted into, the detected box scaled about its centre:
    an all-mask decoder fills that larger box; the reported box stays the detected one."""
    from harvestcli.core.nn.modeling.dasnet import DaSNetOutput
    from harvestcli.core.segment.decode import decode_outputs

    torch.manual_seed(0)
    cfg = _cfg("dasnet-v2", mask_box_channels=8, mask_box_scale=1.5)
    net = build_model(cfg).eval()
    with torch.no_grad():
        out = net(torch.rand(1, 3, 64, 64) * 255)
        net.mask_decoder.out.bias.fill_(20.0)
    det = [torch.full_like(r, -10.0) for r in out.det]
    det[2].view(1, 2, 6, 2, 2)[0, 1, :4, 1, 1] = 0.0  # box centre (48, 48), 32 x 32 px (anchor 1 at stride 32)
    det[2].view(1, 2, 6, 2, 2)[0, 1, 4:, 1, 1] = 10.0
    raw = DaSNetOutput(det=det, mask_embed=out.mask_embed, semantic=torch.zeros(1, 2, 64, 64), mask_maps=out.mask_maps)
    (b, s, lab, masks, semantic), = decode_outputs(raw, model=net, model_config=cfg, params=np.array([[1.0, 0, 0]]),
                                                   sizes_hw=[(64, 64)], conf_thr=0.5, iou_thr=0.45, max_det=10)
    assert np.allclose(b[0], [32, 32, 64, 64])
    ys, xs = np.nonzero(masks[0])
    assert (xs.min(), ys.min(), xs.max(), ys.max()) == (24, 24, 63, 63)  # 48 -/+ 24, clipped to the image


# -- learning -------------------------------------------------------------------------------------------------------

# The floors are set against the worst kernel choice, measured after these 100 steps on an AVX2 EPYC under the default
# kernels, ATEN_CPU_CAPABILITY=default and oneDNN at SSE4.1 (and as the issue that set them reports for an AVX-512
# machine): untrained F1 0, mask IoU 0, branch IoU 0.07; trained F1 1.0 (0.89 on one machine: with 3 frames one missed
# apple costs 0.11), mask IoU 0.796-0.851 for the embedding-only decoder, which 64-px frames cap near there, and
# 0.955-0.970 for the box-reading one, branch IoU 0.56-0.64. Each floor sits a wide step under the worst of these and
# far above the untrained model.
@pytest.mark.parametrize("box_channels,box_scale,min_iou_mask", [(0, 1.0, 0.7), (8, 1.0, 0.88), (8, 1.15, 0.88)])
def test_tiny_v2_overfits_masks(tmp_path, box_channels, box_scale, min_iou_mask):
    """Targets, decoder and paste agree: a tiny DaSNet-v2 learns a few frames (embedding-only decoder, the
    box-reading one, and that one decoding in the scaled box)."""
    from harvestcli.core.io.formats import load_dataset
    from harvestcli.core.nn.data.segmentation import SegTrainDataset, seg_collate, seg_samples_from_dataset
    from harvestcli.core.nn.losses.detection import LossConfig
    from harvestcli.core.nn.losses.segmentation import SegLossConfig, dasnet_loss
    from harvestcli.core.train.segmenter import validate_segmentation

    ds = load_dataset(make_seg_dataset(tmp_path / "d", n=3, size=64, seed=1))
    samples = seg_samples_from_dataset(ds, category_ids=[1])
    images, labels = seg_collate([SegTrainDataset(samples, imgsz=64, seed=0, augment_images=False)[i] for i in range(3)])
    cfg = _cfg("dasnet-v2", width=0.5, mask_box_channels=box_channels, mask_box_scale=box_scale)
    torch.manual_seed(0)
    net = build_model(cfg)
    assert (net.mask_proj is not None) == bool(box_channels)
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    lc = SegLossConfig(det=LossConfig(alpha=8.0, neg_form="focal"), branch_only=True)
    x = images.float()
    for _ in range(100):
        loss, parts = dasnet_loss(net(x), labels, decoder=net.mask_decoder, anchors=cfg.anchors, strides=cfg.strides,
                                  config=lc)
        opt.zero_grad()
        loss.backward()
        opt.step()
    m = validate_segmentation(net, gt=ds, model_config=cfg, imgsz=64, batch=3)
    assert m["f1"] >= 0.75 and m["iou_mask"] >= min_iou_mask, m
    assert m["iou_branch"] > 0.4, m


def test_train_loop_on_mixed_labels(tmp_path):
    """`train` with --model dasnet-v2 on synthetic-like frames + box-only tiles: runs, writes the DaSNet columns."""
    from harvestcli.core.nn.checkpoint import load_model
    from harvestcli.core.train.config import TrainConfig
    from harvestcli.core.train.detector import train

    synth = make_seg_dataset(tmp_path / "s", n=3)
    tiles = make_seg_dataset(tmp_path / "t", n=2, seed=4, with_masks=False)
    out = tmp_path / "run"
    s = train(TrainConfig(data=[str(synth), str(tiles)], val=[str(synth)], out=str(out), model="dasnet-v2", epochs=1,
                          batch=2, imgsz=64, width=0.25, warmup_iters=1, threads=1, seed=0))
    assert s["epochs"] == 1
    header = (out / "metrics.csv").read_text().splitlines()[0].split(",")
    assert {"loss_mask", "loss_sem", "iou_mask", "iou_branch"} <= set(header)
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["iou_branch"] is not None
    model, cfg = load_model(out / "weights" / "best.pt")
    assert cfg.model == "dasnet-v2" and hasattr(model, "mask_decoder")


def test_m2_best_epoch_comes_from_the_segmentation_phase(tmp_path):
    """M2 freezes detection after freeze_epochs, so box F1 cannot improve then; best.pt must still be an epoch
    whose segmentation heads have trained, not the last detection-only epoch."""
    from harvestcli.core.train.config import TrainConfig
    from harvestcli.core.train.detector import train
    from harvestcli.core.train.segmenter import SegTask

    task = SegTask(TrainConfig(data=["x.json"], out="o", model="dasnet-v1", schedule="M2", epochs=3, freeze_epochs=2))
    assert [task.best_eligible(e) for e in (1, 2, 3)] == [False, False, True]
    synth = make_seg_dataset(tmp_path / "s", n=2)
    out = tmp_path / "run"
    s = train(TrainConfig(data=[str(synth)], val=[str(synth)], out=str(out), model="dasnet-v1", variant="A",
                          schedule="M2", epochs=3, freeze_epochs=2, batch=2, imgsz=64, width=0.25, warmup_iters=1,
                          threads=1, seed=0))
    assert s["best_epoch"] == 3
    assert json.loads((out / "metrics.json").read_text())["best_epoch"] == 3


def test_best_epoch_rule_for_m2_and_plain_runs():
    from harvestcli.core.train.config import TrainConfig
    from harvestcli.core.train.detector import _improves
    from harvestcli.core.train.segmenter import SegTask

    m2 = SegTask(TrainConfig(data=["x.json"], out="o", model="dasnet-v1", schedule="M2", epochs=4, freeze_epochs=2))
    rows = [{"epoch": 1, "f1": 0.5, "miou": 0.1}, {"epoch": 2, "f1": 0.6, "miou": 0.1},
            {"epoch": 3, "f1": 0.6, "miou": 0.4}, {"epoch": 4, "f1": 0.6, "miou": 0.5}]
    assert _improves(rows[1], rows[0], task=m2)  # detection phase: by F1
    assert _improves(rows[2], rows[1], task=m2)  # first segmentation epoch replaces a detection-phase best
    assert _improves(rows[3], rows[2], task=m2)  # equal F1 (detection frozen): the better segmentation wins
    assert not _improves(rows[2], rows[3], task=m2)
    # every epoch ineligible (--freeze-epochs = --epochs): still the best F1
    only_det = SegTask(TrainConfig(data=["x.json"], out="o", model="dasnet-v1", schedule="M2", epochs=2,
                                   freeze_epochs=2))
    assert _improves(rows[1], rows[0], task=only_det)
    # a plain run: strictly higher F1 only
    assert _improves(rows[1], rows[0], task=None) and not _improves(rows[2], rows[1], task=None)
    assert _improves(rows[0], None, task=None)


# -- mask-only fine-tuning and the Lovasz hinge -------------------------------------------------------------------

def test_lovasz_hinge_is_the_jaccard_loss_on_binary_errors():
    """With hinge errors of 0 or 1 (logit = the sign on right pixels, 0 on wrong ones) the Lovasz extension is the
    Jaccard loss of the set it describes: 1 - IoU of (the ground truth, right pixels kept, wrong ones flipped)."""
    from harvestcli.core.nn.losses.segmentation import lovasz_hinge

    rng = np.random.default_rng(3)
    labels = (rng.random((5, 40)) < 0.4).astype(np.float32)
    wrong = rng.random((5, 40)) < 0.25
    logits = np.where(wrong, 0.0, 2.0 * labels - 1.0).astype(np.float32)
    got = lovasz_hinge(torch.from_numpy(logits), torch.from_numpy(labels)).numpy()
    pred = np.where(wrong, 1 - labels, labels).astype(bool)
    gt = labels.astype(bool)
    iou = (pred & gt).sum(1) / (pred | gt).sum(1)
    np.testing.assert_allclose(got, 1.0 - iou, atol=1e-6)
    margin = torch.from_numpy(3.0 * (2.0 * labels - 1.0))
    assert torch.all(lovasz_hinge(margin, torch.from_numpy(labels)) == 0)  # right with a margin: nothing to learn


def test_lovasz_hinge_integrates_the_jaccard_loss_over_error_levels():
    """Real-valued errors m >= 0: the Lovasz extension is the integral over t of the Jaccard loss of the pixels
    whose error exceeds t (counted on a fine grid here, an independent route); bf16 logits give the same, and a
    row without foreground scores its largest error."""
    from harvestcli.core.nn.losses.segmentation import lovasz_hinge

    rng = np.random.default_rng(5)
    labels = (rng.random((4, 30)) < 0.5).astype(np.float32)
    logits = rng.normal(0.0, 1.5, (4, 30)).astype(np.float32)
    got = lovasz_hinge(torch.from_numpy(logits), torch.from_numpy(labels)).numpy()
    errors = np.maximum(1.0 - logits * (2.0 * labels - 1.0), 0.0)
    dt = 1e-3
    ts = np.arange(0.0, errors.max() + dt, dt) + dt / 2
    gt = labels.astype(bool)
    want = np.zeros(len(labels))
    for t in ts:
        wrong = errors > t
        pred = np.where(wrong, ~gt, gt)
        want += dt * (1.0 - (pred & gt).sum(1) / np.maximum((pred | gt).sum(1), 1))
    np.testing.assert_allclose(got, want, atol=5e-3)
    bf16 = lovasz_hinge(torch.from_numpy(logits).bfloat16(), torch.from_numpy(labels)).numpy()
    np.testing.assert_allclose(bf16, got, atol=2e-2)
    empty = lovasz_hinge(torch.tensor([[0.5, -2.0, 1.0]]), torch.zeros(1, 3))
    assert float(empty) == pytest.approx(2.0)  # 1 + the largest logit


def test_mask_lovasz_adds_to_the_mask_term_only():
    from harvestcli.core.nn.losses.detection import LossConfig
    from harvestcli.core.nn.losses.segmentation import SegLossConfig, dasnet_loss

    cfg = _cfg("dasnet-v2", mask_box_channels=4)
    torch.manual_seed(0)
    net = build_model(cfg)
    out = net(torch.rand(2, 3, 64, 64) * 255)
    labels = _labels(2, masks=True, semantic=True)
    kw = {"decoder": net.mask_decoder, "anchors": cfg.anchors, "strides": cfg.strides}
    det = LossConfig(alpha=8.0, neg_form="focal")
    _, plain = dasnet_loss(out, labels, config=SegLossConfig(det=det, branch_only=True), **kw)
    _, lov = dasnet_loss(out, labels, config=SegLossConfig(det=det, branch_only=True, mask_lovasz=1.0), **kw)
    assert lov["mask"] > plain["mask"] and lov["n_mask"] == plain["n_mask"] > 0
    assert (lov["box"], lov["obj"], lov["sem"]) == (plain["box"], plain["obj"], plain["sem"])
    _, no_sem = dasnet_loss(out, labels, config=SegLossConfig(det=det, branch_only=True), semantics=False, **kw)
    assert no_sem["sem"] == 0.0 and no_sem["mask"] == plain["mask"]


def test_mask_only_options_are_checked():
    from harvestcli.core.errors import UsageError
    from harvestcli.core.train.config import TrainConfig

    with pytest.raises(UsageError, match="--init"):
        TrainConfig(data=["x"], out="o", model="dasnet-v2", mask_only=True)
    with pytest.raises(UsageError, match="dasnet-v2"):
        TrainConfig(data=["x"], out="o", model="dasnet-v1", mask_only=True, init="w.pt")
    with pytest.raises(UsageError, match="dasnet-v2"):
        TrainConfig(data=["x"], out="o", model="lednet", mask_lovasz=1.0)


def test_mask_only_training_leaves_boxes_scores_and_branches_bit_identical(tmp_path):
    """--mask-only from a trained run: only the mask path's tensors change, every other tensor (batch-norm
    statistics included) is --init's, so the predictions' boxes and scores are too; best epoch by mask IoU."""
    from harvestcli.core.nn.checkpoint import load_model
    from harvestcli.core.train.config import TrainConfig
    from harvestcli.core.train.detector import _improves, train
    from harvestcli.core.train.segmenter import SegTask

    synth = make_seg_dataset(tmp_path / "s", n=3)
    tiles = make_seg_dataset(tmp_path / "t", n=2, seed=4, with_masks=False)  # box-only frames: left out
    common = dict(val=[str(synth)], model="dasnet-v2", batch=2, imgsz=64, width=0.25, warmup_iters=1, threads=1,
                  seed=0)
    train(TrainConfig(data=[str(synth)], out=str(tmp_path / "base"), epochs=1, **common))
    init = tmp_path / "base" / "weights" / "last.pt"
    s = train(TrainConfig(data=[str(synth), str(tiles)], out=str(tmp_path / "masks"), epochs=2, init=str(init),
                          mask_only=True, mask_lovasz=1.0, lr=1e-2, amp="bf16", **common))
    assert s["train_images"] == 3
    before, _ = load_model(init)
    after, _ = load_model(tmp_path / "masks" / "weights" / "last.pt")
    a, b = before.state_dict(), after.state_dict()
    mask_path = ("mask_embed.", "mask_decoder.", "mask_proj.")
    changed = {k for k in a if not torch.equal(a[k], b[k])}
    assert changed and all(k.startswith(mask_path) for k in changed), sorted(changed)[:5]
    assert any(k.startswith("mask_decoder.") for k in changed)
    task = SegTask(TrainConfig(data=["x"], out="o", model="dasnet-v2", init="w.pt", mask_only=True))
    net = build_model(_cfg("dasnet-v2", mask_box_channels=4))
    task.begin_epoch(net, 0)
    assert not task.detection_on and task.segmentation_on and not task.semantics_on
    assert _trainable([net.mask_embed, net.mask_decoder, net.mask_proj])
    frozen = [net.backbone, net.neck, net.aspp, net.head, net.branch_head]
    assert _frozen(frozen) and not any(m.training for m in frozen) and net.mask_decoder.training
    # best epoch by mask IoU, whatever box F1 does (equal on CPU; a GPU's kernels may move it in the last digit)
    rows = [{"epoch": 1, "f1": 0.7, "iou_mask": 0.80, "miou": 0.9}, {"epoch": 2, "f1": 0.69, "iou_mask": 0.82, "miou": 0.8}]
    assert _improves(rows[1], rows[0], task=task) and not _improves(rows[0], rows[1], task=task)


def test_mask_only_needs_a_dasnet_v2_of_the_same_design(tmp_path):
    from harvestcli.core.errors import InputError
    from harvestcli.core.train.config import TrainConfig
    from harvestcli.core.train.detector import train

    synth = make_seg_dataset(tmp_path / "s", n=2)
    tiles = make_seg_dataset(tmp_path / "t", n=2, seed=4, with_masks=False)
    common = dict(val=[str(synth)], batch=2, imgsz=64, width=0.25, warmup_iters=1, threads=1, seed=0, epochs=1)
    train(TrainConfig(data=[str(synth)], out=str(tmp_path / "det"), model="lednet", **common))
    det = tmp_path / "det" / "weights" / "last.pt"
    with pytest.raises(InputError, match="lednet"):
        train(TrainConfig(data=[str(synth)], out=str(tmp_path / "m"), model="dasnet-v2", init=str(det),
                          mask_only=True, **common))
    with pytest.raises(InputError, match="no training image has instance masks"):
        train(TrainConfig(data=[str(tiles)], out=str(tmp_path / "m2"), model="dasnet-v2", init=str(det),
                          mask_only=True, **common))
    # a run saved with a resolved --freeze-epochs resumes (--mask-only ignores it); the CLI refuses it given
    TrainConfig(data=["x"], out="o", model="dasnet-v2", init="w.pt", mask_only=True, epochs=3, freeze_epochs=2)


def test_min_visible_decides_which_cut_box_only_objects_stay_targets(tmp_path):
    """Box-only labels (real tiles) of fruit cut by the augmentation's crop: kept while min_visible of the box
    remains; lower min_visible keeps the slivers the tiles' own labels box at their edges (TrainConfig wiring)."""
    import cv2

    from harvestcli.core.errors import UsageError
    from harvestcli.core.nn.data.segmentation import SegAugmentConfig, SegSample, make_training_example
    from harvestcli.core.train.config import TrainConfig
    from harvestcli.core.train.segmenter import SegTask

    cv2.imwrite(str(tmp_path / "t.png"), np.full((128, 128, 3), 90, np.uint8))
    xs = np.arange(4) * 32.0 + 1
    boxes = np.array([[x, y, x + 30, y + 30] for y in xs for x in xs], np.float32)
    sample = SegSample(path=tmp_path / "t.png", boxes=boxes, classes=np.zeros(len(boxes), np.int64),
                       rles=(None,) * len(boxes), width=128, height=128)

    def targets(min_visible: float, seed: int) -> np.ndarray:
        aug = SegAugmentConfig(scale_min=1.0, scale_max=1.0, rotate_p=0.0, flip_p=0.0, value=(1, 1),
                               saturation=(1, 1), min_visible=min_visible)
        return make_training_example(sample, imgsz=64, mask_size=28, rng=np.random.default_rng(seed), aug=aug)["targets"]

    kept = {m: [len(targets(m, s)) for s in range(12)] for m in (0.1, 0.4)}
    assert all(a >= b for a, b in zip(kept[0.1], kept[0.4])) and sum(kept[0.1]) > sum(kept[0.4])
    for s in range(12):  # what 0.4 keeps has at least 0.4 of its 30 x 30 box; 0.1 keeps boxes down to 0.1
        for m in (0.1, 0.4):
            t = targets(m, s)
            assert ((t[:, 3] - t[:, 1]) * (t[:, 4] - t[:, 2]) >= m * 900 - 1e-3).all()
    config = TrainConfig(data=["x"], out=str(tmp_path / "o"), model="dasnet-v2", min_visible=0.1)
    assert SegTask(config).dataset([sample], imgsz=64, seed=0).aug.min_visible == 0.1
    with pytest.raises(UsageError, match="min-visible"):
        TrainConfig(data=["x"], out=str(tmp_path / "o"), min_visible=1.5)
