"""Foxglove messages in JSON encoding and an MCAP log writer for them (every byte through mcap's Writer).

A schema registry (`JSON_SCHEMAS`, `register_schema`) holds Foxglove JSON Schemas by name: the image,
calibration and transform schemas of recordings (`FOXGLOVE_JSON_SCHEMAS`, also written by
`codecs.FoxgloveJsonCodec`) plus `foxglove.ImageAnnotations` (circles, points, texts; field names as Foxglove's
published jsonschema/ImageAnnotations.json). Message builders return plain dicts; `FoxgloveMcapWriter`
serialises them (`to_json_bytes`: timestamps as {sec, nsec}, bytes as base64) on channels it creates on first
use. It is the one MCAP writer of Foxglove annotation and scene logs: detect/segment (images + annotations),
model-fruits, build-octree and plan (their `foxglove.SceneUpdate` scenes, each with the JSON Schema of the fields
it uses, passed as `schema=`) all write through it. Recordings of frames (RGB-D, CameraInfo, /tf) in any encoding,
Foxglove's included, are `recording.write_recording`'s.

    with FoxgloveMcapWriter("out.mcap") as log:
        log.write("/camera/image", compressed_image(rgb, stamp_ns=t, frame_id="camera"),
                  schema_name="foxglove.CompressedImage", stamp_ns=t)
        log.write("/camera/image/annotations", detection_annotations(boxes_xyxy, scores, stamp_ns=t),
                  schema_name="foxglove.ImageAnnotations", stamp_ns=t)
"""

from __future__ import annotations

import base64
import json
import os
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from harvestcli.core.errors import UsageError

# Foxglove's PointsAnnotationType
POINTS, LINE_LOOP, LINE_STRIP, LINE_LIST = 1, 2, 3, 4

_TIME = {"type": "object", "title": "time", "properties": {
    "sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}}
_POINT2 = {"type": "object", "title": "foxglove.Point2", "properties": {"x": {"type": "number"}, "y": {"type": "number"}},
           "required": ["x", "y"]}
_COLOR = {"type": "object", "title": "foxglove.Color", "properties": {c: {"type": "number"} for c in "rgba"},
          "required": list("rgba")}
_KEY_VALUE = {"type": "array", "items": {"type": "object", "title": "foxglove.KeyValuePair", "properties": {
    "key": {"type": "string"}, "value": {"type": "string"}}, "required": ["key", "value"]}}
_BYTES = {"type": "string", "contentEncoding": "base64"}

# the messages of a recording written with mcap_encoding='foxglove-json' (`codecs.FoxgloveJsonCodec`)
FOXGLOVE_JSON_SCHEMAS: dict[str, dict[str, Any]] = {
    "foxglove.RawImage": {"title": "foxglove.RawImage", "description": "A raw image", "type": "object",
                          "properties": {"timestamp": _TIME, "frame_id": {"type": "string"},
                                         "width": {"type": "integer", "minimum": 0},
                                         "height": {"type": "integer", "minimum": 0},
                                         "encoding": {"type": "string"}, "step": {"type": "integer", "minimum": 0},
                                         "data": _BYTES}},
    "foxglove.CompressedImage": {"title": "foxglove.CompressedImage", "description": "A compressed image",
                                 "type": "object",
                                 "properties": {"timestamp": _TIME, "frame_id": {"type": "string"},
                                                "data": _BYTES, "format": {"type": "string"}}},
    "foxglove.CameraCalibration": {
        "title": "foxglove.CameraCalibration", "description": "Camera calibration parameters", "type": "object",
        "properties": {"timestamp": _TIME, "frame_id": {"type": "string"},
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
            "properties": {"timestamp": _TIME, "parent_frame_id": {"type": "string"},
                           "child_frame_id": {"type": "string"},
                           "translation": {"type": "object", "title": "foxglove.Vector3", "properties": {
                               a: {"type": "number"} for a in "xyz"}},
                           "rotation": {"type": "object", "title": "foxglove.Quaternion", "properties": {
                               a: {"type": "number"} for a in "xyzw"}}}}}}},
}


