"""Recordings as frame sources: ROS1 bags, ROS2 bags (sqlite3/mcap) and plain MCAP logs.

`open_recording` picks the reader (`rosbag.RosbagReader` or `mcap_log.McapLogReader`), chooses the colour,
depth and CameraInfo topics, and streams `Frame`s: depth pairs with colour by the nearest header stamp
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
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, NamedTuple

from harvestcli.core.errors import InputError
from harvestcli.core.progress import ProgressFn
from harvestcli.core.records import CameraIntrinsics, Frame

from harvestcli.core.io.sources import Source, SourceOptions, selected_count

MAX_PENDING = 16  # colour frames waiting for a later depth message
MAX_DEPTHS = 32  # depth messages kept for pairing
LOOKAHEAD_NS = 1_000_000_000  # wait at most this much log time for depth after a colour frame


class TopicEntry(NamedTuple):
    """One topic of a recording; `msgtype` is normalised (`sensor_msgs/Image`, `foxglove.RawImage`, ...)."""

    name: str
    msgtype: str
    count: int


@dataclass(frozen=True)
class TopicPlan:
    """Which topics make the frames."""

    color: str
    color_type: str
    depth: str | None = None
    depth_type: str | None = None
    info: str | None = None  # given with --info-topic: used for every frame
    color_info: str | None = None
    depth_info: str | None = None


def open_recording(path: str | os.PathLike[str], options: SourceOptions | None = None, *, kind: str) -> "RecordingSource":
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
    from harvestcli.core.io.sources import regular_file_problem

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


def _strip(topic: str) -> str:
    return topic.lstrip("/")


MAX_LISTED = 20  # topics named in one message; the rest are counted


def _names(items: list[str]) -> str:
    """`items` joined for a message: the first MAX_LISTED, then how many more."""
    more = len(items) - MAX_LISTED
    return ", ".join(items[:MAX_LISTED]) + (f", and {more} more" if more > 0 else "")


class _Pending(NamedTuple):
    view: Any
    stamp_ns: int
    log_ns: int
    info: tuple[Any, Any] | None  # (decoder, payload) of the newest CameraInfo when the frame arrived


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
                                    and _strip(t.name) == _strip(options.color_topic)][:1])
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

    def _open(self) -> Any:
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

    # -- topic choice -------------------------------------------------------------------------------------

    def _listing(self) -> str:
        return _names([f"{t.name} ({t.msgtype or 'no schema'}, {t.count})" for t in self.topics]) or "(none)"

    def _find(self, name: str, *, what: str, types: frozenset[str]) -> str:
        hits = [t.name for t in self.topics if t.name == name] or \
            [t.name for t in self.topics if _strip(t.name) == _strip(name)]
        if not hits:
            raise InputError(self.path, f"no topic {name!r} in this recording (wanted {what} topic); "
                                        f"topics: {self._listing()}")
        found = hits[0]
        if self._types[found] not in types:
            raise InputError(self.path, f"topic {found} is {self._types[found] or 'schema-less'}, not {what} "
                                        f"({', '.join(sorted(types))})")
        return found

    def _is_depth(self, topic: str) -> bool:
        from harvestcli.core.io.recording.image_msgs import is_depth_encoding

        view = self._first_view.get(topic)
        if view is None:
            return "depth" in topic.lower()
        return is_depth_encoding(view, topic)

    def _info_next_to(self, image_topic: str | None) -> str | None:
        from harvestcli.core.io.recording.image_msgs import INFO_TYPES

        if image_topic is None:
            return None
        infos = {_strip(t.name): t.name for t in self.topics if t.msgtype in INFO_TYPES and t.count > 0}
        if not infos:
            return None
        parts = _strip(image_topic).split("/")
        for k in range(len(parts) - 1, -1, -1):
            prefix = "/".join(parts[:k])
            for leaf in ("camera_info", "info/camera_info", "calibration", "camera_calibration"):
                hit = infos.get(f"{prefix}/{leaf}" if prefix else leaf)
                if hit is not None:
                    return hit
        return next(iter(infos.values())) if len(infos) == 1 else None

    def _resolve(self) -> TopicPlan:
        from harvestcli.core.io.recording.image_msgs import IMAGE_TYPES, INFO_TYPES

        opts = self.options
        images = [t.name for t in self.topics if t.msgtype in IMAGE_TYPES]
        if not images:
            raise InputError(self.path, f"no image topic (sensor_msgs/Image, sensor_msgs/CompressedImage, "
                                        f"foxglove.RawImage, foxglove.CompressedImage); topics: {self._listing()}")
        live = [t for t in images if self._types[t] and t not in self.undecodable
                and any(e.name == t and e.count > 0 for e in self.topics)]
        depth_topics = [t for t in live if self._is_depth(t)]
        color_topics = [t for t in live if t not in depth_topics]
        if opts.color_topic:
            color = self._find(opts.color_topic, what="an image", types=IMAGE_TYPES)
            if color in depth_topics:
                view = self._first_view.get(color)
                what = f"depth ({view.encoding})" if view is not None else "depth (by its name)"
                self.notes.append(f"{color} holds {what}, not colour; detections on it are unlikely to mean "
                                  "anything")
        elif len(color_topics) == 1:
            color = color_topics[0]
        elif not color_topics:
            if not live:
                raise InputError(self.path, f"image topics hold no messages: {_names(images)}")
            raise InputError(self.path, f"no colour image topic, only depth: {_names(depth_topics)}; "
                                        "give --color-topic to read one as an image")
        else:
            raise InputError(self.path, f"several colour image topics: {_names(color_topics)}; "
                                        "choose one with --color-topic")
        depth: str | None
        if opts.depth_topic is not None and opts.depth_topic.strip().lower() in ("", "none"):
            depth = None
        elif opts.depth_topic:
            depth = self._find(opts.depth_topic, what="an image", types=IMAGE_TYPES)
            if depth == color:
                raise InputError(self.path, f"--depth-topic and the colour topic are both {color}")
        else:
            candidates = [t for t in depth_topics if t != color]
            if len(candidates) > 1:
                raise InputError(self.path, f"several depth image topics: {_names(candidates)}; choose one "
                                            "with --depth-topic (or --depth-topic none)")
            depth = candidates[0] if candidates else None
        if depth is None and opts.require_depth:
            raise InputError(self.path, f"depth was asked for but the recording has no depth image topic; "
                                        f"image topics: {_names(images)}")
        info = self._find(opts.info_topic, what="a camera info", types=INFO_TYPES) if opts.info_topic else None
        return TopicPlan(
            color=color, color_type=self._types[color], depth=depth,
            depth_type=self._types[depth] if depth else None, info=info,
            color_info=self._info_next_to(color), depth_info=self._info_next_to(depth),
        )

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

    def _register(self, plan: TopicPlan, item: _Pending, depth: Any, info_order: list[str], *,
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
        from harvestcli.core.io.recording.image_msgs import image_view

        plan = self.plan()
        opts = self.options
        registration = self._registration(plan)
        if registration is not None and registration[1] is None:
            raise InputError(self.path, f"depth ({plan.depth}) and colour ({plan.color}) are different cameras and "
                                        "the recording holds no extrinsics between them; pass --extrinsics FILE")
        every, limit = opts.every, opts.limit
        max_dt_ns = int(round(opts.max_dt_s * 1e9))
        info_order = self._info_order(plan)
        # only the preferred CameraInfo is streamed; a fallback topic serves with its first message
        info_topic = info_order[0] if info_order else None
        topics = [plan.color] + ([plan.depth] if plan.depth else []) + ([info_topic] if info_topic else [])
        start_ns, stop_ns = self._window()
        self.unpaired = 0
        self._parsed_info = (None, None)
        self._intrinsics_cache: dict[Any, CameraIntrinsics | None] = {}
        if limit == 0:
            return
        reader, self._open_reader = self._open_reader, None
        if reader is None:
            reader = self._open().__enter__()
        try:
            decode = {t: reader.decoder(t) for t in topics}
            color_decode, color_type = decode[plan.color], plan.color_type
            depth_decode = decode.get(plan.depth)
            info_decode = decode.get(info_topic)
            content_key = getattr(reader, "content_key", None)
            latest_info = None  # (decode, payload) of the newest CameraInfo, parsed only when a frame uses it
            latest_key = None  # its bytes less the stamp: a repeat of an unchanged CameraInfo is not parsed again
            self._stream_first_info = None  # the first CameraInfo of this pass: for frames that came before it
            pending: deque[_Pending] = deque()
            depths: deque[tuple[int, Any]] = deque()
            newest_depth = newest_color = None
            index = -1
            emitted = 0
            lookahead_ns = max(LOOKAHEAD_NS, 4 * max_dt_ns)
            for topic, log_ns, payload in reader.messages(topics, start_ns=start_ns, stop_ns=stop_ns):
                if topic == plan.color:
                    index += 1
                    if index % every or (limit is not None and emitted + len(pending) >= limit):
                        if not pending and limit is not None and emitted >= limit:
                            return
                        continue
                    view = image_view(color_decode(payload), msgtype=color_type)
                    stamp = view.stamp_ns or log_ns
                    item = _Pending(view, stamp, log_ns, latest_info)
                    newest_color = stamp
                    if depth_decode is None:
                        yield self._frame(plan, item, None, info_order)
                        emitted += 1
                        if limit is not None and emitted >= limit:
                            return
                        continue
                    pending.append(item)
                elif topic == info_topic:
                    key = content_key(payload) if content_key is not None else None
                    if key is None or key != latest_key:
                        latest_info, latest_key = (info_decode, payload), key
                    if self._stream_first_info is None:
                        self._stream_first_info = latest_info
                    continue
                else:
                    view = image_view(depth_decode(payload), msgtype=plan.depth_type)
                    dstamp = view.stamp_ns or log_ns
                    depths.append((dstamp, view))
                    if newest_depth is None or dstamp > newest_depth:
                        newest_depth = dstamp
                    if len(depths) > MAX_DEPTHS:
                        depths.popleft()
                # finalise colour frames that no later depth can pair better: depth stamps grow, so once one
                # at or after the colour stamp has come, every later one is farther away
                while pending and (
                    len(pending) > MAX_PENDING
                    or (newest_depth is not None and newest_depth >= pending[0].stamp_ns)
                    or log_ns - pending[0].log_ns > lookahead_ns
                ):
                    item = pending.popleft()
                    frame = self._frame(plan, item, self._nearest(depths, item.stamp_ns, max_dt_ns), info_order)
                    item = view = payload = None  # let the message bytes go before the next ones are read
                    yield frame
                    frame = None
                    emitted += 1
                    if limit is not None and emitted >= limit:
                        return
                # forget depth too old for any waiting or future colour frame
                floor = pending[0].stamp_ns if pending else newest_color
                if floor is not None:
                    while depths and depths[0][0] < floor - max_dt_ns:
                        depths.popleft()
            while pending:
                item = pending.popleft()
                yield self._frame(plan, item, self._nearest(depths, item.stamp_ns, max_dt_ns), info_order)
                emitted += 1
                if limit is not None and emitted >= limit:
                    return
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

    @staticmethod
    def _nearest(depths: deque[tuple[int, Any]], stamp_ns: int, max_dt_ns: int) -> tuple[Any, int | None]:
        """(view, |dt|) of the depth message nearest `stamp_ns`; view None when beyond max_dt or none at all."""
        best_dt, best = None, None
        for dstamp, view in depths:
            dt = abs(dstamp - stamp_ns)
            if best_dt is None or dt < best_dt:
                best_dt, best = dt, view
        if best_dt is None or best_dt > max_dt_ns:
            return None, best_dt
        return best, best_dt

    def _frame(self, plan: TopicPlan, item: _Pending, match: tuple[Any, int | None] | None,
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

    def _intrinsics(self, plan: TopicPlan, item: _Pending, info_order: list[str], *,
                    size_wh: tuple[int, int]) -> CameraIntrinsics | None:
        for i, topic in enumerate(info_order):
            intr = None
            if i == 0:
                intr = self._latest_intrinsics(item.info or self._stream_first_info)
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

    def info(self, *, progress: ProgressFn | None = None) -> dict[str, Any]:
        """Topics, counts and the first message of each image/CameraInfo topic: read from the index and one
        message per topic, no per-frame loop, so `progress` is accepted and not called."""
        from harvestcli.core.io.recording.image_msgs import IMAGE_TYPES, INFO_TYPES, image_size

        plan = self._plan
        self._peek_separately([t.name for t in self.topics if t.count > 0 and t.msgtype in IMAGE_TYPES | INFO_TYPES
                               and t.name not in self.undecodable])
        rows = []
        for t in self.topics:
            row: dict[str, Any] = {"topic": t.name, "type": t.msgtype, "count": t.count}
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
        out: dict[str, Any] = {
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
                out["rgbd"] = {
                    "color_topic": plan.color,
                    "depth_topic": plan.depth,
                    "info_topic": plan.info or plan.depth_info or plan.color_info,
                    "max_dt_s": self.options.max_dt_s,
                    # how far apart the first colour and depth stamps are: a hint for --max-dt
                    "first_stamp_dt_s": None if gap is None else round(gap, 6),
                }
                out["info_topic"] = plan.info or plan.depth_info or plan.color_info
                registration = self._registration(plan)
                if registration is not None:  # colour intrinsics; depth moved into the colour camera
                    out["info_topic"] = out["rgbd"]["info_topic"] = plan.info or plan.color_info
                    out["rgbd"]["registration"] = {"depth_info_topic": plan.depth_info, "extrinsics": (
                        None if registration[1] is None else registration[1].origin)}
            else:
                out["info_topic"] = plan.info or plan.color_info
        return out
