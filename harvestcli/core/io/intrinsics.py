"""Camera intrinsics files: ROS camera_info YAML (the camera_calibration_parsers file, or a sensor_msgs/CameraInfo
message as `rostopic echo` / `ros2 topic echo` print it), an OpenCV FileStorage YAML (`!!opencv-matrix`, the calibration
samples' camera_matrix / distortion_coefficients / image_width / image_height), or JSON {fx, fy, cx, cy, width,
height}."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from harvestcli.core.atomic import write_yaml
from harvestcli.core.errors import InputError
from harvestcli.core.io.documents import parse_document, read_text, syntax_of
from harvestcli.core.records import CameraIntrinsics


def intrinsics_from_mapping(data: Any, *, source: object) -> CameraIntrinsics:
    """Build intrinsics from a parsed camera_info YAML or a flat {fx, fy, cx, cy, width, height} mapping."""
    if not isinstance(data, dict):
        raise InputError(source, "intrinsics must be a mapping (ROS camera_info YAML or {fx, fy, cx, cy, width, height})")
    try:
        if "camera_matrix" in data:
            k = data["camera_matrix"]["data"]
            if len(k) != 9:
                raise InputError(source, f"camera_matrix.data must hold 9 numbers, got {len(k)}")
            dist = data.get("distortion_coefficients", {}) or {}
            return CameraIntrinsics(
                fx=float(k[0]), fy=float(k[4]), cx=float(k[2]), cy=float(k[5]),
                width=int(data["image_width"]), height=int(data["image_height"]),
                distortion_model=str(data.get("distortion_model") or "plumb_bob"),
                distortion=tuple(float(v) for v in (dist.get("data") or [])),
            )
        for key in ("k", "K"):  # a sensor_msgs/CameraInfo message (ROS2 lower case, ROS1 upper case)
            if key in data and "fx" not in data:
                k = data[key]
                if not isinstance(k, (list, tuple)) or len(k) != 9:
                    raise InputError(source, f"{key} must hold 9 numbers (the row-major camera matrix)")
                missing = [n for n in ("width", "height") if n not in data]
                if missing:
                    raise InputError(source, f"camera_info lacks {', '.join(missing)}")
                dist = data.get("d", data.get("D")) or []
                return CameraIntrinsics(
                    fx=float(k[0]), fy=float(k[4]), cx=float(k[2]), cy=float(k[5]),
                    width=int(data["width"]), height=int(data["height"]),
                    distortion_model=str(data.get("distortion_model") or "plumb_bob"),
                    distortion=tuple(float(v) for v in dist),
                )
        missing = [k for k in ("fx", "fy", "cx", "cy", "width", "height") if k not in data]
        if missing:
            raise InputError(source, f"intrinsics lack {', '.join(missing)}")
        return CameraIntrinsics(
            fx=float(data["fx"]), fy=float(data["fy"]), cx=float(data["cx"]), cy=float(data["cy"]),
            width=int(data["width"]), height=int(data["height"]),
            distortion_model=str(data.get("distortion_model", "plumb_bob")),
            distortion=tuple(float(v) for v in data.get("distortion", data.get("D", [])) or []),
        )
    except InputError:
        raise
    except (KeyError, TypeError, ValueError) as err:
        raise InputError(source, f"bad intrinsics: {err}") from None


def load_intrinsics(path: str | os.PathLike[str]) -> CameraIntrinsics:
    p = Path(path)
    text = read_text(p, cannot_read="cannot read intrinsics")
    if syntax_of(p) == "yaml" and (text.lstrip().startswith("%YAML:1.0") or "!!opencv-matrix" in text):
        # OpenCV FileStorage (`%YAML:1.0` up to OpenCV 4, `%YAML 1.2` after): PyYAML cannot read its matrix tags
        data = _opencv_storage(p)
    else:
        # the first YAML document: a topic echo ends its message with `---`
        data = parse_document(p, text, syntax=syntax_of(p), first_document=True)
    return intrinsics_from_mapping(data, source=p)


def _opencv_storage(path: Path) -> dict[str, Any]:
    """An OpenCV FileStorage YAML → the camera_calibration_parsers mapping intrinsics_from_mapping reads."""
    import cv2

    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except cv2.error as err:
        raise InputError(path, f"malformed OpenCV YAML: {str(err).strip().splitlines()[-1]}") from None
    try:
        k = fs.getNode("camera_matrix").mat()
        if k is None or k.size != 9:
            k = fs.getNode("K").mat()
        if k is None or k.size != 9:
            raise InputError(path, "OpenCV YAML without a 3x3 camera_matrix")
        d = fs.getNode("distortion_coefficients").mat()
        if d is None:
            d = fs.getNode("D").mat()
        w, h = fs.getNode("image_width").real(), fs.getNode("image_height").real()
        if not w or not h:
            raise InputError(path, "OpenCV YAML without image_width and image_height")
        return {"camera_matrix": {"data": [float(v) for v in k.ravel()]}, "image_width": int(w),
                "image_height": int(h), "distortion_coefficients": {"data": [] if d is None else
                                                                   [float(v) for v in d.ravel()]}}
    finally:
        fs.release()


def camera_info_yaml(intrinsics: CameraIntrinsics, *, camera_name: str = "camera") -> dict[str, Any]:
    """The ROS camera_info YAML mapping (as camera_calibration_parsers writes it)."""
    k = intrinsics
    dist = list(k.distortion) or [0.0] * 5
    return {
        "image_width": k.width,
        "image_height": k.height,
        "camera_name": camera_name,
        "camera_matrix": {"rows": 3, "cols": 3, "data": [k.fx, 0.0, k.cx, 0.0, k.fy, k.cy, 0.0, 0.0, 1.0]},
        "distortion_model": k.distortion_model,
        "distortion_coefficients": {"rows": 1, "cols": len(dist), "data": dist},
        "rectification_matrix": {"rows": 3, "cols": 3, "data": [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]},
        "projection_matrix": {
            "rows": 3, "cols": 4, "data": [k.fx, 0.0, k.cx, 0.0, 0.0, k.fy, k.cy, 0.0, 0.0, 0.0, 1.0, 0.0],
        },
    }


def save_camera_yaml(path: str | os.PathLike[str], intrinsics: CameraIntrinsics) -> None:
    write_yaml(path, camera_info_yaml(intrinsics))
