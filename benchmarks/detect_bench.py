"""Benchmark: `harvest detect`'s pipeline end to end against the bare forward pass, in the same run.

Frames: 640x480 JPEG crops of the real orchard tiles in samples/orchard (written to a temporary folder, read back
through `open_source`, so decoding is part of the end-to-end time). End to end = source read (JPEG decode) →
letterbox → forward → decode + NMS → boxes in image pixels, i.e. `Detector.stream`; the bare forward pass is
the same model on a ready channels_last float tensor of the same batch and dtype. The two are timed in
alternating rounds and the median round of each is reported.

Prints one line per figure with its settings: images/s of each, pre+post overhead as a fraction of the forward
(target <= 25%), the per-stage times of a run without the prefetch thread, and (with --backbones) images/s of the
other backbones' bare forward passes. Uses the bundled weights (harvestcli/data/lednet_lwnet.pt) when present,
else a random initialisation (said in the output; a random model finds few boxes, so post-processing is cheap).

    python3 benchmarks/detect_bench.py [--frames 32] [--rounds 5] [--batch 1] [--threads 2] [--half]
                                       [--weights W] [--conf 0.5] [--backbones resnet18,darknet53]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


torch: Any = None  # imported in main(), after the OpenMP settings are in the environment
open_source: Any = None
Detector: Any = None
PredictConfig: Any = None
BUNDLED = ROOT / "harvestcli" / "data" / "lednet_lwnet.pt"


def make_frames(folder: Path, n: int) -> None:
    import cv2

    tiles = sorted((ROOT / "samples" / "orchard" / "images").glob("*.jpg"))
    for i in range(n):
        img = cv2.imread(str(tiles[i % len(tiles)]))
        y0 = (i * 37) % (img.shape[0] - 480 + 1)
        crop = img[y0:y0 + 480, :640]
        if i // len(tiles) % 2:
            crop = crop[:, ::-1]
        cv2.imwrite(str(folder / f"frame_{i:04d}.jpg"), np.ascontiguousarray(crop), [cv2.IMWRITE_JPEG_QUALITY, 90])


def random_checkpoint(path: Path, backbone: str = "lwnet") -> Path:
    from harvestcli.core.nn.checkpoint import save_checkpoint
    from harvestcli.core.nn.modeling.model import ModelConfig, build_model

    torch.manual_seed(0)
    cfg = ModelConfig(backbone=backbone)
    save_checkpoint(path, model_config=cfg, model_state=build_model(cfg).state_dict())
    return path


def time_e2e(detector: Detector, folder: Path) -> tuple[float, int, int]:
    src = open_source(folder)
    t0 = time.perf_counter()
    n = boxes = 0
    for det in detector.stream(src.frames()):
        n += 1
        boxes += len(det)
    return time.perf_counter() - t0, n, boxes


def time_forward(detector: Detector, *, n: int, batch: int) -> float:
    """Seconds per image through the bare model (channels_last float input prepared once, same dtype), over
    at least n images."""
    h, w = detector.input_shape(480, 640)
    x = (torch.rand(batch, 3, h, w) * 255).to(detector.device).contiguous(memory_format=torch.channels_last)
    steps = -(-n // batch)
    t0 = time.perf_counter()
    with torch.inference_mode():
        for _ in range(steps):
            if detector.amp_dtype is not None:
                with torch.autocast(detector.device.type, dtype=detector.amp_dtype):
                    detector.model(x)
            else:
                detector.model(x)
    if detector.device.type == "cuda":
        torch.cuda.synchronize()
    return (time.perf_counter() - t0) / (steps * batch)


def main() -> None:
    global torch, open_source, Detector, PredictConfig
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=32)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--half", action="store_true", help="bf16 autocast (CPU)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--weights", type=Path, default=None)
    ap.add_argument("--conf", type=float, default=0.5)
    ap.add_argument("--imgsz", type=int, default=None,
                    help="network input's longer side (default: as harvest detect, the checkpoint's validation size)")
    ap.add_argument("--backbones", default="", help="comma-separated other backbones to time (bare forward)")
    ap.add_argument("--omp-wait", choices=("passive", "active", "unset"), default="passive",
                    help="OpenMP wait policy (harvest detect uses passive unless OMP_WAIT_POLICY is set)")
    ap.add_argument("--default-malloc", action="store_true",
                    help="leave glibc malloc's thresholds alone (harvest detect raises them: core/nn/allocator.py)")
    args = ap.parse_args()
    if args.omp_wait != "unset":
        os.environ["OMP_WAIT_POLICY"] = args.omp_wait.upper()
    import torch

    from harvestcli.core.detect.predictor import Detector, PredictConfig
    from harvestcli.core.io.sources import open_source
    from harvestcli.core.nn.allocator import retain_freed_memory

    torch.set_num_threads(args.threads)
    malloc = "default" if args.default_malloc else f"raised:{retain_freed_memory()}"  # as harvest detect

    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "frames"
        folder.mkdir()
        make_frames(folder, args.frames)
        weights = args.weights or (BUNDLED if BUNDLED.is_file() else random_checkpoint(Path(tmp) / "random.pt"))
        origin = "bundled" if weights == BUNDLED else ("given" if args.weights else "random init (no bundled weights)")
        config = PredictConfig(conf_thr=args.conf, imgsz=args.imgsz, batch=args.batch, half=args.half,
                               device=args.device)
        detector = Detector.load(weights, config=config)
        dtype = "bf16-autocast" if args.half else "fp32"
        net_wh = "x".join(map(str, detector.input_shape(480, 640)[::-1]))
        settings = (f"threads={args.threads} omp_wait={args.omp_wait} batch={args.batch} dtype={dtype} "
                    f"malloc={malloc} channels_last=1 imgsz={detector.imgsz} (input {net_wh}) frames={args.frames} 640x480 jpeg, "
                    f"weights={origin}, device={detector.device}")
        # warm-up: oneDNN builds its kernels for each shape on first use
        time_e2e(detector, folder)
        time_forward(detector, n=args.batch * 2, batch=args.batch)

        e2e, fwd, boxes = [], [], 0
        for _ in range(args.rounds):
            dt, n, boxes = time_e2e(detector, folder)
            e2e.append(dt / n)
            fwd.append(time_forward(detector, n=n, batch=args.batch))
        e2e_s, fwd_s = statistics.median(e2e), statistics.median(fwd)
        print(f"detect end to end: {1 / e2e_s:.1f} images/s ({e2e_s * 1e3:.1f} ms/image, {boxes / args.frames:.1f} "
              f"boxes/image at conf {args.conf}) [{settings}]; target >= 13 images/s on 2 cores")
        print(f"bare forward:      {1 / fwd_s:.1f} images/s ({fwd_s * 1e3:.1f} ms/image) [same settings]")
        print(f"pre+post overhead: {e2e_s / fwd_s - 1:+.1%} of the forward (end to end / forward - 1, medians of "
              f"{args.rounds} alternating rounds; target <= 25%)")

        # where the time goes, one run without the prefetch thread (stages strictly sequential)
        seq = Detector(detector.model, model_config=detector.model_config,
                       config=PredictConfig(conf_thr=args.conf, imgsz=detector.imgsz, batch=args.batch,
                                            half=args.half, device=args.device, prefetch=False))
        time_e2e(seq, folder)
        seq.timings = type(seq.timings)()
        dt, n, _ = time_e2e(seq, folder)
        t = seq.timings
        print(f"stages without prefetch: {n / dt:.1f} images/s; per image read {t.read / n * 1e3:.1f} ms, "
              f"letterbox {t.pre / n * 1e3:.2f} ms, forward {t.forward / n * 1e3:.1f} ms, post {t.post / n * 1e3:.2f} ms"
              f" → read+pre+post = {(t.read + t.pre + t.post) / t.forward:.1%} of the forward, pre+post alone "
              f"{(t.pre + t.post) / t.forward:.1%}")

        for name in [b for b in args.backbones.split(",") if b]:
            other = Detector.load(random_checkpoint(Path(tmp) / f"{name}.pt", name), config=config)
            time_forward(other, n=args.batch, batch=args.batch)
            base = time_forward(detector, n=8, batch=args.batch)
            s = time_forward(other, n=8, batch=args.batch)
            print(f"backbone {name}: bare forward {1 / s:.1f} images/s vs lwnet {1 / base:.1f} in the same run "
                  f"({base / s:.2f}x) [{settings.split(', weights')[0]}, random init]")


if __name__ == "__main__":
    main()
