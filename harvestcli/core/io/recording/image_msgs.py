"""Image and camera-info messages → arrays and intrinsics, whichever library decoded them.

Works on the message objects of rosbags (ROS1 and ROS2), mcap-ros1/mcap-ros2 (genpy-style or dynamic
classes), Foxglove protobuf messages and Foxglove JSON dicts. Imports neither rosbags nor mcap.

Colour comes back (H, W, 3) uint8 RGB, depth (H, W) float32 metres (0 where invalid).
"""

from __future__ import annotations

import base64
import re
from typing import Any, NamedTuple

import numpy as np

from harvestcli.core.errors import InputError
from harvestcli.core.records import CameraIntrinsics

# Normalised type names (`pkg/msg/Name` and `pkg/Name` both become `pkg/Name`).
RAW_IMAGE_TYPES = frozenset({"sensor_msgs/Image", "foxglove.RawImage", "foxglove_msgs/RawImage"})
COMPRESSED_IMAGE_TYPES = frozenset(
    {"sensor_msgs/CompressedImage", "foxglove.CompressedImage", "foxglove_msgs/CompressedImage"}
)
INFO_TYPES = frozenset({"sensor_msgs/CameraInfo", "foxglove.CameraCalibration", "foxglove_msgs/CameraCalibration"})
IMAGE_TYPES = RAW_IMAGE_TYPES | COMPRESSED_IMAGE_TYPES

DEPTH_ENCODINGS = frozenset({"16uc1", "mono16", "32fc1", "16sc1"})

# Raw encodings: (numpy dtype, channels). Bayer patterns are demosaiced by OpenCV.
_RAW_LAYOUT: dict[str, tuple[str, int]] = {
    "rgb8": ("u1", 3), "bgr8": ("u1", 3), "rgba8": ("u1", 4), "bgra8": ("u1", 4),
    "mono8": ("u1", 1), "8uc1": ("u1", 1), "8uc3": ("u1", 3), "8uc4": ("u1", 4),
    "rgb16": ("u2", 3), "bgr16": ("u2", 3), "rgba16": ("u2", 4), "bgra16": ("u2", 4),
    "mono16": ("u2", 1), "16uc1": ("u2", 1), "16sc1": ("i2", 1), "32fc1": ("f4", 1),
    "bayer_rggb8": ("u1", 1), "bayer_bggr8": ("u1", 1), "bayer_gbrg8": ("u1", 1), "bayer_grbg8": ("u1", 1),
    "bayer_rggb16": ("u2", 1), "bayer_bggr16": ("u2", 1), "bayer_gbrg16": ("u2", 1), "bayer_grbg16": ("u2", 1),
}
# ROS bayer pattern → OpenCV conversion code name (OpenCV names the pattern by its second row).
_BAYER_CV = {"rggb": "COLOR_BayerBG2RGB", "bggr": "COLOR_BayerRG2RGB", "gbrg": "COLOR_BayerGR2RGB",
             "grbg": "COLOR_BayerGB2RGB"}

SUPPORTED_ENCODINGS = tuple(sorted(_RAW_LAYOUT))

_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def normalize_type(name: str) -> str:
    """`sensor_msgs/msg/Image` and `sensor_msgs/Image` → `sensor_msgs/Image`; Foxglove names unchanged."""
    return name.replace("/msg/", "/")


class ImageView(NamedTuple):
    """The fields of one image message, not yet decoded. For compressed images `encoding` is the format."""

    compressed: bool
    encoding: str
    width: int
    height: int
    step: int
    bigendian: bool
    data: Any  # bytes, memoryview or uint8 ndarray
    stamp_ns: int  # header stamp; 0 when the message has none
    frame_id: str


def _stamp_ns(stamp: Any) -> int:
    if stamp is None:
        return 0
    if isinstance(stamp, dict):
        return int(stamp.get("sec", 0)) * 1_000_000_000 + int(stamp.get("nsec", stamp.get("nanosec", 0)))
    for s_name, ns_name in (("sec", "nanosec"), ("secs", "nsecs"), ("sec", "nsec"), ("seconds", "nanos")):
        s = getattr(stamp, s_name, None)
        if s is not None:
            return int(s) * 1_000_000_000 + int(getattr(stamp, ns_name, 0) or 0)
    return 0


