"""Frames per second of `harvest synth` at 640x480, end to end, with 1 worker and with 2 workers.

Each figure is one `run_synth` call into a temporary folder (folder format: scene, render, RealSense-like depth,
ground truth with RLE masks and occupancy voxels, colour/depth/semantic PNGs, the data-set files; the 2-worker
figure includes starting its process pool). Printed with its settings, the load average of the machine while it
ran, and the ratio to a baseline timed in the same run: encoding the frame's colour and depth PNGs with OpenCV
on one core (the unavoidable I/O cost of writing a frame). The files are checked to be the same for 1 and 2
workers.

    python3 benchmarks/synth_bench.py [--frames 48] [--size 640x480] [--occlusion medium] [--distance 0.3-1.5]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path


def _files(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=48)  # enough to amortise the pool start, as a recording does
    ap.add_argument("--size", default="640x480")
    ap.add_argument("--occlusion", default="medium")
    ap.add_argument("--distance", default="0.3-1.5")
    a = ap.parse_args()
    import cv2

    from harvestcli.core.synth import SynthConfig, make_frame, parse_range, parse_size, run_synth

    w, h = parse_size(a.size)
    config = SynthConfig(frames=a.frames, seed=0, width=w, height=h, distance_m=parse_range(a.distance),
                         occlusion=a.occlusion)
    settings = (f"size={w}x{h} occlusion={a.occlusion} distance={a.distance} frames={a.frames} seed=0 format=folder "
                f"cpus={os.cpu_count()}")
    sf = make_frame(config, 0)  # warm-up (imports)
    cv2.setNumThreads(1)
    t = time.perf_counter()
    for _ in range(a.frames):
        cv2.imencode(".png", cv2.cvtColor(sf.view.color, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 3])
        cv2.imencode(".png", sf.depth_mm, [cv2.IMWRITE_PNG_COMPRESSION, 3])
    base_s = (time.perf_counter() - t) / a.frames
    cv2.setNumThreads(-1)
    print(f"baseline png-encode colour+depth, 1 core: {1.0 / base_s:.1f} frames/s ({settings})")
    made = {}
    with tempfile.TemporaryDirectory() as tmp:
        for workers in (1, 2):
            out = Path(tmp) / f"w{workers}"
            load0 = os.getloadavg()[0]
            c = time.process_time()
            t = time.perf_counter()
            run_synth(config, out, workers=workers)
            per_frame = (time.perf_counter() - t) / a.frames
            if workers == 1:
                cpu = (time.process_time() - c) / a.frames
            load1 = os.getloadavg()[0]
            made[workers] = _files(out)
            print(f"synth {workers} worker{'s' if workers > 1 else ''}: {1.0 / per_frame:.2f} frames/s, "
                  f"{1e3 * per_frame:.0f} ms/frame, {per_frame / base_s:.1f}x the PNG-encode baseline's time per frame"
                  f"{' (target >= 5 frames/s)' if workers == 2 else ''}; load average {load0:.1f} -> {load1:.1f} "
                  f"({settings})")
    print(f"CPU per frame (1 worker): {1e3 * cpu:.0f} ms -> about {1.0 / cpu:.2f} frames/s on 1 idle core, "
          f"{2.0 / cpu:.2f} on 2 idle cores ({settings})")
    print(f"same files for 1 and 2 workers: {made[1] == made[2]}")


if __name__ == "__main__":
    main()
