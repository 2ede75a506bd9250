"""Read throughput: harvest's recording source against a bare rosbags + numpy loop on the same bag.

Generates a 300-frame 640x480 RGB-D recording (rgb8 colour + 16UC1 depth in mm + CameraInfo, written with
rosbags' writers) as a ROS1 bag and a ROS2 sqlite3 bag in a temporary folder, then times, best of 3 and
interleaved, `open_source(bag).frames()` against the baseline: rosbags' AnyReader, deserialize, colour
arrays copied out of the message, depth mm -> float32 metres, depth paired to colour by stamp, intrinsics
from the CameraInfo. Both must produce the same arrays (checked on every frame of the first pass).

    python3 benchmarks/read_bench.py [--frames 300] [--width 640] [--height 480] [--repeats 3]

Prints one line per figure; the ratio is harvest / baseline frames per second (target >= 0.9).

`--tuned-baseline` gives the baseline harvest's own two tricks as well (ROS2 payloads deserialised from a
memoryview, so rosbags does not copy each image to strip the CDR header; depth mm -> metres in one OpenCV
pass), so the ratio shows harvest's overhead over the same decoding. (Harvest also parses a CameraInfo only
when its content changes; the baseline deserialises every one, as a hand-written loop does.)
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from harvestcli.core.io.writers.recording import write_recording  # noqa: E402
from harvestcli.core.records import CameraIntrinsics, Frame  # noqa: E402

COLOR_TOPIC = "/camera/color/image_raw"
DEPTH_TOPIC = "/camera/aligned_depth_to_color/image_raw"
INFO_TOPIC = "/camera/color/camera_info"
T0 = 1_700_000_000_000_000_000
PERIOD_NS = 33_333_333


def synthetic_frames(n: int, width: int, height: int) -> Iterator[Frame]:
    """n frames cycling through 8 distinct textured RGB-D images (generation is not what is timed)."""
    rng = np.random.default_rng(0)
    k = CameraIntrinsics(fx=615.0, fy=615.0, cx=width / 2 - 0.5, cy=height / 2 - 0.5, width=width, height=height)
    yy, xx = np.mgrid[0:height, 0:width]
    bank = []
    for i in range(8):
        color = np.stack([(xx + 13 * i) % 256, (yy + 29 * i) % 256, (xx + yy) % 256], axis=-1).astype(np.uint8)
        color ^= rng.integers(0, 16, color.shape, dtype=np.uint8)
        mm = (500 + (xx * 3 + yy * 2 + 97 * i) % 3000).astype(np.uint16)
        mm[rng.random(mm.shape) < 0.05] = 0  # holes, as real depth has
        bank.append((color, mm.astype(np.float32) * np.float32(0.001)))
    for i in range(n):
        color, depth = bank[i % len(bank)]
        yield Frame(key=f"f{i}", stamp_ns=T0 + i * PERIOD_NS, color=color, depth=depth, intrinsics=k)


TUNED = False  # --tuned-baseline


def baseline_frames(path: Path, *, max_dt_ns: int = 20_000_000) -> Iterator[tuple[int, np.ndarray, np.ndarray, tuple]]:
    """What a user would write by hand: AnyReader + deserialize + numpy, pairing depth by stamp."""
    import cv2
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    tuned = TUNED
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
        conns = [c for c in reader.connections if c.topic in (COLOR_TOPIC, DEPTH_TOPIC, INFO_TOPIC)]
        intr = None
        colors: list[tuple[int, np.ndarray]] = []
        depths: list[tuple[int, np.ndarray]] = []
        for conn, _, raw in reader.messages(connections=conns):
            msg = reader.deserialize(memoryview(raw) if tuned else raw, conn.msgtype)
            stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
            if conn.topic == INFO_TOPIC:
                k = msg.K if hasattr(msg, "K") else msg.k
                intr = (float(k[0]), float(k[4]), float(k[2]), float(k[5]), int(msg.width), int(msg.height))
                continue
            if conn.topic == COLOR_TOPIC:
                colors.append((stamp, np.frombuffer(msg.data, np.uint8).reshape(msg.height, msg.width, 3).copy()))
            else:
                mm = np.frombuffer(msg.data, "<u2").reshape(msg.height, msg.width)
                if tuned:
                    depth = cv2.multiply(mm, 1.0, scale=0.001, dtype=cv2.CV_32F)
                else:
                    depth = mm.astype(np.float32)
                    depth *= np.float32(0.001)
                depths.append((stamp, depth))
            while colors and depths:  # pair the oldest of each when close enough, else drop the older
                (cs, color), (ds, depth) = colors[0], depths[0]
                if abs(cs - ds) <= max_dt_ns:
                    colors.pop(0)
                    depths.pop(0)
                    yield cs, color, depth, intr
                elif cs < ds:
                    colors.pop(0)
                else:
                    depths.pop(0)


OPEN_S: list[float] = []  # time spent in open_source() by each harvest pass


def harvest_frames(path: Path) -> Iterator[tuple[int, np.ndarray, np.ndarray, tuple]]:
    from harvestcli.core.io.sources import SourceOptions, open_source

    start = time.perf_counter()
    source = open_source(path, SourceOptions(color_topic=COLOR_TOPIC, depth_topic=DEPTH_TOPIC, require_depth=True))
    OPEN_S.append(time.perf_counter() - start)
    for f in source.frames():
        k = f.intrinsics
        intr = None if k is None else (k.fx, k.fy, k.cx, k.cy, k.width, k.height)
        yield f.stamp_ns, f.color, f.depth, intr


def timed(gen: Iterator) -> tuple[float, int]:
    start = time.perf_counter()
    n = sum(1 for _ in gen)
    return time.perf_counter() - start, n


def check_same(path: Path) -> int:
    n = 0
    for a, b in zip(harvest_frames(path), baseline_frames(path), strict=True):
        assert a[0] == b[0], f"stamps differ: {a[0]} vs {b[0]}"
        assert a[1].dtype == b[1].dtype and np.array_equal(a[1], b[1]), f"colour differs at {a[0]}"
        assert a[2].dtype == b[2].dtype and np.array_equal(a[2], b[2]), f"depth differs at {a[0]}"
        assert a[3] == b[3], f"intrinsics differ: {a[3]} vs {b[3]}"
        n += 1
    return n


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--tuned-baseline", action="store_true",
                    help="give the baseline harvest's memoryview CDR decoding and one-pass OpenCV depth conversion")
    args = ap.parse_args()
    global TUNED
    TUNED = args.tuned_baseline
    settings = f"{args.frames} frames {args.width}x{args.height} rgb8+16UC1+CameraInfo, best of {args.repeats}"
    baseline = "tuned rosbags+OpenCV baseline" if TUNED else "rosbags+numpy baseline"
    worst = None
    with tempfile.TemporaryDirectory(prefix="harvest-read-bench-") as tmp:
        for fmt, name in (("ros1", "bench.bag"), ("ros2", "bench_ros2")):
            path = Path(tmp) / name
            t = time.perf_counter()
            write_recording(path, synthetic_frames(args.frames, args.width, args.height), format=fmt)
            write_s = time.perf_counter() - t
            n = check_same(path)
            if n != args.frames:
                print(f"{fmt}: only {n} of {args.frames} frames paired", file=sys.stderr)
                return 1
            best_h = best_b = best_open = float("inf")
            for _ in range(args.repeats):  # interleaved, so drift in machine load hits both alike
                elapsed = timed(harvest_frames(path))[0]
                if elapsed < best_h:
                    best_h, best_open = elapsed, OPEN_S[-1]
                best_b = min(best_b, timed(baseline_frames(path))[0])
            fps_h, fps_b = n / best_h, n / best_b
            ratio = fps_h / fps_b
            worst = ratio if worst is None else min(worst, ratio)
            print(f"read {fmt:<5} ({settings}; written in {write_s:.1f} s, arrays identical): "
                  f"harvest {fps_h:.1f} frames/s, {baseline} {fps_b:.1f} frames/s, "
                  f"ratio {ratio:.2f} (target >= 0.9); harvest's open_source() took {best_open * 1000:.0f} ms "
                  f"of its {best_h * 1000:.0f} ms, the baseline's whole pass {best_b * 1000:.0f} ms")
    load = " ".join(f"{x:.2f}" for x in os.getloadavg())
    print(f"worst ratio {worst:.2f} -> {'PASS' if worst >= 0.9 else 'BELOW TARGET'} (load average {load})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
