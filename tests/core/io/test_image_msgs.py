"""Image-message decoding without any bag: every encoding, step padding, endianness, bad data."""

from __future__ import annotations

import struct

import cv2
import numpy as np
import pytest

from harvestcli.core.errors import InputError
from harvestcli.core.io.recording.image_msgs import (
    ImageView,
    decode_color,
    decode_depth,
    image_view,
    intrinsics_from_info,
    is_depth_encoding,
    mm_to_metres,
    normalize_type,
)

RNG = np.random.default_rng(7)
RGB = RNG.integers(0, 256, (6, 8, 3), dtype=np.uint8)


def raw(encoding: str, arr: np.ndarray, *, step: int | None = None, bigendian: bool = False, stamp: int = 5) -> ImageView:
    h, w = arr.shape[:2]
    row = arr.reshape(h, -1).view(np.uint8).reshape(h, -1)
    step = step or row.shape[1]
    buf = np.zeros((h, step), np.uint8)
    buf[:, : row.shape[1]] = row
    return ImageView(False, encoding, w, h, step, bigendian, buf.tobytes(), stamp, "cam")


def bayer(rgb: np.ndarray, pattern: str) -> np.ndarray:
    idx = {"r": 0, "g": 1, "b": 2}
    out = np.zeros(rgb.shape[:2], rgb.dtype)
    for k, (dy, dx) in enumerate(((0, 0), (0, 1), (1, 0), (1, 1))):
        out[dy::2, dx::2] = rgb[dy::2, dx::2, idx[pattern[k]]]
    return out


@pytest.mark.parametrize(
    "encoding, arr",
    [
        ("rgb8", RGB),
        ("bgr8", RGB[..., ::-1]),
        ("8UC3", RGB[..., ::-1]),
        ("rgba8", np.dstack([RGB, np.full(RGB.shape[:2], 255, np.uint8)])),
        ("bgra8", np.dstack([RGB[..., ::-1], np.full(RGB.shape[:2], 9, np.uint8)])),
    ],
)
@pytest.mark.parametrize("pad", [0, 5])
def test_colour_encodings_exact(encoding, arr, pad):
    view = raw(encoding, np.ascontiguousarray(arr), step=arr.shape[1] * arr.shape[2] + pad if pad else None)
    out = decode_color(view, source="x.bag", topic="/c")
    assert out.dtype == np.uint8 and out.shape == RGB.shape and out.flags.writeable
    assert np.array_equal(out, RGB)


def test_mono8_becomes_grey_rgb():
    grey = RGB[..., 0].copy()
    out = decode_color(raw("mono8", grey), source="x", topic="/c")
    assert out.shape == (6, 8, 3) and np.array_equal(out[..., 1], grey)


@pytest.mark.parametrize("pattern", ["rggb", "bggr", "gbrg", "grbg"])
def test_bayer_flat_colour(pattern):
    flat = np.empty((8, 8, 3), np.uint8)
    flat[...] = (200, 100, 30)
    out = decode_color(raw(f"bayer_{pattern}8", bayer(flat, pattern)), source="x", topic="/c")
    assert tuple(out[4, 4]) == (200, 100, 30)


@pytest.mark.parametrize("encoding", ["16UC1", "mono16"])
@pytest.mark.parametrize("bigendian", [False, True])
def test_uint16_depth_millimetres(encoding, bigendian):
    mm = RNG.integers(0, 6000, (6, 8)).astype(np.uint16)
    arr = mm.astype(">u2") if bigendian else mm
    out = decode_depth(raw(encoding, arr, step=8 * 2 + 2, bigendian=bigendian), source="x", topic="/d")
    assert out.dtype == np.float32 and np.array_equal(out, mm.astype(np.float32) * np.float32(0.001))


@pytest.mark.parametrize("dtype", [np.uint16, np.int16])
def test_mm_to_metres_bit_identical_for_every_16_bit_value(dtype):
    mm = np.arange(65536, dtype=np.int64).astype(np.uint16).view(dtype).reshape(256, 256)
    out = mm_to_metres(mm)
    assert out.dtype == np.float32 and out.shape == mm.shape and out.flags.writeable
    assert np.array_equal(out, mm.astype(np.float32) * np.float32(0.001))
    assert np.array_equal(mm_to_metres(mm[:, ::3]), mm[:, ::3].astype(np.float32) * np.float32(0.001))


def test_32fc1_depth_as_is_nan_to_zero():
    m = RNG.random((6, 8)).astype(np.float32) * 4
    m[0, 0] = np.nan
    out = decode_depth(raw("32FC1", m), source="x", topic="/d")
    assert out[0, 0] == 0 and np.array_equal(out[1:], m[1:])


