"""Writing `Frame`s as recordings: ROS1 bags, ROS2 bags (sqlite3 or mcap storage) and plain MCAP logs.

Every byte of a bag or MCAP file is written by the libraries' own writers (`rosbags.rosbag1.Writer`,
`rosbags.rosbag2.Writer`, `mcap.writer.Writer`: `sinks.py`); this package only builds message payloads
(`encoders.py` for pixels, `codecs.py` for messages with rosbags' serialisers, protobuf or JSON) and this module
chooses topics and drives them. Frames are written as they arrive, so memory stays flat.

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

import os
import shutil
import tempfile
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from harvestcli.core.errors import UsageError
from harvestcli.core.io.writers.codecs import make_codec
from harvestcli.core.io.writers.encoders import (
    COLOR_ENCODINGS,
    COMPRESSED_COLOR_ENCODINGS,
    COMPRESSED_DEPTH_ENCODINGS,
    DEPTH_ENCODINGS,
    encode_color,
    encode_depth,
)
from harvestcli.core.io.writers.sinks import Sink, open_sink
from harvestcli.core.io.writers.transforms import StampedTransform, TransformsArg, as_transform, per_frame_transforms
from harvestcli.core.records import Frame

# write_recording's own API: its `transforms` take StampedTransform, its encodings are these
__all__ = ["COLOR_ENCODINGS", "DEPTH_ENCODINGS", "FORMATS", "MCAP_ENCODINGS", "MESSAGE_COMPRESSIONS",
           "RecordingWritten", "StampedTransform", "write_recording"]

FORMATS = ("ros1", "ros2", "ros2-mcap", "mcap")
MCAP_ENCODINGS = ("ros1", "ros2", "foxglove-json", "foxglove-protobuf")
MESSAGE_COMPRESSIONS = ("zstd", "lz4")

DEFAULT_COLOR_TOPIC = "/camera/color/image_raw"
DEFAULT_DEPTH_TOPIC = "/camera/aligned_depth_to_color/image_raw"
DEFAULT_INFO_TOPIC = "/camera/color/camera_info"
DEFAULT_DEPTH_INFO_TOPIC = "/camera/aligned_depth_to_color/camera_info"
DEFAULT_TF_TOPIC = "/tf"
DEFAULT_FRAME_ID = "camera_color_optical_frame"


@dataclass
class RecordingWritten:
    """What `write_recording` wrote: per topic its message type and count."""

    path: Path
    format: str
    frames: int = 0
    topics: dict[str, dict[str, Any]] = field(default_factory=dict)
    start_ns: int | None = None
    end_ns: int | None = None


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

    codec = make_codec(format, mcap_encoding)

    summary = RecordingWritten(path=target, format=format if format != "mcap" else f"mcap/{mcap_encoding}")
    sink: Sink | None = None
    try:
        sink = open_sink(format, tmp, codec, chunk_compression=chunk_compression,
                         message_compression=message_compression)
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

        statics = [as_transform(t) for t in static_transforms]
        for frame, frame_transforms in per_frame_transforms(transforms, frames):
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