def _bytes_field(value: Any) -> Any:
    if isinstance(value, str):  # Foxglove JSON: bytes as base64
        return base64.b64decode(value)
    if isinstance(value, list):
        return bytes(value)
    return value


def image_view(msg: Any, *, msgtype: str) -> ImageView:
    """Read the fields of an image message of normalised type `msgtype` (see IMAGE_TYPES)."""
    compressed = msgtype in COMPRESSED_IMAGE_TYPES
    if isinstance(msg, dict):  # Foxglove JSON
        get = msg.get
        stamp, frame_id = get("timestamp"), get("frame_id", "")
        if compressed:
            return ImageView(True, str(get("format", "")), 0, 0, 0, False, _bytes_field(get("data", b"")),
                             _stamp_ns(stamp), str(frame_id))
        return ImageView(False, str(get("encoding", "")), int(get("width", 0)), int(get("height", 0)),
                         int(get("step", 0)), False, _bytes_field(get("data", b"")), _stamp_ns(stamp), str(frame_id))
    header = getattr(msg, "header", None)
    if header is not None:  # ROS
        stamp, frame_id = header.stamp, header.frame_id
    else:  # Foxglove protobuf / foxglove_msgs
        stamp, frame_id = getattr(msg, "timestamp", None), getattr(msg, "frame_id", "")
    if compressed:
        return ImageView(True, str(msg.format), 0, 0, 0, False, _bytes_field(msg.data), _stamp_ns(stamp), str(frame_id))
    return ImageView(
        False, str(msg.encoding), int(msg.width), int(msg.height), int(msg.step),
        bool(getattr(msg, "is_bigendian", False)), _bytes_field(msg.data), _stamp_ns(stamp), str(frame_id),
    )


def info_stamp_ns(msg: Any) -> int:
    if isinstance(msg, dict):
        return _stamp_ns(msg.get("timestamp"))
    header = getattr(msg, "header", None)
    return _stamp_ns(header.stamp if header is not None else getattr(msg, "timestamp", None))


def intrinsics_from_info(msg: Any, *, cache: dict[Any, CameraIntrinsics | None] | None = None) -> CameraIntrinsics | None:
    """CameraInfo / CameraCalibration → intrinsics; None when uncalibrated (K all zero, no size).

    `cache` maps the calibration's contents to the intrinsics already built, for streams that repeat them.
    """
    def field(*names: str) -> Any:
        for n in names:
            v = msg.get(n) if isinstance(msg, dict) else getattr(msg, n, None)
            if v is not None:
                return v
        return None

    k = field("k", "K")
    if k is None:
        return None
    k = tuple(float(v) for v in k)
    width, height = int(field("width") or 0), int(field("height") or 0)
    d = field("d", "D")
    d = tuple(float(v) for v in (d if d is not None else ()))
    model = str(field("distortion_model") or "plumb_bob")
    key = (k, d, width, height, model)
    if cache is not None and key in cache:
        return cache[key]
    intr = None
    if len(k) == 9 and k[0] > 0 and k[4] > 0 and width > 0 and height > 0:
        try:
            intr = CameraIntrinsics(fx=k[0], fy=k[4], cx=k[2], cy=k[5], width=width, height=height,
                                    distortion_model=model, distortion=d)
        except ValueError:
            intr = None
    if cache is not None:
        if len(cache) > 64:
            cache.clear()
        cache[key] = intr
    return intr


def is_depth_encoding(view: ImageView, topic: str = "") -> bool:
    """Whether an image message holds metric depth: by its encoding, else by its topic name."""
    enc = view.encoding.lower()
    if view.compressed:
        return "compresseddepth" in enc.replace(" ", "") or "compressed_depth" in enc
    if enc in DEPTH_ENCODINGS:
        return True
    if enc in _RAW_LAYOUT:
        return False
    return "depth" in topic.lower()


# ---------------------------------------------------------------------------------------------------------------


def _where(topic: str, stamp_ns: int) -> str:
    return f"topic {topic} at stamp {stamp_ns}"


