"""Pick planning (SPEC §4 "plan"): robot.yaml, base-frame poses, collision and reachability checks, pick order.

`run_plan` is the body of `harvest plan` (`plan_files` + its files); `plan_frame` + `finish_plan` let a pipeline plan frame by frame
(`harvest run`). NumPy only; mcap is imported inside `scene.write_scene_mcap`.
"""

from harvestcli.core.planning.api import PlanResult, PlanRun, PlanSummary, plan_files, run_plan
from harvestcli.core.planning.collision import Obstacles, capsule_hits, segment_box_distance, transform_boxes
from harvestcli.core.planning.inputs import (
    FruitFrame,
    PoseSource,
    fruits_from_doc,
    load_fruits,
    load_obstacles,
    obstacles_from_doc,
    obstacles_in_base,
)
from harvestcli.core.planning.planner import FruitTarget, Pick, camera_pose, finish_plan, plan_frame, plan_fruit
from harvestcli.core.planning.robot import RobotConfig, load_robot, robot_from_dict

__all__ = ["FruitFrame", "FruitTarget", "Obstacles", "Pick", "PlanResult", "PlanRun", "PlanSummary", "PoseSource", "RobotConfig",
           "camera_pose", "capsule_hits", "finish_plan", "fruits_from_doc", "load_fruits", "load_obstacles",
           "load_robot", "obstacles_from_doc", "obstacles_in_base", "plan_files", "plan_frame", "plan_fruit",
           "robot_from_dict", "run_plan", "segment_box_distance", "transform_boxes"]
