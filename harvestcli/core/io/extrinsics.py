"""Where the transform between a recording's depth and colour cameras comes from (T_color_depth: maps points in
the depth camera's optical frame into the colour camera's), for registering depth into the colour camera.

In order: `--extrinsics FILE` (YAML or JSON, `T_color_depth` as a 4x4 or `{xyz, quat_xyzw}`; `T_depth_color` is
accepted and inverted); RealSense's extrinsics topics; the recording's /tf_static between the two CameraInfo
frame_ids (falling back to the images' frame_ids).

RealSense (librealsense's rosbag writer) records, once per stream, `/device_D/sensor_S/<Stream>_I/tf/<ref>`: a
geometry_msgs/Transform holding the extrinsics from the device's reference stream `ref` to that stream, i.e. the
rotation and translation that take a point in the reference stream's coordinates into the stream's
(T_stream_ref). So T_color_depth = T_color_ref · T_depth_ref⁻¹ when both streams name the same reference.
"""

from __future__ import annotations

import os
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from harvestcli.core.errors import GeometryError, InputError
from harvestcli.core.geometry.transforms import invert, transform_from_any, transform_from_pq_xyzw
from harvestcli.core.io.documents import load_document

_REALSENSE_STREAM = re.compile(r"^/?(device_\d+/sensor_\d+/[A-Za-z]+_\d+)/")


class Extrinsics(NamedTuple):
    T_color_depth: np.ndarray
    origin: str  # where it came from, for messages and `harvest info`


def load_extrinsics(path: str | os.PathLike[str]) -> Extrinsics:
    """T_color_depth from a YAML/JSON file (`T_color_depth`, or `T_depth_color` inverted)."""
    p = Path(path)
    # any parser failure (not only yaml.YAMLError) reads as malformed YAML, as it always has here
    data = load_document(p, missing="no such extrinsics file", cannot_read="cannot read extrinsics",
                         also_catch=Exception)
    if not isinstance(data, dict) or not ({"T_color_depth", "T_depth_color"} & set(data)):
        raise InputError(p, "expected T_color_depth (a 4x4 matrix or {xyz: [x, y, z], quat_xyzw: [x, y, z, w]}) "
                            "mapping depth-camera points into the colour camera")
    key = "T_color_depth" if "T_color_depth" in data else "T_depth_color"
    try:
        T = transform_from_any(data[key], name=key)
    except (GeometryError, TypeError, ValueError) as err:
        raise InputError(p, str(err)) from None
    return Extrinsics(T if key == "T_color_depth" else invert(T), str(p))


def _first(reader: Any, topic: str) -> Any:
    stream = reader.messages([topic])
    try:
        for _, _, payload in stream:
            return reader.decoder(topic)(payload)
    finally:
        stream.close()
    return None


def _transform_msg(msg: Any) -> np.ndarray:
    tr, rot = msg.translation, msg.rotation
    return transform_from_pq_xyzw([tr.x, tr.y, tr.z], [rot.x, rot.y, rot.z, rot.w])


def realsense_extrinsics(reader: Any, topic_types: dict[str, str], color: str, depth: str) -> Extrinsics | None:
    """From RealSense's `<stream>/tf/<ref>` topics beside the colour and depth image topics."""
    streams = []
    for image_topic in (color, depth):
        m = _REALSENSE_STREAM.match(image_topic)
        if m is None:
            return None
        prefix = m.group(1)
        found = {}
        for name, msgtype in topic_types.items():
            hit = re.fullmatch(rf"/?{re.escape(prefix)}/tf/(\d+)", name)
            if hit and msgtype == "geometry_msgs/Transform":
                found[hit.group(1)] = name
        streams.append(found)
    common = sorted(set(streams[0]) & set(streams[1]))
    if not common:
        return None
    ref = common[0]
    msgs = [_first(reader, streams[0][ref]), _first(reader, streams[1][ref])]
    if any(m is None for m in msgs):
        return None
    try:
        T_color_ref, T_depth_ref = (_transform_msg(m) for m in msgs)
    except (GeometryError, AttributeError):
        return None
    return Extrinsics(T_color_ref @ invert(T_depth_ref), f"{streams[0][ref]} and {streams[1][ref]}")


def tf_static_extrinsics(reader: Any, topic_types: dict[str, str], color_frame: str,
                         depth_frame: str) -> Extrinsics | None:
    """From /tf_static (tf2_msgs/TFMessage or Foxglove FrameTransforms), between the two named frames."""
    from harvestcli.core.io.recording.tf import TF_TYPES, TfBuffer, add_message

    if not color_frame or not depth_frame or color_frame.lstrip("/") == depth_frame.lstrip("/"):
        return None
    topic = next((t for t, ty in topic_types.items() if t.lstrip("/") == "tf_static" and ty in TF_TYPES), None)
    if topic is None:
        return None
    buffer = TfBuffer(source=topic)
    decode = reader.decoder(topic)
    for _, log_ns, payload in reader.messages([topic]):
        try:
            add_message(buffer, decode(payload), static=True, log_ns=int(log_ns))
        except GeometryError:
            continue
    try:
        T = buffer.lookup(color_frame, depth_frame, 0)
    except GeometryError:
        return None
    return Extrinsics(T, f"{topic} ({color_frame} ← {depth_frame})")


def frame_id_of(msg: Any) -> str:
    """The frame_id of a decoded CameraInfo/image message (ROS header, or Foxglove's frame_id)."""
    if msg is None:
        return ""
    if isinstance(msg, dict):
        return str(msg.get("frame_id", ""))
    header = getattr(msg, "header", None)
    return str(getattr(header, "frame_id", "") if header is not None else getattr(msg, "frame_id", ""))


def find_extrinsics(reader: Any, topic_types: dict[str, str], *, color: str, depth: str,
                    frames: Callable[[], tuple[str, str]]) -> Extrinsics | None:
    """RealSense extrinsics topics first, then /tf_static between `frames()` = (colour frame, depth frame)."""
    found = realsense_extrinsics(reader, topic_types, color, depth)
    if found is None and any(t.lstrip("/") == "tf_static" for t in topic_types):
        found = tf_static_extrinsics(reader, topic_types, *frames())
    return found


__all__ = ["Extrinsics", "find_extrinsics", "frame_id_of", "load_extrinsics", "realsense_extrinsics",
           "tf_static_extrinsics"]
