"""The body of `harvest plan`: files in, plan.json document out (`plan_files`), written with its summary (`run_plan`)."""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from harvestcli.core.planning.collision import Obstacles
from harvestcli.core.planning.inputs import FruitFrame, PoseSource, load_fruits, load_obstacles, obstacles_in_base
from harvestcli.core.planning.planner import Pick, camera_pose, finish_plan, plan_frame
from harvestcli.core.planning.robot import RobotConfig, load_robot
from harvestcli.core.progress import ProgressFn


@dataclass
class PlanResult:
    doc: dict[str, Any]
    robot: RobotConfig
    obstacles: Obstacles  # in the base frame
    frames: list[FruitFrame]


def prepare_robot(cfg: RobotConfig, poses: PoseSource, *, stamp_ns: int, frame_id: str | None) -> RobotConfig:
    """Fill what robot.yaml may leave to the data: T_ee_gripper / T_gripper_camera from the tf topic (they are
    fixed; read at `stamp_ns`), camera_frame from the fruits' frame_id. Updates `poses.robot` too."""
    if cfg.T_ee_gripper is None or cfg.T_gripper_camera is None:  # from the tf topic; they are fixed
        T_eg, T_gc = poses.fixed_transforms(stamp_ns)
        cfg = dataclasses.replace(cfg, T_ee_gripper=T_eg, T_gripper_camera=T_gc)
        poses.robot = cfg
    if cfg.camera_frame is None and frame_id:
        cfg = dataclasses.replace(cfg, camera_frame=frame_id or None)
        poses.robot = cfg
    return cfg


def frame_doc(cfg: RobotConfig, *, key: str, stamp_ns: int, T_base_ee: np.ndarray) -> dict[str, Any]:
    """plan.json's entry for one frame: its flange and camera poses."""
    return {"key": key, "stamp_ns": stamp_ns, "T_base_ee": [[round(float(v), 9) for v in row] for row in T_base_ee],
            "T_base_camera": [[round(float(v), 9) for v in row] for row in camera_pose(cfg, T_base_ee)]}


def plan_files(*, fruits: str | os.PathLike[str], robot: str | os.PathLike[str],
               obstacles: str | os.PathLike[str] | None = None, recording: str | os.PathLike[str] | None = None,
               progress: ProgressFn | None = None) -> PlanResult:
    """Plan every fruit of a fruits.json against an octree.json's obstacles with a robot.yaml."""
    cfg = load_robot(robot)
    frames = load_fruits(fruits)
    poses = PoseSource(cfg, recording=Path(recording) if recording is not None else None)
    cfg = prepare_robot(cfg, poses, stamp_ns=frames[0].stamp_ns if frames else 0,
                        frame_id=frames[0].frame_id if frames else None)
    obs_base, obs_frame = Obstacles.empty(), "none"
    if obstacles is not None:
        obs_base, obs_frame = obstacles_in_base(load_obstacles(obstacles), robot=cfg, poses=poses, frames=frames)
    picks: list[Pick] = []
    frame_docs = []
    first_ee: np.ndarray | None = None
    wrap = progress or (lambda it, total, stage: iter(it))
    for fr in wrap(frames, len(frames), "plan"):
        T_base_ee = poses.T_base_ee(fr.key, fr.stamp_ns)
        if first_ee is None:
            first_ee = T_base_ee
        picks.extend(plan_frame(cfg, targets=fr.targets, T_base_ee=T_base_ee, obstacles=obs_base))
        frame_docs.append(frame_doc(cfg, key=fr.key, stamp_ns=fr.stamp_ns, T_base_ee=T_base_ee))
    doc = finish_plan(cfg, picks, obstacles=obs_base, frames=frame_docs, home_T_base_ee=first_ee)
    doc["summary"]["frames"] = len(frames)
    doc["summary"]["obstacles_frame"] = obs_frame
    # robot.yaml lists per-frame poses but not these frames' keys (fruits of another recording?): say so
    doc["summary"]["frames_posed_by_fallback"] = len(poses.fallback_keys)
    return PlanResult(doc=doc, robot=cfg, obstacles=obs_base, frames=frames)


@dataclass(frozen=True, kw_only=True)
class PlanSummary:
    """What `harvest plan` reports (`--json` prints `as_dict()`): plan.json's summary and where the files went."""

    plan: dict[str, Any]  # plan.json's "summary" as finish_plan and plan_files write it (its keys depend on the arm)
    out: str
    mcap_out: str | None

    def as_dict(self) -> dict[str, Any]:
        return {**self.plan, "out": self.out, "mcap_out": self.mcap_out}


@dataclass(frozen=True)
class PlanRun:
    result: PlanResult
    summary: PlanSummary


def run_plan(*, fruits: str | os.PathLike[str], robot: str | os.PathLike[str], out: str | os.PathLike[str],
             obstacles: str | os.PathLike[str] | None = None, recording: str | os.PathLike[str] | None = None,
             mcap_out: str | os.PathLike[str] | None = None,
             progress: ProgressFn | None = None) -> PlanRun:
    """`plan_files`, then plan.json at `out` (atomic) and, with `mcap_out`, the plan as a Foxglove SceneUpdate."""
    from harvestcli.core.atomic import write_json

    result = plan_files(fruits=fruits, robot=robot, obstacles=obstacles, recording=recording, progress=progress)
    write_json(Path(out), result.doc, indent=1)
    if mcap_out is not None:
        from harvestcli.core.planning.scene import write_scene_mcap

        stamp = result.frames[0].stamp_ns if result.frames else 0
        write_scene_mcap(Path(mcap_out), result.doc, result.obstacles, stamp_ns=stamp)
    summary = PlanSummary(plan=dict(result.doc["summary"]), out=str(out), mcap_out=str(mcap_out) if mcap_out else None)
    return PlanRun(result=result, summary=summary)


__all__ = ["PlanResult", "PlanRun", "PlanSummary", "frame_doc", "plan_files", "prepare_robot", "run_plan"]
