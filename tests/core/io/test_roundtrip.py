"""Round trips: frames written with the libraries' own writers (record_writers) read back through open_source.

Bit-exact wherever the encoding is lossless; lossy encodings are compared with what OpenCV makes of the very
same bytes (JPEG decode, Bayer demosaic, grey conversion); depth in mm comes back as float32 mm * 0.001.
"""

from __future__ import annotations

import numpy as np
import pytest

from harvestcli.core.errors import InputError
from harvestcli.core.io.sources import SourceOptions, open_source
from harvestcli.core.io.writers.encoders import (
    COLOR_ENCODINGS,
    bayer_mosaic,
    compressed_depth_quant_params,
    encode_color,
    encode_depth,
)
from harvestcli.core.io.writers.recording import write_recording
from harvestcli.core.records import CameraIntrinsics, Frame

W, H = 32, 24
T0 = 1_700_000_000_000_000_000
PERIOD = 50_000_000  # 20 Hz
K = CameraIntrinsics(fx=30.5, fy=31.25, cx=15.75, cy=11.5, width=W, height=H,
                     distortion_model="plumb_bob", distortion=(0.125, -0.0625, 0.001, -0.002, 0.0))

# name -> (write_recording keywords, file or folder name)
CONTAINERS = {
    "ros1": ({"format": "ros1"}, "rec.bag"),
    "ros1-lz4-chunks": ({"format": "ros1", "chunk_compression": "lz4"}, "rec.bag"),
    "ros2-sqlite3": ({"format": "ros2"}, "rec"),
    "ros2-sqlite3-zstd-msg": ({"format": "ros2", "message_compression": "zstd"}, "rec"),
    "ros2-mcap": ({"format": "ros2-mcap"}, "rec"),
    "ros2-mcap-zstd-msg": ({"format": "ros2-mcap", "message_compression": "zstd"}, "rec"),
    "ros2-mcap-lz4-msg": ({"format": "ros2-mcap", "message_compression": "lz4"}, "rec"),
    "mcap-ros1": ({"format": "mcap", "mcap_encoding": "ros1"}, "rec.mcap"),
    "mcap-ros2": ({"format": "mcap", "mcap_encoding": "ros2"}, "rec.mcap"),
    "mcap-ros2-zstd-chunks": ({"format": "mcap", "mcap_encoding": "ros2", "chunk_compression": "zstd"}, "rec.mcap"),
    "mcap-foxglove-json": ({"format": "mcap", "mcap_encoding": "foxglove-json"}, "rec.mcap"),
    "mcap-foxglove-protobuf": ({"format": "mcap", "mcap_encoding": "foxglove-protobuf"}, "rec.mcap"),
}
ROS_CONTAINERS = [c for c in CONTAINERS if "foxglove" not in c]
# Chunk compression and zstd-on-sqlite3 do not touch payload decoding: a few encodings there keep the suite fast.
SPOT_CHECKED = {"ros1-lz4-chunks", "ros2-sqlite3-zstd-msg", "mcap-ros2-zstd-chunks"}
SPOT_ENCODINGS = {"rgb8", "jpeg", "bayer_rggb8", "16UC1", "32FC1", "compressedDepth"}

# Known reader failures, (container, encoding) -> reason; each is a strict xfail so a fix shows up at once.
KNOWN_READER_GAPS: dict[tuple[str, str], str] = {}

_BAYER_CV = {"rggb": "COLOR_BayerBG2RGB", "bggr": "COLOR_BayerRG2RGB", "gbrg": "COLOR_BayerGR2RGB",
             "grbg": "COLOR_BayerGB2RGB"}


def make_frames(n: int = 2, *, depth: bool = True, seed: int = 0) -> list[Frame]:
    rng = np.random.default_rng(seed)
    frames = []
    for i in range(n):
        color = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
        d = None
        if depth:
            mm = rng.integers(200, 6000, (H, W)).astype(np.uint16)
            mm[0, :5] = 0  # holes stay 0
            d = mm.astype(np.float32) * np.float32(0.001)
        frames.append(Frame(key=f"f{i}", stamp_ns=T0 + i * PERIOD, color=color, depth=d, intrinsics=K,
                            frame_id="camera_color_optical_frame"))
    return frames


