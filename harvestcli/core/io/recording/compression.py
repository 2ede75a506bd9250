"""Payload bytes as recordings store them: per-message zstd/lz4 frames and the stamp-free content key.

Shared by both readers (`rosbag.py`: ROS2 bags with `compression_mode: message`; `mcap.py`: MCAP logs written by
such recorders); zstandard and lz4 are imported only when a compressed payload is met.
"""

from __future__ import annotations

from typing import Any

ZSTD_MAGIC = b"\x28\xb5\x2f\xfd"
LZ4_MAGIC = b"\x04\x22\x4d\x18"
COMPRESSED_MAGICS = (ZSTD_MAGIC, LZ4_MAGIC)  # a payload's first 4 bytes when it is compressed per message


def decompress_payload(raw: Any) -> Any:
    """A zstd- or lz4-framed payload decompressed; anything else returned as is."""
    head = bytes(raw[:4])
    if head == ZSTD_MAGIC:
        import zstandard

        return zstandard.ZstdDecompressor().decompress(bytes(raw), max_output_size=1 << 31)
    if head == LZ4_MAGIC:
        import lz4.frame

        return lz4.frame.decompress(bytes(raw))
    return raw


# Bytes before a message's content that only say when it was stamped: std_msgs/Header's `seq` + `stamp` in ROS1,
# its `stamp` in CDR (after the 4-byte encapsulation header); Foxglove's CameraCalibration has no seq.
_STAMP_BYTES = {"sensor_msgs/CameraInfo": (12, 8), "foxglove_msgs/CameraCalibration": (8, 8)}


def stamp_free_key(raw: Any, *, msgtype: str, ros1: bool) -> bytes | None:
    """`raw` without its leading seq/stamp (ROS1 or CDR wire format), or None for other types and for payloads
    compressed per message (their bytes differ whenever the stamp does)."""
    skip = _STAMP_BYTES.get(msgtype)
    if skip is None:
        return None
    if ros1:
        return bytes(raw[skip[0]:])
    head = bytes(raw[:4])
    if head in COMPRESSED_MAGICS or len(raw) < 4 + skip[1]:
        return None
    return head + bytes(raw[4 + skip[1]:])
