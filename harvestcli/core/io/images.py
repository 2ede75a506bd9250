"""Image files: decoding with truncation checks, and writing (atomically)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from harvestcli.core.atomic import atomic_path
from harvestcli.core.errors import InputError

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff")


def _cv2():
    import cv2

    # OpenCV prints libjpeg/libpng warnings to stderr for damaged files; we report those ourselves.
    try:
        cv2.setLogLevel(0)
    except AttributeError:  # pragma: no cover - very old OpenCV
        pass
    return cv2


def _looks_truncated(data: bytes) -> str | None:
    """A reason if an encoded JPEG/PNG is visibly cut short (OpenCV silently pads those with grey)."""
    if data[:3] == b"\xff\xd8\xff":
        if b"\xff\xd9" not in data[-64:]:
            return "truncated JPEG (no end-of-image marker)"
    elif data[:8] == b"\x89PNG\r\n\x1a\n":
        if b"IEND" not in data[-16:]:
            return "truncated PNG (no IEND chunk)"
    return None


def decode_image_bytes(data: bytes | np.ndarray, *, source: object, unchanged: bool = False) -> np.ndarray:
    """Decode JPEG/PNG/... bytes. Colour images come back (H, W, 3) uint8 RGB; with `unchanged`, as stored.

    Raises InputError naming `source` when the data is empty, truncated or not an image.
    """
    cv2 = _cv2()
    buf = np.frombuffer(data, dtype=np.uint8) if isinstance(data, (bytes, bytearray, memoryview)) else data
    if buf.size == 0:
        raise InputError(source, "empty image data")
    reason = _looks_truncated(buf.tobytes() if buf.size < 80 else bytes(buf[:8]) + bytes(buf[-64:]))
    if reason:
        raise InputError(source, reason)
    flags = cv2.IMREAD_UNCHANGED if unchanged else cv2.IMREAD_COLOR
    img = cv2.imdecode(buf, flags)
    if img is None:
        raise InputError(source, "cannot decode image (corrupt, truncated or not an image)")
    if unchanged:
        if img.ndim == 3 and img.shape[2] == 3:
            img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
        elif img.ndim == 3 and img.shape[2] == 4:
            img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGBA)
        return img
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def read_color(path: str | os.PathLike[str]) -> np.ndarray:
    """Read an image file as (H, W, 3) uint8 RGB."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except FileNotFoundError:
        raise InputError(p, "no such file") from None
    except OSError as err:
        raise InputError(p, f"cannot read: {err.strerror or err}") from None
    return decode_image_bytes(data, source=p)


def read_depth(path: str | os.PathLike[str], *, depth_scale: float = 0.001) -> np.ndarray:
    """Read a depth image as (H, W) float32 metres: uint16 PNG times `depth_scale`, or `.npy` float metres."""
    p = Path(path)
    if p.suffix.lower() == ".npy":
        try:
            arr = np.load(p, allow_pickle=False)
        except FileNotFoundError:
            raise InputError(p, "no such file") from None
        except (ValueError, OSError) as err:
            raise InputError(p, f"not a readable .npy array ({err})") from None
        if arr.ndim != 2 or arr.dtype.kind != "f":
            raise InputError(p, f"depth .npy must be HxW float metres, got shape {arr.shape} dtype {arr.dtype}")
        return np.ascontiguousarray(arr, dtype=np.float32)
    try:
        data = p.read_bytes()
    except FileNotFoundError:
        raise InputError(p, "no such file") from None
    raw = decode_image_bytes(data, source=p, unchanged=True)
    if raw.ndim != 2 or raw.dtype not in (np.uint16, np.uint8):
        raise InputError(p, f"depth image must be single-channel 16-bit (millimetres), got shape {raw.shape} {raw.dtype}")
    return raw.astype(np.float32) * np.float32(depth_scale)


def depth_to_mm_u16(depth_m: np.ndarray) -> np.ndarray:
    """Metres → uint16 millimetres, 0 for invalid (NaN, non-positive, beyond 65.535 m)."""
    d = np.nan_to_num(depth_m, nan=0.0, posinf=0.0, neginf=0.0)
    mm = np.rint(d * 1000.0)
    mm[(mm <= 0) | (mm > 65535)] = 0
    return mm.astype(np.uint16)


def write_image(path: str | os.PathLike[str], image: np.ndarray, *, jpeg_quality: int = 95) -> None:
    """Write an RGB (H, W, 3) uint8, a single-channel uint8/uint16 image atomically; format from the suffix."""
    cv2 = _cv2()
    arr = image
    if arr.ndim == 3 and arr.shape[2] == 3:
        arr = cv2.cvtColor(arr, cv2.COLOR_RGB2BGR)
    params: list[int] = []
    suffix = Path(path).suffix.lower()
    if suffix in (".jpg", ".jpeg"):
        params = [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality]
    elif suffix == ".png":
        params = [cv2.IMWRITE_PNG_COMPRESSION, 3]
    ok, buf = cv2.imencode(suffix or ".png", arr, params)
    if not ok:  # pragma: no cover - OpenCV refuses only unsupported dtypes
        raise InputError(path, f"cannot encode a {arr.dtype} image of shape {arr.shape} as {suffix}")
    from harvestcli.core.atomic import write_bytes

    write_bytes(path, buf.tobytes())


def encode_image(image: np.ndarray, *, fmt: str = ".png", jpeg_quality: int = 95) -> bytes:
    """Encode an RGB or single-channel image to bytes (`fmt` '.png' or '.jpg')."""
    cv2 = _cv2()
    arr = cv2.cvtColor(image, cv2.COLOR_RGB2BGR) if image.ndim == 3 and image.shape[2] == 3 else image
    params = [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality] if fmt in (".jpg", ".jpeg") else []
    ok, buf = cv2.imencode(fmt, arr, params)
    if not ok:  # pragma: no cover
        raise ValueError(f"cannot encode {arr.dtype} {arr.shape} as {fmt}")
    return buf.tobytes()


__all__ = [
    "IMAGE_SUFFIXES",
    "atomic_path",
    "decode_image_bytes",
    "depth_to_mm_u16",
    "encode_image",
    "read_color",
    "read_depth",
    "write_image",
]
