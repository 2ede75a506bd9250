"""Plan on a synthetic data set with obstacles from build-octree; check the plans against the true occupancy.

    python3 benchmarks/plan_bench.py [--frames 4] [--seed 11] [--size 640x480] [--distance 0.4-0.8]

Synth frames are independent scenes, so each frame is planned on its own (its fruits_gt fruits against the
obstacle boxes build-octree found in that frame, `--per-frame`), as `harvest run` will. Figures printed:
- planned: share of ground-truth fruits whose plan status is `planned`;
- collision-free in truth: of those, the share whose chosen approach capsule (gripper radius, pre-grasp →
  grasp) touches none of the frame's true leaf/branch voxels (occupancy_gt.json, voxels as boxes mapped to the
  base frame) that lie farther than build-octree's clearance (0.10 m) from every fruit's surface (the voxels
  a perfect obstacle model would hold), and the same share for the fruits' own straight approach ignoring obstacles (the baseline);
- stricter: voxels near other fruits count too (only those within 0.10 m of the picked fruit are excused);
- the planned share when the true voxels (beyond the clearance of every fruit) are the obstacles: what a
  perfect obstacle model would leave pickable;
- ms per fruit for planning (absolute, this machine; noisy).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

CLEARANCE_M = 0.10  # build-octree's default: voxels this close to a fruit's surface are not obstacles


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=4)
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--size", default="640x480")
    ap.add_argument("--distance", default="0.4-0.8")
    args = ap.parse_args()

    from harvestcli.core.names import file_safe
    from harvestcli.core.planning import (
        Obstacles,
        PoseSource,
        finish_plan,
        load_fruits,
        load_obstacles,
        load_robot,
        obstacles_in_base,
        plan_frame,
    )
    from harvestcli.core.planning.collision import capsule_hits, segment_box_distance, transform_boxes
    from harvestcli.core.planning.planner import camera_pose

    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp) / "synth"
        harvest = [sys.executable, "-m", "harvestcli"]
        subprocess.run(harvest + ["synth", "--out", str(d), "--frames", str(args.frames), "--seed", str(args.seed),
                                  "--size", args.size, "--distance", args.distance, "--no-progress"], check=True,
                       stdout=subprocess.DEVNULL)
        ws = Path(tmp) / "ws"
        subprocess.run(harvest + ["build-octree", str(d / "annotations.json"), "--predictions",
                                  str(d / "annotations.json"), "--depth-dir", str(d / "depth"), "--intrinsics",
                                  str(d / "camera.yaml"), "--fruits", str(d / "fruits_gt.json"), "--per-frame",
                                  "--out", str(ws), "--no-progress"], check=True, stdout=subprocess.DEVNULL)
        robot = load_robot(d / "robot.yaml")
        poses = PoseSource(robot)
        frames = load_fruits(d / "fruits_gt.json")
        occ = {f["key"]: f["voxels"] for f in json.loads((d / "occupancy_gt.json").read_text())["frames"]}
        n_fruits = n_planned = free_truth = own_free_truth = n_boxes = oracle_planned = strict_free = 0
        t_plan = 0.0
        for fr in frames:
            T_base_ee = poses.T_base_ee(fr.key, fr.stamp_ns)
            ob_file = load_obstacles(ws / "frames" / file_safe(fr.key) / "octree.json")
            ob, _ = obstacles_in_base(ob_file, robot=robot, poses=poses, frames=[fr])
            n_boxes += len(ob)
            t0 = time.perf_counter()
            picks = plan_frame(robot, targets=fr.targets, T_base_ee=T_base_ee, obstacles=ob)
            finish_plan(robot, picks, obstacles=ob, home_T_base_ee=T_base_ee)
            t_plan += time.perf_counter() - t0
            vox = occ.get(fr.key, [])
            c = np.array([v["center_m"] for v in vox]).reshape(-1, 3)
            h = np.array([v["size_m"] for v in vox]).reshape(-1, 1) / 2
            truth = transform_boxes(Obstacles(tuple(range(len(c))), ("x",) * len(c), c - h, c + h),
                                    camera_pose(robot, T_base_ee))
            n_fruits += len(picks)
            # oracle: the true voxels beyond the clearance of every fruit as the obstacles
            centres = np.array([p.T_base_fruit[:3, 3] for p in picks]).reshape(-1, 3)
            radii = np.array([p.radius_m for p in picks])
            if len(truth) and len(centres):
                dist = segment_box_distance(centres, centres, truth.min_m, truth.max_m) - radii[:, None]
                keep = ~(dist < CLEARANCE_M).any(axis=0)
            else:
                keep = np.ones(len(truth), dtype=bool)
            kept = Obstacles(tuple(np.flatnonzero(keep).tolist()), ("x",) * int(keep.sum()), truth.min_m[keep],
                             truth.max_m[keep])
            oracle = plan_frame(robot, targets=fr.targets, T_base_ee=T_base_ee, obstacles=kept)
            oracle_planned += sum(p.status == "planned" for p in oracle)
            for p in picks:
                if p.status != "planned":
                    continue
                n_planned += 1
                a = p.approach_axis
                back = p.T_base_approach[:3, 3] - a * robot.gripper_length_m
                c0 = p.T_base_fruit[:3, 3]
                # the true voxels beyond the clearance around this fruit (what build-octree keeps)
                near = segment_box_distance(c0[None], c0[None], truth.min_m, truth.max_m)[0] < p.radius_m + CLEARANCE_M
                hit = capsule_hits(back[None], p.T_base_grasp[:3, 3][None], robot.gripper_radius_m, truth)[0]
                free_truth += not (hit & keep).any()
                strict_free += not (hit & ~near).any()
                own = p.T_base_fruit[:3, 2]
                pre = c0 - own * (p.radius_m + robot.approach_distance_m)
                hit0 = capsule_hits((pre - own * robot.gripper_length_m)[None], c0[None], robot.gripper_radius_m,
                                    truth)[0] & keep
                own_free_truth += not hit0.any()
        settings = f"frames={args.frames} seed={args.seed} size={args.size} distance={args.distance}"
        print(f"plan planned share: {n_planned}/{n_fruits} = {n_planned / max(n_fruits, 1):.3f} ({settings}, "
              f"{n_boxes} obstacle boxes)")
        print(f"plan collision-free in true occupancy beyond 0.10 m of every fruit (chosen approach): {free_truth}/"
              f"{n_planned} = {free_truth / max(n_planned, 1):.3f}; own straight approach of the same fruits: "
              f"{own_free_truth}/{n_planned} = {own_free_truth / max(n_planned, 1):.3f} ({settings})")
        print(f"plan collision-free in true occupancy beyond 0.10 m of its own fruit only (stricter): {strict_free}/"
              f"{n_planned} = {strict_free / max(n_planned, 1):.3f} ({settings})")
        print(f"plan planned share with the true voxels (beyond the clearance) as obstacles: {oracle_planned}/"
              f"{n_fruits} = {oracle_planned / max(n_fruits, 1):.3f} ({settings})")
        print(f"plan time: {1000 * t_plan / max(n_fruits, 1):.1f} ms per fruit ({settings}; absolute, noisy)")


if __name__ == "__main__":
    main()
