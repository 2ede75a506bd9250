"""Writing `Frame`s as recordings: ROS1 bags, ROS2 bags (sqlite3 or mcap storage) and plain MCAP logs.

Every byte of a bag or MCAP file is written by the libraries' own writers (`rosbags.rosbag1.Writer`,
`rosbags.rosbag2.Writer`, `mcap.writer.Writer`); this module only builds message payloads (with rosbags'
serialisers, protobuf or JSON) and chooses topics. Frames are written as they arrive, so memory stays flat.

    from harvestcli.core.io.writers.recording import write_recording
    write_recording("out.bag", frames, format="ros1")
    write_recording("out_bag", frames, format="ros2-mcap", message_compression="zstd")
    write_recording("out.mcap", frames, format="mcap", mcap_encoding="foxglove-protobuf")

Topics (defaults; image_transport naming for compressed encodings):

    colour      /camera/color/image_raw             (.../image_raw/compressed for jpeg/png)
    depth       /camera/aligned_depth_to_color/image_raw   (.../image_raw/compressedDepth)
    colour info /camera/color/camera_info           (only for frames with intrinsics)
    depth info  /camera/aligned_depth_to_color/camera_info  (same intrinsics: depth is aligned to colour)
    transforms  /tf                                 (only when `transforms` is given)
"""

from __future__ import annotations

import base64
import json
import os
import shutil
import struct
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Iterable, Iterator, Sequence

import numpy as np

from harvestcli.core.errors import UsageError
from harvestcli.core.records import CameraIntrinsics, Frame

if TYPE_CHECKING:  # pragma: no cover
    pass

FORMATS = ("ros1", "ros2", "ros2-mcap", "mcap")
MCAP_ENCODINGS = ("ros1", "ros2", "foxglove-json", "foxglove-protobuf")
MESSAGE_COMPRESSIONS = ("zstd", "lz4")

RAW_COLOR_ENCODINGS = (
    "rgb8", "bgr8", "rgba8", "bgra8", "mono8", "8UC3",
    "bayer_rggb8", "bayer_bggr8", "bayer_gbrg8", "bayer_grbg8",
)
COMPRESSED_COLOR_ENCODINGS = ("jpeg", "png")
COLOR_ENCODINGS = RAW_COLOR_ENCODINGS + COMPRESSED_COLOR_ENCODINGS
RAW_DEPTH_ENCODINGS = ("16UC1", "mono16", "32FC1")
COMPRESSED_DEPTH_ENCODINGS = ("compressedDepth", "compressedDepth-32FC1")
DEPTH_ENCODINGS = RAW_DEPTH_ENCODINGS + COMPRESSED_DEPTH_ENCODINGS

DEFAULT_COLOR_TOPIC = "/camera/color/image_raw"
DEFAULT_DEPTH_TOPIC = "/camera/aligned_depth_to_color/image_raw"
DEFAULT_INFO_TOPIC = "/camera/color/camera_info"
DEFAULT_DEPTH_INFO_TOPIC = "/camera/aligned_depth_to_color/camera_info"
DEFAULT_TF_TOPIC = "/tf"
DEFAULT_FRAME_ID = "camera_color_optical_frame"

# compressed_depth_image_transport: ConfigHeader {int32 format (INV_DEPTH = 0); float depthParam[2]}.
COMPRESSED_DEPTH_HEADER = struct.Struct("<iff")
# Its defaults for 32FC1 inverse-depth quantisation (depth_max metres, depth_quantization).
COMPRESSED_DEPTH_MAX_M = 10.0
COMPRESSED_DEPTH_QUANTIZATION = 100.0

# Which colour channel (RGB index) sits at each position of the 2x2 Bayer tile, row-major.
_BAYER_TILES = {"rggb": (0, 1, 1, 2), "bggr": (2, 1, 1, 0), "gbrg": (1, 2, 0, 1), "grbg": (1, 0, 2, 1)}


@dataclass(frozen=True, kw_only=True)
class StampedTransform:
    """`T_parent_child` (4x4, maps points in `child_frame_id` into `parent_frame_id`); stamp defaults to the frame's."""

    parent_frame_id: str
    child_frame_id: str
    T_parent_child: np.ndarray  # noqa: N815 - the project's transform naming
    stamp_ns: int | None = None

    def __post_init__(self) -> None:
        T = np.asarray(self.T_parent_child, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f"T_parent_child must be a finite 4x4 matrix, got shape {T.shape}")
        if not self.parent_frame_id or not self.child_frame_id:
            raise ValueError("a transform needs both parent_frame_id and child_frame_id")
        object.__setattr__(self, "T_parent_child", T)


TransformsArg = (
    Iterable[Sequence["StampedTransform | tuple[str, str, Any]"]]
    | Callable[[Frame], Sequence["StampedTransform | tuple[str, str, Any]"]]
    | None
)


@dataclass
class RecordingWritten:
    """What `write_recording` wrote: per topic its message type and count."""

    path: Path
    format: str
    frames: int = 0
    topics: dict[str, dict[str, Any]] = field(default_factory=dict)
    start_ns: int | None = None
    end_ns: int | None = None


# ---------------------------------------------------------------------------------------------------------------
# Pixel payloads: pure numpy/OpenCV, shared by every container.


@dataclass(frozen=True)
class ImagePayload:
    """A raw image (`encoding`, `step`, `data`) or a compressed one (`format`, `data`), ready for a message."""

    compressed: bool
    data: bytes
    width: int
    height: int
    encoding: str = ""  # raw images: the sensor_msgs/Image encoding
    step: int = 0
    format: str = ""  # compressed images: the sensor_msgs/CompressedImage format string


def _cv2():
    import cv2

    return cv2


