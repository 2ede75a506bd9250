"""Image files: decoding with truncation checks, and writing (atomically)."""

from __future__ import annotations

import functools
import io
import os
import threading
import warnings
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from harvestcli.core.atomic import atomic_path
from harvestcli.core.errors import InputError

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff")

# The most pixels harvest decodes in one image (16384 x 16384; a frame beyond it takes gigabytes). Checked on the
# header before decoding, so a huge file is refused by name and size instead of filling the memory.
MAX_DECODE_PIXELS = 1 << 28

_TIFF_MAGIC = (b"II*\x00", b"MM\x00*")


@functools.cache
def _cv2():
    """cv2, with its log silenced once for the process: OpenCV's decoders log warnings (libtiff's "can not handle
    images with 32-bit samples", ...) straight to stderr; harvest checks and reports what is wrong itself."""
    import cv2

    try:
        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    except AttributeError:  # pragma: no cover - OpenCV without cv2.utils.logging
        getattr(cv2, "setLogLevel", lambda level: None)(0)
    return cv2


# -- headers ------------------------------------------------------------------------------------------------------

_PIL_LIMIT_LOCK = threading.Lock()


@contextmanager
def _pil_without_bomb_limit():
    """PIL's decompression-bomb limit (a warning past 89 Mpx, an error past 179 Mpx, raised by Image.open itself)
    guards decoding; a header read decodes nothing, so it is lifted around header reads only. PIL's warnings
    about a header (a corrupt EXIF block, ...) are silenced there too: the caller judges the header itself."""
    from PIL import Image

    with _PIL_LIMIT_LOCK, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        saved = Image.MAX_IMAGE_PIXELS
        Image.MAX_IMAGE_PIXELS = None
        try:
            yield Image
        finally:
            Image.MAX_IMAGE_PIXELS = saved


@dataclass(frozen=True)
class ImageHeader:
    """What an image's header says: its size as stored and its EXIF orientation (1-8, None when absent)."""

    width: int
    height: int
    orientation: int | None = None

    @property
    def sizes_wh(self) -> list[tuple[int, int]]:
        """(width, height) as stored, then, when the orientation turns it by 90 degrees, as displayed."""
        wh = (self.width, self.height)
        return [wh, (self.height, self.width)] if self.orientation in (5, 6, 7, 8) else [wh]

    @property
    def displayed_wh(self) -> tuple[int, int]:
        """(width, height) as displayed (EXIF orientation applied), as OpenCV decodes it."""
        return self.sizes_wh[-1]


def _tiff_header(fp) -> ImageHeader | None:
    """The size of a TIFF whose samples PIL cannot represent (e.g. 3 x 32-bit float), from its first IFD."""
    from PIL import TiffImagePlugin

    try:
        fp.seek(0)
        ifd = TiffImagePlugin.ImageFileDirectory_v2(fp.read(8))
        fp.seek(ifd.next)
        ifd.load(fp)
        return ImageHeader(int(ifd[256]), int(ifd[257]), ifd.get(274))
    except Exception:  # noqa: BLE001 - any failure here means the header is unreadable
        return None


def read_header(src: str | os.PathLike[str] | bytes, *, source: object = None) -> ImageHeader:
    """An image's header (size, EXIF orientation) from a file or encoded bytes, decoding no pixels, however big
    the image. InputError naming `source` (default: the path) when it is empty or not a readable image."""
    from PIL import UnidentifiedImageError

    is_bytes = isinstance(src, (bytes, bytearray, memoryview))
    source = ("image data" if is_bytes else src) if source is None else source
    try:
        fp = io.BytesIO(src) if is_bytes else open(src, "rb")  # noqa: SIM115 - closed below
    except FileNotFoundError:
        raise InputError(source, "image file not found") from None
    except OSError as err:
        raise InputError(source, f"cannot read: {err.strerror or err}") from None
    with fp:
        head = fp.read(8)
        if not head:
            raise InputError(source, "empty file (0 bytes)" if not is_bytes else "empty image data")
        fp.seek(0)
        try:
            with _pil_without_bomb_limit() as Image, Image.open(fp) as img:
                w, h = int(img.size[0]), int(img.size[1])
                try:
                    orientation = img.getexif().get(0x0112)
                except Exception:  # noqa: BLE001 - a broken EXIF block does not make the size unknown
                    orientation = None
                return ImageHeader(w, h, orientation)
        except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as err:
            hdr = _tiff_header(fp) if head[:4] in _TIFF_MAGIC else None
            if hdr is not None:
                return hdr
            unknown = isinstance(err, UnidentifiedImageError)
            raise InputError(source, "not an image (unknown format)" if unknown else "corrupt image header") from None


def probe_image(path: str | os.PathLike[str]) -> tuple[int, int]:
    """(width, height) as displayed, from the header, for a file harvest can decode as far as can be told without
    decoding it; InputError naming the file when it is empty, not an image, or visibly cut short."""
    hdr = read_header(path)
    with open(path, "rb") as f:
        head = f.read(8)
        f.seek(0, os.SEEK_END)
        f.seek(max(0, f.tell() - 64))
        tail = f.read()
    reason = _looks_truncated(head + tail)
    if reason:
        raise InputError(path, reason)
    return hdr.displayed_wh


