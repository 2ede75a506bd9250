"""Foxglove protobuf schemas (RawImage, CompressedImage, CameraCalibration, FrameTransforms) built by hand.

Field names and numbers follow Foxglove's published .proto files; the descriptors are made with protobuf's own
`descriptor_pb2` (google.protobuf imported on first use), so no generated code is needed. Why not the
`foxglove-schemas-protobuf` package, which ships these messages: its descriptors leave `json_name` unset, these set
it on every field (to the field's name), so the schema bytes written into an MCAP file would differ (messages
themselves would not). Kept as they are, so files stay byte-identical to those written before.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any


def foxglove_file_descriptor_set(type_name: str) -> bytes:
    """A serialised FileDescriptorSet for one Foxglove message (`foxglove.RawImage`, ...) with its dependencies.

    Field names and numbers follow Foxglove's published .proto files (schemas/proto/foxglove/*.proto).
    """
    files = foxglove_proto_files()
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


def foxglove_proto_files() -> dict[str, Any]:
    """FileDescriptorProtos by file name (timestamp.proto and the Foxglove ones), built once."""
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
