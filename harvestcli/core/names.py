"""File stems for frame keys: `file_safe` (one key) and `FrameNames` (unique within one output folder).

A frame's semantic PNG and overlay are named after its key made file-safe (SPEC §2), but that is not one-to-one:
`x.png` and `x.jpg` in one folder, or `sub/y.png` and `sub_y.png` under `--recursive`, give the same stem, and the
second file would overwrite the first. The first key keeps the plain stem, later ones get `_2`, `_3`, ... in the
order the frames come (the source's order, so a resumed run names its new frames as a fresh run would).
"""

from __future__ import annotations

import re


def file_safe(key: str) -> str:
    """A frame key as a file name stem: path separators, '@' and other odd characters become '_'."""
    stem = re.sub(r"\.(png|jpe?g|bmp|tiff?)$", "", key, flags=re.IGNORECASE)
    return re.sub(r"[^A-Za-z0-9._-]+", "_", stem).strip("_") or "frame"


class FrameNames:
    """key → file stem, first come first served."""

    def __init__(self) -> None:
        self._by_key: dict[str, str] = {}
        self._taken: set[str] = set()  # lower case: case-insensitive file systems too

    def reserve(self, key: str, stem: str) -> None:
        """Record the stem an earlier run gave `key` (resume)."""
        self._by_key.setdefault(key, stem)
        self._taken.add(stem.lower())

    def stem(self, key: str) -> str:
        if key in self._by_key:
            return self._by_key[key]
        base = file_safe(key)
        stem, n = base, 1
        while stem.lower() in self._taken:
            n += 1
            stem = f"{base}_{n}"
        self._by_key[key] = stem
        self._taken.add(stem.lower())
        return stem
