"""Transforms written beside the frames of a recording (/tf, /tf_static): `StampedTransform` and its forms."""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from harvestcli.core.records import Frame


@dataclass(frozen=True, kw_only=True)
class StampedTransform:
    """`T_parent_child` (4x4, maps points in `child_frame_id` into `parent_frame_id`); stamp defaults to the frame's."""

    parent_frame_id: str
    child_frame_id: str
    T_parent_child: np.ndarray  # the project's transform naming
    stamp_ns: int | None = None

    def __post_init__(self) -> None:
        T = np.asarray(self.T_parent_child, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f"T_parent_child must be a finite 4x4 matrix, got shape {T.shape}")
        if not self.parent_frame_id or not self.child_frame_id:
            raise ValueError("a transform needs both parent_frame_id and child_frame_id")
        object.__setattr__(self, "T_parent_child", T)


TransformsArg = (
    Iterable[Sequence["StampedTransform | tuple[str, str, Any]"]]
    | Callable[[Frame], Sequence["StampedTransform | tuple[str, str, Any]"]]
    | None
)


def rotation_xyzw(T: np.ndarray) -> tuple[float, float, float, float]:
    """The rotation of a 4x4 transform as an (x, y, z, w) quaternion of floats, as scipy's `Rotation` gives it
    (its sign unchanged: the written bytes depend on it)."""
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(T[:3, :3]).as_quat()
    return float(x), float(y), float(z), float(w)


def as_transform(item: Any) -> StampedTransform:
    if isinstance(item, StampedTransform):
        return item
    if isinstance(item, (tuple, list)) and len(item) in (3, 4):
        return StampedTransform(
            parent_frame_id=item[0], child_frame_id=item[1], T_parent_child=item[2],
            stamp_ns=item[3] if len(item) == 4 else None,
        )
    raise ValueError(f"a transform must be a StampedTransform or (parent, child, T_parent_child), got {item!r}")


def per_frame_transforms(transforms: TransformsArg, frames: Iterable[Frame]) -> Iterator[tuple[Frame, list[StampedTransform]]]:
    """Each frame with its transforms: from the callable, or the next item of the iterable (in step)."""
    if transforms is None:
        for frame in frames:
            yield frame, []
    elif callable(transforms):
        for frame in frames:
            yield frame, [as_transform(t) for t in (transforms(frame) or ())]
    else:
        it = iter(transforms)
        for frame in frames:
            try:
                per_frame = next(it)
            except StopIteration:
                raise ValueError(f"transforms ran out before the frames (at frame {frame.key!r})") from None
            yield frame, [as_transform(t) for t in (per_frame or ())]