def _raw_array(view: ImageView, *, source: object, topic: str) -> tuple[np.ndarray, str]:
    """(H, W[, C]) array of a raw image, honouring `step` and `is_bigendian`; a view into the message bytes."""
    enc = view.encoding.lower()
    layout = _RAW_LAYOUT.get(enc)
    if layout is None:
        raise InputError(source, f"{_where(topic, view.stamp_ns)}: unsupported image encoding {view.encoding!r} "
                                 f"(supported: {', '.join(SUPPORTED_ENCODINGS)})")
    kind, channels = layout
    dtype = np.dtype(kind)
    if dtype.itemsize > 1:
        dtype = dtype.newbyteorder(">" if view.bigendian else "<")
    w, h = view.width, view.height
    if w <= 0 or h <= 0:
        raise InputError(source, f"{_where(topic, view.stamp_ns)}: image has size {w}x{h}")
    row = w * channels * dtype.itemsize
    step = view.step or row
    buf = np.frombuffer(view.data, dtype=np.uint8)
    need = step * (h - 1) + row
    if step < row or buf.size < need:
        raise InputError(
            source,
            f"{_where(topic, view.stamp_ns)}: image data is {buf.size} bytes, shorter than "
            f"{w}x{h}x{channels} {view.encoding} needs ({need} bytes, step {step})",
        )
    if step == row:
        arr = buf[: h * row].view(dtype)
    else:  # padded rows
        arr = np.lib.stride_tricks.as_strided(buf, shape=(h, row), strides=(step, 1))
        arr = np.ascontiguousarray(arr).view(dtype)
    arr = arr.reshape((h, w, channels) if channels > 1 else (h, w))
    if not arr.dtype.isnative:
        arr = arr.astype(arr.dtype.newbyteorder("="))
    return arr, enc


def _cv2():
    from harvestcli.core.io.images import _cv2 as quiet_cv2  # cv2 with its log silenced, set in one place

    return quiet_cv2()


def _to_u8(arr: np.ndarray) -> np.ndarray:
    if arr.dtype == np.uint8:
        return arr
    if arr.dtype == np.uint16:
        return (arr >> 8).astype(np.uint8)
    if arr.dtype == np.int16:
        return (np.clip(arr, 0, None).astype(np.uint16) >> 7).astype(np.uint8)
    finite = np.nan_to_num(arr.astype(np.float32), nan=0.0, posinf=0.0, neginf=0.0)
    top = float(finite.max()) or 1.0
    return np.clip(finite * (255.0 / top), 0, 255).astype(np.uint8)


def decode_color(view: ImageView, *, source: object, topic: str) -> np.ndarray:
    """An image message → (H, W, 3) uint8 RGB (a new, writable array)."""
    if view.compressed:
        return _decode_compressed_color(view, source=source, topic=topic)
    arr, enc = _raw_array(view, source=source, topic=topic)
    cv2 = _cv2()
    if enc.startswith("bayer_"):
        code = getattr(cv2, _BAYER_CV[enc[6:10]])
        rgb = cv2.cvtColor(np.ascontiguousarray(arr), code)
        return _to_u8(rgb) if rgb.dtype != np.uint8 else rgb
    if arr.ndim == 2:
        return cv2.cvtColor(np.ascontiguousarray(_to_u8(arr)), cv2.COLOR_GRAY2RGB)
    arr = _to_u8(arr)
    if enc in ("rgb8", "rgb16"):
        return arr.copy()
    if enc in ("bgr8", "bgr16", "8uc3"):  # 8UC3: OpenCV's channel order, BGR
        return cv2.cvtColor(arr, cv2.COLOR_BGR2RGB)
    if enc in ("rgba8", "rgba16"):
        return cv2.cvtColor(arr, cv2.COLOR_RGBA2RGB)
    return cv2.cvtColor(arr, cv2.COLOR_BGRA2RGB)  # bgra8, bgra16, 8uc4


def _decode_compressed_color(view: ImageView, *, source: object, topic: str) -> np.ndarray:
    from harvestcli.core.io.images import decode_image_bytes

    if is_depth_encoding(view):
        raise InputError(source, f"{_where(topic, view.stamp_ns)}: format {view.encoding!r} is compressed depth, "
                                 "not a colour image (give it as --depth-topic)")
    try:
        return decode_image_bytes(view.data, source=f"{source} {_where(topic, view.stamp_ns)}")
    except InputError as err:
        raise InputError(source, f"{_where(topic, view.stamp_ns)}: {err.problem} (format {view.encoding!r})") from None


