"""Benchmark: many recordings at once (issue #26). `harvest detect` on N synthetic ROS2 recordings
(`harvest synth --format ros2 --frames F`, different seeds) three ways, in one run:

- local: `harvest detect REC_1 ... REC_N --engine local` (one process, one model load, torch on every core);
- ray:   `--engine ray --ray-workers W --threads-per-worker T` against a local Ray started once beforehand (its
         start-up is printed apart: a cluster is started once for many runs);
- loop:  a shell loop of N `harvest detect REC_i` processes, one after another (what users write today).

Prints frames/s of each, Ray's and the loop's ratio against local, and the overhead per work unit in ms
((wall - local wall) / N: Ray's actor start, model load per worker and scheduling; the loop's interpreter
start-up and model load per process). Local and Ray are timed in-process (main()), the loop as subprocesses.

    python3 benchmarks/many_sources.py [--recordings 8] [--frames 4] [--workers 2] [--threads 1]
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def harvest(*args: str) -> list[str]:
    return [sys.executable, "-c", "from harvestcli.cli import main; raise SystemExit(main())", *args]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--recordings", type=int, default=8)
    ap.add_argument("--frames", type=int, default=4)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as `harvest` sets it, before torch loads
    from harvestcli.cli import main as cli

    tmp = Path(tempfile.mkdtemp(prefix="many_sources_"))
    try:
        recs = []
        for i in range(a.recordings):
            d = tmp / f"rec{i}"
            subprocess.run(harvest("synth", "--format", "ros2", "--frames", str(a.frames), "--seed", str(i),
                                   "--out", str(d), "--no-progress", "--json"), check=True, capture_output=True)
            recs.append(str(d / "recording"))
        n_frames = a.recordings * a.frames
        rows = {}

        t0 = time.perf_counter()
        assert cli(["detect", *recs, "--out", str(tmp / "local"), "--no-progress", "--json"]) == 0
        rows["local"] = time.perf_counter() - t0

        import ray

        t0 = time.perf_counter()
        ray.init(num_cpus=a.workers * a.threads, include_dashboard=False, log_to_driver=False,
                 logging_level=logging.ERROR)
        ray_start = time.perf_counter() - t0
        t0 = time.perf_counter()
        assert cli(["detect", *recs, "--out", str(tmp / "ray"), "--no-progress", "--json", "--engine", "ray",
                    "--ray-workers", str(a.workers), "--threads-per-worker", str(a.threads)]) == 0
        rows["ray"] = time.perf_counter() - t0
        ray.shutdown()

        t0 = time.perf_counter()
        for i, rec in enumerate(recs):
            subprocess.run(harvest("detect", rec, "--out", str(tmp / "loop" / f"rec{i}"), "--no-progress",
                                   "--json"), check=True, capture_output=True)
        rows["loop"] = time.perf_counter() - t0

        names = [u["name"] for u in json.loads((tmp / "local" / "manifest.json").read_text())["units"]]
        same = all((tmp / "local" / n / "predictions.json").read_bytes() ==
                   (tmp / "ray" / n / "predictions.json").read_bytes() for n in names)
        print(f"{a.recordings} recordings x {a.frames} frames (harvest synth --format ros2), harvest detect, "
              f"{os.cpu_count()} cores; Ray: {a.workers} workers x {a.threads} thread(s), local Ray start-up "
              f"{ray_start:.1f} s (not counted)")
        for name, wall in rows.items():
            ratio = rows["local"] / wall
            over = (wall - rows["local"]) / a.recordings * 1000
            print(f"  {name:5s}: {wall:6.2f} s  {n_frames / wall:6.2f} frames/s  ratio vs local {ratio:4.2f}"
                  + ("" if name == "local" else f"  overhead per unit {over:+.0f} ms"))
        print(f"  ray predictions byte-identical to local: {same} (equal only with equal threads per process)")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