def bayer_mosaic(rgb: np.ndarray, pattern: str) -> np.ndarray:
    """The (H, W) uint8 Bayer mosaic of an RGB image; `pattern` is 'rggb', 'bggr', 'gbrg' or 'grbg'."""
    tile = _BAYER_TILES[pattern]
    mosaic = np.empty(rgb.shape[:2], dtype=np.uint8)
    for i, channel in enumerate(tile):
        dy, dx = divmod(i, 2)
        mosaic[dy::2, dx::2] = rgb[dy::2, dx::2, channel]
    return mosaic


def encode_color(rgb: np.ndarray, encoding: str, *, jpeg_quality: int = 95, legacy_format: bool = False) -> ImagePayload:
    """Encode an (H, W, 3) uint8 RGB image as `encoding` (see COLOR_ENCODINGS).

    Lossy cases: 'mono8' keeps OpenCV's grey; bayer keeps one channel per pixel; 'jpeg' is JPEG.
    Compressed formats are written as compressed_image_transport does ('rgb8; jpeg compressed bgr8'), or as
    the bare 'jpeg'/'png' of older recorders with `legacy_format`.
    """
    cv2 = _cv2()
    h, w = rgb.shape[:2]
    if encoding in COMPRESSED_COLOR_ENCODINGS:
        bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
        if encoding == "jpeg":
            ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
        else:
            ok, buf = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, 3])
        if not ok:  # pragma: no cover - OpenCV encodes any uint8 BGR image
            raise UsageError(f"OpenCV could not encode a {w}x{h} image as {encoding}")
        fmt = encoding if legacy_format else f"rgb8; {encoding} compressed bgr8"
        return ImagePayload(compressed=True, data=buf.tobytes(), width=w, height=h, format=fmt)
    if encoding == "rgb8":
        arr = rgb
    elif encoding in ("bgr8", "8UC3"):
        arr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    elif encoding == "rgba8":
        arr = cv2.cvtColor(rgb, cv2.COLOR_RGB2RGBA)
    elif encoding == "bgra8":
        arr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGRA)
    elif encoding == "mono8":
        arr = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    elif encoding.startswith("bayer_") and encoding[6:10] in _BAYER_TILES and encoding.endswith("8"):
        arr = bayer_mosaic(rgb, encoding[6:10])
    else:
        raise UsageError(f"unsupported colour encoding {encoding!r}: expected one of {', '.join(COLOR_ENCODINGS)}")
    arr = np.ascontiguousarray(arr)
    step = w * (arr.shape[2] if arr.ndim == 3 else 1)
    return ImagePayload(compressed=False, data=arr.tobytes(), width=w, height=h, encoding=encoding, step=step)


def depth_mm(depth_m: np.ndarray) -> np.ndarray:
    """Metres → uint16 millimetres (rounded), 0 for invalid (NaN, non-positive, beyond 65.535 m)."""
    from harvestcli.core.io.images import depth_to_mm_u16

    return depth_to_mm_u16(depth_m)


def compressed_depth_quant_params(
    *, depth_max_m: float = COMPRESSED_DEPTH_MAX_M, depth_quantization: float = COMPRESSED_DEPTH_QUANTIZATION
) -> tuple[float, float]:
    """compressed_depth_image_transport's inverse-depth parameters (A, B) for 32FC1, in float32 as it computes them."""
    z0 = np.float32(depth_quantization)
    a = np.float32(z0 * (z0 + np.float32(1.0)))
    b = np.float32(np.float32(1.0) - a / np.float32(depth_max_m))
    return float(a), float(b)


def encode_depth(depth_m: np.ndarray, encoding: str) -> ImagePayload:
    """Encode (H, W) float32 metres as `encoding` (see DEPTH_ENCODINGS).

    '16UC1'/'mono16' store rounded millimetres; '32FC1' stores the metres as they are; 'compressedDepth' is
    compressed_depth_image_transport's PNG of uint16 mm after its 12-byte header ('16UC1; compressedDepth png');
    'compressedDepth-32FC1' is its inverse-depth quantised 32FC1 form ('32FC1; compressedDepth png').
    """
    h, w = depth_m.shape
    if encoding in ("16UC1", "mono16"):
        arr = depth_mm(depth_m)
        return ImagePayload(compressed=False, data=arr.tobytes(), width=w, height=h, encoding=encoding, step=2 * w)
    if encoding == "32FC1":
        arr = np.ascontiguousarray(depth_m, dtype="<f4")
        return ImagePayload(compressed=False, data=arr.tobytes(), width=w, height=h, encoding=encoding, step=4 * w)
    cv2 = _cv2()
    if encoding == "compressedDepth":
        header = COMPRESSED_DEPTH_HEADER.pack(0, 0.0, 0.0)
        ok, buf = cv2.imencode(".png", depth_mm(depth_m), [cv2.IMWRITE_PNG_COMPRESSION, 3])
        fmt = "16UC1; compressedDepth png"
    elif encoding == "compressedDepth-32FC1":
        a, b = compressed_depth_quant_params()
        d = np.nan_to_num(np.asarray(depth_m, dtype=np.float32), nan=np.inf)
        valid = (d > 0) & (d < np.float32(COMPRESSED_DEPTH_MAX_M))
        inv = np.zeros(d.shape, dtype=np.float32)
        inv[valid] = np.float32(a) / d[valid] + np.float32(b)
        # The C++ encoder assigns the float to an unsigned short: truncation toward zero.
        quantised = np.clip(inv, 0, 65535).astype(np.uint16)
        header = COMPRESSED_DEPTH_HEADER.pack(0, a, b)
        ok, buf = cv2.imencode(".png", quantised, [cv2.IMWRITE_PNG_COMPRESSION, 3])
        fmt = "32FC1; compressedDepth png"
    else:
        raise UsageError(f"unsupported depth encoding {encoding!r}: expected one of {', '.join(DEPTH_ENCODINGS)}")
    if not ok:  # pragma: no cover
        raise UsageError(f"OpenCV could not encode a {w}x{h} depth image as PNG")
    return ImagePayload(compressed=True, data=header + buf.tobytes(), width=w, height=h, format=fmt)