# -- decoding -----------------------------------------------------------------------------------------------------


def _looks_truncated(data: bytes) -> str | None:
    """A reason if an encoded JPEG/PNG is visibly cut short (OpenCV silently pads those with grey)."""
    if data[:3] == b"\xff\xd8\xff":
        if b"\xff\xd9" not in data[-64:]:
            return "truncated JPEG (no end-of-image marker)"
    elif data[:8] == b"\x89PNG\r\n\x1a\n":
        if b"IEND" not in data[-16:]:
            return "truncated PNG (no IEND chunk)"
    return None


def _check_decodable_size(data: bytes, *, source: object) -> None:
    """InputError naming `source` and the size when the header says the image is beyond MAX_DECODE_PIXELS (a
    header PIL cannot read is left to OpenCV, which has its own limit)."""
    try:
        hdr = read_header(data, source=source)
    except InputError:
        return
    if hdr.width * hdr.height > MAX_DECODE_PIXELS:
        raise InputError(source, f"{hdr.width}x{hdr.height} image ({hdr.width * hdr.height / 1e6:.0f} megapixels) "
                                 f"is too large to decode (the limit is {MAX_DECODE_PIXELS / 1e6:.0f} megapixels)")


def _rgb8_from_stored(img: np.ndarray, *, source: object) -> np.ndarray:
    """An image decoded as stored (OpenCV's BGR order) → (H, W, 3) uint8 RGB: 16-bit samples keep their high byte
    (as OpenCV's colour decoding does), float samples in 0..1 are scaled by 255; anything else is refused."""
    cv2 = _cv2()
    channels = 1 if img.ndim == 2 else img.shape[2]
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    elif img.dtype.kind == "f":
        finite = img[np.isfinite(img)]
        lo, hi = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 0.0)
        if lo < 0.0 or hi > 1.0:
            hint = " (a float depth image in metres goes with --depth-dir)" if channels == 1 else ""
            raise InputError(source, f"{img.dtype} samples range {lo:g}..{hi:g}, not 0..1: not a colour image "
                                     f"harvest can read{hint}")
        img = np.rint(np.nan_to_num(img, nan=0.0) * 255.0).astype(np.uint8)
    elif img.dtype != np.uint8:
        raise InputError(source, f"unsupported sample type {img.dtype} for a colour image")
    if channels not in (1, 3, 4):
        raise InputError(source, f"unsupported colour image with {channels} channels")
    code = {1: cv2.COLOR_GRAY2RGB, 3: cv2.COLOR_BGR2RGB, 4: cv2.COLOR_BGRA2RGB}[channels]
    return cv2.cvtColor(np.ascontiguousarray(img), code)


def decode_image_bytes(data: bytes | np.ndarray, *, source: object, unchanged: bool = False) -> np.ndarray:
    """Decode JPEG/PNG/... bytes. Colour images come back (H, W, 3) uint8 RGB; with `unchanged`, as stored.

    Raises InputError naming `source` when the data is empty, truncated, not an image, or more than
    MAX_DECODE_PIXELS pixels.
    """
    cv2 = _cv2()
    buf = np.frombuffer(data, dtype=np.uint8) if isinstance(data, (bytes, bytearray, memoryview)) else data
    if buf.size == 0:
        raise InputError(source, "empty image data")
    reason = _looks_truncated(buf.tobytes() if buf.size < 80 else bytes(buf[:8]) + bytes(buf[-64:]))
    if reason:
        raise InputError(source, reason)
    _check_decodable_size(data if isinstance(data, bytes) else buf.tobytes(), source=source)
    flags = cv2.IMREAD_UNCHANGED if unchanged else cv2.IMREAD_COLOR
    img = cv2.imdecode(buf, flags)
    if img is None and not unchanged and bytes(buf[:4]) in _TIFF_MAGIC:
        # OpenCV reads float (and other unusual) TIFF samples only as stored
        img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
        if img is not None:
            return _rgb8_from_stored(img, source=source)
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
    """Read a depth image as (H, W) float32 metres: uint16 PNG times `depth_scale`, or float metres (`.npy`, a
    32-bit float TIFF)."""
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
    if raw.ndim == 2 and raw.dtype.kind == "f":  # a float TIFF: metres, as a .npy
        return np.ascontiguousarray(raw, dtype=np.float32)
    if raw.ndim != 2 or raw.dtype not in (np.uint16, np.uint8):
        raise InputError(p, f"depth image must be single-channel 16-bit (millimetres) or 32-bit float (metres), "
                            f"got shape {raw.shape} {raw.dtype}")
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
    "MAX_DECODE_PIXELS",
    "ImageHeader",
    "atomic_path",
    "decode_image_bytes",
    "depth_to_mm_u16",
    "encode_image",
    "probe_image",
    "read_color",
    "read_header",
    "read_depth",
    "write_image",
]
