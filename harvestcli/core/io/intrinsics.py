"""Camera intrinsics files: ROS camera_info YAML, or JSON {fx, fy, cx, cy, width, height}."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from harvestcli.core.atomic import write_yaml
from harvestcli.core.errors import InputError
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
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(p, "no such file") from None
    except (OSError, UnicodeDecodeError) as err:
        raise InputError(p, f"cannot read intrinsics: {err}") from None
    if p.suffix.lower() == ".json":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as err:
            raise InputError(p, f"malformed JSON at line {err.lineno} column {err.colno}: {err.msg}") from None
    else:
        import yaml

        try:
            data = yaml.safe_load(text)
        except yaml.YAMLError as err:
            raise InputError(p, f"malformed YAML: {str(err).splitlines()[0]}") from None
    return intrinsics_from_mapping(data, source=p)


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