def _quat_xyzw_from_matrix(T: np.ndarray) -> tuple[float, float, float, float]:
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(T[:3, :3]).as_quat()
    return float(x), float(y), float(z), float(w)


def _as_transform(item: Any) -> StampedTransform:
    if isinstance(item, StampedTransform):
        return item
    if isinstance(item, (tuple, list)) and len(item) in (3, 4):
        return StampedTransform(
            parent_frame_id=item[0], child_frame_id=item[1], T_parent_child=item[2],
            stamp_ns=item[3] if len(item) == 4 else None,
        )
    raise ValueError(f"a transform must be a StampedTransform or (parent, child, T_parent_child), got {item!r}")


# ---------------------------------------------------------------------------------------------------------------
# Message codecs: turn payloads into serialised messages of one family (ROS1, ROS2 CDR, Foxglove JSON/protobuf).


class _Codec:
    """Builds serialised messages. `kinds`: image, compressed, info, tf."""

    def type_name(self, kind: str) -> str:
        raise NotImplementedError

    def image(self, p: ImagePayload, *, stamp_ns: int, frame_id: str, seq: int) -> bytes:
        raise NotImplementedError

    def info(self, k: CameraIntrinsics, *, stamp_ns: int, frame_id: str, seq: int) -> bytes:
        raise NotImplementedError

    def tf(self, transforms: Sequence[StampedTransform], *, stamp_ns: int, seq: int) -> bytes:
        raise NotImplementedError


