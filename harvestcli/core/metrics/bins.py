"""Bins of a ground-truth attribute used to split metric tables (`--by`) and the fruit distance bins."""

from __future__ import annotations

import math

# [low, high) in metres, on the distance from the camera; the thesis's bins are the middle three.
DISTANCE_BINS: tuple[tuple[str, float, float], ...] = (
    ("<0.3m", 0.0, 0.3),
    ("0.3-0.5m", 0.3, 0.5),
    ("0.5-0.7m", 0.5, 0.7),
    (">0.7m", 0.7, math.inf),
)
THESIS_DISTANCE_BINS = DISTANCE_BINS[1:]
# [low, high) of the hidden fraction of an object.
OCCLUSION_BINS: tuple[tuple[str, float, float], ...] = (
    ("occ0-0.25", 0.0, 0.25),
    ("occ0.25-0.5", 0.25, 0.5),
    ("occ0.5-1", 0.5, math.inf),
)
# COCO's area ranges in px² (small < 32², medium < 96², large).
SIZE_BINS: tuple[tuple[str, float, float], ...] = (
    ("small", 0.0, 32.0**2),
    ("medium", 32.0**2, 96.0**2),
    ("large", 96.0**2, math.inf),
)
BY_BINS = {"distance": DISTANCE_BINS, "occlusion": OCCLUSION_BINS, "size": SIZE_BINS}
BY_ATTRIBUTE = {"distance": "distance_m", "occlusion": "occlusion"}


def bin_of(value: float, bins: tuple[tuple[str, float, float], ...]) -> str | None:
    """The label of the bin holding `value`, None if it lies in none (negative, NaN)."""
    for label, low, high in bins:
        if low <= value < high:
            return label
    return None
