"""`harvest extract`: colour/depth PNGs, camera.yaml and images.json that re-read as a source; --resume."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

H, W = 6, 8
T0 = 1_700_000_000 * 1_000_000_000
MS = 1_000_000


def write_rgbd_bag(path, n=3):
    """A ROS1 bag (rosbags' writer): rgb8 colour, 16UC1 depth 2 ms later, one CameraInfo."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    T = ts.types

    def header(t):
        return T["std_msgs/msg/Header"](seq=0, stamp=T["builtin_interfaces/msg/Time"](sec=t // 10**9, nanosec=t % 10**9),
                                        frame_id="cam")

    def image(t, enc, arr):
        return T["sensor_msgs/msg/Image"](header=header(t), height=H, width=W, encoding=enc, is_bigendian=0,
                                          step=arr.strides[0], data=np.frombuffer(arr.tobytes(), np.uint8))

    rng = np.random.default_rng(1)
    colors = [rng.integers(0, 256, (H, W, 3), dtype=np.uint8) for _ in range(n)]
    depths = [rng.integers(0, 6000, (H, W)).astype(np.uint16) for _ in range(n)]
    roi = T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    cam = T["sensor_msgs/msg/CameraInfo"](
        header=header(T0), height=H, width=W, distortion_model="plumb_bob", D=np.zeros(5),
        K=np.array([40.0, 0, 4, 0, 41.0, 3, 0, 0, 1]), R=np.eye(3).ravel(), P=np.zeros(12), binning_x=0,
        binning_y=0, roi=roi)
    with Writer(path) as w:
        c = w.add_connection("/cam/color/image_raw", "sensor_msgs/msg/Image", typestore=ts)
        d = w.add_connection("/cam/depth/image_raw", "sensor_msgs/msg/Image", typestore=ts)
        k = w.add_connection("/cam/color/camera_info", "sensor_msgs/msg/CameraInfo", typestore=ts)
        w.write(k, T0, ts.serialize_ros1(cam, "sensor_msgs/msg/CameraInfo"))
        for i in range(n):
            t = T0 + i * 100 * MS
            w.write(c, t, ts.serialize_ros1(image(t, "rgb8", colors[i]), "sensor_msgs/msg/Image"))
            w.write(d, t + 2 * MS, ts.serialize_ros1(image(t + 2 * MS, "16UC1", depths[i]), "sensor_msgs/msg/Image"))
    return colors, depths


def test_extract_writes_a_folder_that_reads_back(run_cli, tmp_path):
    colors, depths = write_rgbd_bag(tmp_path / "rec.bag")
    out = tmp_path / "out"
    code, stdout, err = run_cli("extract", tmp_path / "rec.bag", "--out", out, "--json")
    assert code == 0, err
    summary = json.loads(stdout.strip().splitlines()[-1])
    assert summary["frames"] == 3 and summary["with_depth"] == 3 and summary["written"] == 3
    index = json.loads((out / "images.json").read_text())
    im = index["images"][0]
    assert im["file_name"] == f"color/cam_color_image_raw_{T0}.png" and (out / im["file_name"]).is_file()
    assert im["key"] == f"/cam/color/image_raw@{T0}" and im["topic"] == "/cam/color/image_raw"
    assert im["stamp_ns"] == T0 and im["source"] == str(tmp_path / "rec.bag") and (im["width"], im["height"]) == (W, H)
    assert im["depth_file"] == f"depth/cam_color_image_raw_{T0}.png"
    depth_png = cv2.imread(str(out / im["depth_file"]), cv2.IMREAD_UNCHANGED)
    assert depth_png.dtype == np.uint16 and np.array_equal(depth_png, depths[0])
    assert "fx" not in (out / "camera.yaml").read_text() and "40.0" in (out / "camera.yaml").read_text()

    from harvestcli.core.io.sources import SourceOptions, open_source

    again = list(open_source(out / "color", SourceOptions(depth_dir=out / "depth",
                                                          intrinsics_path=out / "camera.yaml")).frames())
    assert len(again) == 3
    for f, c, d in zip(again, colors, depths):
        assert np.array_equal(f.color, c) and np.array_equal(f.depth, d * np.float32(0.001))
        assert f.intrinsics.fx == 40.0
    assert len(list(open_source(out / "images.json").frames())) == 3  # COCO source: file_name resolves


def test_resume_and_existing_output(run_cli, tmp_path):
    write_rgbd_bag(tmp_path / "rec.bag", n=4)
    out = tmp_path / "out"
    assert run_cli("extract", tmp_path / "rec.bag", "--out", out, "--limit", "2")[0] == 0
    code, _, err = run_cli("extract", tmp_path / "rec.bag", "--out", out)
    assert code == 2 and "--resume" in err
    code, stdout, _ = run_cli("extract", tmp_path / "rec.bag", "--out", out, "--resume", "--json")
    summary = json.loads(stdout.strip().splitlines()[-1])
    assert code == 0 and summary["skipped"] == 2 and summary["written"] == 2 and summary["frames"] == 4
    assert len(json.loads((out / "images.json").read_text())["images"]) == 4
    code, stdout, _ = run_cli("extract", tmp_path / "rec.bag", "--out", out, "--overwrite", "--every", "2", "--json")
    assert code == 0 and json.loads(stdout.strip().splitlines()[-1])["written"] == 2
    assert len(list((out / "color").iterdir())) == 2


def test_selection_and_unpaired_note(run_cli, tmp_path):
    write_rgbd_bag(tmp_path / "rec.bag", n=4)
    code, stdout, _ = run_cli("extract", tmp_path / "rec.bag", "--out", tmp_path / "o", "--max-dt", "0.001",
                              "--start", "0.15", "--no-progress")
    assert code == 0 and "2 frames (0 with depth)" in stdout and "had no depth within 1 ms" in stdout
    code, _, err = run_cli("extract", tmp_path / "rec.bag", "--out", tmp_path / "o2", "--max-dt", "0.001",
                           "--require-depth")
    assert code == 3 and "has no depth on /cam/depth/image_raw within 1 ms" in err


def test_realsense_rgbd(run_cli, shared_data, tmp_path):
    bag = shared_data / "bags/ros1/librealsense_single_depth_color_640x480.bag"
    code, stdout, err = run_cli("extract", bag, "--out", tmp_path / "rs", "--max-dt", "0.15", "--json")
    assert code == 0, err
    assert json.loads(stdout.strip().splitlines()[-1])["with_depth"] == 1
    (depth_file,) = (tmp_path / "rs" / "depth").iterdir()
    mm = cv2.imread(str(depth_file), cv2.IMREAD_UNCHANGED)
    assert mm.shape == (480, 640) and mm.dtype == np.uint16 and mm.max() > 1000
    assert "613.20" in (tmp_path / "rs" / "camera.yaml").read_text()  # Color_0's (depth is registered into it)


@pytest.mark.parametrize("rel", ["bags/ros2_db3/rosbag2_talker", "bags/ros1/rosbagjs_empty-file.bag"])
def test_bad_sources_exit_3(run_cli, shared_data, tmp_path, rel):
    code, _, err = run_cli("extract", shared_data / rel, "--out", tmp_path / "x")
    assert code == 3 and str(shared_data / rel) in err and len(err.strip().splitlines()) == 1


def test_image_folder_keeps_names_and_empty_selection_fails(run_cli, tmp_path):
    src = tmp_path / "imgs"
    (src / "sub").mkdir(parents=True)
    rgb = np.random.default_rng(2).integers(0, 256, (H, W, 3), dtype=np.uint8)
    cv2.imwrite(str(src / "a.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(src / "sub" / "b.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    code, _, err = run_cli("extract", src, "--out", tmp_path / "o", "--recursive", "--no-progress")
    assert code == 0, err
    names = [im["file_name"] for im in json.loads((tmp_path / "o" / "images.json").read_text())["images"]]
    assert names == ["color/a.png", "color/sub/b.png"]
    assert np.array_equal(cv2.imread(str(tmp_path / "o" / "color/sub/b.png"))[..., ::-1], rgb)
    write_rgbd_bag(tmp_path / "rec.bag", n=2)
    code, _, err = run_cli("extract", tmp_path / "rec.bag", "--out", tmp_path / "e", "--start", "5")
    assert code == 3 and "no frames in the selection" in err
