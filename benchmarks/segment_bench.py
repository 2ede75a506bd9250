"""Benchmark: `harvest segment`'s pipeline end to end against the bare forward pass, in the same run.

Frames: the synthetic sample frames (samples/synth/color, 320x240) resized to 640x480 and written as PNG to a
temporary folder, read back through `open_source` (decoding is part of end to end). End to end = read →
letterbox → forward → boxes + NMS + mask decoder + paste into boxes + semantic argmax (`Segmenter.stream`), plus
the RLE encoding of every mask as `harvest segment` writes them (`rles_from_masks`); the bare forward pass is the
same model on a ready channels_last float tensor of the same batch. Alternating rounds; the median round of each is reported.

`--table`: model sizes (parameters, fp16 MB) and bare-forward ms per 640x480 image of DaSNet-v1 A/B/C and
DaSNet-v2 (LW-net, random weights), timed in the same run.

    python3 benchmarks/segment_bench.py [--weights W] [--frames 16] [--rounds 3] [--batch 1] [--threads 2] [--table]
"""

from __future__ import annotations

import argparse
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


def make_frames(folder: Path, n: int) -> None:
    import cv2

    src = sorted((ROOT / "samples" / "synth" / "color").glob("*.png"))
    for i in range(n):
        img = cv2.resize(cv2.imread(str(src[i % len(src)])), (640, 480), interpolation=cv2.INTER_LINEAR)
        if i // len(src) % 2:
            img = img[:, ::-1]
        cv2.imwrite(str(folder / f"frame_{i:04d}.png"), np.ascontiguousarray(img))


def model_config(model: str, variant: str = ""):
    from harvestcli.core.nn.model import ModelConfig
    from harvestcli.core.nn.seg_train import MASK_BOX_CHANNELS

    extra = ({"aspp_dilations": [1, 2, 4], "mask_box_channels": MASK_BOX_CHANNELS} if model == "dasnet-v2"
             else {"variant": variant, "aspp_branch_channels": 64})
    return ModelConfig(model=model, **extra)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--weights", type=Path, default=None)
    ap.add_argument("--frames", type=int, default=16)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--conf", type=float, default=0.5)
    ap.add_argument("--table", action="store_true")
    args = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", str(args.threads))
    import torch

    from harvestcli.core.io.sources import open_source
    from harvestcli.core.nn.checkpoint import save_checkpoint
    from harvestcli.core.nn.model import build_model, count_parameters
    from harvestcli.core.predict import PredictConfig
    from harvestcli.core.segment import Segmenter, rles_from_masks

    torch.set_num_threads(args.threads)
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
    make_frames(frames_dir, args.frames)
    seg = Segmenter.load(weights, config=PredictConfig(conf_thr=args.conf, imgsz=640, batch=args.batch, device="cpu"))

    def end_to_end() -> tuple[float, int]:
        t0 = time.perf_counter()
        n = 0
        for r in seg.stream(open_source(frames_dir).frames()):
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

    end_to_end(), bare()  # warm-up
    e2e, fwd, found = [], [], 0
    for _ in range(args.rounds):
        t, found = end_to_end()
        e2e.append(t)
        fwd.append(bare())
    te, tf = statistics.median(e2e), statistics.median(fwd)
    n = args.frames
    print(f"segment end to end, 640x480, batch {args.batch}, {args.threads} threads: {n / te:.2f} images/s "
          f"({found} apples in {n} frames)")
    print(f"bare forward, same model and batch: {n / tf:.2f} images/s")
    print(f"pre+post overhead: {(te - tf) / tf:.1%} of the forward pass (target <= 25%)")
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
