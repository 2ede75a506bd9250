"""Benchmark: `harvest segment`'s pipeline end to end against the bare forward pass, in the same run.

Frames (`--format`): by default the frames detect_bench times, 640x480 JPEG crops of the real orchard tiles in
samples/orchard (a camera's photos or compressed image topics); `png` / `jpg`: the synthetic sample frames
(samples/synth/color, 320x240) resized to 640x480 and stored as PNG / JPEG. They are written to a temporary folder
and read back through `open_source` (decoding is part of end to end). End to end = read → letterbox → forward →
boxes + NMS + mask decoder + paste into boxes + semantic argmax (`Segmenter.stream`), plus the RLE encoding of
every mask as `harvest segment` writes them (the stream's `rles`, else `rles_from_masks`), with glibc malloc's
thresholds raised as `harvest segment` does (`core/nn/allocator.py`; `--default-malloc` leaves them). End to end
runs as `harvest segment` does (reading and letterboxing on a prefetch thread, the rest in turn).

Two bare forward passes, both the same model on a ready channels_last float tensor of the same batch:
- the whole network: backbone, neck and heads plus DaSNet-v2's mask decoder on the kept boxes (box sampling
  included; each frame's own kept boxes, found once beforehand). The decoder is part of the network (the instance head decodes each
  mask from its positive cell), so this is the forward the overhead is quoted against;
- backbone, neck and heads only (`model(x)`, no masks decoded), printed as well.

`--compare-pipeline` also times `PredictConfig(pipeline=True)` (the forward and the torch part of decoding on
their own thread, one batch ahead of pasting/RLE) in the same rounds: on this 2-core machine with 2 torch threads
it is slower (the OpenMP team loses its cores to the other threads), so it is not the default. Alternating
rounds; the median round of each is reported, with the load average before and after.

`--table`: model sizes (parameters, fp16 MB) and bare-forward ms per 640x480 image of DaSNet-v1 A/B/C and
DaSNet-v2 (LW-net, random weights), timed in the same run.

    python3 benchmarks/segment_bench.py [--format orchard|png|jpg] [--weights W] [--frames 16] [--rounds 3]
        [--batch 1] [--threads 2] [--default-malloc] [--compare-pipeline] [--fold-bn] [--table]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
BUNDLED = ROOT / "harvestcli" / "data" / "dasnet_v2_lwnet.pt"


def make_frames(folder: Path, n: int, *, fmt: str = "png") -> None:
    import cv2

    if fmt == "orchard":  # the frames detect_bench times: 640x480 JPEG crops of the real tiles
        from detect_bench import make_frames as orchard_frames

        return orchard_frames(folder, n)

    src = sorted((ROOT / "samples" / "synth" / "color").glob("*.png"))
    for i in range(n):
        img = cv2.resize(cv2.imread(str(src[i % len(src)])), (640, 480), interpolation=cv2.INTER_LINEAR)
        if i // len(src) % 2:
            img = img[:, ::-1]
        params = [cv2.IMWRITE_JPEG_QUALITY, 95] if fmt == "jpg" else []
        cv2.imwrite(str(folder / f"frame_{i:04d}.{fmt}"), np.ascontiguousarray(img), params)


def model_config(model: str, variant: str = ""):
    from harvestcli.core.nn.modeling.model import ModelConfig
    from harvestcli.core.train.segmenter import MASK_BOX_CHANNELS, MASK_BOX_SCALE

    extra = ({"aspp_dilations": [1, 2, 4], "mask_box_channels": MASK_BOX_CHANNELS, "mask_box_scale": MASK_BOX_SCALE}
             if model == "dasnet-v2"
             else {"variant": variant, "aspp_branch_channels": 64})
    return ModelConfig(model=model, **extra)


def bare_with_decoder(seg, frames_dir: Path, x, *, batch: int):
    """A timer of the whole network's bare forward: `model(x)` plus the mask decoder (box sampling included) on
    each frame's own kept boxes (found once beforehand), batch by batch as the stream runs them."""
    import torch

    from harvestcli.core.io.sources import open_source
    from harvestcli.core.nn.modeling.mask_head import decode_masks, mask_boxes
    from harvestcli.core.nn.postprocess import decode
    from harvestcli.core.segment.decode import _gather_embeddings, _select

    cfg, pc = seg.model_config, seg.config
    kept = []  # per frame: (flat indices, their boxes in input pixels)
    for f in open_source(frames_dir).frames():
        batch_nhwc, _ = seg.preprocess([f.color])
        out = seg.forward(batch_nhwc)
        with torch.inference_mode():
            boxes, scores, labels = decode(out.det, anchors=cfg.anchors, strides=cfg.strides)
            s = _select(boxes[0], scores[0], labels[0], conf_thr=pc.conf_thr, iou_thr=pc.iou_thr,
                        max_det=pc.max_det)
        kept.append((s, mask_boxes(boxes[0][s], scale=seg.model.mask_decoder.box_scale)))
    batches = [kept[k:k + batch] for k in range(0, len(kept), batch)]

    def timed() -> float:
        t0 = time.perf_counter()
        with torch.inference_mode():
            for group in batches:
                o = seg.model(x[:len(group)])
                for i, (s, b) in enumerate(group):
                    z = _gather_embeddings(o.mask_embed, image=i, flat_index=s, num_anchors=len(cfg.anchors[0]))
                    decode_masks(seg.model.mask_decoder, z, mask_maps=o.mask_maps,
                                 image_index=torch.full((len(s),), i, dtype=torch.long), boxes=b)
        return time.perf_counter() - t0

    return timed


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--weights", type=Path, default=None)
    ap.add_argument("--frames", type=int, default=16)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--conf", type=float, default=0.5)
    ap.add_argument("--format", choices=("orchard", "png", "jpg"), default="orchard",
                    help="how the frames are stored (decoding is part of end to end)")
    ap.add_argument("--default-malloc", action="store_true",
                    help="leave glibc malloc's thresholds alone (harvest segment raises them: core/nn/allocator.py)")
    ap.add_argument("--table", action="store_true")
    ap.add_argument("--compare-pipeline", action="store_true", help="also time the stream with pipeline=True")
    ap.add_argument("--fold-bn", action="store_true",
                    help="fold batch norms into the convs first (both sides; not what harvest segment does)")
    args = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", str(args.threads))
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as harvest segment runs (both sides of the ratio)
    import torch

    from harvestcli.core.detect.predictor import PredictConfig
    from harvestcli.core.io.sources import open_source
    from harvestcli.core.nn.allocator import retain_freed_memory
    from harvestcli.core.nn.checkpoint import save_checkpoint
    from harvestcli.core.nn.modeling.model import build_model, count_parameters
    from harvestcli.core.segment import Segmenter, rles_from_masks

    torch.set_num_threads(args.threads)
    malloc = "default" if args.default_malloc else f"thresholds raised: {retain_freed_memory()}"  # as harvest segment
    tmp = Path(tempfile.mkdtemp(prefix="segbench-"))
    weights = args.weights or (BUNDLED if BUNDLED.is_file() else None)
    if weights is None:
        torch.manual_seed(0)
        cfg = model_config("dasnet-v2")
        weights = tmp / "random.pt"
        save_checkpoint(weights, model_config=cfg, model_state=build_model(cfg).state_dict())
        print("weights: random DaSNet-v2(LW-net) (no bundled weights; few boxes pass --conf)")
    else:
        print(f"weights: {weights}")
    frames_dir = tmp / "frames"
    frames_dir.mkdir()
    make_frames(frames_dir, args.frames, fmt=args.format)
    # as harvest segment, except the batch (its default is 4; the bench's 1 is the latency case)
    config = PredictConfig(conf_thr=args.conf, imgsz=640, batch=args.batch, device="cpu")
    seg = Segmenter.load(weights, config=config)
    if args.fold_bn:
        print(f"batch norms folded into convs: {seg.fold_batch_norms()}")

    def end_to_end(pipeline: bool = False) -> tuple[float, int]:
        seg.config = dataclasses.replace(config, pipeline=pipeline)
        t0 = time.perf_counter()
        n = 0
        for r in seg.stream(open_source(frames_dir).frames()):
            if r.rles is None:
                rles_from_masks(r.masks)  # as SegmentationWriter encodes them
            n += len(r)
        return time.perf_counter() - t0, n

    x = torch.rand(args.batch, 3, 480, 640).mul(255).contiguous(memory_format=torch.channels_last)

    def bare() -> float:
        t0 = time.perf_counter()
        with torch.inference_mode():
            for _ in range(0, args.frames, args.batch):
                seg.model(x)
        return time.perf_counter() - t0

    bare_dec = bare_with_decoder(seg, frames_dir, x, batch=args.batch)
    end_to_end(), bare(), bare_dec()  # warm-up
    if args.compare_pipeline:
        end_to_end(True)
    e2e, fwd, fwd_dec, piped, found = [], [], [], [], 0
    stages = []
    load0 = os.getloadavg()
    for _ in range(args.rounds):
        seg.timings = type(seg.timings)()
        t, found = end_to_end()
        e2e.append(t)
        stages.append(dataclasses.replace(seg.timings))
        fwd.append(bare())
        fwd_dec.append(bare_dec())
        if args.compare_pipeline:
            piped.append(end_to_end(True)[0])
    load1 = os.getloadavg()
    te, tf, td = statistics.median(e2e), statistics.median(fwd), statistics.median(fwd_dec)
    n = args.frames
    print(f"load average (1 min) {load0[0]:.2f} before, {load1[0]:.2f} after; {args.rounds} rounds, medians; "
          f"frames {args.format}; malloc {malloc}; OMP_WAIT_POLICY {os.environ.get('OMP_WAIT_POLICY')}")
    print(f"segment end to end, 640x480, batch {args.batch}, {args.threads} threads: {n / te:.2f} images/s "
          f"({found} apples in {n} frames)")
    print(f"bare forward, whole network (mask decoder on the kept boxes included): {n / td:.2f} images/s")
    print(f"pre+post overhead: {(te - td) / td:.1%} of the whole network's forward (target <= 25%)")
    print(f"bare forward, backbone + neck + heads only (no masks decoded): {n / tf:.2f} images/s; end to end is "
          f"{(te - tf) / tf:.1%} more than that")
    st = stages[e2e.index(sorted(e2e)[len(e2e) // 2])]
    print(f"  its stages, ms per image: read {st.read / n * 1e3:.1f} (prefetch thread), forward {st.forward / n * 1e3:.1f}, "
          f"post {st.post / n * 1e3:.1f} (decode, NMS, mask decoder, paste, semantic, RLE); bare forward "
          f"{tf / n * 1e3:.1f}, with the decoder {td / n * 1e3:.1f}")
    if args.compare_pipeline:
        tp = statistics.median(piped)
        print(f"pipelined stream (pipeline=True): {n / tp:.2f} images/s, overhead {(tp - td) / td:.1%} of the whole "
              f"network")
    if args.table:
        print("model, parameters, fp16 MB, bare forward ms per 640x480 image (batch 1), ratio to DaSNet-v2")
        rows = []
        for model, variant in (("dasnet-v1", "A"), ("dasnet-v1", "B"), ("dasnet-v1", "C"), ("dasnet-v2", "")):
            torch.manual_seed(0)
            net = build_model(model_config(model, variant)).eval().to(memory_format=torch.channels_last)
            x1 = x[:1]
            with torch.inference_mode():
                net(x1)
                ts = []
                for _ in range(args.rounds):
                    t0 = time.perf_counter()
                    net(x1)
                    ts.append(time.perf_counter() - t0)
            p = count_parameters(net)
            rows.append((f"{model}{' ' + variant if variant else ''}", p, p * 2 / 1e6, statistics.median(ts) * 1e3))
        base = rows[-1][3]
        for name, p, mb, ms in rows:
            print(f"{name}: {p / 1e6:.2f} M parameters, {mb:.1f} MB fp16, {ms:.0f} ms ({ms / base:.2f}x)")


if __name__ == "__main__":
    main()