def test_short_data_names_topic_and_stamp():
    view = raw("rgb8", RGB)._replace(data=b"\0" * 10, stamp_ns=123)
    with pytest.raises(InputError, match=r"topic /cam/image at stamp 123: image data is 10 bytes, shorter"):
        decode_color(view, source="x.bag", topic="/cam/image")


def test_unsupported_encoding_named():
    with pytest.raises(InputError, match="unsupported image encoding 'yuv422'"):
        decode_color(raw("rgb8", RGB)._replace(encoding="yuv422"), source="x", topic="/c")


def test_compressed_colour_png_and_truncated_jpeg():
    ok, png = cv2.imencode(".png", cv2.cvtColor(RGB, cv2.COLOR_RGB2BGR))
    view = ImageView(True, "png", 0, 0, 0, False, png.tobytes(), 1, "")
    assert np.array_equal(decode_color(view, source="x", topic="/c"), RGB)
    _, jpg = cv2.imencode(".jpg", RGB)
    with pytest.raises(InputError, match="truncated JPEG"):
        decode_color(view._replace(encoding="jpeg", data=jpg.tobytes()[:-40]), source="x", topic="/c")


def _compressed_depth(png: bytes, fmt: int = 0, a: float = 0.0, b: float = 0.0) -> bytes:
    return struct.pack("<iff", fmt, a, b) + png


def test_compressed_depth_16uc1_with_and_without_header():
    mm = RNG.integers(0, 6000, (6, 8)).astype(np.uint16)
    png = cv2.imencode(".png", mm)[1].tobytes()
    for data in (_compressed_depth(png), png):
        view = ImageView(True, "16UC1; compressedDepth", 0, 0, 0, False, data, 1, "")
        assert is_depth_encoding(view)
        assert np.array_equal(decode_depth(view, source="x", topic="/d"), mm.astype(np.float32) * np.float32(0.001))


def test_compressed_depth_32fc1_inverse_depth():
    depth = np.full((6, 8), 2.0, np.float32)
    depth[0, 0] = 0
    # compressed_depth_image_transport's quantisation: A = Z0 (Z0 + 1), B = 1 - A / depth_max; q = A / z + B
    a = 100.0 * 101.0
    b = 1.0 - a / 10.0
    q = np.where(depth > 0, np.rint(a / np.where(depth > 0, depth, 1) + b), 0).astype(np.uint16)
    png = cv2.imencode(".png", q)[1].tobytes()
    view = ImageView(True, "32FC1; compressedDepth png", 0, 0, 0, False, _compressed_depth(png, 0, a, b), 1, "")
    out = decode_depth(view, source="x", topic="/d")
    assert out[0, 0] == 0 and np.allclose(out[1:], 2.0, atol=0.01)


def test_compressed_depth_rvl_is_a_clear_error():
    view = ImageView(True, "16UC1; compressedDepth rvl", 0, 0, 0, False, _compressed_depth(b"\0" * 20, 2), 1, "")
    with pytest.raises(InputError, match="RVL"):
        decode_depth(view, source="x", topic="/d")


def test_type_names_and_foxglove_json_view():
    assert normalize_type("sensor_msgs/msg/Image") == normalize_type("sensor_msgs/Image") == "sensor_msgs/Image"
    import base64

    msg = {"timestamp": {"sec": 2, "nsec": 5}, "frame_id": "f", "width": 8, "height": 6, "encoding": "rgb8",
           "step": 24, "data": base64.b64encode(RGB.tobytes()).decode()}
    view = image_view(msg, msgtype="foxglove.RawImage")
    assert view.stamp_ns == 2_000_000_005 and view.frame_id == "f"
    assert np.array_equal(decode_color(view, source="x", topic="/c"), RGB)


def test_intrinsics_from_info_variants():
    ros2 = type("Info", (), {"k": [500.0, 0, 320, 0, 501.0, 240, 0, 0, 1], "d": [0.1, 0, 0, 0, 0], "width": 640,
                             "height": 480, "distortion_model": "plumb_bob"})()
    k = intrinsics_from_info(ros2)
    assert (k.fx, k.fy, k.cx, k.cy, k.width) == (500, 501, 320, 240, 640) and k.distortion[0] == 0.1
    fox = {"K": [400.0, 0, 10, 0, 400, 20, 0, 0, 1], "D": [], "width": 64, "height": 48, "distortion_model": ""}
    assert intrinsics_from_info(fox).fx == 400
    assert intrinsics_from_info({"K": [0.0] * 9, "width": 0, "height": 0}) is None  # uncalibrated