def _obj(title: str, description: str, props: dict[str, Any], required: Sequence[str]) -> dict[str, Any]:
    return {"title": title, "description": description, "type": "object", "properties": props,
            "required": list(required)}


_CIRCLE = _obj("foxglove.CircleAnnotation", "A circle annotation on a 2D image", {
    "timestamp": _TIME, "position": _POINT2, "diameter": {"type": "number"}, "thickness": {"type": "number"},
    "fill_color": _COLOR, "outline_color": _COLOR, "metadata": _KEY_VALUE},
    ["timestamp", "position", "diameter", "thickness", "fill_color", "outline_color"])
_POINTS = _obj("foxglove.PointsAnnotation", "An array of points on a 2D image", {
    "timestamp": _TIME,
    "type": {"title": "foxglove.PointsAnnotationType", "oneOf": [
        {"title": t, "const": i} for i, t in enumerate(("UNKNOWN", "POINTS", "LINE_LOOP", "LINE_STRIP", "LINE_LIST"))]},
    "points": {"type": "array", "items": _POINT2}, "outline_color": _COLOR,
    "outline_colors": {"type": "array", "items": _COLOR}, "fill_color": _COLOR, "thickness": {"type": "number"},
    "metadata": _KEY_VALUE},
    ["timestamp", "type", "points", "outline_color", "outline_colors", "fill_color", "thickness"])
_TEXT = _obj("foxglove.TextAnnotation", "A text label on a 2D image", {
    "timestamp": _TIME, "position": _POINT2, "text": {"type": "string"}, "font_size": {"type": "number"},
    "text_color": _COLOR, "background_color": _COLOR, "metadata": _KEY_VALUE},
    ["timestamp", "position", "text", "font_size", "text_color", "background_color"])

IMAGE_ANNOTATIONS_SCHEMA = _obj("foxglove.ImageAnnotations", "Array of annotations for a 2D image", {
    "circles": {"type": "array", "items": _CIRCLE}, "points": {"type": "array", "items": _POINTS},
    "texts": {"type": "array", "items": _TEXT}}, ["circles", "points", "texts"])


def _registry() -> dict[str, dict[str, Any]]:
    reg = {name: dict(schema) for name, schema in FOXGLOVE_JSON_SCHEMAS.items()}
    reg["foxglove.ImageAnnotations"] = IMAGE_ANNOTATIONS_SCHEMA
    return reg


JSON_SCHEMAS: dict[str, dict[str, Any]] = _registry()


def register_schema(name: str, schema: dict[str, Any]) -> None:
    """Add (or replace) a JSON Schema under its Foxglove name, e.g. 'foxglove.SceneUpdate'."""
    JSON_SCHEMAS[name] = schema


def json_schema(name: str) -> dict[str, Any]:
    try:
        return JSON_SCHEMAS[name]
    except KeyError:
        raise UsageError(f"no Foxglove JSON schema registered for {name!r} (known: {', '.join(sorted(JSON_SCHEMAS))})") from None


# -- message builders (plain dicts; timestamps as int nanoseconds, bytes as bytes) -------------------------------

def color(r: float, g: float, b: float, a: float = 1.0) -> dict[str, float]:
    """A Foxglove Color, components in [0, 1]."""
    return {"r": float(r), "g": float(g), "b": float(b), "a": float(a)}


TRANSPARENT = color(0, 0, 0, 0)


def compressed_image(rgb: np.ndarray, *, stamp_ns: int, frame_id: str, fmt: str = "jpeg",
                     jpeg_quality: int = 90) -> dict[str, Any]:
    """foxglove.CompressedImage of an (H, W, 3) uint8 RGB image ('jpeg' or 'png')."""
    from harvestcli.core.io.writers.encoders import encode_color

    payload = encode_color(rgb, fmt, jpeg_quality=jpeg_quality, legacy_format=True)
    return {"timestamp": int(stamp_ns), "frame_id": frame_id, "data": payload.data, "format": fmt}