def expected_color(rgb: np.ndarray, encoding: str) -> np.ndarray:
    import cv2

    if encoding == "mono8":
        return cv2.cvtColor(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), cv2.COLOR_GRAY2RGB)
    if encoding.startswith("bayer_"):
        return cv2.cvtColor(bayer_mosaic(rgb, encoding[6:10]), getattr(cv2, _BAYER_CV[encoding[6:10]]))
    if encoding == "jpeg":
        data = np.frombuffer(encode_color(rgb, "jpeg").data, np.uint8)
        return cv2.cvtColor(cv2.imdecode(data, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    return rgb


def expected_depth(depth_m: np.ndarray, encoding: str) -> np.ndarray:
    if encoding == "32FC1":
        return depth_m
    mm = np.rint(depth_m.astype(np.float64) * 1000).astype(np.uint16)
    return mm.astype(np.float32) * np.float32(0.001)


def write(tmp_path, container: str, frames, **kwargs):
    opts, name = CONTAINERS[container]
    path = tmp_path / name
    written = write_recording(path, frames, **opts, **kwargs)
    return path, written


def read(path, **options) -> list[Frame]:
    return list(open_source(path, SourceOptions(**options)).frames())


def gap(container: str, encoding: str):
    reason = KNOWN_READER_GAPS.get((container, encoding))
    return [pytest.mark.xfail(strict=True, reason=reason)] if reason else []


def check_intrinsics(k: CameraIntrinsics | None) -> None:
    assert k is not None, "CameraInfo was not matched to the image topic"
    assert (k.fx, k.fy, k.cx, k.cy, k.width, k.height) == (K.fx, K.fy, K.cx, K.cy, K.width, K.height)
    assert k.distortion_model == K.distortion_model
    assert k.distortion == K.distortion


# --- colour: every encoding in every container ------------------------------------------------------------------

COLOR_CASES = [
    pytest.param(c, e, marks=gap(c, e), id=f"{c}-{e}")
    for c in CONTAINERS
    for e in COLOR_ENCODINGS
    if c not in SPOT_CHECKED or e in SPOT_ENCODINGS
]


@pytest.mark.parametrize(("container", "encoding"), COLOR_CASES)
def test_color_roundtrip(tmp_path, container, encoding):
    frames = make_frames(2, depth=False)
    path, written = write(tmp_path, container, frames, color_encoding=encoding)
    topic = next(t for t in written.topics if t.startswith("/camera/color/image_raw"))
    got = read(path, color_topic=topic)
    assert len(got) == len(frames)
    for want, frame in zip(frames, got):
        assert frame.stamp_ns == want.stamp_ns
        assert frame.key == f"{topic}@{want.stamp_ns}"
        assert frame.topic.lstrip("/") == topic.lstrip("/")
        assert frame.frame_id == "camera_color_optical_frame"
        assert frame.color.dtype == np.uint8 and frame.color.shape == (H, W, 3)
        np.testing.assert_array_equal(frame.color, expected_color(want.color, encoding))
        assert frame.depth is None
        check_intrinsics(frame.intrinsics)


# --- depth: every encoding in every container that can carry it ------------------------------------------------

DEPTH_CASES = [
    pytest.param(c, e, marks=gap(c, e), id=f"{c}-{e}")
    for c in CONTAINERS
    for e in ("16UC1", "mono16", "32FC1") + (("compressedDepth",) if c in ROS_CONTAINERS else ())
    if c not in SPOT_CHECKED or e in SPOT_ENCODINGS
]


@pytest.mark.parametrize(("container", "encoding"), DEPTH_CASES)
def test_depth_roundtrip(tmp_path, container, encoding):
    frames = make_frames(2)
    path, written = write(tmp_path, container, frames, depth_encoding=encoding)
    depth_topic = next(t for t in written.topics if "image_raw" in t and "depth" in t)
    got = read(path, color_topic="/camera/color/image_raw", depth_topic=depth_topic, require_depth=True)
    assert len(got) == len(frames)
    for want, frame in zip(frames, got):
        assert frame.stamp_ns == want.stamp_ns
        np.testing.assert_array_equal(frame.color, want.color)
        assert frame.depth is not None and frame.depth.dtype == np.float32 and frame.depth.shape == (H, W)
        np.testing.assert_array_equal(frame.depth, expected_depth(want.depth, encoding))
        check_intrinsics(frame.intrinsics)


@pytest.mark.parametrize("container", [pytest.param(c, marks=gap(c, "compressedDepth-32FC1")) for c in ("ros1", "ros2-mcap")])
def test_compressed_depth_32fc1_inverse_depth(tmp_path, container):
    """compressed_depth_image_transport's 32FC1 form: depth = A / (q - B), NaN/0 where q == 0."""
    import cv2

    frames = make_frames(1)
    path, _ = write(tmp_path, container, frames, depth_encoding="compressedDepth-32FC1")
    got = read(path, color_topic="/camera/color/image_raw",
               depth_topic="/camera/aligned_depth_to_color/image_raw/compressedDepth", require_depth=True)
    payload = encode_depth(frames[0].depth, "compressedDepth-32FC1")
    q = cv2.imdecode(np.frombuffer(payload.data[12:], np.uint8), cv2.IMREAD_UNCHANGED).astype(np.float32)
    a, b = compressed_depth_quant_params()
    want = np.where(q > 0, np.float32(a) / (q - np.float32(b)), np.float32(0)).astype(np.float32)
    depth = np.nan_to_num(got[0].depth, nan=0.0)
    np.testing.assert_allclose(depth, want, rtol=1e-6, atol=0)


# --- single storage files of ROS2 bags, auto topic choice, info topics -----------------------------------------


@pytest.mark.parametrize("container", ["ros2-sqlite3", "ros2-mcap", "ros2-mcap-zstd-msg", "ros2-mcap-lz4-msg"])
def test_ros2_storage_file_opened_directly(tmp_path, container):
    frames = make_frames(2)
    path, _ = write(tmp_path, container, frames)
    storage = next(p for p in path.iterdir() if p.suffix in (".db3", ".mcap"))
    got = read(storage, color_topic="/camera/color/image_raw", depth_topic="/camera/aligned_depth_to_color/image_raw")
    assert [f.stamp_ns for f in got] == [f.stamp_ns for f in frames]
    np.testing.assert_array_equal(got[1].color, frames[1].color)
    np.testing.assert_array_equal(got[1].depth, expected_depth(frames[1].depth, "16UC1"))


@pytest.mark.parametrize("container", list(CONTAINERS))
def test_single_image_topic_is_chosen_automatically(tmp_path, container):
    frames = make_frames(2, depth=False)
    path, _ = write(tmp_path, container, frames)
    got = read(path)
    assert [f.key for f in got] == [f"/camera/color/image_raw@{f.stamp_ns}" for f in frames]
    check_intrinsics(got[0].intrinsics)


@pytest.mark.parametrize("container", ["ros1", "ros2-mcap", "mcap-foxglove-protobuf"])
def test_topic_given_without_leading_slash(tmp_path, container):
    frames = make_frames(1)
    path, _ = write(tmp_path, container, frames)
    got = read(path, color_topic="camera/color/image_raw", depth_topic="camera/aligned_depth_to_color/image_raw")
    assert got[0].stamp_ns == frames[0].stamp_ns
    np.testing.assert_array_equal(got[0].color, frames[0].color)
    assert got[0].depth is not None
    check_intrinsics(got[0].intrinsics)


@pytest.mark.parametrize("container", ["ros1", "mcap-ros2"])
def test_info_topic_without_leading_slash(tmp_path, container):
    frames = make_frames(1, depth=False)
    path, _ = write(tmp_path, container, frames, color_topic="camera/color/image_raw",
                    info_topic="/camera/color/camera_info")
    got = read(path)
    check_intrinsics(got[0].intrinsics)


# --- depth pairing within --max-dt ------------------------------------------------------------------------------

PAIRING = [
    # (depth offset ns, max_dt_s, paired)
    (0, 0.02, True),
    (15_000_000, 0.02, True),
    (-15_000_000, 0.02, True),
    (22_000_000, 0.02, False),
    (22_000_000, 0.03, True),
    (5_000_000, 0.001, False),
]


@pytest.mark.parametrize("container", ["ros1", "ros2-mcap-zstd-msg", "mcap-foxglove-json"])
@pytest.mark.parametrize(("offset_ns", "max_dt_s", "paired"), PAIRING)
def test_depth_pairing_within_max_dt(tmp_path, container, offset_ns, max_dt_s, paired):
    frames = make_frames(3)
    path, _ = write(tmp_path, container, frames, depth_stamp_offset_ns=offset_ns)
    topics = {"color_topic": "/camera/color/image_raw", "depth_topic": "/camera/aligned_depth_to_color/image_raw"}
    if paired:
        got = read(path, max_dt_s=max_dt_s, require_depth=True, **topics)
        assert [f.stamp_ns for f in got] == [f.stamp_ns for f in frames]  # the colour stamp keys the frame
        for want, frame in zip(frames, got):
            np.testing.assert_array_equal(frame.depth, expected_depth(want.depth, "16UC1"))
    else:
        with pytest.raises(InputError, match="depth"):
            read(path, max_dt_s=max_dt_s, require_depth=True, **topics)


def test_nearest_depth_wins(tmp_path):
    """Two depth images around one colour image: the nearer one in time is paired."""
    frames = make_frames(3)
    # colour at 0, 50, 100 ms; depth 18 ms late: colour 50 sees depth 18 (32 ms) and 68 (18 ms) -> 68.
    path, _ = write(tmp_path, "ros1", frames, depth_stamp_offset_ns=18_000_000)
    got = read(path, color_topic="/camera/color/image_raw", depth_topic="/camera/aligned_depth_to_color/image_raw",
               max_dt_s=0.04)
    np.testing.assert_array_equal(got[1].depth, expected_depth(frames[1].depth, "16UC1"))


def test_frames_missing_depth(tmp_path):
    frames = make_frames(3)
    frames[1] = Frame(key="f1", stamp_ns=frames[1].stamp_ns, color=frames[1].color, intrinsics=K)
    path, _ = write(tmp_path, "ros2-sqlite3", frames)
    topics = {"color_topic": "/camera/color/image_raw", "depth_topic": "/camera/aligned_depth_to_color/image_raw"}
    with pytest.raises(InputError, match="depth"):
        read(path, require_depth=True, **topics)


# --- selection: --every / --start / --end / --limit --------------------------------------------------------------

SELECTION = [
    # (options, indices of the 8 frames, spaced 50 ms from the recording's start)
    ({}, [0, 1, 2, 3, 4, 5, 6, 7]),
    ({"every": 3}, [0, 3, 6]),
    ({"limit": 2}, [0, 1]),
    ({"limit": 0}, []),
    ({"start_s": 0.12}, [3, 4, 5, 6, 7]),
    ({"end_s": 0.12}, [0, 1, 2]),
    ({"start_s": 0.07, "end_s": 0.28}, [2, 3, 4, 5]),
    ({"start_s": 0.07, "every": 2}, [2, 4, 6]),
    ({"start_s": 0.07, "every": 2, "limit": 2}, [2, 4]),
    ({"start_s": 5.0}, []),
]


@pytest.mark.parametrize("container", ["ros1", "ros2-sqlite3", "mcap-ros2"])
@pytest.mark.parametrize(("options", "indices"), SELECTION)
def test_selection(tmp_path, container, options, indices):
    frames = make_frames(8)
    path, _ = write(tmp_path, container, frames)
    got = read(path, color_topic="/camera/color/image_raw", depth_topic="/camera/aligned_depth_to_color/image_raw",
               **options)
    assert [f.stamp_ns for f in got] == [frames[i].stamp_ns for i in indices]
    for i, frame in zip(indices, got):
        np.testing.assert_array_equal(frame.color, frames[i].color)
        assert frame.depth is not None


def test_count_hint_matches_selection(tmp_path):
    frames = make_frames(8, depth=False)
    path, _ = write(tmp_path, "ros2-mcap", frames)
    source = open_source(path, SourceOptions(every=3))
    hint = source.count_hint()
    assert hint is None or hint == 3
    assert len(list(source.frames())) == 3
    assert len(list(source.frames())) == 3  # frames() streams again from the start


# --- transforms ride along without disturbing frames ------------------------------------------------------------


@pytest.mark.parametrize("container", ["ros1", "ros2-mcap", "mcap-foxglove-protobuf"])
def test_tf_topic_does_not_disturb_frames(tmp_path, container):
    frames = make_frames(2)
    T = np.eye(4)
    T[:3, 3] = [0.5, 0.0, 1.0]
    path, written = write(tmp_path, container, frames, transforms=lambda f: [("base", "camera_link", T)],
                          static_transforms=[("camera_link", "camera_color_optical_frame", np.eye(4))])
    assert written.topics["/tf"]["count"] == 2 and written.topics["/tf_static"]["count"] == 1
    got = read(path, color_topic="/camera/color/image_raw", depth_topic="/camera/aligned_depth_to_color/image_raw")
    assert [f.stamp_ns for f in got] == [f.stamp_ns for f in frames]
    np.testing.assert_array_equal(got[0].color, frames[0].color)
