"""Intrinsics files in the forms field teams have: camera_calibration_parsers YAML, a CameraInfo topic echo
(ROS1 and ROS2), an OpenCV FileStorage YAML, flat JSON."""

import json

import numpy as np
import pytest

from harvestcli.core.errors import InputError
from harvestcli.core.io.intrinsics import load_intrinsics, save_camera_yaml
from harvestcli.core.records import CameraIntrinsics

K = dict(fx=307.5, fy=308.0, cx=159.5, cy=119.5, width=320, height=240)


def _check(k: CameraIntrinsics, *, distortion=(0.1, -0.2, 0.0, 0.0, 0.01)) -> None:
    assert (k.fx, k.fy, k.cx, k.cy, k.width, k.height) == tuple(K.values())
    assert np.allclose(k.distortion, distortion)


def test_calibration_parsers_yaml_roundtrip(tmp_path):
    p = tmp_path / "camera.yaml"
    save_camera_yaml(p, CameraIntrinsics(**K, distortion=(0.1, -0.2, 0.0, 0.0, 0.01)))
    _check(load_intrinsics(p))


@pytest.mark.parametrize("upper", [False, True])
def test_camera_info_topic_echo(tmp_path, upper):
    k, d = ("K", "D") if upper else ("k", "d")
    text = ("header:\n  stamp:\n    sec: 1\n    nanosec: 0\n  frame_id: camera_color_optical_frame\n"
            "height: 240\nwidth: 320\ndistortion_model: plumb_bob\n"
            f"{d}: [0.1, -0.2, 0.0, 0.0, 0.01]\n"
            f"{k}:\n- 307.5\n- 0.0\n- 159.5\n- 0.0\n- 308.0\n- 119.5\n- 0.0\n- 0.0\n- 1.0\n"
            "r: [1, 0, 0, 0, 1, 0, 0, 0, 1]\np: [307.5, 0, 159.5, 0, 0, 308.0, 119.5, 0, 0, 0, 1, 0]\n"
            "binning_x: 0\nbinning_y: 0\n---\n")  # the echo's document end
    p = tmp_path / "info.yaml"
    p.write_text(text)
    _check(load_intrinsics(p))


def test_camera_info_without_size_names_what_is_missing(tmp_path):
    p = tmp_path / "info.yaml"
    p.write_text("k: [307.5, 0, 159.5, 0, 308.0, 119.5, 0, 0, 1]\n")
    with pytest.raises(InputError, match="lacks width, height"):
        load_intrinsics(p)
    p.write_text("k: [307.5, 0, 159.5]\nwidth: 320\nheight: 240\n")
    with pytest.raises(InputError, match="9 numbers"):
        load_intrinsics(p)


def test_opencv_filestorage_yaml(tmp_path):
    import cv2

    p = tmp_path / "calib.yml"
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 320)
    fs.write("image_height", 240)
    fs.write("camera_matrix", np.array([[307.5, 0, 159.5], [0, 308.0, 119.5], [0, 0, 1]]))
    fs.write("distortion_coefficients", np.array([[0.1, -0.2, 0.0, 0.0, 0.01]]))
    fs.release()
    assert "!!opencv-matrix" in p.read_text()
    _check(load_intrinsics(p))
    # the OpenCV 3/4 header
    p.write_text(p.read_text().replace("%YAML 1.2", "%YAML:1.0"))
    _check(load_intrinsics(p))
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 320)
    fs.release()
    with pytest.raises(InputError, match="camera_matrix|lack fx"):
        load_intrinsics(p)


def test_flat_json(tmp_path):
    p = tmp_path / "k.json"
    p.write_text(json.dumps({**K, "distortion": [0.1, -0.2, 0.0, 0.0, 0.01]}))
    _check(load_intrinsics(p))
    p.write_text(json.dumps({"fx": 1.0}))
    with pytest.raises(InputError, match="lack fy, cx, cy, width, height"):
        load_intrinsics(p)