def raw_image(rgb: np.ndarray, *, stamp_ns: int, frame_id: str) -> dict[str, Any]:
    """foxglove.RawImage (rgb8) of an (H, W, 3) uint8 RGB image."""
    h, w = rgb.shape[:2]
    return {"timestamp": int(stamp_ns), "frame_id": frame_id, "width": int(w), "height": int(h), "encoding": "rgb8",
            "step": int(w) * 3, "data": np.ascontiguousarray(rgb).tobytes()}


def points_annotation(points_xy: Iterable[Sequence[float]], *, stamp_ns: int, kind: int = LINE_LOOP,
                      outline: dict[str, float], fill: dict[str, float] = TRANSPARENT,
                      thickness: float = 2.0) -> dict[str, Any]:
    """foxglove.PointsAnnotation: points (pixels, origin at the top-left corner of the top-left pixel)."""
    return {"timestamp": int(stamp_ns), "type": int(kind),
            "points": [{"x": float(x), "y": float(y)} for x, y in points_xy],
            "outline_color": outline, "outline_colors": [], "fill_color": fill, "thickness": float(thickness),
            "metadata": []}


def box_outline(box_xyxy: Sequence[float], *, stamp_ns: int, outline: dict[str, float],
                thickness: float = 2.0) -> dict[str, Any]:
    """An axis-aligned box as a closed LINE_LOOP of its four corners."""
    x0, y0, x1, y1 = (float(v) for v in box_xyxy)
    return points_annotation([(x0, y0), (x1, y0), (x1, y1), (x0, y1)], stamp_ns=stamp_ns, outline=outline,
                             thickness=thickness)


def circle_annotation(center_xy: Sequence[float], *, diameter: float, stamp_ns: int, outline: dict[str, float],
                      fill: dict[str, float] = TRANSPARENT, thickness: float = 2.0) -> dict[str, Any]:
    return {"timestamp": int(stamp_ns), "position": {"x": float(center_xy[0]), "y": float(center_xy[1])},
            "diameter": float(diameter), "thickness": float(thickness), "fill_color": fill, "outline_color": outline,
            "metadata": []}


def text_annotation(text: str, *, position_xy: Sequence[float], stamp_ns: int, font_size: float = 12.0,
                    text_color: dict[str, float], background: dict[str, float] = TRANSPARENT) -> dict[str, Any]:
    """foxglove.TextAnnotation; `position_xy` is the text's bottom-left corner."""
    return {"timestamp": int(stamp_ns), "position": {"x": float(position_xy[0]), "y": float(position_xy[1])},
            "text": str(text), "font_size": float(font_size), "text_color": text_color, "background_color": background,
            "metadata": []}


def image_annotations(*, circles: Sequence[dict] = (), points: Sequence[dict] = (),
                      texts: Sequence[dict] = ()) -> dict[str, Any]:
    return {"circles": list(circles), "points": list(points), "texts": list(texts)}


def detection_annotations(boxes_xyxy: np.ndarray, scores: np.ndarray, *, stamp_ns: int,
                          labels: Sequence[str] | None = None, outline: dict[str, float] | None = None,
                          thickness: float = 2.0, font_size: float = 12.0) -> dict[str, Any]:
    """foxglove.ImageAnnotations for detections: each box a LINE_LOOP, its score (and label) as text above it."""
    outline = outline or color(1.0, 0.2, 0.2)
    pts, texts = [], []
    for i, (box, score) in enumerate(zip(boxes_xyxy, scores)):
        pts.append(box_outline(box, stamp_ns=stamp_ns, outline=outline, thickness=thickness))
        name = f"{labels[i]} " if labels is not None else ""
        texts.append(text_annotation(f"{name}{float(score):.2f}", position_xy=(float(box[0]), max(float(box[1]) - 2, font_size)),
                                     stamp_ns=stamp_ns, font_size=font_size, text_color=color(1, 1, 1),
                                     background=color(outline["r"], outline["g"], outline["b"], 0.6)))
    return image_annotations(points=pts, texts=texts)


