"""model-fruits benchmark: accuracy by distance bin and ms per fruit, hough against the ransac/lsq baselines.

Makes three synthetic RGB-D sets (`harvest synth`, medium occlusion, canopy at 0.3-0.45 m, 0.45-0.65 m and
0.7-1.5 m, so each thesis distance bin holds >= 300 fruits), models every ground-truth instance mask with each
method (`core.fruits.run.run_model_fruits`, what `harvest model-fruits` runs) and scores the result with
`core.metrics.fruits` (what `harvest evaluate --task fruits` runs), pooling the three sets.

The fits run with `clamp="none"`; the ±π/3 limit is then applied to the records exactly as the pipeline does
(it is the last step, `orientation.fruit_pose`), so one run reports orientation accuracy
- unclamped against the ground truth ("none"),
- with the SPEC's limit against the raw ground truth ("angles/raw"): synth's truth is not limited, so about a
  fifth of the near fruits (those whose true axis lies outside the limit by > 10°) cannot be right,
- with the SPEC's limit against the ground truth limited the same way ("angles/limited"),
- with a 60° cone, the default ("cone/raw"), and against the ground truth limited the same way ("cone/limited").
Times: the fitting (points, denoising, fit, orientation) per fruit, excluding image decoding, as wall time and
as the process's CPU time (what the fit costs on an idle core; on a loaded machine the wall time also counts
the waits), ratios to lsq in the same run, with the load average before and after.

    python benchmarks/fruits_bench.py --seed 2024 --out /tmp/fruits_bench

Develop on another seed (the defaults of this file were tuned on seeds 101 and 102).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from harvestcli.core.fruits import FruitConfig, fruit_pose  # noqa: E402
from harvestcli.core.fruits.run import run_model_fruits  # noqa: E402
from harvestcli.core.io.sources import SourceOptions  # noqa: E402
from harvestcli.core.metrics.bins import THESIS_DISTANCE_BINS  # noqa: E402
from harvestcli.core.metrics.fruits import evaluate_fruits, parse_fruits, summarise_outcomes  # noqa: E402
from harvestcli.core.synth import SynthConfig, run_synth  # noqa: E402

SETS = (("near", (0.3, 0.45)), ("mid", (0.45, 0.65)), ("far", (0.7, 1.5)))


def make_sets(out: Path, seed: int, frames: dict[str, int]) -> dict[str, Path]:
    dirs = {}
    for i, (name, dist) in enumerate(SETS):
        d = out / f"synth_{name}"
        cfg = SynthConfig(frames=frames[name], seed=seed + 1000 * i, distance_m=dist, occlusion="medium")
        t = time.perf_counter()
        summary = run_synth(cfg, d, resume=True)
        print(f"# synth {name}: seed {cfg.seed}, distance {dist[0]}-{dist[1]} m, {summary['frames']} frames, "
              f"{summary['apples']} apples ({summary['skipped']} frames cached, {time.perf_counter() - t:.1f} s)",
              flush=True)
        dirs[name] = d
    return dirs


def limited(data: dict, mode: str) -> dict:
    """A copy of a fruits.json (or fruits_gt.json) with the approach limit `mode` applied to every ok fruit."""
    out = json.loads(json.dumps(data))
    for fr in out["frames"]:
        for f in fr["fruits"]:
            if f.get("status", "ok") != "ok":
                continue
            T = np.asarray(f["T_camera_fruit"], dtype=np.float64)
            theta, phi, T2, _ = fruit_pose(T[:3, 3], T[:3, 2], clamp=mode)
            f["theta_rad"], f["phi_rad"], f["T_camera_fruit"] = theta, phi, T2.tolist()
    return out


def score(pairs: list[tuple[dict, dict]]) -> list:
    outcomes = []
    for gt, pred in pairs:
        res = evaluate_fruits(parse_fruits(gt, path=Path("gt")), parse_fruits(pred, path=Path("pred")),
                              pred_path=Path("pred"))
        outcomes.extend(res.outcomes)
    return outcomes


def table(outcomes: list) -> dict[str, dict]:
    rows = {"all": summarise_outcomes(outcomes)}
    for label, lo, hi in THESIS_DISTANCE_BINS:
        rows[label] = summarise_outcomes([o for o in outcomes if lo <= o.distance_m < hi])
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seed", type=int, default=2024, help="synth seed (sets use seed, seed+1000, seed+2000)")
    ap.add_argument("--out", type=Path, default=Path("/tmp/harvest_fruits_bench"))
    ap.add_argument("--frames", default="near=75,mid=45,far=14", help="frames per set")
    ap.add_argument("--methods", default="hough,ransac,lsq")
    args = ap.parse_args()
    frames = {k: int(v) for k, v in (kv.split("=") for kv in args.frames.split(","))}
    dirs = make_sets(args.out, args.seed, frames)
    methods = args.methods.split(",")
    preds: dict[str, dict[str, dict]] = {m: {} for m in methods}
    ms: dict[str, float] = {}
    cpu_ms: dict[str, float] = {}
    n_fruits: dict[str, int] = {}
    load0 = os.getloadavg()
    for m in methods:
        fit_s, cpu_s, n = 0.0, 0.0, 0
        for name, d in dirs.items():
            out = args.out / f"fruits_{m}_{name}.json"
            summary = run_model_fruits(d / "color", predictions_path=d / "annotations.json", out_path=out,
                                       config=FruitConfig(method=m, clamp="none"),
                                       source_options=SourceOptions(depth_dir=d / "depth",
                                                                    intrinsics_path=d / "camera.yaml"))
            fit_s += summary["fit_ms_per_fruit"] * summary["fruits"] / 1000.0
            cpu_s += summary["fit_cpu_ms_per_fruit"] * summary["fruits"] / 1000.0
            n += summary["fruits"]
            preds[m][name] = json.loads(out.read_text())
        ms[m], cpu_ms[m], n_fruits[m] = 1000.0 * fit_s / n, 1000.0 * cpu_s / n, n
        print(f"# {m}: {n} fruits fitted", flush=True)
    gts = {name: json.loads((d / "fruits_gt.json").read_text()) for name, d in dirs.items()}
    base = "lsq" if "lsq" in methods else methods[-1]
    load1 = os.getloadavg()
    print("\n## time (fit per fruit: points, denoise, fit, orientation; image decoding excluded)")
    print(f"# load average (1/5/15 min) before {load0[0]:.2f}/{load0[1]:.2f}/{load0[2]:.2f}, after "
          f"{load1[0]:.2f}/{load1[1]:.2f}/{load1[2]:.2f} on {os.cpu_count()} CPUs")
    for m in methods:
        print(f"time  method={m:6s} fruits={n_fruits[m]} ms_per_fruit={ms[m]:.2f} ratio_to_{base}={ms[m] / ms[base]:.2f} "
              f"cpu_ms_per_fruit={cpu_ms[m]:.2f} cpu_ratio_to_{base}={cpu_ms[m] / cpu_ms[base]:.2f}")
    print("\n## accuracy (centre <= 5 cm, orientation <= 10 deg; GT masks; medium occlusion; pooled sets)")
    variants = [("none", "raw")]
    results: dict[tuple[str, str, str], dict[str, dict]] = {}
    for m in methods:
        for clamp, gt_kind in ([("none", "raw"), ("angles", "raw"), ("angles", "limited"), ("cone", "raw"),
                                 ("cone", "limited")]
                               if m == "hough" else variants):
            pairs = []
            for name in dirs:
                p = preds[m][name] if clamp == "none" else limited(preds[m][name], clamp)
                g = gts[name] if gt_kind == "raw" else limited(gts[name], clamp)
                pairs.append((g, p))
            rows = table(score(pairs))
            results[(m, clamp, gt_kind)] = rows
            for label, r in rows.items():
                if not r["n_fruits"]:
                    continue
                print(f"acc  method={m:6s} clamp={clamp:6s} gt={gt_kind:7s} bin={label:8s} n={r['n_fruits']:4d} "
                      f"centre_acc_5cm={r['centre_acc_5cm']:.3f} orient_acc_10deg={r['orient_acc_10deg']:.3f} "
                      f"centre_err_mm={1000 * (r['centre_err_mean_m'] or 0):.2f}±{1000 * (r['centre_err_sd_m'] or 0):.2f} "
                      f"orient_err_deg={r['orient_err_mean_deg'] or 0:.2f}±{r['orient_err_sd_deg'] or 0:.2f}")
    print("\n## centre error of hough against the baselines on the same fruits (both fitted), mean and median")
    outs = {m: score([(gts[n], preds[m][n]) for n in dirs]) for m in methods}
    for other in [m for m in methods if m != "hough"]:
        for label, lo, hi in (("all", 0.0, np.inf),) + THESIS_DISTANCE_BINS:
            h, o = [], []
            for a, b in zip(outs["hough"], outs[other]):
                assert (a.key, a.index) == (b.key, b.index)
                if a.matched and b.matched and lo <= a.distance_m < hi:
                    h.append(a.centre_err_m)
                    o.append(b.centre_err_m)
            if not h:
                continue
            print(f"ratio  {other}/hough bin={label:8s} n={len(h):4d} mean {1000 * np.mean(o):.2f}/{1000 * np.mean(h):.2f} mm "
                  f"= {np.mean(o) / np.mean(h):.2f}x  median {1000 * np.median(o):.2f}/{1000 * np.median(h):.2f} mm "
                  f"= {np.median(o) / np.median(h):.2f}x")
    (args.out / "bench.json").write_text(json.dumps(
        {"ms_per_fruit": ms, "cpu_ms_per_fruit": cpu_ms, "load_avg": [load0, load1], "n_fruits": n_fruits,
         "accuracy": {"/".join(k): v for k, v in results.items()}}, indent=1, default=float))


if __name__ == "__main__":
    main()
