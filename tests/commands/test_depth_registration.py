"""Depth from a camera other than the colour one is registered into the colour camera (SPEC §1): with the
RealSense extrinsics topics, /tf_static, or --extrinsics FILE; without any the command refuses. Colour frames
carry the colour camera's intrinsics."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

pytest.importorskip("rosbags")

from rosbags.typesys import Stores, get_typestore  # noqa: E402

from harvestcli.core.geometry.transforms import rot_y, transform_from  # noqa: E402

TS = get_typestore(Stores.ROS1_NOETIC)
if "tf2_msgs/msg/TFMessage" not in TS.types:  # rosbags' Noetic store lacks tf2_msgs
    from rosbags.typesys import get_types_from_msg

    TS.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"))
STAMP = 1_700_000_000 * 1_000_000_000
W, H = 80, 60
COLOR_K = (70.0, 70.0, 39.5, 29.5)  # fx, fy, cx, cy
DEPTH_K = (45.0, 45.0, 41.0, 30.5)
PLANE_Z = 1.0  # a wall 1 m in front of the depth camera
T_COLOR_DEPTH = transform_from(rot_y(np.radians(6.0)), [0.03, 0.0, 0.002])
COLOR, DEPTH = "/cam/color/image_raw", "/cam/depth/image_raw"


def _header(frame_id: str):
    stamp = TS.types["builtin_interfaces/msg/Time"](sec=STAMP // 10**9, nanosec=STAMP % 10**9)
    return TS.types["std_msgs/msg/Header"](seq=0, stamp=stamp, frame_id=frame_id)


def _info(k, frame_id: str):
    fx, fy, cx, cy = k
    roi = TS.types["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    return TS.types["sensor_msgs/msg/CameraInfo"](
        header=_header(frame_id), height=H, width=W, distortion_model="plumb_bob", D=np.zeros(5),
        K=np.array([fx, 0, cx, 0, fy, cy, 0, 0, 1], float), R=np.eye(3).ravel(), P=np.zeros(12), binning_x=0,
        binning_y=0, roi=roi)


def _image(arr: np.ndarray, encoding: str, frame_id: str):
    data = arr.reshape(H, -1).view(np.uint8).reshape(-1)
    return TS.types["sensor_msgs/msg/Image"](header=_header(frame_id), height=H, width=W, encoding=encoding,
                                              is_bigendian=0, step=data.size // H, data=data)


def write_two_camera_bag(path: Path, *, tf_static: bool = False) -> Path:
    """Colour and depth from two cameras (their own CameraInfo and frame_id); the depth camera sees a wall."""
    from rosbags.rosbag1 import Writer

    color = np.random.default_rng(0).integers(0, 256, (H, W, 3), dtype=np.uint8)
    depth_mm = np.full((H, W), int(PLANE_Z * 1000), np.uint16)
    msgs = [
        ("/cam/color/camera_info", "sensor_msgs/msg/CameraInfo", _info(COLOR_K, "color_optical")),
        ("/cam/depth/camera_info", "sensor_msgs/msg/CameraInfo", _info(DEPTH_K, "depth_optical")),
        (COLOR, "sensor_msgs/msg/Image", _image(color, "rgb8", "color_optical")),
        (DEPTH, "sensor_msgs/msg/Image", _image(depth_mm, "16UC1", "depth_optical")),
    ]
    if tf_static:
        from harvestcli.core.geometry.transforms import quat_xyzw_from_matrix

        q = quat_xyzw_from_matrix(T_COLOR_DEPTH[:3, :3])
        t = T_COLOR_DEPTH[:3, 3]
        tr = TS.types["geometry_msgs/msg/Transform"](
            translation=TS.types["geometry_msgs/msg/Vector3"](x=t[0], y=t[1], z=t[2]),
            rotation=TS.types["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]))
        stamped = TS.types["geometry_msgs/msg/TransformStamped"](header=_header("color_optical"),
                                                                 child_frame_id="depth_optical", transform=tr)
        tf_msg = TS.types["tf2_msgs/msg/TFMessage"](transforms=[stamped])
        msgs.insert(0, ("/tf_static", "tf2_msgs/msg/TFMessage", tf_msg))
    with Writer(path) as w:
        conns = {}
        for topic, msgtype, msg in msgs:
            conns[topic] = w.add_connection(topic, msgtype, typestore=TS)
            w.write(conns[topic], STAMP, TS.serialize_ros1(msg, msgtype))
    return path


def true_color_depth() -> np.ndarray:
    """The wall's z in the colour camera, per colour pixel: the plane z = PLANE_Z of the depth camera, moved."""
    R, t = T_COLOR_DEPTH[:3, :3], T_COLOR_DEPTH[:3, 3]
    n = R @ np.array([0.0, 0.0, 1.0])
    c = PLANE_Z + n @ t
    fx, fy, cx, cy = COLOR_K
    u, v = np.meshgrid(np.arange(W, dtype=float), np.arange(H, dtype=float))
    d = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], -1)
    return c / (d @ n)


