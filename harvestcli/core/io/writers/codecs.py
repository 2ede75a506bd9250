"""Message codecs: image payloads, intrinsics and transforms as serialised messages of one family.

`RosCodec` (sensor_msgs / tf2_msgs through a rosbags typestore, ROS1 or ROS2 CDR), `FoxgloveJsonCodec` (the JSON
Schemas and `to_json_bytes` of `foxglove.py`) and `FoxgloveProtobufCodec` (the descriptors of `foxglove_proto.py`);
`make_codec` picks one for a recording format. The containers they write into are in `sinks.py`.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from typing import Any

import numpy as np

from harvestcli.core.errors import UsageError
from harvestcli.core.io.writers.encoders import ImagePayload
from harvestcli.core.io.writers.foxglove import FOXGLOVE_JSON_SCHEMAS, to_json_bytes
from harvestcli.core.io.writers.foxglove_proto import foxglove_file_descriptor_set, foxglove_proto_files
from harvestcli.core.io.writers.transforms import StampedTransform, rotation_xyzw
from harvestcli.core.records import CameraIntrinsics


class Codec:
    """Builds serialised messages. `kinds`: image, compressed, info, tf."""

    def type_name(self, kind: str) -> str:
        raise NotImplementedError

    def image(self, p: ImagePayload, *, stamp_ns: int, frame_id: str, seq: int) -> bytes:
        raise NotImplementedError

    def info(self, k: CameraIntrinsics, *, stamp_ns: int, frame_id: str, seq: int) -> bytes:
        raise NotImplementedError

    def tf(self, transforms: Sequence[StampedTransform], *, stamp_ns: int, seq: int) -> bytes:
        raise NotImplementedError


class RosCodec(Codec):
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
            x, y, z, w = rotation_xyzw(T)
            items.append(self._TS(
                header=self._header(stamp_ns if t.stamp_ns is None else t.stamp_ns, t.parent_frame_id, seq),
                child_frame_id=t.child_frame_id,
                transform=self._Tr(translation=self._V3(x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
                                   rotation=self._Q(x=x, y=y, z=z, w=w)),
            ))
        return bytes(self._serialize(self._TF(transforms=items), self.TYPES["tf"]))


class FoxgloveCodec(Codec):
    """Foxglove schemas; `to_bytes(type_name, dict)` serialises (JSON or protobuf). Timestamps are int ns in the
    dicts (both serialisers take them so)."""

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
            return self.to_bytes(self.TYPES["compressed"], {"timestamp": int(stamp_ns), "frame_id": frame_id,
                                                            "data": p.data, "format": fmt})
        return self.to_bytes(self.TYPES["image"], {
            "timestamp": int(stamp_ns), "frame_id": frame_id, "width": p.width, "height": p.height,
            "encoding": p.encoding, "step": p.step, "data": p.data})

    def info(self, k: CameraIntrinsics, *, stamp_ns: int, frame_id: str, seq: int) -> bytes:
        return self.to_bytes(self.TYPES["info"], {
            "timestamp": int(stamp_ns), "frame_id": frame_id, "width": k.width, "height": k.height,
            "distortion_model": k.distortion_model, "D": list(k.distortion or (0.0,) * 5),
            "K": [k.fx, 0.0, k.cx, 0.0, k.fy, k.cy, 0.0, 0.0, 1.0],
            "R": [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            "P": [k.fx, 0.0, k.cx, 0.0, 0.0, k.fy, k.cy, 0.0, 0.0, 0.0, 1.0, 0.0]})

    def tf(self, transforms: Sequence[StampedTransform], *, stamp_ns: int, seq: int) -> bytes:
        items = []
        for t in transforms:
            T = t.T_parent_child
            x, y, z, w = rotation_xyzw(T)
            items.append({"timestamp": int(stamp_ns if t.stamp_ns is None else t.stamp_ns),
                          "parent_frame_id": t.parent_frame_id, "child_frame_id": t.child_frame_id,
                          "translation": {"x": float(T[0, 3]), "y": float(T[1, 3]), "z": float(T[2, 3])},
                          "rotation": {"x": x, "y": y, "z": z, "w": w}})
        return self.to_bytes(self.TYPES["tf"], {"transforms": items})


class FoxgloveJsonCodec(FoxgloveCodec):
    schema_encoding = "jsonschema"
    message_encoding = "json"

    def schema(self, type_name: str) -> bytes:
        return json.dumps(FOXGLOVE_JSON_SCHEMAS[type_name]).encode()

    def to_bytes(self, type_name: str, msg: dict[str, Any]) -> bytes:
        return to_json_bytes(msg)


class FoxgloveProtobufCodec(FoxgloveCodec):
    schema_encoding = "protobuf"
    message_encoding = "protobuf"

    def __init__(self) -> None:
        from google.protobuf import descriptor_pool, message_factory

        self._pool = descriptor_pool.DescriptorPool()  # private: never clashes with other users of these names
        for name in ("google/protobuf/timestamp.proto", "foxglove/Vector3.proto", "foxglove/Quaternion.proto",
                     "foxglove/RawImage.proto", "foxglove/CompressedImage.proto", "foxglove/CameraCalibration.proto",
                     "foxglove/FrameTransform.proto", "foxglove/FrameTransforms.proto"):
            self._pool.Add(foxglove_proto_files()[name])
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


def make_codec(format: str, mcap_encoding: str) -> Codec:  # noqa: A002 - write_recording's name
    """The codec of a recording `format` ('ros1', 'ros2', 'ros2-mcap', 'mcap' with `mcap_encoding`)."""
    if format == "ros1":
        return RosCodec(1)
    if format in ("ros2", "ros2-mcap"):
        return RosCodec(2)
    if mcap_encoding == "ros1":
        return RosCodec(1)
    if mcap_encoding == "ros2":
        return RosCodec(2)
    if mcap_encoding == "foxglove-json":
        return FoxgloveJsonCodec()
    return FoxgloveProtobufCodec()