# -- serialisation and the log writer -----------------------------------------------------------------------------

def to_json_bytes(msg: dict[str, Any], *, allow_nan: bool = True) -> bytes:
    """Foxglove JSON encoding: any 'timestamp' int nanoseconds → {sec, nsec}; bytes → base64. `allow_nan=False`:
    ValueError on NaN/inf instead of writing them (they are not JSON)."""

    def convert(value: Any, key: str = "") -> Any:
        if key == "timestamp" and isinstance(value, (int, np.integer)):
            return {"sec": int(value) // 1_000_000_000, "nsec": int(value) % 1_000_000_000}
        if isinstance(value, (bytes, bytearray, memoryview)):
            return base64.b64encode(bytes(value)).decode("ascii")
        if isinstance(value, dict):
            return {k: convert(v, k) for k, v in value.items()}
        if isinstance(value, (list, tuple)):
            return [convert(v) for v in value]
        if isinstance(value, np.generic):
            return value.item()
        return value

    return json.dumps(convert(msg), separators=(",", ":"), allow_nan=allow_nan).encode()


class FoxgloveMcapWriter:
    """A plain MCAP log of Foxglove JSON messages; channels (topic → schema) are made on first write.

    Written to a temporary file beside the target and renamed on `close()` (atomic, like every output);
    `abort()` removes it. `library` goes into the MCAP header; `allow_nan=False` refuses NaN/inf in messages.
    """

    def __init__(self, path: str | os.PathLike[str], *, compression: str = "zstd", library: str = "harvestcli",
                 allow_nan: bool = True) -> None:
        import tempfile

        from mcap.writer import CompressionType, Writer

        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{self.path.stem}.", suffix=".tmp.mcap", dir=self.path.parent)
        os.close(fd)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; outputs get the usual permissions
        self._tmp = Path(tmp)
        self._stream = open(self._tmp, "wb")  # noqa: SIM115 - closed in close()/abort()
        self._writer = Writer(self._stream, compression=CompressionType[compression.upper()])
        self._writer.start(profile="", library=library)
        self._allow_nan = allow_nan
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, tuple[int, str]] = {}
        self._seq: dict[str, int] = {}
        self.messages = 0

    def channel(self, topic: str, schema_name: str, *, schema: dict[str, Any] | None = None) -> int:
        """The channel id of `topic` (made on first use). `schema`: this log's JSON Schema for `schema_name`
        instead of the registry's (the first one given for a name is the one written)."""
        if topic in self._channels:
            cid, name = self._channels[topic]
            if name != schema_name:
                raise UsageError(f"topic {topic} already carries {name}, not {schema_name}")
            return cid
        if schema_name not in self._schemas:
            self._schemas[schema_name] = self._writer.register_schema(
                name=schema_name, encoding="jsonschema",
                data=json.dumps(schema if schema is not None else json_schema(schema_name)).encode())
        cid = self._writer.register_channel(topic=topic, message_encoding="json", schema_id=self._schemas[schema_name])
        self._channels[topic] = (cid, schema_name)
        self._seq[topic] = 0
        return cid

    def write(self, topic: str, msg: dict[str, Any], *, schema_name: str, stamp_ns: int,
              schema: dict[str, Any] | None = None) -> None:
        cid = self.channel(topic, schema_name, schema=schema)
        self._writer.add_message(channel_id=cid, log_time=int(stamp_ns), publish_time=int(stamp_ns),
                                 data=to_json_bytes(msg, allow_nan=self._allow_nan), sequence=self._seq[topic])
        self._seq[topic] += 1
        self.messages += 1

    def close(self) -> None:
        if self._stream.closed:
            return
        self._writer.finish()
        self._stream.close()
        os.replace(self._tmp, self.path)

    def abort(self) -> None:
        if not self._stream.closed:
            self._stream.close()
        self._tmp.unlink(missing_ok=True)

    def __enter__(self) -> FoxgloveMcapWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()