class _RosCodec(_Codec):
    """sensor_msgs / tf2_msgs through a rosbags typestore (ROS1 Noetic or ROS2 Humble definitions)."""

    TYPES = {
        "image": "sensor_msgs/msg/Image",
        "compressed": "sensor_msgs/msg/CompressedImage",
        "info": "sensor_msgs/msg/CameraInfo",
        "tf": "tf2_msgs/msg/TFMessage",
    }

    def __init__(self, ros_version: int) -> None:
        from rosbags.typesys import Stores, get_typestore

        self.ros_version = ros_version
        self.typestore = get_typestore(Stores.ROS1_NOETIC if ros_version == 1 else Stores.ROS2_HUMBLE)
        if "tf2_msgs/msg/TFMessage" not in self.typestore.types:  # rosbags' Noetic store lacks tf2_msgs
            from rosbags.typesys import get_types_from_msg

            self.typestore.register(get_types_from_msg(
                "geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"))
        t = self.typestore.types
        self._Header = t["std_msgs/msg/Header"]
        self._Time = t["builtin_interfaces/msg/Time"]
        self._Image = t["sensor_msgs/msg/Image"]
        self._Compressed = t["sensor_msgs/msg/CompressedImage"]
        self._Info = t["sensor_msgs/msg/CameraInfo"]
        self._Roi = t["sensor_msgs/msg/RegionOfInterest"]
        self._TF = t["tf2_msgs/msg/TFMessage"]
        self._TS = t["geometry_msgs/msg/TransformStamped"]
        self._Tr = t["geometry_msgs/msg/Transform"]
        self._V3 = t["geometry_msgs/msg/Vector3"]
        self._Q = t["geometry_msgs/msg/Quaternion"]
        self._serialize = self.typestore.serialize_ros1 if ros_version == 1 else self.typestore.serialize_cdr

    def type_name(self, kind: str) -> str:
        return self.TYPES[kind]

    def msgdef(self, kind: str) -> tuple[str, str]:
        """(definition text, md5 or rihs01 hash) for an MCAP schema or a bag connection."""
        msgtype = self.TYPES[kind]
        if self.ros_version == 1:
            return self.typestore.generate_msgdef(msgtype)
        text, _ = self.typestore.generate_msgdef(msgtype, ros_version=2)
        return text, self.typestore.hash_rihs01(msgtype)

    def _header(self, stamp_ns: int, frame_id: str, seq: int) -> Any:
        stamp = self._Time(sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000)
        if self.ros_version == 1:
            return self._Header(seq=seq, stamp=stamp, frame_id=frame_id)
        return self._Header(stamp=stamp, frame_id=frame_id)

    def image(self, p: ImagePayload, *, stamp_ns: int, frame_id: str, seq: int) -> bytes:
        header = self._header(stamp_ns, frame_id, seq)
        data = np.frombuffer(p.data, dtype=np.uint8)
        if p.compressed:
            msg = self._Compressed(header=header, format=p.format, data=data)
            return bytes(self._serialize(msg, self.TYPES["compressed"]))
        msg = self._Image(header=header, height=p.height, width=p.width, encoding=p.encoding, is_bigendian=0,
                          step=p.step, data=data)
        return bytes(self._serialize(msg, self.TYPES["image"]))

    def info(self, k: CameraIntrinsics, *, stamp_ns: int, frame_id: str, seq: int) -> bytes:
        K = np.array([k.fx, 0.0, k.cx, 0.0, k.fy, k.cy, 0.0, 0.0, 1.0])
        R = np.eye(3).ravel()
        P = np.array([k.fx, 0.0, k.cx, 0.0, 0.0, k.fy, k.cy, 0.0, 0.0, 0.0, 1.0, 0.0])
        D = np.array(k.distortion or (0.0,) * 5, dtype=np.float64)
        roi = self._Roi(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
        arrays = {"D": D, "K": K, "R": R, "P": P} if self.ros_version == 1 else {"d": D, "k": K, "r": R, "p": P}
        msg = self._Info(header=self._header(stamp_ns, frame_id, seq), height=k.height, width=k.width,
                         distortion_model=k.distortion_model, binning_x=0, binning_y=0, roi=roi, **arrays)
        return bytes(self._serialize(msg, self.TYPES["info"]))

    def tf(self, transforms: Sequence[StampedTransform], *, stamp_ns: int, seq: int) -> bytes:
        items = []
        for t in transforms:
            T = t.T_parent_child
            x, y, z, w = _quat_xyzw_from_matrix(T)
            items.append(self._TS(
                header=self._header(stamp_ns if t.stamp_ns is None else t.stamp_ns, t.parent_frame_id, seq),
                child_frame_id=t.child_frame_id,
                transform=self._Tr(translation=self._V3(x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
                                   rotation=self._Q(x=x, y=y, z=z, w=w)),
            ))
        return bytes(self._serialize(self._TF(transforms=items), self.TYPES["tf"]))


def _timestamp_dict(stamp_ns: int) -> dict[str, int]:
    return {"sec": stamp_ns // 1_000_000_000, "nsec": stamp_ns % 1_000_000_000}


_JSON_TIME = {"type": "object", "title": "time", "properties": {
    "sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}}
_JSON_BYTES = {"type": "string", "contentEncoding": "base64"}

FOXGLOVE_JSON_SCHEMAS: dict[str, dict[str, Any]] = {
    "foxglove.RawImage": {"title": "foxglove.RawImage", "description": "A raw image", "type": "object",
                          "properties": {"timestamp": _JSON_TIME, "frame_id": {"type": "string"},
                                         "width": {"type": "integer", "minimum": 0},
                                         "height": {"type": "integer", "minimum": 0},
                                         "encoding": {"type": "string"}, "step": {"type": "integer", "minimum": 0},
                                         "data": _JSON_BYTES}},
    "foxglove.CompressedImage": {"title": "foxglove.CompressedImage", "description": "A compressed image",
                                 "type": "object",
                                 "properties": {"timestamp": _JSON_TIME, "frame_id": {"type": "string"},
                                                "data": _JSON_BYTES, "format": {"type": "string"}}},
    "foxglove.CameraCalibration": {
        "title": "foxglove.CameraCalibration", "description": "Camera calibration parameters", "type": "object",
        "properties": {"timestamp": _JSON_TIME, "frame_id": {"type": "string"},
                       "width": {"type": "integer", "minimum": 0}, "height": {"type": "integer", "minimum": 0},
                       "distortion_model": {"type": "string"},
                       "D": {"type": "array", "items": {"type": "number"}},
                       "K": {"type": "array", "items": {"type": "number"}, "minItems": 9, "maxItems": 9},
                       "R": {"type": "array", "items": {"type": "number"}, "minItems": 9, "maxItems": 9},
                       "P": {"type": "array", "items": {"type": "number"}, "minItems": 12, "maxItems": 12}}},
    "foxglove.FrameTransforms": {
        "title": "foxglove.FrameTransforms", "description": "An array of FrameTransform messages", "type": "object",
        "properties": {"transforms": {"type": "array", "items": {
            "type": "object", "title": "foxglove.FrameTransform",
            "properties": {"timestamp": _JSON_TIME, "parent_frame_id": {"type": "string"},
                           "child_frame_id": {"type": "string"},
                           "translation": {"type": "object", "title": "foxglove.Vector3", "properties": {
                               a: {"type": "number"} for a in "xyz"}},
                           "rotation": {"type": "object", "title": "foxglove.Quaternion", "properties": {
                               a: {"type": "number"} for a in "xyzw"}}}}}}},
}


class _FoxgloveCodec(_Codec):
    """Foxglove schemas; `to_bytes(type_name, dict)` serialises (JSON or protobuf)."""

    TYPES = {"image": "foxglove.RawImage", "compressed": "foxglove.CompressedImage",
             "info": "foxglove.CameraCalibration", "tf": "foxglove.FrameTransforms"}

    def type_name(self, kind: str) -> str:
        return self.TYPES[kind]

    def to_bytes(self, type_name: str, msg: dict[str, Any]) -> bytes:
        raise NotImplementedError

    def image(self, p: ImagePayload, *, stamp_ns: int, frame_id: str, seq: int) -> bytes:
        if p.compressed:
            if "compressedDepth" in p.format:
                raise UsageError("Foxglove CompressedImage has no compressedDepth form: use a raw depth encoding")
            fmt = p.format.split(";")[1].split()[0] if ";" in p.format else p.format
            return self.to_bytes(self.TYPES["compressed"], {"timestamp": stamp_ns, "frame_id": frame_id,
                                                            "data": p.data, "format": fmt})
        return self.to_bytes(self.TYPES["image"], {
            "timestamp": stamp_ns, "frame_id": frame_id, "width": p.width, "height": p.height,
            "encoding": p.encoding, "step": p.step, "data": p.data})

    def info(self, k: CameraIntrinsics, *, stamp_ns: int, frame_id: str, seq: int) -> bytes:
        return self.to_bytes(self.TYPES["info"], {
            "timestamp": stamp_ns, "frame_id": frame_id, "width": k.width, "height": k.height,
            "distortion_model": k.distortion_model, "D": list(k.distortion or (0.0,) * 5),
            "K": [k.fx, 0.0, k.cx, 0.0, k.fy, k.cy, 0.0, 0.0, 1.0],
            "R": [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            "P": [k.fx, 0.0, k.cx, 0.0, 0.0, k.fy, k.cy, 0.0, 0.0, 0.0, 1.0, 0.0]})

    def tf(self, transforms: Sequence[StampedTransform], *, stamp_ns: int, seq: int) -> bytes:
        items = []
        for t in transforms:
            T = t.T_parent_child
            x, y, z, w = _quat_xyzw_from_matrix(T)
            items.append({"timestamp": stamp_ns if t.stamp_ns is None else t.stamp_ns,
                          "parent_frame_id": t.parent_frame_id, "child_frame_id": t.child_frame_id,
                          "translation": {"x": float(T[0, 3]), "y": float(T[1, 3]), "z": float(T[2, 3])},
                          "rotation": {"x": x, "y": y, "z": z, "w": w}})
        return self.to_bytes(self.TYPES["tf"], {"transforms": items})


class _FoxgloveJsonCodec(_FoxgloveCodec):
    schema_encoding = "jsonschema"
    message_encoding = "json"

    def schema(self, type_name: str) -> bytes:
        return json.dumps(FOXGLOVE_JSON_SCHEMAS[type_name]).encode()

    def to_bytes(self, type_name: str, msg: dict[str, Any]) -> bytes:
        def convert(value: Any, key: str = "") -> Any:
            if key == "timestamp":
                return _timestamp_dict(int(value))
            if isinstance(value, bytes):
                return base64.b64encode(value).decode("ascii")
            if isinstance(value, dict):
                return {k: convert(v, k) for k, v in value.items()}
            if isinstance(value, list):
                return [convert(v) for v in value]
            return value

        return json.dumps(convert(msg), separators=(",", ":")).encode()


def foxglove_file_descriptor_set(type_name: str) -> bytes:
    """A serialised FileDescriptorSet for one Foxglove message (`foxglove.RawImage`, ...) with its dependencies.

    Field names and numbers follow Foxglove's published .proto files (schemas/proto/foxglove/*.proto).
    """
    files = _foxglove_proto_files()
    needed: list[str] = []

    def visit(name: str) -> None:
        for dep in files[name].dependency:
            visit(dep)
        if name not in needed:
            needed.append(name)

    visit(f"foxglove/{type_name.split('.')[-1]}.proto")
    from google.protobuf import descriptor_pb2

    fds = descriptor_pb2.FileDescriptorSet()
    fds.file.extend(files[name] for name in needed)
    return fds.SerializeToString()


_PROTO_FILES: dict[str, Any] | None = None


def _foxglove_proto_files() -> dict[str, Any]:
    global _PROTO_FILES
    if _PROTO_FILES is not None:
        return _PROTO_FILES
    from google.protobuf import descriptor_pb2, timestamp_pb2

    F = descriptor_pb2.FieldDescriptorProto
    ts_file = descriptor_pb2.FileDescriptorProto()
    timestamp_pb2.DESCRIPTOR.CopyToProto(ts_file)
    files: dict[str, Any] = {ts_file.name: ts_file}

    def message_file(name: str, fields: list[tuple[str, int, int, str]], deps: Sequence[str] = ()) -> None:
        f = descriptor_pb2.FileDescriptorProto(name=f"foxglove/{name}.proto", package="foxglove", syntax="proto3")
        f.dependency.extend(deps)
        m = f.message_type.add(name=name)
        for fname, number, ftype, type_name in fields:
            label = F.LABEL_REPEATED if fname in ("D", "K", "R", "P", "transforms") else F.LABEL_OPTIONAL
            field = m.field.add(name=fname, number=number, type=ftype, label=label, json_name=fname)
            if type_name:
                field.type_name = type_name
        files[f.name] = f

    ts = (F.TYPE_MESSAGE, ".google.protobuf.Timestamp")
    tsdep = "google/protobuf/timestamp.proto"
    message_file("RawImage", [("timestamp", 1, *ts), ("frame_id", 7, F.TYPE_STRING, ""),
                              ("width", 2, F.TYPE_FIXED32, ""), ("height", 3, F.TYPE_FIXED32, ""),
                              ("encoding", 4, F.TYPE_STRING, ""), ("step", 5, F.TYPE_FIXED32, ""),
                              ("data", 6, F.TYPE_BYTES, "")], [tsdep])
    message_file("CompressedImage", [("timestamp", 1, *ts), ("frame_id", 4, F.TYPE_STRING, ""),
                                     ("data", 2, F.TYPE_BYTES, ""), ("format", 3, F.TYPE_STRING, "")], [tsdep])
    message_file("CameraCalibration", [("timestamp", 1, *ts), ("frame_id", 9, F.TYPE_STRING, ""),
                                       ("width", 2, F.TYPE_FIXED32, ""), ("height", 3, F.TYPE_FIXED32, ""),
                                       ("distortion_model", 4, F.TYPE_STRING, ""), ("D", 5, F.TYPE_DOUBLE, ""),
                                       ("K", 6, F.TYPE_DOUBLE, ""), ("R", 7, F.TYPE_DOUBLE, ""),
                                       ("P", 8, F.TYPE_DOUBLE, "")], [tsdep])
    message_file("Vector3", [("x", 1, F.TYPE_DOUBLE, ""), ("y", 2, F.TYPE_DOUBLE, ""), ("z", 3, F.TYPE_DOUBLE, "")])
    message_file("Quaternion", [("x", 1, F.TYPE_DOUBLE, ""), ("y", 2, F.TYPE_DOUBLE, ""),
                                ("z", 3, F.TYPE_DOUBLE, ""), ("w", 4, F.TYPE_DOUBLE, "")])
    message_file("FrameTransform", [("timestamp", 1, *ts), ("parent_frame_id", 2, F.TYPE_STRING, ""),
                                    ("child_frame_id", 3, F.TYPE_STRING, ""),
                                    ("translation", 4, F.TYPE_MESSAGE, ".foxglove.Vector3"),
                                    ("rotation", 5, F.TYPE_MESSAGE, ".foxglove.Quaternion")],
                 ["foxglove/Quaternion.proto", "foxglove/Vector3.proto", tsdep])
    message_file("FrameTransforms", [("transforms", 1, F.TYPE_MESSAGE, ".foxglove.FrameTransform")],
                 ["foxglove/FrameTransform.proto"])
    _PROTO_FILES = files
    return files


class _FoxgloveProtobufCodec(_FoxgloveCodec):
    schema_encoding = "protobuf"
    message_encoding = "protobuf"

    def __init__(self) -> None:
        from google.protobuf import descriptor_pool, message_factory

        self._pool = descriptor_pool.DescriptorPool()  # private: never clashes with other users of these names
        for name in ("google/protobuf/timestamp.proto", "foxglove/Vector3.proto", "foxglove/Quaternion.proto",
                     "foxglove/RawImage.proto", "foxglove/CompressedImage.proto", "foxglove/CameraCalibration.proto",
                     "foxglove/FrameTransform.proto", "foxglove/FrameTransforms.proto"):
            self._pool.Add(_foxglove_proto_files()[name])
        self._classes = {t: message_factory.GetMessageClass(self._pool.FindMessageTypeByName(t))
                         for t in self.TYPES.values()}

    def schema(self, type_name: str) -> bytes:
        return foxglove_file_descriptor_set(type_name)

    def to_bytes(self, type_name: str, msg: dict[str, Any]) -> bytes:
        def fill(pb: Any, values: dict[str, Any]) -> None:
            for key, value in values.items():
                if key == "timestamp":
                    pb.timestamp.seconds, pb.timestamp.nanos = divmod(int(value), 1_000_000_000)
                elif isinstance(value, dict):
                    fill(getattr(pb, key), value)
                elif isinstance(value, list) and value and isinstance(value[0], dict):
                    for item in value:
                        fill(getattr(pb, key).add(), item)
                elif isinstance(value, list):
                    getattr(pb, key).extend(value)
                else:
                    setattr(pb, key, value)

        pb = self._classes[type_name]()
        fill(pb, msg)
        return pb.SerializeToString()


# ---------------------------------------------------------------------------------------------------------------
# Containers: each wraps one library writer. Topics are registered lazily, on their first message.


class _Sink:
    def add_topic(self, topic: str, kind: str) -> None:
        raise NotImplementedError

    def write(self, topic: str, stamp_ns: int, data: bytes) -> None:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError

    def abort(self) -> None:
        self.close()


class _Rosbag1Sink(_Sink):
    def __init__(self, path: Path, codec: _RosCodec, *, chunk_compression: str | None) -> None:
        from rosbags.rosbag1 import Writer

        self._writer = Writer(path)
        if chunk_compression:
            self._writer.set_compression(Writer.CompressionFormat[chunk_compression.upper()])
        self._writer.open()
        self._codec = codec
        self._conns: dict[str, Any] = {}

    def add_topic(self, topic: str, kind: str) -> None:
        self._conns[topic] = self._writer.add_connection(topic, self._codec.type_name(kind),
                                                         typestore=self._codec.typestore)

    def write(self, topic: str, stamp_ns: int, data: bytes) -> None:
        self._writer.write(self._conns[topic], stamp_ns, data)

    def close(self) -> None:
        self._writer.close()

    def abort(self) -> None:
        self._writer.abort()


class _Rosbag2Sink(_Sink):
    """rosbags' rosbag2 writer; per-message zstd by rosbags itself, lz4 compressed here (rosbags writes zstd only).

    metadata.yaml then says `compression_mode: MESSAGE` as rosbag2's C++ writer spells it.
    """

    def __init__(self, path: Path, codec: _RosCodec, *, storage: str, message_compression: str | None) -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer
        from rosbags.rosbag2.enums import CompressionFormat, CompressionMode

        self._path = path
        self._writer = Writer(path, version=Writer.VERSION_LATEST,
                              storage_plugin=StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3)
        self._compress: Callable[[bytes], bytes] | None = None
        self._message_compression = message_compression
        if message_compression == "zstd":
            self._writer.set_compression(CompressionMode.MESSAGE, CompressionFormat.ZSTD)
        elif message_compression == "lz4":
            import lz4.frame

            self._compress = lz4.frame.compress
        self._writer.open()
        self._codec = codec
        self._conns: dict[str, Any] = {}

    def add_topic(self, topic: str, kind: str) -> None:
        self._conns[topic] = self._writer.add_connection(topic, self._codec.type_name(kind),
                                                         typestore=self._codec.typestore)

    def write(self, topic: str, stamp_ns: int, data: bytes) -> None:
        self._writer.write(self._conns[topic], stamp_ns, self._compress(data) if self._compress else data)

    def close(self) -> None:
        self._writer.close()
        if self._message_compression:
            import yaml

            meta_path = self._path / "metadata.yaml"
            meta = yaml.safe_load(meta_path.read_text(encoding="utf-8"))
            info = meta["rosbag2_bagfile_information"]
            info["compression_format"] = self._message_compression
            info["compression_mode"] = "MESSAGE"
            meta_path.write_text(yaml.safe_dump(meta, sort_keys=False), encoding="utf-8")

    def abort(self) -> None:
        self._writer.abort()


class _McapSink(_Sink):
    """A plain MCAP log through mcap's Writer; schemas from the codec (ROS msgdefs, JSON Schema, protobuf)."""

    def __init__(self, path: Path, codec: _Codec, *, chunk_compression: str | None) -> None:
        from mcap.writer import CompressionType, Writer

        self._stream = open(path, "wb")  # noqa: SIM115 - closed in close()/abort()
        compression = CompressionType[(chunk_compression or "none").upper()]
        self._writer = Writer(self._stream, compression=compression)
        self._codec = codec
        if isinstance(codec, _RosCodec):
            profile = "ros1" if codec.ros_version == 1 else "ros2"
        else:
            profile = ""
        self._writer.start(profile=profile, library="harvestcli")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq: dict[str, int] = {}

    def add_topic(self, topic: str, kind: str) -> None:
        codec = self._codec
        type_name = codec.type_name(kind)
        if isinstance(codec, _RosCodec):
            name = type_name.replace("/msg/", "/") if codec.ros_version == 1 else type_name
            schema_encoding = "ros1msg" if codec.ros_version == 1 else "ros2msg"
            message_encoding = "ros1" if codec.ros_version == 1 else "cdr"
            schema_data = codec.msgdef(kind)[0].encode()
        else:
            name = type_name
            schema_encoding = codec.schema_encoding  # type: ignore[attr-defined]
            message_encoding = codec.message_encoding  # type: ignore[attr-defined]
            schema_data = codec.schema(type_name)  # type: ignore[attr-defined]
        if name not in self._schemas:
            self._schemas[name] = self._writer.register_schema(name=name, encoding=schema_encoding, data=schema_data)
        self._channels[topic] = self._writer.register_channel(
            topic=topic, message_encoding=message_encoding, schema_id=self._schemas[name])
        self._seq[topic] = 0

    def write(self, topic: str, stamp_ns: int, data: bytes) -> None:
        self._writer.add_message(channel_id=self._channels[topic], log_time=stamp_ns, publish_time=stamp_ns,
                                 data=data, sequence=self._seq[topic])
        self._seq[topic] += 1

    def close(self) -> None:
        try:
            self._writer.finish()
        finally:
            self._stream.close()

    def abort(self) -> None:
        self._stream.close()


# ---------------------------------------------------------------------------------------------------------------


def _iter_transforms(transforms: TransformsArg, frames: Iterable[Frame]) -> Iterator[tuple[Frame, list[StampedTransform]]]:
    if transforms is None:
        for frame in frames:
            yield frame, []
    elif callable(transforms):
        for frame in frames:
            yield frame, [_as_transform(t) for t in (transforms(frame) or ())]
    else:
        it = iter(transforms)
        for frame in frames:
            try:
                per_frame = next(it)
            except StopIteration:
                raise ValueError(f"transforms ran out before the frames (at frame {frame.key!r})") from None
            yield frame, [_as_transform(t) for t in (per_frame or ())]


def _compressed_topic(topic: str, suffix: str) -> str:
    return topic if topic.endswith("/" + suffix) else f"{topic}/{suffix}"


def write_recording(
    path: str | os.PathLike[str],
    frames: Iterable[Frame],
    *,
    format: str,  # noqa: A002 - the user-facing name
    color_encoding: str = "rgb8",
    depth_encoding: str | None = "16UC1",
    color_topic: str | None = None,
    depth_topic: str | None = None,
    info_topic: str | None = DEFAULT_INFO_TOPIC,
    depth_info_topic: str | None = DEFAULT_DEPTH_INFO_TOPIC,
    tf_topic: str = DEFAULT_TF_TOPIC,
    transforms: TransformsArg = None,
    static_transforms: Sequence[StampedTransform | tuple[str, str, Any]] = (),
    mcap_encoding: str = "ros2",
    message_compression: str | None = None,
    chunk_compression: str | None = None,
    depth_stamp_offset_ns: int = 0,
    jpeg_quality: int = 95,
    legacy_compressed_format: bool = False,
    overwrite: bool = False,
) -> RecordingWritten:
    """Write `frames` (streamed, one at a time) as a recording at `path`; returns what was written.

    format:
        'ros1'      ROS1 bag file (rosbags.rosbag1.Writer); `chunk_compression` None, 'lz4' or 'bz2'.
        'ros2'      ROS2 bag folder with sqlite3 storage (rosbags.rosbag2.Writer, metadata.yaml + PATH.db3).
        'ros2-mcap' ROS2 bag folder with mcap storage (metadata.yaml + PATH.mcap).
                    Both ROS2 kinds take `message_compression` None, 'zstd' or 'lz4': each message payload
                    compressed, metadata.yaml `compression_format: zstd|lz4`, `compression_mode: MESSAGE`.
        'mcap'      plain MCAP log (mcap.writer.Writer), `mcap_encoding` 'ros1', 'ros2' (CDR),
                    'foxglove-json' or 'foxglove-protobuf' (foxglove.RawImage / CompressedImage /
                    CameraCalibration / FrameTransforms); `chunk_compression` None, 'zstd' or 'lz4'.
    color_encoding: rgb8 bgr8 rgba8 bgra8 mono8 8UC3 (BGR order) bayer_rggb8/bggr8/gbrg8/grbg8 (sensor_msgs/Image)
        or jpeg / png (sensor_msgs/CompressedImage, topic COLOR_TOPIC/compressed unless `color_topic` is given).
    depth_encoding: 16UC1 / mono16 (uint16 mm), 32FC1 (float metres), compressedDepth (16UC1 PNG with the
        compressed_depth_image_transport header, topic DEPTH_TOPIC/compressedDepth), compressedDepth-32FC1
        (its inverse-depth 32FC1 form), or None for no depth. Frames without depth write no depth message.
    Header stamps and log times are `frame.stamp_ns` (depth: plus `depth_stamp_offset_ns`); frame_id is
    `frame.frame_id` or 'camera_color_optical_frame'. CameraInfo is written for frames with intrinsics on
    `info_topic` (and `depth_info_topic` when depth is written; None skips either).
    transforms: per frame a sequence of StampedTransform (or `(parent, child, T_parent_child)`), either an
        iterable consumed in step with `frames` or a callable `frame -> sequence`; written as one
        tf2_msgs/TFMessage (foxglove.FrameTransforms) on `tf_topic`. `static_transforms` go once to /tf_static.
    The recording is written beside `path` under a temporary name and renamed into place when complete.
    An existing `path` is an error unless `overwrite`.
    """
    if format not in FORMATS:
        raise UsageError(f"unknown recording format {format!r}: expected one of {', '.join(FORMATS)}")
    if color_encoding not in COLOR_ENCODINGS:
        raise UsageError(f"unsupported colour encoding {color_encoding!r}: expected one of {', '.join(COLOR_ENCODINGS)}")
    if depth_encoding is not None and depth_encoding not in DEPTH_ENCODINGS:
        raise UsageError(f"unsupported depth encoding {depth_encoding!r}: expected one of {', '.join(DEPTH_ENCODINGS)}")
    if message_compression is not None:
        if format not in ("ros2", "ros2-mcap"):
            raise UsageError("message_compression applies to ROS2 bags ('ros2', 'ros2-mcap') only")
        if message_compression not in MESSAGE_COMPRESSIONS:
            raise UsageError(f"message_compression must be one of {', '.join(MESSAGE_COMPRESSIONS)}, "
                             f"got {message_compression!r}")
    allowed_chunk = {"ros1": ("lz4", "bz2"), "mcap": ("zstd", "lz4")}.get(format, ())
    if chunk_compression is not None and chunk_compression not in allowed_chunk:
        raise UsageError(f"chunk_compression {chunk_compression!r} does not apply to {format!r}"
                         + (f" (choose {', '.join(allowed_chunk)})" if allowed_chunk else ""))
    if format == "mcap" and mcap_encoding not in MCAP_ENCODINGS:
        raise UsageError(f"unknown mcap_encoding {mcap_encoding!r}: expected one of {', '.join(MCAP_ENCODINGS)}")
    foxglove = format == "mcap" and mcap_encoding.startswith("foxglove")
    if foxglove and depth_encoding in COMPRESSED_DEPTH_ENCODINGS:
        raise UsageError("Foxglove images have no compressedDepth form: use depth_encoding 16UC1, mono16 or 32FC1")

    if color_topic is None:
        color_topic = DEFAULT_COLOR_TOPIC
        if color_encoding in COMPRESSED_COLOR_ENCODINGS:
            color_topic = _compressed_topic(color_topic, "compressed")
    if depth_topic is None:
        depth_topic = DEFAULT_DEPTH_TOPIC
        if depth_encoding in COMPRESSED_DEPTH_ENCODINGS:
            depth_topic = _compressed_topic(depth_topic, "compressedDepth")

    target = Path(path)
    if target.exists() or target.is_symlink():
        if not overwrite:
            raise UsageError(f"{target} exists already: remove it or pass overwrite=True")
    target.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent))
    tmp = staging / target.name  # same name: rosbag2 names its storage file after the folder

    codec: _Codec
    if format == "ros1":
        codec = _RosCodec(1)
    elif format in ("ros2", "ros2-mcap"):
        codec = _RosCodec(2)
    elif mcap_encoding == "ros1":
        codec = _RosCodec(1)
    elif mcap_encoding == "ros2":
        codec = _RosCodec(2)
    elif mcap_encoding == "foxglove-json":
        codec = _FoxgloveJsonCodec()
    else:
        codec = _FoxgloveProtobufCodec()

    summary = RecordingWritten(path=target, format=format if format != "mcap" else f"mcap/{mcap_encoding}")
    sink: _Sink | None = None
    try:
        if format == "ros1":
            sink = _Rosbag1Sink(tmp, codec, chunk_compression=chunk_compression)  # type: ignore[arg-type]
        elif format in ("ros2", "ros2-mcap"):
            sink = _Rosbag2Sink(tmp, codec, storage="mcap" if format == "ros2-mcap" else "sqlite3",  # type: ignore[arg-type]
                                message_compression=message_compression)
        else:
            sink = _McapSink(tmp, codec, chunk_compression=chunk_compression)
        seqs: dict[str, int] = {}

        def emit(topic: str, kind: str, stamp_ns: int, build: Callable[[int], bytes]) -> None:
            if topic not in seqs:
                sink.add_topic(topic, kind)  # type: ignore[union-attr]
                seqs[topic] = 0
                summary.topics[topic] = {"type": codec.type_name(kind), "count": 0}
            sink.write(topic, stamp_ns, build(seqs[topic]))  # type: ignore[union-attr]
            seqs[topic] += 1
            summary.topics[topic]["count"] += 1
            summary.start_ns = stamp_ns if summary.start_ns is None else min(summary.start_ns, stamp_ns)
            summary.end_ns = stamp_ns if summary.end_ns is None else max(summary.end_ns, stamp_ns)

        statics = [_as_transform(t) for t in static_transforms]
        for frame, frame_transforms in _iter_transforms(transforms, frames):
            if not isinstance(frame, Frame):
                raise ValueError(f"write_recording takes Frame objects, got {type(frame).__name__}")
            stamp = frame.stamp_ns
            frame_id = frame.frame_id or DEFAULT_FRAME_ID
            if statics and summary.frames == 0:
                emit("/tf_static", "tf", stamp, lambda seq: codec.tf(statics, stamp_ns=stamp, seq=seq))
            if frame_transforms:
                emit(tf_topic, "tf", stamp, lambda seq: codec.tf(frame_transforms, stamp_ns=stamp, seq=seq))
            if frame.intrinsics is not None and info_topic:
                emit(info_topic, "info", stamp,
                     lambda seq: codec.info(frame.intrinsics, stamp_ns=stamp, frame_id=frame_id, seq=seq))
            color = encode_color(frame.color, color_encoding, jpeg_quality=jpeg_quality,
                                 legacy_format=legacy_compressed_format)
            emit(color_topic, "compressed" if color.compressed else "image", stamp,
                 lambda seq: codec.image(color, stamp_ns=stamp, frame_id=frame_id, seq=seq))
            if frame.depth is not None and depth_encoding is not None:
                dstamp = stamp + depth_stamp_offset_ns
                if frame.intrinsics is not None and depth_info_topic:
                    emit(depth_info_topic, "info", dstamp,
                         lambda seq: codec.info(frame.intrinsics, stamp_ns=dstamp, frame_id=frame_id, seq=seq))
                depth = encode_depth(frame.depth, depth_encoding)
                emit(depth_topic, "compressed" if depth.compressed else "image", dstamp,
                     lambda seq: codec.image(depth, stamp_ns=dstamp, frame_id=frame_id, seq=seq))
            summary.frames += 1
        sink.close()
        sink = None
        if target.exists() or target.is_symlink():
            if target.is_dir() and not target.is_symlink():
                shutil.rmtree(target)
            else:
                target.unlink()
        os.replace(tmp, target)
    except BaseException:
        if sink is not None:
            try:
                sink.abort()
            except Exception:  # noqa: BLE001 - the original error matters more
                pass
        raise
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return summary
