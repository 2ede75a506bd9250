"""Frames per second of `harvest synth` at 640x480 (render + depth sensor + ground truth), one core and two.

Prints one line per figure with its settings, and the ratio to a baseline timed in the same run: encoding the
frame's colour and depth PNGs with OpenCV (the unavoidable I/O cost of writing a frame).

    python3 benchmarks/synth_bench.py [--frames 12] [--size 640x480] [--occlusion medium]
"""

from __future__ import annotations

import argparse
import os
import time
from concurrent.futures import ProcessPoolExecutor


def _one_core() -> None:
    import cv2

    cv2.setNumThreads(1)
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = "1"


def _make(args: tuple) -> int:
    _one_core()
    from harvestcli.core.synth import SynthConfig, make_frame
    from harvestcli.core.synth.generate import _part

    config, index = args
    sf = make_frame(config, index)
    _part(config, sf)  # masks → RLE, occupancy voxels: the whole ground truth
    return len(sf.apples)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=12)
    ap.add_argument("--size", default="640x480")
    ap.add_argument("--occlusion", default="medium")
    ap.add_argument("--distance", default="0.3-1.5")
    a = ap.parse_args()
    _one_core()
    import cv2

    from harvestcli.core.synth import SynthConfig, make_frame, parse_range, parse_size

    w, h = parse_size(a.size)
    config = SynthConfig(frames=a.frames, seed=0, width=w, height=h, distance_m=parse_range(a.distance),
                         occlusion=a.occlusion)
    settings = f"size={w}x{h} occlusion={a.occlusion} distance={a.distance} frames={a.frames}"
    _make((config, 0))  # warm-up (imports)
    sf = make_frame(config, 0)
    t = time.perf_counter()
    for _ in range(a.frames):
        cv2.imencode(".png", cv2.cvtColor(sf.view.color, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 3])
        cv2.imencode(".png", sf.depth_mm, [cv2.IMWRITE_PNG_COMPRESSION, 3])
    base_s = (time.perf_counter() - t) / a.frames
    t = time.perf_counter()
    for i in range(a.frames):
        _make((config, i))
    one_s = (time.perf_counter() - t) / a.frames
    with ProcessPoolExecutor(max_workers=2) as pool:
        list(pool.map(_make, [(config, 0)] * 2))  # start the workers
        t = time.perf_counter()
        list(pool.map(_make, [(config, i) for i in range(a.frames)]))
        two_s = (time.perf_counter() - t) / a.frames
    print(f"baseline png-encode colour+depth: {1.0 / base_s:.1f} frames/s ({settings})")
    print(f"synth 1 core: {1.0 / one_s:.2f} frames/s, {1e3 * one_s:.0f} ms/frame, "
          f"{one_s / base_s:.1f}x the PNG-encode baseline ({settings})")
    print(f"synth 2 processes: {1.0 / two_s:.2f} frames/s, {two_s / base_s:.1f}x the PNG-encode baseline "
          f"(target >= 5 frames/s) ({settings})")


if __name__ == "__main__":
    main()
