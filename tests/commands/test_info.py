"""`harvest info`: tables and --json for recordings and image folders; bad input exits 3 naming the file."""

from __future__ import annotations

import json

import numpy as np
import pytest

REALSENSE = "bags/ros1/librealsense_single_depth_color_640x480.bag"


def test_realsense_table_and_json(run_cli, shared_data):
    code, out, err = run_cli("info", shared_data / REALSENSE)
    assert code == 0, err
    assert "ros1 (bag)" in out and "135 messages" in out and "70 topics" in out
    assert "/device_0/sensor_0/Depth_0/image/data" in out and "mono16" in out and "640x480" in out
    assert "RGB-D: colour /device_0/sensor_1/Color_0/image/data + depth /device_0/sensor_0/Depth_0/image/data" in out
    assert "101.6 ms apart" in out  # the hint to raise --max-dt
    code, out, _ = run_cli("info", shared_data / REALSENSE, "--json")
    data = json.loads(out.strip().splitlines()[-1])
    assert code == 0 and data["format"] == "ros1" and data["frames"] == 1
    assert data["rgbd"]["info_topic"] == "/device_0/sensor_1/Color_0/info/camera_info"  # depth is registered
    assert data["rgbd"]["registration"]["depth_info_topic"] == "/device_0/sensor_0/Depth_0/info/camera_info"
    by_topic = {t["topic"]: t for t in data["topics"]}
    assert by_topic["/device_0/sensor_1/Color_0/image/data"]["encoding"] == "rgb8"
    assert by_topic["/device_0/sensor_0/Depth_0/info/camera_info"]["fx"] == pytest.approx(390.43, abs=0.01)


def test_board_611_topic_without_slash(run_cli, shared_data):
    code, out, _ = run_cli("info", shared_data / "bags/ros1/fiducials_board_611.bag")
    assert code == 0
    assert "colour raspicam_node/camera/image/compressed" in out
    assert "intrinsics from /raspicam_node/camera/camera_info" in out and "1280x720" in out


@pytest.mark.parametrize("rel, listed", [
    ("bags/ros1/rosbagjs_example-lz4.bag", "/turtle1/pose"),
    ("bags/ros2_db3/rosbag2_talker", "std_msgs/String"),
    ("bags/ros2_mcap/rosbag2_talker_mcap", "rcl_interfaces/Log"),
    ("bags/ros2_db3/rosbag2_reindex_multiple_files_no_metadata", "/chatter"),
])
def test_recordings_without_images_list_their_topics(run_cli, shared_data, rel, listed):
    code, out, _ = run_cli("info", shared_data / rel)
    assert code == 0 and listed in out and "no image topic" in out


@pytest.mark.parametrize("rel", [
    "bags/ros1/rosbagjs_empty-file.bag",
    "bags/ros2_db3/rosbag2_empty_bag",
    "bags/mcap/keelson_test_empty.mcap",
    "bags/mcap/keelson_klog_2024-05-15_crlf_damaged.mcap",
])
def test_bad_recordings_exit_3_with_one_line(run_cli, shared_data, rel):
    code, out, err = run_cli("info", shared_data / rel)
    assert code == 3 and out == ""
    assert len(err.strip().splitlines()) == 1 and str(shared_data / rel) in err and "Traceback" not in err


def test_image_folder(run_cli, tmp_path):
    import cv2

    for i in range(3):
        cv2.imwrite(str(tmp_path / f"{i}.png"), np.zeros((4, 6, 3), np.uint8))
    code, out, _ = run_cli("info", tmp_path)
    assert code == 0 and "3 images" in out and "6x4" in out
    code, out, _ = run_cli("info", tmp_path, "--json")
    assert json.loads(out.strip().splitlines()[-1])["images"] == 3


def test_truncated_jpeg_listed_unreadable_without_libjpeg_noise(tmp_path):
    """info reads sizes from headers and checks the files' ends as decoding does: a truncated JPEG is named as
    unreadable (exit 3) and libjpeg's "Premature end of JPEG file" (printed by the C library straight to the
    stderr descriptor when pixels are decoded, so the command runs in a subprocess here) stays out."""
    import subprocess
    import sys

    import cv2

    ok, buf = cv2.imencode(".jpg", np.random.default_rng(0).integers(0, 256, (40, 60, 3), dtype=np.uint8))
    (tmp_path / "cut.jpg").write_bytes(buf.tobytes()[: len(buf) // 2])
    (tmp_path / "junk.png").write_bytes(b"not a png")
    proc = subprocess.run([sys.executable, "-m", "harvestcli", "info", str(tmp_path), "--json", "--no-progress"],
                          capture_output=True, text=True, timeout=120)
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert proc.returncode == 3 and summary["image_sizes"] == {} and summary["unreadable_in_sample"] == 2
    assert [u["file"] for u in summary["unreadable"]] == ["cut.jpg", "junk.png"]
    assert "Premature" not in proc.stderr and len(proc.stderr.strip().splitlines()) == 1


def test_missing_path(run_cli, tmp_path):
    code, _, err = run_cli("info", tmp_path / "nope.bag")
    assert code == 3 and "nope.bag: no such file" in err


def test_image_folder_progress_and_no_progress(run_cli, tmp_path):
    import cv2

    for i in range(3):
        cv2.imwrite(str(tmp_path / f"{i}.png"), np.zeros((4, 6, 3), np.uint8))
    for args in ([], ["--json"]):
        code, shown, err = run_cli("info", tmp_path, *args)
        assert code == 0, err
        # run_cli's stderr is not a terminal: plain progress lines over the sampled images
        assert "info (image sizes): 3 images done in" in err
        code, quiet, err = run_cli("info", tmp_path, *args, "--no-progress")
        assert code == 0 and err == ""
        assert quiet == shown
    assert json.loads(quiet.strip().splitlines()[-1])["images"] == 3