def _check_registered(out: Path) -> None:
    camera = (out / "camera.yaml").read_text()
    assert "70.0" in camera and "45.0" not in camera  # the colour camera's intrinsics
    (depth_file,) = (out / "depth").iterdir()
    mm = cv2.imread(str(depth_file), cv2.IMREAD_UNCHANGED)
    assert mm.shape == (H, W)
    got = mm.astype(float) / 1000
    has = got > 0
    assert has.mean() > 0.9
    assert np.median(np.abs(got[has] - true_color_depth()[has])) < 0.005
    # the wall is tilted in the colour camera: the depth was moved, not copied pixel for pixel
    assert got[has].max() - got[has].min() > 0.05


def test_two_cameras_without_extrinsics_are_refused(run_cli, tmp_path):
    bag = write_two_camera_bag(tmp_path / "rec.bag")
    code, _, err = run_cli("extract", bag, "--out", tmp_path / "o", "--no-progress")
    assert code == 3
    assert err.strip() == (f"harvest: error: {bag}: depth ({DEPTH}) and colour ({COLOR}) are different cameras and the recording "
                           "holds no extrinsics between them; pass --extrinsics FILE")
    code, out, _ = run_cli("info", bag)
    assert code == 0 and "intrinsics from /cam/color/camera_info" in out and "--extrinsics FILE" in out


@pytest.mark.parametrize("form", ["matrix-yaml", "pq-json", "inverse-yaml"])
def test_extrinsics_file_is_honoured(run_cli, tmp_path, form):
    import yaml

    bag = write_two_camera_bag(tmp_path / "rec.bag")
    if form == "matrix-yaml":
        ext = tmp_path / "ext.yaml"
        ext.write_text(yaml.safe_dump({"T_color_depth": T_COLOR_DEPTH.tolist()}))
    elif form == "pq-json":
        from harvestcli.core.geometry.transforms import quat_xyzw_from_matrix

        ext = tmp_path / "ext.json"
        ext.write_text(json.dumps({"T_color_depth": {"xyz": T_COLOR_DEPTH[:3, 3].tolist(),
                                                     "quat_xyzw": quat_xyzw_from_matrix(T_COLOR_DEPTH[:3, :3]).tolist()}}))
    else:
        ext = tmp_path / "ext.yaml"
        ext.write_text(yaml.safe_dump({"T_depth_color": np.linalg.inv(T_COLOR_DEPTH).tolist()}))
    code, _, err = run_cli("extract", bag, "--out", tmp_path / "o", "--extrinsics", ext, "--no-progress")
    assert code == 0, err
    _check_registered(tmp_path / "o")


def test_bad_extrinsics_file_exits_3(run_cli, tmp_path):
    bag = write_two_camera_bag(tmp_path / "rec.bag")
    ext = tmp_path / "ext.yaml"
    ext.write_text("T_color_depth: [[1, 0], [0, 1]]\n")
    code, _, err = run_cli("extract", bag, "--out", tmp_path / "o", "--extrinsics", ext)
    assert code == 3 and str(ext) in err and "4x4" in err and len(err.strip().splitlines()) == 1


def test_tf_static_between_the_camera_frames_is_used(run_cli, tmp_path):
    bag = write_two_camera_bag(tmp_path / "rec.bag", tf_static=True)
    code, _, err = run_cli("extract", bag, "--out", tmp_path / "o", "--no-progress")
    assert code == 0, err
    _check_registered(tmp_path / "o")


def test_realsense_raw_depth_is_registered_into_colour(run_cli, shared_data, tmp_path):
    bag = shared_data / "bags/ros1/librealsense_single_depth_color_640x480.bag"
    code, stdout, err = run_cli("extract", bag, "--out", tmp_path / "rs", "--max-dt", "0.15", "--json")
    assert code == 0, err
    assert json.loads(stdout.strip().splitlines()[-1])["with_depth"] == 1
    import yaml

    camera = yaml.safe_load((tmp_path / "rs" / "camera.yaml").read_text())
    assert camera["camera_matrix"]["data"][0] == pytest.approx(613.20, abs=0.01)  # Color_0's, not Depth_0's 390.43
    assert camera["camera_matrix"]["data"][2] == pytest.approx(319.94, abs=0.01)
    (depth_file,) = (tmp_path / "rs" / "depth").iterdir()
    mm = cv2.imread(str(depth_file), cv2.IMREAD_UNCHANGED)
    assert mm.shape == (480, 640) and mm.dtype == np.uint16
    assert 0.8 < (mm > 0).mean() < 1.0  # the wider depth camera covers most of the colour view
    assert 500 < np.median(mm[mm > 0]) < 5000
    code, out, _ = run_cli("info", bag)
    assert code == 0 and "intrinsics from /device_0/sensor_1/Color_0/info/camera_info" in out
    assert "registered into the colour camera" in out and "/device_0/sensor_1/Color_0/tf/0" in out


@pytest.mark.parametrize("command", ["detect", "segment", "label"])
def test_colour_only_commands_ignore_another_cameras_depth(run_cli, tmp_path, command):
    """detect, segment and label read no depth, so a depth camera without extrinsics does not stop them."""
    bag = write_two_camera_bag(tmp_path / "rec.bag")
    code, _, err = run_cli(command, bag, "--out", tmp_path / "o", "--no-progress")
    assert code == 0, err
    out = tmp_path / "o" / ("labels.json" if command == "label" else "predictions.json")
    images = json.loads(out.read_text())["images"]
    assert [im["topic"] for im in images] == [COLOR]
