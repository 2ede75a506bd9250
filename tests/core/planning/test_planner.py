import math

import numpy as np
import pytest

from harvestcli.core.errors import InputError
from harvestcli.core.geometry.transforms import rot_y, rot_z, transform_from
from harvestcli.core.planning import (
    FruitTarget,
    Obstacles,
    camera_pose,
    finish_plan,
    obstacles_from_doc,
    plan_frame,
    plan_fruit,
    robot_from_dict,
)
from harvestcli.core.planning.order import nearest_neighbour, path_cost, plan_order, two_opt
from harvestcli.core.planning.planner import home_tip

R_FORWARD = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # flange z = base +x, camera x = -y


def _robot(**over):
    data = {
        "arm": "none", "T_ee_gripper": transform_from(np.eye(3), [0, 0, 0.15]).tolist(),
        "T_gripper_camera": transform_from(np.eye(3), [0, -0.07, -0.06]).tolist(),
        "T_base_ee": transform_from(R_FORWARD, [0.0, 0.0, 0.5]).tolist(),
        "observe_distance_m": 0.4, "approach_distance_m": 0.1, "gripper_radius_m": 0.04, "gripper_length_m": 0.15,
    }
    data.update(over)
    return robot_from_dict(data)


def _fruit(center_cam, *, axis_angles=(0.0, 0.0), fid=1, key="k0", radius=0.04, status="ok"):
    T = np.eye(4)
    T[:3, :3] = rot_z(axis_angles[0]) @ rot_y(axis_angles[1])
    T[:3, 3] = center_cam
    return FruitTarget(key=key, stamp_ns=0, fruit_id=fid, T_camera_fruit=T, radius_m=radius, status=status)


def test_transform_chain_with_hand_made_poses():
    # flange 0.5 up, looking along base +x; tool 0.15 out; camera 0.07 above the tool tip, 0.06 behind it
    robot = _robot()
    T_base_ee = transform_from(R_FORWARD, [0.1, 0.2, 0.5])
    target = _fruit([0.0, 0.0, 0.5])  # straight ahead of the camera, 0.5 m
    pick = plan_fruit(robot, target=target, T_base_ee=T_base_ee, obstacles=Obstacles.empty())
    # camera: flange + 0.15 - 0.06 along base x, 0.07 "up" (camera -y = base +z)
    cam = camera_pose(robot, T_base_ee)
    assert np.allclose(cam[:3, 3], [0.1 + 0.09, 0.2, 0.5 + 0.07])
    assert np.allclose(pick.T_base_fruit[:3, 3], [0.19 + 0.5, 0.2, 0.57])
    expected = T_base_ee @ robot.T_ee_gripper @ robot.T_gripper_camera @ target.T_camera_fruit
    assert np.allclose(pick.T_base_fruit, expected, atol=1e-12)
    # the fruit's approach axis (camera +z) is base +x
    assert np.allclose(pick.T_base_fruit[:3, 2], [1.0, 0.0, 0.0])
    # observation: the camera 0.4 m before the centre on the axis, looking at it
    obs = pick.T_base_observe
    assert np.allclose(obs[:3, 3], [0.69 - 0.4, 0.2, 0.57])
    assert np.allclose(obs[:3, 2], [1.0, 0.0, 0.0])
    # grasp at the centre, pre-grasp radius + 0.1 before it, both with z along the axis
    assert np.allclose(pick.T_base_grasp[:3, 3], [0.69, 0.2, 0.57])
    assert np.allclose(pick.T_base_approach[:3, 3], [0.69 - 0.14, 0.2, 0.57])
    assert np.allclose(pick.T_base_grasp[:3, 2], [1.0, 0.0, 0.0])
    for T in (obs, pick.T_base_grasp, pick.T_base_approach):
        assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3)) and np.linalg.det(T[:3, :3]) > 0
    assert pick.status == "planned" and pick.approach_source == "fruit"


def test_tilted_axis_observation_aims_at_the_centre():
    robot = _robot()
    T_base_ee = transform_from(R_FORWARD, [0.0, 0.0, 0.5])
    target = _fruit([0.05, -0.02, 0.45], axis_angles=(0.7, 0.4))
    pick = plan_fruit(robot, target=target, T_base_ee=T_base_ee, obstacles=Obstacles.empty())
    c = pick.T_base_fruit[:3, 3]
    o = pick.T_base_observe
    assert np.isclose(np.linalg.norm(c - o[:3, 3]), 0.4)
    assert np.allclose((c - o[:3, 3]) / 0.4, o[:3, 2])
    assert np.allclose(o[:3, 2], pick.T_base_fruit[:3, 2])


def _wall_in_front(c, *, half=0.03, gap=0.08, extent=0.03):
    """A small box on the fruit's -x side, between pre-grasp and fruit (axis = +x)."""
    lo = np.array([c[0] - gap - 0.02, c[1] - extent, c[2] - extent])
    hi = np.array([c[0] - gap + 0.0, c[1] + extent, c[2] + extent])
    return lo, hi


