"""Pixel payloads for recording messages: colour and depth encoded as ROS/Foxglove images carry them.

Pure numpy/OpenCV (cv2 imported on first use), shared by every codec and container: raw encodings
(rgb8 ... bayer, 16UC1/32FC1), image_transport's compressed jpeg/png and compressed_depth_image_transport's
compressedDepth (its 12-byte header and inverse-depth quantisation, as the C++ encoder computes them).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np

from harvestcli.core.errors import UsageError

RAW_COLOR_ENCODINGS = (
    "rgb8", "bgr8", "rgba8", "bgra8", "mono8", "8UC3",
    "bayer_rggb8", "bayer_bggr8", "bayer_gbrg8", "bayer_grbg8",
)
COMPRESSED_COLOR_ENCODINGS = ("jpeg", "png")
COLOR_ENCODINGS = RAW_COLOR_ENCODINGS + COMPRESSED_COLOR_ENCODINGS
RAW_DEPTH_ENCODINGS = ("16UC1", "mono16", "32FC1")
COMPRESSED_DEPTH_ENCODINGS = ("compressedDepth", "compressedDepth-32FC1")
DEPTH_ENCODINGS = RAW_DEPTH_ENCODINGS + COMPRESSED_DEPTH_ENCODINGS

# compressed_depth_image_transport: ConfigHeader {int32 format (INV_DEPTH = 0); float depthParam[2]}.
COMPRESSED_DEPTH_HEADER = struct.Struct("<iff")
# Its defaults for 32FC1 inverse-depth quantisation (depth_max metres, depth_quantization).
COMPRESSED_DEPTH_MAX_M = 10.0
COMPRESSED_DEPTH_QUANTIZATION = 100.0

# Which colour channel (RGB index) sits at each position of the 2x2 Bayer tile, row-major.
_BAYER_TILES = {"rggb": (0, 1, 1, 2), "bggr": (2, 1, 1, 0), "gbrg": (1, 2, 0, 1), "grbg": (1, 0, 2, 1)}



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
