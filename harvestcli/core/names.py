"""File stems for frame keys, unique within one output folder.

A frame's semantic PNG and overlay are named after its key made file-safe (SPEC §2), but that is not one-to-one:
`x.png` and `x.jpg` in one folder, or `sub/y.png` and `sub_y.png` under `--recursive`, give the same stem, and the
second file would overwrite the first. The first key keeps the plain stem, later ones get `_2`, `_3`, ... in the
order the frames come (the source's order, so a resumed run names its new frames as a fresh run would).
"""

from __future__ import annotations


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
        from harvestcli.core.synth.generate import file_safe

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