def test_blocked_approach_takes_a_free_one_within_the_cone():
    robot = _robot()
    T_base_ee = transform_from(R_FORWARD, [0.0, 0.0, 0.5])
    target = _fruit([0.0, 0.0, 0.5])
    free = plan_fruit(robot, target=target, T_base_ee=T_base_ee, obstacles=Obstacles.empty())
    c = free.T_base_fruit[:3, 3]
    lo, hi = _wall_in_front(c)
    obstacles = Obstacles(("leafbox",), ("leaf",), lo[None], hi[None])
    pick = plan_fruit(robot, target=target, T_base_ee=T_base_ee, obstacles=obstacles)
    assert pick.status == "planned" and pick.approach_source == "cone"
    assert pick.own_blocked_by == ["leafbox"]
    assert pick.collision is False and pick.blocked_by == []
    assert 0 < pick.approach_deviation_rad <= math.pi / 3 + 1e-12
    axis = pick.approach_axis
    assert math.acos(np.clip(axis @ [1.0, 0.0, 0.0], -1, 1)) == pytest.approx(pick.approach_deviation_rad)
    assert np.allclose(pick.T_base_grasp[:3, 2], axis)
    # the chosen capsule really clears the box by the gripper radius
    from harvestcli.core.planning.collision import segment_box_distance
    back = pick.T_base_approach[:3, 3] - axis * robot.gripper_length_m
    d = segment_box_distance(back[None], pick.T_base_grasp[:3, 3][None], lo, hi)
    assert d[0, 0] > robot.gripper_radius_m
    assert "blocked by obstacle leafbox" in pick.detail


def test_blocked_everywhere_is_skipped_with_the_reason():
    robot = _robot()
    T_base_ee = transform_from(R_FORWARD, [0.0, 0.0, 0.5])
    target = _fruit([0.0, 0.0, 0.5])
    c = plan_fruit(robot, target=target, T_base_ee=T_base_ee, obstacles=Obstacles.empty()).T_base_fruit[:3, 3]
    # a plate 8-10 cm before the fruit, wide enough to cover every approach within 60°
    lo = np.array([c[0] - 0.10, c[1] - 0.6, c[2] - 0.6])
    hi = np.array([c[0] - 0.08, c[1] + 0.6, c[2] + 0.6])
    pick = plan_fruit(robot, target=target, T_base_ee=T_base_ee,
                      obstacles=Obstacles((3,), ("branch",), lo[None], hi[None]))
    assert pick.status == "skipped" and pick.reason == "blocked"
    assert pick.collision is True and pick.blocked_by == [3] and pick.own_blocked_by == [3]
    assert pick.segment_blocked_by == [3]
    assert pick.candidates_tried > 1 and "none of" in pick.detail
    assert pick.joints_grasp is None


def test_ur5_blocked_fruit_gets_an_alternative_with_ik():
    robot = _robot(arm="ur5", T_base_ee=transform_from(R_FORWARD, [0.2, 0.0, 0.4]).tolist())
    T_base_ee = robot.T_base_ee
    target = _fruit([0.0, 0.05, 0.35])
    free = plan_fruit(robot, target=target, T_base_ee=T_base_ee, obstacles=Obstacles.empty())
    assert free.status == "planned", free.detail
    assert free.joints_grasp is not None and free.ik_solutions >= 1
    from harvestcli.core.planning import ur5
    flange = free.T_base_grasp @ np.linalg.inv(robot.T_ee_gripper)
    assert np.allclose(ur5.forward(free.joints_grasp), flange, atol=1e-9)
    lo, hi = _wall_in_front(free.T_base_fruit[:3, 3])
    pick = plan_fruit(robot, target=target, T_base_ee=T_base_ee, obstacles=Obstacles((0,), ("leaf",), lo[None], hi[None]))
    assert pick.status == "planned" and pick.approach_source == "cone" and pick.own_blocked_by == [0]
    assert np.allclose(ur5.forward(pick.joints_grasp), pick.T_base_grasp @ np.linalg.inv(robot.T_ee_gripper), atol=1e-9)
    assert np.allclose(ur5.forward(pick.joints_observe),
                       pick.T_base_observe @ np.linalg.inv(robot.T_ee_camera), atol=1e-9)


def test_unreachable_and_workspace_and_rejected():
    robot = _robot(arm="ur5", T_base_ee=transform_from(R_FORWARD, [0.2, 0.0, 0.4]).tolist(),
                   workspace={"min_m": [-1, -1, 0.0], "max_m": [1, 1, 1]})
    far = plan_fruit(robot, target=_fruit([0.0, 0.0, 2.0]), T_base_ee=robot.T_base_ee, obstacles=Obstacles.empty())
    assert far.status == "skipped" and far.reason in ("unreachable", "outside_workspace")
    low = plan_fruit(robot, target=_fruit([0.0, 1.0, 0.4]), T_base_ee=robot.T_base_ee, obstacles=Obstacles.empty())
    assert low.status == "skipped" and low.reason == "outside_workspace"  # 0.47 m below the camera: z < 0
    rej = plan_fruit(robot, target=_fruit([0.0, 0.0, 0.4], status="rejected"), T_base_ee=robot.T_base_ee,
                     obstacles=Obstacles.empty())
    assert rej.status == "skipped" and rej.reason == "rejected" and rej.T_base_grasp is None


