"""End-to-end acceptance figures on fresh synthetic data, with the segmenter's PREDICTED masks (and, for comparison,
the ground-truth masks on the same frames), through the same commands a user runs.

    python3 benchmarks/e2e_synth.py [--seed 4242] [--weights W] [--out /tmp/harvest_e2e]

1. `harvest synth` (medium occlusion, 640x480): three folder sets with the canopy at 0.3-0.45, 0.45-0.65 and
   0.7-1.5 m (seeds S, S+1000, S+2000; frame counts `--frames`, so each thesis distance bin holds >= 300 GT
   fruits, pooled over the sets) and one ROS2 MCAP recording (seed S+3000, canopy 0.4-0.8 m, `--rec-frames`).
2. Per set: `harvest segment SET/color --weights W` (predicted masks), `harvest evaluate --task segment`
   (mask quality, for context); `harvest model-fruits` with hough (the default `--clamp cone`, and
   `--clamp none`), lsq and ransac (`--clamp none`) on the predicted masks and on the ground-truth masks
   (SET/annotations.json); `harvest evaluate --task fruits` of every fruits.json against SET/fruits_gt.json (the
   prediction keys are `000000.png`, the GT's `color/000000.png`: evaluate pairs them by path suffix).
   Figures are pooled over the sets by distance bin of the GT centre, with the same code evaluate runs
   (`core.metrics.fruits`): centre acc @5 cm, orientation acc @10° over all GT fruits and over the GT fruits
   whose true axis lies within the π/3 cone (what `--clamp cone` can represent), error means and SDs, and the
   lsq/hough and ransac/hough mean centre error ratio on the fruits all methods matched.
3. Occupancy: `benchmarks/octree_accuracy.score_set` (build-octree's count mode, clearance 0, frame by frame) on
   the predicted and the GT masks against occupancy_gt.json; precision/recall by the voxel centre's distance bin
   at `--min-points` (default 50, the thesis's and build-octree's default, and 10).
4. `harvest run RECORDING --robot robot.yaml --weights W` (segment → model-fruits → build-octree → plan): GT fruits
   matched one to one (nearest first) to the run's fruits within 5 cm in the camera frame; the share of GT
   fruits whose match is `planned`; of those, the share whose chosen approach (the gripper capsule, radius
   gripper_radius_m, from pre-grasp tip - axis·gripper_length_m to the grasp tip, as the planner checks it) is
   clear of the TRUE occupancy (occupancy_gt.json voxels, exact boxes in the camera frame) that lies beyond
   build-octree's clearance (0.10 m) of every true fruit surface, and the stricter share where only voxels within
   0.10 m of the picked fruit itself are excused.
One line per figure, with its settings. The commands run with 1 torch/OpenMP thread (`--threads`); synth
outputs are reused when present (`--out` caches them; delete it to start over).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

SETS = (("near", (0.3, 0.45)), ("mid", (0.45, 0.65)), ("far", (0.7, 1.5)))
CLEARANCE_M = 0.10
MATCH_M = 0.05
# (name, extra model-fruits options); the first is the shipped default
VARIANTS = (("hough", ["--method", "hough"]), ("hough-none", ["--method", "hough", "--clamp", "none"]),
            ("lsq", ["--method", "lsq", "--clamp", "none"]), ("ransac", ["--method", "ransac", "--clamp", "none"]))


def harvest(*args: str, env: dict[str, str], log: Path) -> dict:
    """Run `harvest ARGS [--no-progress] --json`; return its JSON summary (the last stdout line)."""
    quiet = [] if args[0] == "evaluate" else ["--no-progress"]
    cmd = [sys.executable, "-m", "harvestcli", *args, *quiet, "--json"]
    with log.open("a") as fh:
        fh.write("$ harvest " + " ".join(args) + "\n")
        r = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True)
        fh.write(r.stdout + r.stderr)
    if r.returncode != 0:
        raise SystemExit(f"harvest {' '.join(args)} failed ({r.returncode}):\n{r.stderr[-2000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def fmt(v, spec: str = ".3f") -> str:
    return "n/a" if v is None else format(v, spec)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seed", type=int, default=4242, help="synth seed (sets S, S+1000, S+2000; recording S+3000)")
    ap.add_argument("--weights", type=Path, default=None, help="DaSNet checkpoint (default: the bundled one)")
    ap.add_argument("--out", type=Path, default=Path("/tmp/harvest_e2e"))
    ap.add_argument("--frames", default="near=75,mid=45,far=14", help="frames per set")
    ap.add_argument("--rec-frames", type=int, default=8, help="frames of the ROS2 recording for harvest run")
    ap.add_argument("--min-points", type=int, nargs="+", default=[50, 10])
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    t_start = time.perf_counter()
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    log = out / "commands.log"
    env = {**os.environ, "OMP_NUM_THREADS": str(args.threads), "MKL_NUM_THREADS": str(args.threads),
           "OMP_WAIT_POLICY": "PASSIVE", "PYTHONPATH": str(REPO)}
    wopt = ["--weights", str(args.weights)] if args.weights else []
    wname = str(args.weights) if args.weights else "bundled dasnet_v2_lwnet.pt"
    frames = {k: int(v) for k, v in (kv.split("=") for kv in args.frames.split(","))}

    from harvestcli.core.metrics.bins import THESIS_DISTANCE_BINS
    from harvestcli.core.metrics.fruits import evaluate_fruits, parse_fruits, summarise_outcomes

    # -- 1. data -------------------------------------------------------------------------------------------------
    sets: dict[str, Path] = {}
    for i, (name, (lo, hi)) in enumerate(SETS):
        d = out / f"synth_{name}"
        s = harvest("synth", "--out", str(d), "--frames", str(frames[name]), "--seed", str(args.seed + 1000 * i),
                    "--distance", f"{lo}-{hi}", "--occlusion", "medium", "--size", "640x480", "--resume",
                    env=env, log=log)
        print(f"# synth {name}: seed {args.seed + 1000 * i}, canopy {lo}-{hi} m, {frames[name]} frames, "
              f"{s.get('apples')} apples", flush=True)
        sets[name] = d
    rec = out / "synth_rec"
    harvest("synth", "--out", str(rec), "--frames", str(args.rec_frames), "--seed", str(args.seed + 3000),
            "--distance", "0.4-0.8", "--occlusion", "medium", "--size", "640x480", "--format", "ros2", "--resume",
            env=env, log=log)
    settings = (f"seed {args.seed}, medium occlusion, 640x480, {'/'.join(str(frames[n]) for n, _ in SETS)} frames "
                f"(canopy {', '.join(f'{a}-{b}' for _, (a, b) in SETS)} m), weights {wname}")
    print(f"# settings: {settings}; {args.threads} thread(s)", flush=True)

    # -- 2. segment, model-fruits, evaluate -------------------------------------------------------------------------
    preds: dict[str, Path] = {}
    seg_s = 0.0
    for name, d in sets.items():
        seg = out / f"seg_{name}"
        t0 = time.perf_counter()
        harvest("segment", str(d / "color"), "--out", str(seg), *wopt, "--resume", env=env, log=log)
        seg_s += time.perf_counter() - t0
        preds[name] = seg / "predictions.json"
        m = harvest("evaluate", str(preds[name]), "--gt", str(d / "annotations.json"), "--task", "segment",
                    "--out", str(out / f"eval_segment_{name}"), env=env, log=log)
        mm = json.loads((out / f"eval_segment_{name}" / "metrics.json").read_text())
        print(f"segment  set={name:4s} f1={fmt(mm.get('f1'))} precision={fmt(mm.get('precision'))} "
              f"recall={fmt(mm.get('recall'))} iou_mask={fmt(mm.get('iou_mask'))} ap50_mask={fmt(mm.get('ap50_mask'))} "
              f"(harvest evaluate --task segment, conf 0.5, IoU 0.5; {m.get('n_images', frames[name])} images)",
              flush=True)
    print(f"# segment: {seg_s:.0f} s for {sum(frames.values())} frames", flush=True)

    fruits_files: dict[tuple[str, str, str], Path] = {}
    for masks in ("pred", "gt"):
        for name, d in sets.items():
            p = preds[name] if masks == "pred" else d / "annotations.json"
            for var, opts in VARIANTS:
                f = out / f"fruits_{masks}_{var}_{name}.json"
                if not f.is_file():
                    harvest("model-fruits", str(d / "color"), "--depth-dir", str(d / "depth"), "--intrinsics",
                            str(d / "camera.yaml"), "--predictions", str(p), *opts, "--out", str(f), env=env, log=log)
                harvest("evaluate", str(f), "--gt", str(d / "fruits_gt.json"), "--task", "fruits", "--out",
                        str(out / f"eval_{masks}_{var}_{name}"), env=env, log=log)
                fruits_files[(masks, var, name)] = f
    print(f"# model-fruits + evaluate done ({time.perf_counter() - t_start:.0f} s so far)", flush=True)

    def outcomes(masks: str, var: str) -> list:
        res = []
        for name, d in sets.items():
            gt_p, pr_p = d / "fruits_gt.json", fruits_files[(masks, var, name)]
            ev = evaluate_fruits(parse_fruits(json.loads(gt_p.read_text()), path=gt_p),
                                 parse_fruits(json.loads(pr_p.read_text()), path=pr_p), pred_path=pr_p, gt_path=gt_p)
            # cross-check: the CLI's metrics.json holds the same per-set figure
            cli = json.loads((out / f"eval_{masks}_{var}_{name}" / "metrics.json").read_text())
            assert cli["centre_acc_5cm"] == ev.metrics["centre_acc_5cm"], (masks, var, name)
            res.extend((name, o) for o in ev.outcomes)
        return res

    bins = (("all", 0.0, np.inf),) + THESIS_DISTANCE_BINS
    summary: dict = {"settings": settings, "fruits": {}, "octree": {}, "plan": {}}
    for masks in ("pred", "gt"):
        outs = {var: outcomes(masks, var) for var, _ in VARIANTS}
        for var, _ in VARIANTS:
            for label, lo, hi in bins:
                sel = [o for _, o in outs[var] if lo <= o.distance_m < hi]
                r = summarise_outcomes(sel)
                summary["fruits"][f"{masks}/{var}/{label}"] = r
                print(f"fruits  masks={masks:4s} method={var:10s} bin={label:8s} n={r['n_fruits']:4d} "
                      f"matched={r['n_matched']:4d} centre_acc_5cm={fmt(r['centre_acc_5cm'])} "
                      f"orient_acc_10deg={fmt(r['orient_acc_10deg'])} (in cone: n={r['n_fruits_in_cone']} "
                      f"acc={fmt(r['orient_acc_10deg_in_cone'])}) "
                      f"centre_err={fmt(1000 * r['centre_err_mean_m'] if r['centre_err_mean_m'] is not None else None, '.1f')}"
                      f"±{fmt(1000 * r['centre_err_sd_m'] if r['centre_err_sd_m'] is not None else None, '.1f')} mm "
                      f"orient_err={fmt(r['orient_err_mean_deg'], '.1f')}±{fmt(r['orient_err_sd_deg'], '.1f')} deg",
                      flush=True)
        for other in ("lsq", "ransac"):
            for label, lo, hi in bins:
                h, o = [], []
                for (na, a), (nb, b), (nc, c) in zip(outs["hough-none"], outs[other], outs["ransac" if other == "lsq" else "lsq"]):
                    assert (na, a.key, a.index) == (nb, b.key, b.index) == (nc, c.key, c.index)
                    if a.matched and b.matched and c.matched and lo <= a.distance_m < hi:
                        h.append(a.centre_err_m)
                        o.append(b.centre_err_m)
                if h:
                    ratio = float(np.mean(o) / np.mean(h))
                    summary["fruits"][f"{masks}/ratio_{other}/{label}"] = ratio
                    print(f"fruits  masks={masks:4s} mean centre error {other}/hough bin={label:8s} n={len(h):4d} "
                          f"{1000 * np.mean(o):.1f}/{1000 * np.mean(h):.1f} mm = {ratio:.2f}x "
                          f"(median {np.median(o) / np.median(h):.2f}x; fruits all three methods matched)", flush=True)

    # -- 3. occupancy ----------------------------------------------------------------------------------------------
    from octree_accuracy import VOXEL_BINS, score_set

    occ_settings = [(mp, 0.5) for mp in args.min_points]
    for masks in ("pred", "gt"):
        total: dict = {s: {} for s in occ_settings}
        for name, d in sets.items():
            tallies, _, _ = score_set(d, predictions=preds[name] if masks == "pred" else d / "annotations.json",
                                      settings=occ_settings, max_range=1.5 if name != "far" else 2.0,
                                      voxel_bins=VOXEL_BINS)
            for s, per_bin in tallies.items():
                for b, t in per_bin.items():
                    acc = total[s].setdefault(b, [0, 0, 0, 0])
                    for k in range(4):
                        acc[k] += t[k]
        for (mp, band), per_bin in total.items():
            for b in ["all"] + [v[0] for v in VOXEL_BINS]:
                tp, npred, ngt, cls = per_bin[b]
                p, r = (tp / npred if npred else None), (tp / ngt if ngt else None)
                summary["octree"][f"{masks}/min_points{mp}/{b}"] = {"precision": p, "recall": r, "tp": tp,
                                                                    "predicted": npred, "true": ngt}
                print(f"octree  masks={masks:4s} min_points={mp:3d} voxel_bin={b:8s} precision={fmt(p)} recall={fmt(r)} "
                      f"class_acc={fmt(cls / tp if tp else None)} ({npred} predicted / {ngt} true voxels; count mode, "
                      f"5 cm, clearance 0, canopy band {band} m, frame by frame, all sets)", flush=True)

    # -- 4. harvest run on the recording -----------------------------------------------------------------------------
    from harvestcli.core.metrics.fruits import match_fruits
    from harvestcli.core.planning import PoseSource, load_robot
    from harvestcli.core.planning.collision import Obstacles, capsule_hits, segment_box_distance
    from harvestcli.core.planning.planner import camera_pose

    run_dir = out / "run_rec"
    t0 = time.perf_counter()
    rs = harvest("run", str(rec / "recording"), "--robot", str(rec / "robot.yaml"), "--out", str(run_dir), *wopt,
                 "--resume", env=env, log=log)
    run_s = time.perf_counter() - t0
    robot = load_robot(rec / "robot.yaml")
    poses = PoseSource(robot)
    gt_p, run_f = rec / "fruits_gt.json", run_dir / "fruits.json"
    gt_frames = {f.key: f for f in parse_fruits(json.loads(gt_p.read_text()), path=gt_p)}
    run_frames = {f.key: f for f in parse_fruits(json.loads(run_f.read_text()), path=run_f)}
    run_ids = {fr["key"]: [f["id"] for f in fr["fruits"] if f.get("status", "ok") == "ok"]
               for fr in json.loads(run_f.read_text())["frames"]}
    picks = {(p["key"], p["fruit_id"]): p for p in json.loads((run_dir / "plan.json").read_text())["picks"]}
    occ = {f["key"]: f["voxels"] for f in json.loads((rec / "occupancy_gt.json").read_text())["frames"]}
    stamps = {fr["key"]: fr.get("stamp_ns", 0) for fr in json.loads(gt_p.read_text())["frames"]}
    n_gt = n_matched = n_planned = free = strict = 0
    n_planned_all = sum(p["status"] == "planned" for p in picks.values())
    for key, g in gt_frames.items():
        g_ok = [f for f in g.fruits if f.ok]
        n_gt += len(g_ok)
        pr = run_frames.get(key)
        if pr is None:
            continue
        p_ok = [f for f in pr.fruits if f.ok]
        ids = run_ids[key]
        m = match_fruits(g_ok, p_ok, match_dist_m=MATCH_M)
        n_matched += len(m)
        T_base_cam = camera_pose(robot, poses.T_base_ee(key, stamps[key]))
        T_cam_base = np.linalg.inv(T_base_cam)
        vox = occ.get(key, [])
        c = np.array([v["center_m"] for v in vox], dtype=np.float64).reshape(-1, 3)
        h = np.array([v["size_m"] for v in vox], dtype=np.float64).reshape(-1, 1) / 2
        truth = Obstacles(tuple(range(len(c))), ("x",) * len(c), c - h, c + h)  # exact voxels, camera frame
        gc = np.array([f.center_m for f in g_ok]).reshape(-1, 3)
        gr = np.array([f.radius_m for f in g_ok])
        dist = segment_box_distance(gc, gc, truth.min_m, truth.max_m) - gr[:, None]  # (fruits, voxels)
        near_any = (dist < CLEARANCE_M).any(axis=0)
        for gi, pi in m.items():
            pick = picks.get((key, ids[pi]))
            if pick is None or pick["status"] != "planned":
                continue
            n_planned += 1
            a = np.asarray(pick["approach_axis"], dtype=np.float64)
            pre = np.asarray(pick["T_base_approach"], dtype=np.float64)[:3, 3]
            grasp = np.asarray(pick["T_base_grasp"], dtype=np.float64)[:3, 3]
            back = pre - a * robot.gripper_length_m
            p0 = T_cam_base[:3, :3] @ back + T_cam_base[:3, 3]
            p1 = T_cam_base[:3, :3] @ grasp + T_cam_base[:3, 3]
            hit = capsule_hits(p0[None], p1[None], robot.gripper_radius_m, truth)[0]
            free += not (hit & ~near_any).any()
            strict += not (hit & ~(dist[gi] < CLEARANCE_M)).any()
    rsett = (f"harvest run on a ROS2 MCAP recording, seed {args.seed + 3000}, {args.rec_frames} frames, canopy 0.4-0.8 m, "
             f"medium occlusion, per-frame octrees, weights {wname}; GT↔run fruits within {MATCH_M} m")
    summary["plan"] = {"gt_fruits": n_gt, "matched": n_matched, "planned": n_planned, "free_beyond_clearance": free,
                       "free_strict": strict, "run_planned_picks": n_planned_all, "run_counts": rs.get("counts"),
                       "run_s": run_s}
    print(f"plan  GT fruits matched by a run fruit: {n_matched}/{n_gt} = {fmt(n_matched / max(n_gt, 1))} ({rsett})")
    print(f"plan  GT fruits planned: {n_planned}/{n_gt} = {fmt(n_planned / max(n_gt, 1))} (run planned "
          f"{n_planned_all} picks in all, {n_planned_all - n_planned} of them on no GT fruit; {rsett})")
    print(f"plan  of those, chosen approach clear of the TRUE occupancy beyond {CLEARANCE_M} m of every true fruit: "
          f"{free}/{n_planned} = {fmt(free / max(n_planned, 1))}; beyond {CLEARANCE_M} m of the picked fruit only "
          f"(stricter): {strict}/{n_planned} = {fmt(strict / max(n_planned, 1))} (gripper capsule r="
          f"{robot.gripper_radius_m} m, length {robot.gripper_length_m} m; {rsett})")
    print(f"# harvest run: {run_s:.0f} s; total {time.perf_counter() - t_start:.0f} s", flush=True)
    (out / "e2e_summary.json").write_text(json.dumps(summary, indent=1, default=float))


if __name__ == "__main__":
    main()
