"""Transforms from a recording's /tf and /tf_static: a time-indexed lookup like tf2's buffer.

Reads `tf2_msgs/TFMessage` (ROS1 and ROS2 bags through rosbags, MCAP logs through mcap's ROS decoders) and
`foxglove.FrameTransforms` (JSON or protobuf MCAP). Each (parent, child) edge keeps its stamped samples;
`lookup(target, source, stamp_ns)` walks the frame tree from `source` to `target` and composes the edges,
each interpolated at the stamp: translation linearly, rotation by spherical linear interpolation (slerp, scipy's
`Slerp`) of its quaternion. Static transforms hold at every stamp. A stamp outside an edge's samples by more
than `max_extrapolation_ns` is an error (as tf2's ExtrapolationException); within it the nearest sample is used.
"""

from __future__ import annotations

import bisect
import os
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from harvestcli.core.errors import BagError, GeometryError
from harvestcli.core.geometry.transforms import matrix_from_quat_xyzw, quat_xyzw_from_matrix

TF_TYPES = frozenset({"tf2_msgs/TFMessage", "tf/tfMessage", "foxglove.FrameTransforms", "foxglove.FrameTransform"})
DEFAULT_MAX_EXTRAPOLATION_NS = 100_000_000  # 0.1 s


def slerp_xyzw(q0: np.ndarray, q1: np.ndarray, t: float) -> np.ndarray:
    """Spherical linear interpolation between unit quaternions (x, y, z, w), along the shorter arc (scipy's
    `Slerp`; scipy imported here, when a stamp falls between two samples)."""
    from scipy.spatial.transform import Rotation, Slerp

    q0 = np.asarray(q0, dtype=np.float64) / np.linalg.norm(q0)
    q1 = np.asarray(q1, dtype=np.float64) / np.linalg.norm(q1)
    return Slerp([0.0, 1.0], Rotation.from_quat(np.stack([q0, q1])))(float(t)).as_quat()


@dataclass
class _Edge:
    parent: str
    child: str
    static: bool = False
    stamps: list[int] = field(default_factory=list)
    xyz: list[np.ndarray] = field(default_factory=list)
    quat_xyzw: list[np.ndarray] = field(default_factory=list)

    def add(self, stamp_ns: int, xyz: np.ndarray, quat_xyzw: np.ndarray) -> None:
        if self.stamps and stamp_ns >= self.stamps[-1]:  # the usual case: in time order
            if stamp_ns == self.stamps[-1]:
                self.xyz[-1], self.quat_xyzw[-1] = xyz, quat_xyzw
                return
            i = len(self.stamps)
        else:
            i = bisect.bisect_left(self.stamps, stamp_ns)
            if i < len(self.stamps) and self.stamps[i] == stamp_ns:
                self.xyz[i], self.quat_xyzw[i] = xyz, quat_xyzw
                return
        self.stamps.insert(i, stamp_ns)
        self.xyz.insert(i, xyz)
        self.quat_xyzw.insert(i, quat_xyzw)

    def at(self, stamp_ns: int, max_extrapolation_ns: int) -> np.ndarray:
        """T_parent_child at the stamp, (4, 4)."""
        if self.static or len(self.stamps) == 1 and self.static:
            return _matrix(self.xyz[-1], self.quat_xyzw[-1])
        i = bisect.bisect_left(self.stamps, stamp_ns)
        if i < len(self.stamps) and self.stamps[i] == stamp_ns:
            return _matrix(self.xyz[i], self.quat_xyzw[i])
        if i == 0 or i == len(self.stamps):
            j = 0 if i == 0 else len(self.stamps) - 1
            gap = abs(self.stamps[j] - stamp_ns)
            if gap > max_extrapolation_ns:
                side = "before the first" if i == 0 else "after the last"
                raise GeometryError(
                    f"transform {self.parent} → {self.child}: stamp {stamp_ns} lies {gap / 1e9:.3f} s {side} sample "
                    f"(samples {self.stamps[0]}..{self.stamps[-1]}); extrapolating more than "
                    f"{max_extrapolation_ns / 1e9:.3f} s is refused")
            return _matrix(self.xyz[j], self.quat_xyzw[j])
        t0, t1 = self.stamps[i - 1], self.stamps[i]
        u = (stamp_ns - t0) / (t1 - t0)
        xyz = (1.0 - u) * self.xyz[i - 1] + u * self.xyz[i]
        return _matrix(xyz, slerp_xyzw(self.quat_xyzw[i - 1], self.quat_xyzw[i], u))