def test_arm_none_reach():
    robot = _robot(reach_m=0.8)
    T_base_ee = robot.T_base_ee
    near = plan_fruit(robot, target=_fruit([0.0, 0.0, 0.4]), T_base_ee=T_base_ee, obstacles=Obstacles.empty())
    far = plan_fruit(robot, target=_fruit([0.0, 0.0, 1.5]), T_base_ee=T_base_ee, obstacles=Obstacles.empty())
    assert near.status == "planned" and far.status == "skipped" and far.reason == "unreachable"


def test_finish_plan_orders_dedupes_and_sums():
    robot = _robot(arm="ur5", T_base_ee=transform_from(R_FORWARD, [0.2, 0.0, 0.4]).tolist())
    targets = [_fruit([x, y, 0.35], fid=i + 1) for i, (x, y) in enumerate([(0.0, 0.05), (0.1, 0.0), (-0.1, 0.1)])]
    picks = plan_frame(robot, targets=targets, T_base_ee=robot.T_base_ee, obstacles=Obstacles.empty())
    # the same first fruit seen again from a second frame
    picks += plan_frame(robot, targets=[_fruit([0.0, 0.05, 0.35], fid=1, key="k1")], T_base_ee=robot.T_base_ee,
                        obstacles=Obstacles.empty())
    doc = finish_plan(robot, picks)
    s = doc["summary"]
    assert s["planned"] == 3 and s["by_reason"] == {"duplicate": 1}
    orders = sorted(p["order"] for p in doc["picks"] if p["status"] == "planned")
    assert orders == [1, 2, 3]
    travel = sum(p["travel"] for p in doc["picks"] if p["status"] == "planned")
    assert s["path_length_rad"] == pytest.approx(travel, abs=1e-5)  # home after each pick: order-independent
    assert s["order_cost_2opt"] <= s["order_cost_nearest_neighbour"] + 1e-9
    assert doc["frame_id"] == "base"
    first = doc["picks"][0]
    for key in ("order", "fruit_id", "key", "status", "reason", "T_base_fruit", "T_base_observe", "T_base_approach",
                "T_base_grasp", "ik_joints_rad", "collision", "blocked_by"):
        assert key in first
    assert len(first["ik_joints_rad"]) == 6


def test_two_opt_is_never_worse_than_nearest_neighbour():
    rng = np.random.default_rng(0)
    improved = 0
    for trial in range(40):
        n = int(rng.integers(2, 14))
        if trial % 2:  # symmetric, points in the plane
            pts = rng.uniform(0, 1, (n, 2))
            between = np.linalg.norm(pts[:, None] - pts[None], axis=2)
            home = rng.uniform(0, 1, 2)
            start = end = np.linalg.norm(pts - home, axis=1)
        else:  # asymmetric
            between = rng.uniform(0, 1, (n, n))
            start, end = rng.uniform(0, 1, n), rng.uniform(0, 1, n)
        nn = nearest_neighbour(start=start, between=between)
        opt = two_opt(nn, start=start, between=between, end=end)
        assert sorted(opt) == list(range(n))
        c_nn = path_cost(nn, start=start, between=between, end=end)
        c_opt = path_cost(opt, start=start, between=between, end=end)
        assert c_opt <= c_nn + 1e-12
        improved += c_opt < c_nn - 1e-9
        order, a, b = plan_order(start=start, between=between, end=end)
        assert a == pytest.approx(c_nn) and b == pytest.approx(c_opt) and order == opt
    assert improved > 0


def test_home_tip_is_fk_of_home():
    robot = _robot(arm="ur5")
    from harvestcli.core.planning import ur5
    assert np.allclose(home_tip(robot), (ur5.forward(robot.home_joints) @ robot.T_ee_gripper)[:3, 3])


def test_obstacles_doc_validation():
    ob = obstacles_from_doc({"frame_id": "cam", "frames": ["k0"], "obstacles": [
        {"id": 4, "class": "branch", "min_m": [0, 0, 0], "max_m": [1, 1, 1]}]})
    assert ob.key == "k0" and ob.obstacles.ids == (4,)
    with pytest.raises(InputError, match=r"obstacles\[0\]: min_m"):
        obstacles_from_doc({"obstacles": [{"id": 1, "min_m": [2, 0, 0], "max_m": [1, 1, 1]}]})
    with pytest.raises(InputError, match=r"obstacles\[0\]: min_m and max_m"):
        obstacles_from_doc({"obstacles": [{"id": 1, "min_m": [0, 0], "max_m": [1, 1, 1]}]})
    assert obstacles_from_doc({"frame_id": "cam", "obstacles": []}).obstacles.ids == ()  # an empty workspace
    # another file given as --obstacles by mistake must not plan as a free workspace
    for wrong in ({}, {"frames": [{"key": "k0", "fruits": []}]}, {"images": [], "annotations": []}, [1, 2]):
        with pytest.raises(InputError, match="not an octree.json"):
            obstacles_from_doc(wrong)
