"""Pick planning: base-frame poses, collision, workspace and reachability checks per fruit, and the pick order.

Per frame (`plan_frame`, what `harvest run` calls once per frame) and per fruit:

    T_base_camera = T_base_ee · T_ee_gripper · T_gripper_camera           (the camera when the frame was taken)
    T_base_fruit  = T_base_camera · T_camera_fruit

Candidate approach axes: the fruit's own (third column of T_base_fruit), then rings of directions within
`approach_cone_rad` (±π/3) of it; only directions that come from the camera's side of the fruit
(axis · view ray > 0) are candidates, since nothing is known about the canopy behind a fruit. For each axis
(poses in `poses.py`) these checks, each reported:

    collision   the gripper's swept volume, a capsule of gripper_radius_m around the segment from
                (pre-grasp tip - axis·gripper_length_m) to the grasp tip, against the obstacle boxes
                (exact segment–box distance); `segment_blocked_by`: the bare approach segment pre-grasp → grasp
    workspace   grasp, pre-grasp and observation positions inside robot.yaml's workspace box
    reachable   ur5: the observation, pre-grasp and grasp flange poses have IK solutions within the joint
                limits, each the one nearest the previous (home → observe → pre-grasp → grasp), and the straight
                line pre-grasp → grasp stays on one IK branch (no joint moves more than 0.5 rad between 6
                steps); none: the flange positions lie within reach_m of the arm base
    view        (reported only) the line of sight from the observation pose to the fruit's surface

The fruit's own axis is used when it passes; otherwise the cone's passing axis with the smallest deviation
(ties: the lowest joint-space cost) is chosen and reported (`approach_source: cone`, `approach_deviation_rad`).
A fruit that passes with no axis is skipped with the reason of its own axis (blocked, outside_workspace,
unreachable, singular_approach).

Pick order and travel (`finish_plan`): each pick is home → observe → pre-grasp → grasp → pre-grasp (retreat)
→ home, as the thesis's robot does. Travel is the joint-space distance (Euclidean norm of the joint change, rad,
summed over these moves; arm: none uses the gripper tip's straight-line distance in metres instead). Every IK
solution is chosen from home, so with `return_home: true` each pick's travel does not depend on the order, and
the total is the same for every order: the order is then the one that minimises the travel between
consecutive picks as if the arm went straight from one pick's retreat to the next pick's observation pose
(what `return_home: false` executes), by nearest neighbour from home improved by 2-opt. Fruits seen in more
than one frame (base-frame centres closer than the larger radius) are planned once, as the first frame saw them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from harvestcli.core.errors import GeometryError
from harvestcli.core.planning import ur5
from harvestcli.core.planning.collision import Obstacles, capsule_hits
from harvestcli.core.planning.order import path_cost, plan_order
from harvestcli.core.planning.poses import cone_axes, frames_along
from harvestcli.core.planning.robot import RobotConfig

LINE_STEPS = 6
MAX_JOINT_STEP_RAD = 0.5
CONE_RINGS = 3
ROUND = 9


@dataclass(frozen=True, kw_only=True)
class FruitTarget:
    """One fruit of fruits.json, in the camera optical frame of its frame."""

    key: str
    stamp_ns: int
    fruit_id: Any
    annotation_id: Any = None
    status: str = "ok"
    reason: str = ""
    T_camera_fruit: np.ndarray
    radius_m: float
    center_m: np.ndarray | None = None  # fruits.json's center_m as written (build-octree's clearance spheres)


@dataclass(kw_only=True)
class Pick:
    """The plan of one fruit (a plan.json pick)."""

    key: str
    stamp_ns: int
    fruit_id: Any
    annotation_id: Any
    radius_m: float
    T_base_fruit: np.ndarray
    status: str = "skipped"
    reason: str = ""
    detail: str = ""
    order: int | None = None
    T_base_observe: np.ndarray | None = None  # camera optical frame at the observation pose
    T_base_approach: np.ndarray | None = None  # gripper tip frame at the pre-grasp pose
    T_base_grasp: np.ndarray | None = None  # gripper tip frame at the grasp
    joints_observe: np.ndarray | None = None
    joints_approach: np.ndarray | None = None
    joints_grasp: np.ndarray | None = None
    ik_solutions: int = 0
    collision: bool = False
    blocked_by: list[Any] = field(default_factory=list)
    segment_blocked_by: list[Any] = field(default_factory=list)
    own_blocked_by: list[Any] = field(default_factory=list)
    view_blocked_by: list[Any] = field(default_factory=list)
    approach_source: str | None = None
    approach_deviation_rad: float | None = None
    approach_axis: np.ndarray | None = None
    in_workspace: bool | None = None
    reachable: bool | None = None
    candidates_tried: int = 0
    travel: float | None = None  # this pick's home → … → home travel (rad for ur5, m for arm none)
    tip_points: np.ndarray | None = None  # (3, 3): observe, pre-grasp, grasp gripper-tip positions

    def to_json(self) -> dict[str, Any]:
        def mat(T: np.ndarray | None) -> list[list[float]] | None:
            return None if T is None else [[round(float(v), ROUND) for v in row] for row in T]

        def vec(v: np.ndarray | None) -> list[float] | None:
            return None if v is None else [round(float(x), ROUND) for x in v]

        return {
            "order": self.order, "fruit_id": self.fruit_id, "annotation_id": self.annotation_id, "key": self.key,
            "stamp_ns": self.stamp_ns, "status": self.status, "reason": self.reason, "detail": self.detail,
            "radius_m": round(float(self.radius_m), ROUND),
            "T_base_fruit": mat(self.T_base_fruit), "T_base_observe": mat(self.T_base_observe),
            "T_base_approach": mat(self.T_base_approach), "T_base_grasp": mat(self.T_base_grasp),
            "ik_joints_rad": vec(self.joints_grasp), "ik_joints_observe_rad": vec(self.joints_observe),
            "ik_joints_approach_rad": vec(self.joints_approach), "ik_solutions": self.ik_solutions,
            "collision": bool(self.collision), "blocked_by": list(self.blocked_by),
            "segment_blocked_by": list(self.segment_blocked_by), "own_blocked_by": list(self.own_blocked_by),
            "view_blocked_by": list(self.view_blocked_by), "approach_source": self.approach_source,
            "approach_deviation_rad": None if self.approach_deviation_rad is None
            else round(float(self.approach_deviation_rad), ROUND),
            "approach_axis": vec(self.approach_axis), "in_workspace": self.in_workspace,
            "reachable": self.reachable, "candidates_tried": self.candidates_tried,
            "travel": None if self.travel is None else round(float(self.travel), ROUND),
        }


def _ids(obstacles: Obstacles, mask: np.ndarray) -> list[Any]:
    return [obstacles.ids[i] for i in np.flatnonzero(mask)]


def camera_pose(robot: RobotConfig, T_base_ee: np.ndarray) -> np.ndarray:
    """T_base_camera = T_base_ee · T_ee_gripper · T_gripper_camera."""
    return np.asarray(T_base_ee, dtype=np.float64) @ robot.T_ee_gripper @ robot.T_gripper_camera


def _inside(points: np.ndarray, lo: np.ndarray | None, hi: np.ndarray | None) -> np.ndarray:
    if lo is None or hi is None:
        return np.ones(points.shape[:-1], dtype=bool)
    return np.all((points >= lo - 1e-12) & (points <= hi + 1e-12), axis=-1)


class _Evaluation:
    """All checks for K candidate axes of one fruit (arrays indexed by candidate)."""

    def __init__(self, robot: RobotConfig, *, centre: np.ndarray, radius: float, axes: np.ndarray,
                 T_base_gripper0: np.ndarray, T_base_camera0: np.ndarray, obstacles: Obstacles) -> None:
        r = robot
        k = len(axes)
        self.axes = axes
        grasp_tip = centre - axes * r.grasp_offset_m
        pre_tip = centre - axes * (radius + r.approach_distance_m)
        observe_cam = centre - axes * r.observe_distance_m
        self.T_grasp = frames_along(axes, grasp_tip, T_base_gripper0[:3, 0])
        self.T_approach = frames_along(axes, pre_tip, T_base_gripper0[:3, 0])
        self.T_observe = frames_along(axes, observe_cam, T_base_camera0[:3, 0])
        inv_ee_gripper = np.linalg.inv(r.T_ee_gripper)
        self.E_grasp = self.T_grasp @ inv_ee_gripper  # flange poses
        self.E_approach = self.T_approach @ inv_ee_gripper
        self.E_observe = self.T_observe @ np.linalg.inv(r.T_ee_camera)
        observe_tip = (self.E_observe @ r.T_ee_gripper)[:, :3, 3]
        self.tips = np.stack([observe_tip, pre_tip, grasp_tip], axis=1)  # (K, 3, 3)
        if len(obstacles):
            back = pre_tip - axes * r.gripper_length_m
            self.capsule = capsule_hits(back, grasp_tip, r.gripper_radius_m, obstacles)
            self.segment = capsule_hits(pre_tip, grasp_tip, 0.0, obstacles)
            self.view = capsule_hits(observe_cam, centre - axes * radius, 0.0, obstacles)
        else:
            self.capsule = self.segment = self.view = np.zeros((k, 0), dtype=bool)
        self.free = ~self.capsule.any(axis=1)
        positions = np.concatenate([self.tips, observe_cam[:, None]], axis=1)
        self.in_workspace = _inside(positions, r.workspace_min_m, r.workspace_max_m).all(axis=1)
        self.reachable = np.zeros(k, dtype=bool)
        self.line_ok = np.zeros(k, dtype=bool)
        self.joints = np.full((k, 3, 6), np.nan)
        self.solutions = np.zeros(k, dtype=int)
        self.cost = np.full(k, np.inf)

    def check_reach(self, robot: RobotConfig, idx: np.ndarray) -> None:
        """Fill reachability (and joints, travel) for the candidates idx."""
        if len(idx) == 0:
            return
        r = robot
        T_arm_base = np.linalg.inv(r.T_base_arm)
        if r.arm == "none":
            flanges = np.stack([self.E_observe[idx], self.E_approach[idx], self.E_grasp[idx]], axis=1)
            pos = np.einsum("ij,...j->...i", T_arm_base[:3, :3], flanges[..., :3, 3]) + T_arm_base[:3, 3]
            ok = np.ones(len(idx), dtype=bool) if r.reach_m is None else \
                np.all(np.linalg.norm(pos, axis=-1) <= r.reach_m, axis=1)
            self.reachable[idx] = ok
            self.line_ok[idx] = ok
            return
        limits = r.joint_limits_rad
        n = len(idx)
        home = np.broadcast_to(r.home_joints, (n, 6))
        # every pose in one IK call: observe, pre-grasp, then LINE_STEPS steps of the straight line to the grasp
        line = np.repeat(self.E_approach[idx][:, None], LINE_STEPS, axis=1)
        u = (np.arange(1, LINE_STEPS + 1) / LINE_STEPS)[None, :, None]
        line[:, :, :3, 3] = (1 - u) * self.E_approach[idx][:, None, :3, 3] + u * self.E_grasp[idx][:, None, :3, 3]
        poses = np.concatenate([self.E_observe[idx][:, None], self.E_approach[idx][:, None], line], axis=1)
        sols, valid = ur5.inverse_all(T_arm_base @ poses.reshape(-1, 4, 4))
        sols = sols.reshape(n, LINE_STEPS + 2, 8, 6)
        valid = valid.reshape(n, LINE_STEPS + 2, 8)
        q_obs, ok_obs, _ = ur5.nearest_solutions(sols[:, 0], valid[:, 0], reference=home, limits=limits)
        q_app, ok_app, _ = ur5.nearest_solutions(sols[:, 1], valid[:, 1],
                                                 reference=np.where(ok_obs[:, None], q_obs, home), limits=limits)
        ok = ok_obs & ok_app
        # the straight line pre-grasp → grasp: each step's IK nearest the previous, no big joint jumps
        prev = np.where(ok_app[:, None], q_app, home)
        line_ok = ok.copy()
        n_sol = np.zeros(n, dtype=int)
        for s in range(1, LINE_STEPS + 1):
            q, found, count = ur5.nearest_solutions(sols[:, s + 1], valid[:, s + 1], reference=prev, limits=limits)
            step = np.abs(np.where(found[:, None], q, prev) - prev).max(axis=1)
            if s == LINE_STEPS:
                ok = ok & found
                n_sol = count
            line_ok &= found & (step <= MAX_JOINT_STEP_RAD)
            prev = np.where(found[:, None], q, prev)
        q_grasp = prev
        self.reachable[idx] = ok
        self.line_ok[idx] = line_ok
        self.solutions[idx] = n_sol
        self.joints[idx, 0], self.joints[idx, 1], self.joints[idx, 2] = q_obs, q_app, q_grasp
        d = lambda a, b: np.linalg.norm(a - b, axis=1)  # noqa: E731
        travel = d(home, q_obs) + d(q_obs, q_app) + 2 * d(q_app, q_grasp) + d(q_app, home)
        self.cost[idx] = np.where(ok & line_ok, travel, np.inf)

    def passes(self) -> np.ndarray:
        return self.free & self.in_workspace & self.reachable & self.line_ok


def _tip_travel(tips: np.ndarray, home_tip: np.ndarray) -> float:
    obs, pre, grasp = tips
    return float(np.linalg.norm(obs - home_tip) + np.linalg.norm(pre - obs) + 2 * np.linalg.norm(grasp - pre)
                 + np.linalg.norm(home_tip - pre))


def home_tip(robot: RobotConfig, T_base_ee: np.ndarray | None = None) -> np.ndarray:
    """The gripper tip at home: FK(home_joints) for ur5; for arm none the tip at the given (capture) pose."""
    if robot.arm == "ur5":
        return (robot.T_base_arm @ ur5.forward(robot.home_joints) @ robot.T_ee_gripper)[:3, 3]
    if T_base_ee is None:
        return np.zeros(3)
    return (np.asarray(T_base_ee) @ robot.T_ee_gripper)[:3, 3]


def plan_fruit(robot: RobotConfig, *, target: FruitTarget, T_base_ee: np.ndarray,
               obstacles: Obstacles) -> Pick:
    """Plan one fruit against obstacles already in the base frame."""
    T_base_camera = camera_pose(robot, T_base_ee)
    T_base_fruit = T_base_camera @ target.T_camera_fruit
    pick = Pick(key=target.key, stamp_ns=target.stamp_ns, fruit_id=target.fruit_id,
                annotation_id=target.annotation_id, radius_m=target.radius_m, T_base_fruit=T_base_fruit)
    if target.status != "ok":
        pick.reason = "rejected"
        pick.detail = f"model-fruits rejected it: {target.reason}" if target.reason else "model-fruits rejected it"
        return pick
    centre = T_base_fruit[:3, 3]
    own = T_base_fruit[:3, 2]
    axes, deviation = cone_axes(own, x_ref=T_base_fruit[:3, 0], cone_rad=robot.approach_cone_rad, rings=CONE_RINGS)
    view_ray = centre - T_base_camera[:3, 3]
    view_ray /= max(np.linalg.norm(view_ray), 1e-12)
    keep = np.r_[True, axes[1:] @ view_ray > 1e-9]
    axes, deviation = axes[keep], deviation[keep]
    T_base_gripper0 = T_base_ee @ robot.T_ee_gripper
    ev = _Evaluation(robot, centre=centre, radius=target.radius_m, axes=axes, T_base_gripper0=T_base_gripper0,
                     T_base_camera0=T_base_camera, obstacles=obstacles)
    ev.check_reach(robot, np.array([0]))
    passes = ev.passes()
    pick.own_blocked_by = _ids(obstacles, ev.capsule[0])
    chosen = 0 if passes[0] else None
    tried = 1
    if chosen is None and len(axes) > 1:
        rest = np.flatnonzero(ev.free & ev.in_workspace)
        rest = rest[rest > 0]
        ev.check_reach(robot, rest)
        passes = ev.passes()
        tried = len(axes)
        ok = np.flatnonzero(passes)
        if len(ok):
            cost = ev.cost[ok] if robot.arm == "ur5" else np.array(
                [_tip_travel(ev.tips[i], home_tip(robot, T_base_ee)) for i in ok])
            chosen = int(ok[np.lexsort((cost, deviation[ok]))[0]])
    pick.candidates_tried = tried
    show = 0 if chosen is None else chosen
    pick.T_base_observe, pick.T_base_approach, pick.T_base_grasp = ev.T_observe[show], ev.T_approach[show], ev.T_grasp[show]
    pick.approach_axis = axes[show]
    pick.tip_points = ev.tips[show]
    pick.view_blocked_by = _ids(obstacles, ev.view[show])
    pick.segment_blocked_by = _ids(obstacles, ev.segment[show])
    pick.blocked_by = _ids(obstacles, ev.capsule[show])
    pick.collision = bool(ev.capsule[show].any())
    pick.in_workspace = bool(ev.in_workspace[show])
    pick.reachable = bool(ev.reachable[show] and ev.line_ok[show])
    if chosen is not None:
        pick.status = "planned"
        pick.approach_source = "fruit" if chosen == 0 else "cone"
        pick.approach_deviation_rad = float(deviation[chosen])
        if robot.arm == "ur5":
            pick.joints_observe, pick.joints_approach, pick.joints_grasp = ev.joints[chosen]
            pick.ik_solutions = int(ev.solutions[chosen])
            pick.travel = float(ev.cost[chosen])
        else:
            pick.travel = _tip_travel(ev.tips[chosen], home_tip(robot, T_base_ee))
        if chosen != 0:
            why = _why(ev, 0, obstacles)
            pick.detail = f"own approach {why}; took one {math.degrees(deviation[chosen]):.0f}° off it"
        return pick
    pick.reason = ("blocked" if not ev.free[0] else "outside_workspace" if not ev.in_workspace[0]
                   else "unreachable" if not ev.reachable[0] else "singular_approach")
    n_alt = len(axes) - 1
    alt = ""
    if n_alt:
        sel = np.arange(1, len(axes))
        alt = (f"; none of {n_alt} approaches within ±{math.degrees(robot.approach_cone_rad):.0f}° passes "
               f"({int((~ev.free[sel]).sum())} blocked, {int((ev.free[sel] & ~ev.in_workspace[sel]).sum())} outside "
               f"the workspace, {int((ev.free[sel] & ev.in_workspace[sel] & ~(ev.reachable[sel] & ev.line_ok[sel])).sum())}"
               " unreachable)")
    pick.detail = f"own approach {_why(ev, 0, obstacles)}{alt}"
    return pick


def _why(ev: _Evaluation, i: int, obstacles: Obstacles) -> str:
    if not ev.free[i]:
        return "blocked by obstacle " + ", ".join(str(x) for x in _ids(obstacles, ev.capsule[i]))
    if not ev.in_workspace[i]:
        return "leaves the workspace"
    if not ev.reachable[i]:
        return "beyond the arm's reach or joint limits"
    return "passes a singularity on the straight line to the grasp"


def plan_frame(robot: RobotConfig, *, targets: list[FruitTarget], T_base_ee: np.ndarray,
               obstacles: Obstacles) -> list[Pick]:
    """Plan the fruits of one frame (obstacles in the base frame). Order comes later, in `finish_plan`."""
    if robot.T_ee_gripper is None or robot.T_gripper_camera is None:
        raise GeometryError("T_ee_gripper / T_gripper_camera unknown: give them in robot.yaml or on the tf topic")
    return [plan_fruit(robot, target=t, T_base_ee=T_base_ee, obstacles=obstacles) for t in targets]


def _dedupe(picks: list[Pick]) -> None:
    kept: list[Pick] = []
    for p in picks:
        if p.status != "planned":
            continue
        c = p.T_base_fruit[:3, 3]
        for q in kept:
            if q.key != p.key and np.linalg.norm(c - q.T_base_fruit[:3, 3]) < max(p.radius_m, q.radius_m):
                p.status, p.reason = "skipped", "duplicate"
                p.detail = f"the same fruit as {q.key} fruit {q.fruit_id} (centres {np.linalg.norm(c - q.T_base_fruit[:3, 3]) * 100:.1f} cm apart)"
                break
        else:
            kept.append(p)


def finish_plan(robot: RobotConfig, picks: list[Pick], *, obstacles: Obstacles | None = None,
                frames: list[dict[str, Any]] | None = None, home_T_base_ee: np.ndarray | None = None,
                dedupe: bool = True) -> dict[str, Any]:
    """Drop duplicates, order the planned picks and build the plan.json document. `dedupe=False` when the frames
    are independent scenes (a fruit cannot be seen twice; coinciding base-frame centres are different fruits)."""
    if dedupe:
        _dedupe(picks)
    planned = [p for p in picks if p.status == "planned"]
    n = len(planned)
    ur = robot.arm == "ur5"
    h_tip = home_tip(robot, home_T_base_ee)
    if ur:
        home = robot.home_joints
        obs = np.array([p.joints_observe for p in planned]).reshape(n, 6)
        app = np.array([p.joints_approach for p in planned]).reshape(n, 6)
    else:
        home = h_tip
        obs = np.array([p.tip_points[0] for p in planned]).reshape(n, 3)
        app = np.array([p.tip_points[1] for p in planned]).reshape(n, 3)
    start = np.linalg.norm(obs - home, axis=1)
    end = np.linalg.norm(app - home, axis=1)
    between = np.linalg.norm(app[:, None, :] - obs[None, :, :], axis=2)
    order, nn_cost, opt_cost = plan_order(start=start, between=between, end=end)
    for rank, i in enumerate(order, start=1):
        planned[i].order = rank
    if not ur:  # one home for all frames: the tip at the first frame's capture pose
        for p in planned:
            p.travel = _tip_travel(p.tip_points, h_tip)
    travel = np.array([p.travel for p in planned], dtype=np.float64)
    internal = travel - start - end  # observe → pre-grasp → grasp → pre-grasp
    if robot.return_home:
        total = float(travel.sum())
    else:
        total = float(internal.sum()) + path_cost(order, start=start, between=between, end=end)
    # the gripper tip's path, straight segments between the waypoints, in the order executed
    tip_len = 0.0
    prev = h_tip
    for i in order:
        o, a, g = planned[i].tip_points
        tip_len += float(np.linalg.norm(o - prev) + np.linalg.norm(a - o) + 2 * np.linalg.norm(g - a))
        if robot.return_home:
            tip_len += float(np.linalg.norm(h_tip - a))
            prev = h_tip
        else:
            prev = a
    if order and not robot.return_home:
        tip_len += float(np.linalg.norm(h_tip - prev))
    by_reason: dict[str, int] = {}
    for p in picks:
        if p.status != "planned":
            by_reason[p.reason] = by_reason.get(p.reason, 0) + 1
    picks_sorted = sorted(picks, key=lambda p: (p.order is None, p.order or 0))
    unit = "rad" if ur else "m"
    summary = {
        "fruits": len(picks), "planned": n, "skipped": len(picks) - n,
        "by_status": {"planned": n, "skipped": len(picks) - n},
        "by_reason": dict(sorted(by_reason.items())),
        "approach_from_cone": sum(1 for p in planned if p.approach_source == "cone"),
        "own_approach_blocked": sum(1 for p in picks if p.own_blocked_by),
        "arm": robot.arm, "return_home": robot.return_home,
        f"path_length_{unit}": round(total, 6),
        "path_length_m" if ur else "tip_path_length_m": round(tip_len, 6),
        "path_metric": ("joint-space distance (rad, Euclidean norm of joint changes) of home → observe → pre-grasp → "
                        "grasp → pre-grasp → home per pick" if ur else
                        "gripper-tip straight-line distance (m) of home → observe → pre-grasp → grasp → pre-grasp → "
                        "home per pick") + ("" if robot.return_home else ", going straight from pick to pick"),
        "order_cost_nearest_neighbour": round(nn_cost, 6), "order_cost_2opt": round(opt_cost, 6),
        "order_metric": "travel between consecutive picks (pre-grasp of one → observation of the next) plus home "
                        "→ first and last → home" + (
                            "; with return_home every order has the same path_length" if robot.return_home else ""),
        "obstacles": 0 if obstacles is None else len(obstacles),
    }
    doc: dict[str, Any] = {"frame_id": robot.base_frame, "picks": [p.to_json() for p in picks_sorted],
                           "summary": summary}
    if frames is not None:
        doc["frames"] = frames
    return doc


__all__ = ["FruitTarget", "Pick", "camera_pose", "finish_plan", "home_tip", "plan_fruit", "plan_frame"]