def _matrix(xyz: np.ndarray, quat_xyzw: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = matrix_from_quat_xyzw(quat_xyzw)
    T[:3, 3] = xyz
    return T


def _strip(frame: str) -> str:
    return frame.lstrip("/")


class TfBuffer:
    """Stamped transforms between named frames (names compared without a leading '/')."""

    def __init__(self, *, max_extrapolation_ns: int = DEFAULT_MAX_EXTRAPOLATION_NS, source: str = "") -> None:
        self.max_extrapolation_ns = int(max_extrapolation_ns)
        self.source = source
        self._edges: dict[tuple[str, str], _Edge] = {}
        self._neighbours: dict[str, set[str]] = {}

    def __len__(self) -> int:
        return len(self._edges)

    @property
    def frames(self) -> list[str]:
        return sorted(self._neighbours)

    def add(self, *, parent: str, child: str, stamp_ns: int, T_parent_child: np.ndarray | None = None,
            xyz: Any = None, quat_xyzw: Any = None, static: bool = False) -> None:
        """Add one sample, as a (4, 4) matrix or as translation + (x, y, z, w) quaternion."""
        parent, child = _strip(parent), _strip(child)
        if not parent or not child or parent == child:
            raise GeometryError(f"a transform needs two different frame names, got {parent!r} → {child!r}")
        if T_parent_child is not None:
            T = np.asarray(T_parent_child, dtype=np.float64)
            xyz_arr, q = T[:3, 3].copy(), quat_xyzw_from_matrix(T[:3, :3])
        else:
            xyz_arr, q = np.asarray(xyz, dtype=np.float64).reshape(3), np.asarray(quat_xyzw, dtype=np.float64).reshape(4)
            n = np.linalg.norm(q)
            if not np.isfinite(n) or n < 1e-12 or not np.all(np.isfinite(xyz_arr)):
                raise GeometryError(f"transform {parent} → {child} at {stamp_ns}: non-finite or zero quaternion")
            q = q / n
        key = (parent, child)
        edge = self._edges.get(key)
        if edge is None:
            if (child, parent) in self._edges:
                raise GeometryError(f"frames {parent} and {child} are linked both ways")
            edge = self._edges[key] = _Edge(parent, child, static=static)
            self._neighbours.setdefault(parent, set()).add(child)
            self._neighbours.setdefault(child, set()).add(parent)
        edge.static = edge.static or static
        edge.add(int(stamp_ns), xyz_arr, q)

    def _path(self, target: str, source: str) -> list[str]:
        if target not in self._neighbours or source not in self._neighbours:
            missing = [f for f in (target, source) if f not in self._neighbours]
            known = ", ".join(self.frames) or "(none)"
            where = f" in {self.source}" if self.source else ""
            raise GeometryError(f"unknown frame {', '.join(missing)}{where}; frames: {known}")
        prev: dict[str, str | None] = {source: None}
        queue = deque([source])
        while queue:
            f = queue.popleft()
            if f == target:
                break
            for g in sorted(self._neighbours[f]):
                if g not in prev:
                    prev[g] = f
                    queue.append(g)
        if target not in prev:
            raise GeometryError(f"frames {target} and {source} are not connected"
                                f"{' in ' + self.source if self.source else ''}")
        path = [target]
        while path[-1] != source:
            path.append(prev[path[-1]])  # type: ignore[arg-type]
        return path  # target … source

    def connected(self, target: str, source: str) -> bool:
        """Whether both frames are known and linked by a chain of transforms."""
        try:
            self._path(_strip(target), _strip(source))
        except GeometryError:
            return False
        return True

    def lookup(self, target: str, source: str, stamp_ns: int) -> np.ndarray:
        """T_target_source at `stamp_ns` (maps points in `source` into `target`), (4, 4)."""
        target, source = _strip(target), _strip(source)
        if target == source:
            return np.eye(4)
        path = self._path(target, source)
        T = np.eye(4)
        for a, b in zip(path[:-1], path[1:]):  # T_target_source = Π T_a_b along the path
            edge = self._edges.get((a, b))
            if edge is not None:
                T = T @ edge.at(stamp_ns, self.max_extrapolation_ns)
            else:
                Tba = self._edges[(b, a)].at(stamp_ns, self.max_extrapolation_ns)
                Ti = np.eye(4)
                Ti[:3, :3] = Tba[:3, :3].T
                Ti[:3, 3] = -Tba[:3, :3].T @ Tba[:3, 3]
                T = T @ Ti
        return T


# -- reading recordings -------------------------------------------------------------------------------------------

def _get(obj: Any, *names: str, default: Any = None) -> Any:
    for n in names:
        if isinstance(obj, dict):
            if n in obj:
                return obj[n]
        elif hasattr(obj, n):
            return getattr(obj, n)
    return default


def _stamp_ns(stamp: Any) -> int:
    if stamp is None:
        return 0
    if hasattr(stamp, "to_nsec"):  # genpy / mcap-ros1 Time
        return int(stamp.to_nsec())
    sec = _get(stamp, "sec", "secs", "seconds", default=0)
    nsec = _get(stamp, "nanosec", "nsec", "nsecs", "nanos", default=0)
    return int(sec) * 1_000_000_000 + int(nsec)


def _vec(v: Any, names: str) -> list[float]:
    return [float(_get(v, n, default=0.0)) for n in names]


def add_message(buffer: TfBuffer, msg: Any, *, static: bool = False, log_ns: int = 0) -> int:
    """Add the transforms of one decoded TFMessage / foxglove.FrameTransforms(FrameTransform); returns how many."""
    items = _get(msg, "transforms")
    if items is None:
        items = [msg]
    n = 0
    for ts in items:
        transform = _get(ts, "transform")
        if transform is not None:  # geometry_msgs/TransformStamped
            header = _get(ts, "header")
            parent = str(_get(header, "frame_id", default=""))
            child = str(_get(ts, "child_frame_id", default=""))
            stamp = _stamp_ns(_get(header, "stamp"))
            xyz = _vec(_get(transform, "translation"), "xyz")
            q = _vec(_get(transform, "rotation"), "xyzw")
        else:  # foxglove.FrameTransform
            parent = str(_get(ts, "parent_frame_id", default=""))
            child = str(_get(ts, "child_frame_id", default=""))
            stamp = _stamp_ns(_get(ts, "timestamp"))
            xyz = _vec(_get(ts, "translation"), "xyz")
            q = _vec(_get(ts, "rotation"), "xyzw")
        buffer.add(parent=parent, child=child, stamp_ns=stamp or log_ns, xyz=xyz, quat_xyzw=q, static=static)
        n += 1
    return n


def read_tf(path: str | os.PathLike[str], *, tf_topic: str = "/tf", static_topic: str | None = "/tf_static",
            max_extrapolation_ns: int = DEFAULT_MAX_EXTRAPOLATION_NS) -> TfBuffer:
    """All transforms on `tf_topic` (and `static_topic`) of a ROS1 bag, ROS2 bag or MCAP log, as a TfBuffer."""
    from harvestcli.core.io.kinds import detect_kind

    p = Path(path)
    kind = detect_kind(p)
    if kind not in ("ros1", "ros2", "mcap"):
        raise BagError(p, f"not a recording (a ROS1 .bag, ROS2 bag or .mcap); cannot read {tf_topic} from it")
    if kind == "mcap":
        from harvestcli.core.io.recording.mcap import McapLogReader

        reader: Any = McapLogReader(p)
    else:
        from harvestcli.core.io.recording.rosbag import RosbagReader

        reader = RosbagReader(p, kind=kind)
    buffer = TfBuffer(max_extrapolation_ns=max_extrapolation_ns, source=str(p))
    with reader:
        topics = {t.name: t for t in reader.topics()}

        def find(name: str) -> str | None:
            if name in topics:
                return name
            hits = [t for t in topics if t.lstrip("/") == name.lstrip("/")]
            return hits[0] if hits else None

        tf_name = find(tf_topic)
        if tf_name is None:
            listing = ", ".join(f"{t.name} ({t.msgtype})" for t in topics.values()) or "(none)"
            raise BagError(p, f"no transform topic {tf_topic!r}; topics: {listing}")
        wanted = {tf_name: False}
        static_name = find(static_topic) if static_topic else None
        if static_name is not None and static_name != tf_name:
            wanted[static_name] = True
        for name in wanted:
            if topics[name].msgtype not in TF_TYPES:
                raise BagError(p, f"topic {name} is {topics[name].msgtype or 'schema-less'}, not "
                                  "tf2_msgs/TFMessage or foxglove.FrameTransforms")
        decoders = {name: reader.decoder(name) for name in wanted}
        for name, log_ns, payload in reader.messages(list(wanted)):
            msg = decoders[name](payload)
            try:
                add_message(buffer, msg, static=wanted[name], log_ns=int(log_ns))
            except GeometryError as err:
                raise BagError(p, f"topic {name}: {err}") from None
    if len(buffer) == 0:
        raise BagError(p, f"topic {tf_name} holds no transforms")
    return buffer


def buffer_from_samples(samples: Iterable[tuple[str, str, int, np.ndarray]], **kwargs: Any) -> TfBuffer:
    """A TfBuffer from (parent, child, stamp_ns, T_parent_child) tuples (tests, synthetic poses)."""
    buffer = TfBuffer(**kwargs)
    for parent, child, stamp, T in samples:
        buffer.add(parent=parent, child=child, stamp_ns=stamp, T_parent_child=T)
    return buffer


__all__ = ["TF_TYPES", "TfBuffer", "add_message", "buffer_from_samples", "read_tf", "slerp_xyzw"]
