"""Recordings as frame sources: ROS1 bags, ROS2 bags (sqlite3/mcap) and plain MCAP logs.

`open_recording` picks the reader (`rosbag.RosbagReader` or `mcap.McapLogReader`; both speak `_types.py`'s
`RecordingReader` and never import this dispatcher), chooses the colour, depth and CameraInfo topics
(`topics.py`), and streams `Frame`s (`pairing.py`): depth pairs with colour by the nearest header stamp
within `max_dt_s`, looking ahead only a few messages, so memory stays flat however long the recording is.

Intrinsics: `info_topic` when given; otherwise, when a depth topic is read, the CameraInfo next to it (it
describes the depth pixels that get deprojected; for depth registered to colour it equals the colour one),
falling back to the colour topic's; without depth, the CameraInfo next to the colour topic. The latest
CameraInfo at or before the frame is used (the first one when none came yet).

Depth from another camera (its own CameraInfo, differing from the colour one in size or intrinsics, e.g.
RealSense's raw Depth_0 beside Color_0) is registered into the colour camera (`geometry.registration`) with the
extrinsics of `extrinsics.py` (--extrinsics, RealSense's tf topics, /tf_static), and the frames then carry the
colour camera's intrinsics; without extrinsics, frames() refuses.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from harvestcli.core.errors import InputError
from harvestcli.core.io.kinds import regular_file_problem
from harvestcli.core.io.recording._types import RecordingReader, TopicEntry
from harvestcli.core.io.recording.pairing import LOOKAHEAD_NS, Pending, StreamState, paired_frames
from harvestcli.core.io.recording.topics import TopicPlan, choose_topics, is_depth, strip_slash
from harvestcli.core.io.source_api import RecordingInfo, RgbdPairing, Source, SourceOptions, TopicRow, selected_count
from harvestcli.core.progress import ProgressFn
from harvestcli.core.records import CameraIntrinsics, Frame

__all__ = ["RecordingSource", "TopicEntry", "TopicPlan", "open_recording"]


def open_recording(path: str | os.PathLike[str], options: SourceOptions | None = None, *, kind: str) -> RecordingSource:
    """Open a ROS1 bag ('ros1'), a ROS2 bag dir/.db3/.mcap ('ros2') or a plain MCAP log ('mcap')."""
    if kind not in ("ros1", "ros2", "mcap"):
        raise ValueError(f"unknown recording kind {kind!r}")
    p = Path(path)
    if kind == "ros2" and p.is_dir() and not (p / "metadata.yaml").is_file() and not any(p.glob("*.db3")):
        logs = sorted(p.glob("*.mcap"))
        if len(logs) == 1:  # a folder holding one MCAP file: read it as a log, whatever its profile
            p, kind = logs[0], "mcap"
    if not p.is_dir():
        _check_container(p)
    return RecordingSource(p, options or SourceOptions(), kind=kind)


# what a recording file's first bytes say it is, and the suffix it reads under
_MAGICS = ((b"SQLite format 3\0", "a ROS2 SQLite bag file", ".db3"), (b"\x89MCAP", "an MCAP file", ".mcap"),
           (b"#ROSBAG V2.0", "a ROS1 bag", ".bag"))
_SUFFIX_MEANS = {".bag": "a ROS1 bag", ".db3": "a ROS2 SQLite bag file", ".mcap": "an MCAP file"}


def _check_container(path: Path) -> None:
    """Refuse a file whose first bytes say it is another kind of recording than its suffix (a .db3 or an MCAP file
    named .bag, a ROS1 bag named .mcap), saying how to read it; and a FIFO or device, without opening it."""
    if (problem := regular_file_problem(path)) is not None:
        raise InputError(path, problem)
    expected = _SUFFIX_MEANS.get(path.suffix.lower())
    try:
        with open(path, "rb") as fh:
            head = fh.read(16)
    except OSError:
        return  # the reader reports it
    for magic, what, suffix in _MAGICS:
        if head.startswith(magic) and expected is not None and what != expected:
            how = f"rename it to {suffix}" + (" (or pass the bag folder that holds it)" if suffix == ".db3" else "")
            raise InputError(path, f"this is {what}, not {expected}: {how}")


class RecordingSource(Source):
    """Frames of a recording. Construction opens it once to list topics and peek at the first messages."""

    def __init__(self, path: Path, options: SourceOptions, *, kind: str) -> None:
        self.path = path
        self.options = options
        self.kind = kind
        self.unpaired = 0  # colour frames of the last frames() pass that found no depth within max_dt
        self.notes: list[str] = []  # for the user (the command prints them): e.g. a depth topic read as colour
        from harvestcli.core.io.recording.image_msgs import IMAGE_TYPES

        self._open_reader: Any = None
        reader = self._open().__enter__()
        try:
            self.storage = reader.storage
            self.compression = reader.compression
            self.start_ns, self.end_ns, self.message_count = reader.start_ns, reader.end_ns, reader.message_count
            self.topics = reader.topics()
            self._types = {t.name: t.msgtype for t in self.topics}
            # topic -> why its messages cannot be decoded (e.g. a service event whose definition does not parse):
            # listed by info(), never chosen or peeked at
            self.undecodable: dict[str, str] = dict(getattr(reader, "undecodable", {}))
            self._first_view: dict[str, Any] = {}  # topic -> ImageView of its first message (peeked lazily)
            self._first_info: dict[str, CameraIntrinsics | None] = {}
            if not (options.color_topic and options.depth_topic):  # choosing topics needs their encodings
                self._peek(reader, [t.name for t in self.topics if t.msgtype in IMAGE_TYPES and t.count > 0
                                    and t.name not in self.undecodable])
            else:  # the colour topic's encoding: is it depth?
                self._peek(reader, [t.name for t in self.topics if t.msgtype in IMAGE_TYPES and t.count > 0
                                    and t.name not in self.undecodable
                                    and strip_slash(t.name) == strip_slash(options.color_topic)][:1])
        except BaseException:
            reader.__exit__(None, None, None)
            raise
        self._open_reader = reader  # the first frames() pass reuses it: opening a bag twice costs
        try:
            self._plan: TopicPlan | None = self._resolve()
            self._plan_error: InputError | None = None
        except InputError as err:
            self._plan, self._plan_error = None, err
            self.close()

    # -- reader -------------------------------------------------------------------------------------------

    def _open(self) -> RecordingReader:
        if self.kind == "mcap":
            from harvestcli.core.io.recording.mcap import McapLogReader

            return McapLogReader(self.path)
        from harvestcli.core.io.recording.rosbag import RosbagReader

        return RosbagReader(self.path, kind=self.kind)

    def _peek(self, reader: Any, topics: list[str]) -> None:
        """Remember the first message of each topic (image fields or intrinsics); costs a read per topic."""
        from harvestcli.core.io.recording.image_msgs import IMAGE_TYPES, image_view, intrinsics_from_info

        for name in topics:
            if name in self._first_view or name in self._first_info:
                continue
            first = self._first_message(reader, name)
            if self._types[name] in IMAGE_TYPES:
                self._first_view[name] = None if first is None else image_view(first, msgtype=self._types[name])
            else:
                self._first_info[name] = None if first is None else intrinsics_from_info(first)

    def _peek_separately(self, topics: list[str]) -> None:
        """Peek with a reader of its own (safe while a frames() pass streams from another)."""
        todo = [t for t in topics if t not in self._first_view and t not in self._first_info]
        if todo:
            with self._open() as reader:
                self._peek(reader, todo)

    def _first_intrinsics(self, topic: str) -> CameraIntrinsics | None:
        if topic not in self._first_info:
            self._peek_separately([topic])
        return self._first_info.get(topic)

    @staticmethod
    def _first_message(reader: Any, topic: str) -> Any:
        stream = reader.messages([topic])
        try:
            for name, _, payload in stream:
                return reader.decoder(name)(payload)
        finally:
            stream.close()
        return None

    # -- topic choice (topics.py) -------------------------------------------------------------------------

    def _is_depth(self, topic: str) -> bool:
        return is_depth(topic, self._first_view.get(topic))

    def _resolve(self) -> TopicPlan:
        return choose_topics(self.path, self.topics, self.options, first_view=self._first_view,
                             undecodable=self.undecodable, notes=self.notes)

    def plan(self) -> TopicPlan:
        """The topics frames come from; InputError when they cannot be chosen (no or ambiguous image topics)."""
        if self._plan is None:
            assert self._plan_error is not None
            raise self._plan_error
        return self._plan

    # -- depth from another camera ------------------------------------------------------------------------

    def _registration(self, plan: TopicPlan) -> tuple[CameraIntrinsics, Any] | None:
        """(depth intrinsics, Extrinsics or None when none are known) when depth comes from a camera other than
        the colour one (its own CameraInfo differs in size or intrinsics); None when depth is used as it is."""
        cached = self.__dict__.get("_registration_cache", False)
        if cached is not False:
            return cached
        from harvestcli.core.geometry.registration import same_camera

        result = None
        color_info = plan.info or plan.color_info
        if plan.depth and plan.depth_info and color_info and color_info != plan.depth_info:
            color_intr, depth_intr = self._first_intrinsics(color_info), self._first_intrinsics(plan.depth_info)
            if color_intr is not None and depth_intr is not None and not same_camera(color_intr, depth_intr):
                result = (depth_intr, self._find_extrinsics(plan, color_info))
        self.__dict__["_registration_cache"] = result
        return result

    def _find_extrinsics(self, plan: TopicPlan, color_info: str) -> Any:
        from harvestcli.core.io.extrinsics import find_extrinsics, frame_id_of, load_extrinsics

        if self.options.extrinsics_path is not None:
            return load_extrinsics(self.options.extrinsics_path)
        reader = self._open_reader  # still unused by frames(): peek with it rather than opening the file again
        own = reader is None
        if own:
            reader = self._open().__enter__()
        try:
            def frames() -> tuple[str, str]:  # the CameraInfo frame_ids, else the images'
                ids = []
                for info, image in ((color_info, plan.color), (plan.depth_info, plan.depth)):
                    view = self._first_view.get(image)
                    ids.append(frame_id_of(self._first_message(reader, info)) or (view.frame_id if view else ""))
                return ids[0], ids[1]

            return find_extrinsics(reader, self._types, color=plan.color, depth=plan.depth, frames=frames)
        finally:
            if own:
                reader.__exit__(None, None, None)

    def _register(self, plan: TopicPlan, item: Pending, depth: Any, info_order: list[str], *,
                  size_wh: tuple[int, int]) -> Any:
        """Depth from the depth camera → depth in the colour camera's pixels."""
        from harvestcli.core.errors import GeometryError
        from harvestcli.core.geometry.registration import register_depth

        depth_intr, extrinsics = self._registration(plan)
        h, w = depth.shape
        if (depth_intr.width, depth_intr.height) != (w, h):
            if depth_intr.width * h != depth_intr.height * w:
                raise InputError(self.path, f"CameraInfo on {plan.depth_info} is for {depth_intr.width}x"
                                            f"{depth_intr.height} but depth on {plan.depth} is {w}x{h}")
            depth_intr = depth_intr.scaled(width=w, height=h)
        color_intr = self._intrinsics(plan, item, info_order, size_wh=size_wh)
        if color_intr is None:
            raise InputError(self.path, f"no colour CameraInfo for {plan.color}@{item.stamp_ns} to register depth into")
        try:
            return register_depth(depth, depth_intr, color_intr, extrinsics.T_color_depth)
        except GeometryError as err:
            raise InputError(self.path, f"registering depth ({plan.depth}) into colour ({plan.color}): {err}") from None

    # -- Source -------------------------------------------------------------------------------------------

    def count_hint(self) -> int | None:
        if self._plan is None or self.options.start_s is not None or self.options.end_s is not None:
            return None
        total = next(t.count for t in self.topics if t.name == self._plan.color)
        return selected_count(total, self.options)

    def _window(self) -> tuple[int | None, int | None]:
        o = self.options
        start = self.start_ns + int(round(o.start_s * 1e9)) if o.start_s is not None else None
        stop = self.start_ns + int(round(o.end_s * 1e9)) if o.end_s is not None else None
        return start, stop

    def _info_order(self, plan: TopicPlan) -> list[str]:
        """CameraInfo topics to take intrinsics from, best first: one rule per source, so all its frames agree."""
        if self._registration(plan) is not None:  # depth is moved into the colour camera's pixels
            order = [plan.info or plan.color_info]
        elif plan.info:
            order = [plan.info]
        elif plan.depth:
            order = [plan.depth_info, plan.color_info]
        else:
            order = [plan.color_info]
        return [t for i, t in enumerate(order) if t and t not in order[:i]]

    def frames(self) -> Iterator[Frame]:
        plan = self.plan()
        opts = self.options
        registration = self._registration(plan)
        if registration is not None and registration[1] is None:
            raise InputError(self.path, f"depth ({plan.depth}) and colour ({plan.color}) are different cameras and "
                                        "the recording holds no extrinsics between them; pass --extrinsics FILE")
        max_dt_ns = int(round(opts.max_dt_s * 1e9))
        info_order = self._info_order(plan)
        # only the preferred CameraInfo is streamed; a fallback topic serves with its first message
        info_topic = info_order[0] if info_order else None
        topics = [plan.color] + ([plan.depth] if plan.depth else []) + ([info_topic] if info_topic else [])
        start_ns, stop_ns = self._window()
        self.unpaired = 0
        self._parsed_info = (None, None)
        self._intrinsics_cache: dict[Any, CameraIntrinsics | None] = {}
        if opts.limit == 0:
            return
        reader, self._open_reader = self._open_reader, None
        if reader is None:
            reader = self._open().__enter__()
        try:
            decode = {t: reader.decoder(t) for t in topics}
            content_key = getattr(reader, "content_key", None)
            self._stream = StreamState()
            # a margin around a range: the depth (and CameraInfo) its edge frames pair with may lie outside it
            margin = max(LOOKAHEAD_NS, 4 * max_dt_ns)
            read_start = None if start_ns is None else start_ns - margin
            read_stop = None if stop_ns is None else stop_ns + margin
            yield from paired_frames(
                reader.messages(topics, start_ns=read_start, stop_ns=read_stop), color=plan.color,
                color_range=(start_ns, stop_ns),
                color_type=plan.color_type, depth=plan.depth, depth_type=plan.depth_type, info_topic=info_topic,
                decode=decode, content_key=content_key, every=opts.every, limit=opts.limit, max_dt_ns=max_dt_ns,
                state=self._stream, make_frame=lambda item, match: self._frame(plan, item, match, info_order))
        finally:
            reader.__exit__(None, None, None)

    def close(self) -> None:
        """Release the reader kept open since construction (frames() reuses it once, then opens its own)."""
        reader, self._open_reader = self._open_reader, None
        if reader is not None:
            reader.__exit__(None, None, None)

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass

    def _frame(self, plan: TopicPlan, item: Pending, match: tuple[Any, int | None] | None,
               info_order: list[str]) -> Frame:
        from harvestcli.core.io.recording.image_msgs import decode_color, decode_depth

        color = decode_color(item.view, source=self.path, topic=plan.color)
        depth = None
        if match is not None:
            dview, nearest = match
            if dview is None:
                self.unpaired += 1
                if self.options.require_depth:
                    near = f"the nearest is {nearest / 1e6:.1f} ms away" if nearest is not None else \
                        f"{plan.depth} has no messages near it"
                    raise InputError(
                        self.path,
                        f"colour frame {plan.color}@{item.stamp_ns} has no depth on {plan.depth} within "
                        f"{self.options.max_dt_s * 1000:g} ms ({near}); raise --max-dt",
                    )
            else:
                depth = decode_depth(dview, source=self.path, topic=plan.depth)
                if self._registration(plan) is not None:
                    depth = self._register(plan, item, depth, info_order, size_wh=(color.shape[1], color.shape[0]))
                if depth.shape != color.shape[:2]:
                    raise InputError(
                        self.path,
                        f"depth on {plan.depth} is {depth.shape[1]}x{depth.shape[0]} but colour on {plan.color} "
                        f"is {color.shape[1]}x{color.shape[0]} at stamp {item.stamp_ns}: depth must be "
                        "registered to colour",
                    )
        intrinsics = self._intrinsics(plan, item, info_order, size_wh=(color.shape[1], color.shape[0]))
        try:
            return Frame(
                key=f"{plan.color}@{item.stamp_ns}", stamp_ns=item.stamp_ns, color=color, depth=depth,
                intrinsics=intrinsics, frame_id=item.view.frame_id, source=str(self.path), topic=plan.color,
            )
        except ValueError as err:  # pragma: no cover - decoders return valid arrays
            raise InputError(self.path, f"{plan.color}@{item.stamp_ns}: {err}") from None

    def _latest_intrinsics(self, latest: tuple[Any, Any] | None) -> CameraIntrinsics | None:
        from harvestcli.core.io.recording.image_msgs import intrinsics_from_info

        if latest is None:
            return None
        key, parsed = self._parsed_info
        if key is not latest[1]:
            parsed = intrinsics_from_info(latest[0](latest[1]), cache=self._intrinsics_cache)
            self._parsed_info = (latest[1], parsed)
        return parsed

    def _intrinsics(self, plan: TopicPlan, item: Pending, info_order: list[str], *,
                    size_wh: tuple[int, int]) -> CameraIntrinsics | None:
        for i, topic in enumerate(info_order):
            intr = None
            if i == 0:
                intr = self._latest_intrinsics(item.info or self._stream.first_info)
            intr = intr or self._first_intrinsics(topic)
            if intr is None:
                continue
            if (intr.width, intr.height) == size_wh:
                return intr
            if intr.width * size_wh[1] == intr.height * size_wh[0]:
                return intr.scaled(width=size_wh[0], height=size_wh[1])
            if plan.info:
                raise InputError(self.path, f"CameraInfo on {topic} is for {intr.width}x{intr.height} but images "
                                            f"on {plan.color} are {size_wh[0]}x{size_wh[1]}")
        return None

    # -- info ---------------------------------------------------------------------------------------------

    def info(self, *, progress: ProgressFn | None = None) -> RecordingInfo:
        """Topics, counts and the first message of each image/CameraInfo topic: read from the index and one
        message per topic, no per-frame loop, so `progress` is accepted and not called."""
        from harvestcli.core.io.recording.image_msgs import IMAGE_TYPES, INFO_TYPES, image_size

        plan = self._plan
        self._peek_separately([t.name for t in self.topics if t.count > 0 and t.msgtype in IMAGE_TYPES | INFO_TYPES
                               and t.name not in self.undecodable])
        rows = []
        for t in self.topics:
            row: TopicRow = {"topic": t.name, "type": t.msgtype, "count": t.count}
            if t.name in self.undecodable:
                row["role"], row["problem"] = "undecodable", self.undecodable[t.name]
            elif t.msgtype in IMAGE_TYPES:
                view = self._first_view.get(t.name)
                row["role"] = "depth" if self._is_depth(t.name) else "color"
                if view is not None:
                    row["encoding"] = view.encoding
                    try:
                        w, h = image_size(view, source=self.path, topic=t.name)
                        row["width"], row["height"] = w, h
                    except InputError as err:
                        row["problem"] = err.problem
            elif t.msgtype in INFO_TYPES:
                row["role"] = "camera_info"
                intr = self._first_info.get(t.name)
                if intr is not None:
                    row["width"], row["height"] = intr.width, intr.height
                    row["fx"], row["fy"], row["cx"], row["cy"] = intr.fx, intr.fy, intr.cx, intr.cy
            else:
                row["role"] = "other"
            rows.append(row)
        duration_ns = max(self.end_ns - self.start_ns, 0)
        out: RecordingInfo = {
            "format": self.kind,
            "path": str(self.path),
            "storage": self.storage,
            "compression": self.compression,
            "message_count": self.message_count,
            "start_ns": self.start_ns,
            "end_ns": self.end_ns,
            "duration_s": round(duration_ns / 1e9, 6),
            "topics": rows,
            "undecodable": dict(self.undecodable),
            "rgbd": None,
            "frames": None,
            "problem": self._plan_error.problem if self._plan_error else None,
        }
        if plan is not None:
            out["frames"] = next(t.count for t in self.topics if t.name == plan.color)
            out["color_topic"] = plan.color
            if plan.depth:
                first_c, first_d = self._first_view.get(plan.color), self._first_view.get(plan.depth)
                gap = abs(first_c.stamp_ns - first_d.stamp_ns) / 1e9 if first_c and first_d and \
                    first_c.stamp_ns and first_d.stamp_ns else None
                rgbd: RgbdPairing = {
                    "color_topic": plan.color,
                    "depth_topic": plan.depth,
                    "info_topic": plan.info or plan.depth_info or plan.color_info,
                    "max_dt_s": self.options.max_dt_s,
                    # how far apart the first colour and depth stamps are: a hint for --max-dt
                    "first_stamp_dt_s": None if gap is None else round(gap, 6),
                }
                out["rgbd"] = rgbd
                out["info_topic"] = plan.info or plan.depth_info or plan.color_info
                registration = self._registration(plan)
                if registration is not None:  # colour intrinsics; depth moved into the colour camera
                    out["info_topic"] = rgbd["info_topic"] = plan.info or plan.color_info
                    rgbd["registration"] = {"depth_info_topic": plan.depth_info, "extrinsics": (
                        None if registration[1] is None else registration[1].origin)}
            else:
                out["info_topic"] = plan.info or plan.color_info
        return out
