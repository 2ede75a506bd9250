"""Benchmark: many recordings at once (issue #26). `harvest detect` on N synthetic ROS2 recordings
(`harvest synth --format ros2 --frames F`, different seeds) three ways, in one run:

- local: `harvest detect REC_1 ... REC_N --engine local` (one process, one model load, torch on every core);
- ray:   `--engine ray --ray-workers W --threads-per-worker T` against a local Ray started once beforehand (its
         start-up is printed apart: a cluster is started once for many runs);
- loop:  a shell loop of N `harvest detect REC_i` processes, one after another (what users write today).

Prints frames/s of each, Ray's and the loop's ratio against local, and the overhead per work unit in ms
((wall - local wall) / N: Ray's actor start, model load per worker and scheduling; the loop's interpreter
start-up and model load per process). Local and Ray are timed in-process (main()), the loop as subprocesses.

    python3 benchmarks/many_sources.py [--recordings 8] [--frames 4] [--workers 2] [--threads 1] [--rounds 2]
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def harvest(*args: str) -> list[str]:
    return [sys.executable, "-c", "from harvestcli.cli import main; raise SystemExit(main())", *args]


def _units(out: Path) -> list[float]:
    return [u["seconds"] for u in json.loads((out / "manifest.json").read_text())["units"]]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--recordings", type=int, default=8)
    ap.add_argument("--frames", type=int, default=4)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--rounds", type=int, default=2, help="local and Ray alternately, this many times each")
    ap.add_argument("--no-loop", action="store_true", help="leave out the shell loop (the slowest row)")
    a = ap.parse_args()
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as `harvest` sets it, before torch loads
    t0 = time.perf_counter()
    import torch  # each Ray worker pays this import in the run: local's is measured here and added to its wall

    import_torch = time.perf_counter() - t0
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
        import ray

        t0 = time.perf_counter()
        ray.init(num_cpus=a.workers * a.threads, include_dashboard=False, log_to_driver=False,
                 logging_level=logging.ERROR)
        ray_start = time.perf_counter() - t0
        threads = torch.get_num_threads()
        walls: dict[str, list[float]] = {"local": [], "local1": [], "ray": []}
        secs: dict[str, list[list[float]]] = {k: [] for k in walls}

        def once(name: str) -> None:
            out = tmp / name
            shutil.rmtree(out, ignore_errors=True)
            extra = (["--engine", "ray", "--ray-workers", str(a.workers), "--threads-per-worker", str(a.threads)]
                     if name == "ray" else [])
            torch.set_num_threads(a.threads if name == "local1" else threads)
            t0 = time.perf_counter()
            assert cli(["detect", *recs, "--out", str(out), "--no-progress", "--json", *extra]) == 0
            walls[name].append(time.perf_counter() - t0 + (import_torch if name != "ray" else 0.0))
            secs[name].append(_units(out))
            torch.set_num_threads(threads)

        for r in range(a.rounds):  # alternate the order: the machine is shared, its load drifts
            for name in (("local", "local1", "ray") if r % 2 == 0 else ("ray", "local1", "local")):
                once(name)
        ray.shutdown()
        loop = None
        if not a.no_loop:
            t0 = time.perf_counter()
            for i, rec in enumerate(recs):
                subprocess.run(harvest("detect", rec, "--out", str(tmp / "loop" / f"rec{i}"), "--no-progress",
                                       "--json"), check=True, capture_output=True)
            loop = time.perf_counter() - t0

        names = [u["name"] for u in json.loads((tmp / "local1" / "manifest.json").read_text())["units"]]
        same = all((tmp / "local1" / n / "predictions.json").read_bytes() ==
                   (tmp / "ray" / n / "predictions.json").read_bytes() for n in names)
        load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
        print(f"{a.recordings} recordings x {a.frames} frames (harvest synth --format ros2), harvest detect, "
              f"{os.cpu_count()} cores (load average {load:.1f}); Ray: {a.workers} workers x {a.threads} "
              f"thread(s), local Ray start-up {ray_start:.1f} s (not counted); local: {threads} torch threads, "
              f"local1: {a.threads}; local's walls include one import torch ({import_torch:.1f} s), as each Ray "
              f"worker pays it; {a.rounds} rounds, alternating")
        med = {k: statistics.median(v) for k, v in walls.items()}
        for name, ws in walls.items():
            ratios = [wl / w for wl, w in zip(walls["local"], ws)]
            print(f"  {name:6s}: {med[name]:6.2f} s (min {min(ws):.2f}, max {max(ws):.2f})  "
                  f"{n_frames / med[name]:6.2f} frames/s  ratio vs local {med['local'] / med[name]:4.2f} "
                  f"(per round {min(ratios):.2f}-{max(ratios):.2f})"
                  + ("" if name == "local" else
                     f"  overhead per unit {(med[name] - med['local']) / a.recordings * 1000:+.0f} ms"))
        if loop is not None:
            print(f"  loop  : {loop:6.2f} s  {n_frames / loop:6.2f} frames/s  ratio vs local {med['local'] / loop:4.2f}"
                  f"  overhead per unit {(loop - med['local']) / a.recordings * 1000:+.0f} ms")
        # where Ray's overhead goes: a worker's first unit (one per worker, the first submitted) carries its
        # import torch and model load; the other units are the steady state
        w = min(a.workers, a.recordings)
        first = statistics.mean(s for run in secs["ray"] for s in run[:w])
        steady = statistics.median(s for run in secs["ray"] for s in run[w:]) if a.recordings > w else float("nan")
        local_steady = statistics.median(s for run in secs["local"] for s in run[1:])
        print(f"  ray per worker: first unit {first:.2f} s against {steady:.2f} s for the others: start-up "
              f"(import torch, model load) about {first - steady:.1f} s per worker, in parallel; per unit after "
              f"it: {steady / w * 1000:.0f} ms per unit over {w} workers against local's {local_steady * 1000:.0f} "
              f"ms (steady-state ratio {local_steady / (steady / w):.2f})")
        print(f"  ray predictions byte-identical to local1 (same threads per process): {same}")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