def decode_depth(view: ImageView, *, source: object, topic: str) -> np.ndarray:
    """A depth message → (H, W) float32 metres: uint16 millimetres × 0.001, 32FC1 metres as is, 0 = invalid."""
    if view.compressed:
        return _decode_compressed_depth(view, source=source, topic=topic)
    arr, enc = _raw_array(view, source=source, topic=topic)
    if arr.ndim != 2 or enc.startswith("bayer_") or enc in ("mono8", "8uc1"):
        raise InputError(source, f"{_where(topic, view.stamp_ns)}: encoding {view.encoding!r} is not depth "
                                 "(expected 16UC1/mono16 millimetres or 32FC1 metres)")
    if arr.dtype == np.float32:
        out = arr.astype(np.float32, copy=True)
        out[~np.isfinite(out)] = 0.0
        return out
    return mm_to_metres(arr)


def mm_to_metres(mm: np.ndarray) -> np.ndarray:
    """(H, W) uint16/int16 millimetres → float32 metres in one pass over the pixels (a new array).

    OpenCV's scaled conversion, bit-identical to `mm.astype(np.float32) * np.float32(0.001)` for every
    16-bit value (a test checks all of them) without numpy's intermediate float copy.
    """
    cv2 = _cv2()
    return cv2.multiply(np.ascontiguousarray(mm), 1.0, scale=0.001, dtype=cv2.CV_32F)


def _decode_compressed_depth(view: ImageView, *, source: object, topic: str) -> np.ndarray:
    """compressed_depth_image_transport: a 12-byte ConfigHeader (int32 format, float32 depthParam[2]) + PNG."""
    fmt = view.encoding
    data = bytes(view.data) if not isinstance(view.data, bytes) else view.data
    where = _where(topic, view.stamp_ns)
    m = re.match(r"\s*([0-9A-Za-z]+)\s*;", fmt)
    depth_enc = (m.group(1) if m else "16UC1").lower()
    if "rvl" in fmt.lower():
        raise InputError(source, f"{where}: compressedDepth with RVL coding is not supported (only PNG); "
                                 "re-record with the png format")
    if data[:8] == _PNG_MAGIC:
        header, png = None, data
    elif data[12:20] == _PNG_MAGIC:
        header, png = data[:12], data[12:]
    else:
        raise InputError(source, f"{where}: compressedDepth data is neither PNG nor ConfigHeader+PNG "
                                 f"(format {fmt!r})")
    cv2 = _cv2()
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None or img.ndim != 2:
        raise InputError(source, f"{where}: cannot decode compressedDepth PNG (format {fmt!r})")
    if depth_enc == "32fc1":
        if header is None:
            raise InputError(source, f"{where}: 32FC1 compressedDepth without its ConfigHeader")
        fmt_id, quant_a, quant_b = np.frombuffer(header, dtype="<i4,<f4,<f4", count=1)[0]
        if int(fmt_id) == 2:
            raise InputError(source, f"{where}: compressedDepth with RVL coding is not supported (only PNG)")
        inv = img.astype(np.float32)
        with np.errstate(divide="ignore", invalid="ignore"):
            depth = np.float32(quant_a) / (inv - np.float32(quant_b))
        depth[(img == 0) | ~np.isfinite(depth)] = 0.0
        return depth.astype(np.float32)
    if img.dtype != np.uint16:
        raise InputError(source, f"{where}: compressedDepth PNG is {img.dtype}, expected 16-bit millimetres")
    return mm_to_metres(img)


def image_size(view: ImageView, *, source: object, topic: str) -> tuple[int, int]:
    """(width, height) of an image message; compressed ones are decoded to find out."""
    if not view.compressed:
        return view.width, view.height
    arr = decode_depth(view, source=source, topic=topic) if is_depth_encoding(view) else \
        decode_color(view, source=source, topic=topic)
    return int(arr.shape[1]), int(arr.shape[0])
