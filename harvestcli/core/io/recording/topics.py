"""Which topics of a recording make the frames: colour, depth and the CameraInfo beside each.

Chosen from the topic list and the first message of each image topic (its encoding says depth or colour), or
from --color-topic / --depth-topic / --info-topic. Every refusal names the topics that were there, so the user
can pick one. Pure functions of what `RecordingSource` peeked: no reader is opened here.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from harvestcli.core.errors import InputError
from harvestcli.core.io.recording._types import TopicEntry
from harvestcli.core.io.source_api import SourceOptions

MAX_LISTED = 20  # topics named in one message; the rest are counted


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


def strip_slash(topic: str) -> str:
    return topic.lstrip("/")


def names(items: list[str]) -> str:
    """`items` joined for a message: the first MAX_LISTED, then how many more."""
    more = len(items) - MAX_LISTED
    return ", ".join(items[:MAX_LISTED]) + (f", and {more} more" if more > 0 else "")


def listing(topics: list[TopicEntry]) -> str:
    return names([f"{t.name} ({t.msgtype or 'no schema'}, {t.count})" for t in topics]) or "(none)"


def find_topic(path: Path, topics: list[TopicEntry], name: str, *, what: str, types: frozenset[str]) -> str:
    """The recording's topic `name` (leading slash optional); InputError when missing or of another type."""
    hits = [t.name for t in topics if t.name == name] or \
        [t.name for t in topics if strip_slash(t.name) == strip_slash(name)]
    if not hits:
        raise InputError(path, f"no topic {name!r} in this recording (wanted {what} topic); "
                               f"topics: {listing(topics)}")
    found = hits[0]
    msgtype = {t.name: t.msgtype for t in topics}[found]
    if msgtype not in types:
        raise InputError(path, f"topic {found} is {msgtype or 'schema-less'}, not {what} "
                               f"({', '.join(sorted(types))})")
    return found


def is_depth(topic: str, first_view: Any) -> bool:
    """Whether an image topic holds depth: by its first message's encoding, else (none peeked) by its name."""
    from harvestcli.core.io.recording.image_msgs import is_depth_encoding

    if first_view is None:
        return "depth" in topic.lower()
    return is_depth_encoding(first_view, topic)


def info_next_to(topics: list[TopicEntry], image_topic: str | None) -> str | None:
    """The CameraInfo topic beside `image_topic` (image_transport naming, nearest folder first); the only
    CameraInfo topic when there is just one; else None."""
    from harvestcli.core.io.recording.image_msgs import INFO_TYPES

    if image_topic is None:
        return None
    infos = {strip_slash(t.name): t.name for t in topics if t.msgtype in INFO_TYPES and t.count > 0}
    if not infos:
        return None
    parts = strip_slash(image_topic).split("/")
    for k in range(len(parts) - 1, -1, -1):
        prefix = "/".join(parts[:k])
        for leaf in ("camera_info", "info/camera_info", "calibration", "camera_calibration"):
            hit = infos.get(f"{prefix}/{leaf}" if prefix else leaf)
            if hit is not None:
                return hit
    return next(iter(infos.values())) if len(infos) == 1 else None


def choose_topics(path: Path, topics: list[TopicEntry], opts: SourceOptions, *, first_view: dict[str, Any],
                  undecodable: dict[str, str], notes: list[str]) -> TopicPlan:
    """The plan for `opts`; InputError when no image topic fits or several do. Appends to `notes` what the
    user should hear (a depth topic chosen as colour)."""
    from harvestcli.core.io.recording.image_msgs import IMAGE_TYPES, INFO_TYPES

    types = {t.name: t.msgtype for t in topics}
    images = [t.name for t in topics if t.msgtype in IMAGE_TYPES]
    if not images:
        raise InputError(path, f"no image topic (sensor_msgs/Image, sensor_msgs/CompressedImage, "
                               f"foxglove.RawImage, foxglove.CompressedImage); topics: {listing(topics)}")
    live = [t for t in images if types[t] and t not in undecodable
            and any(e.name == t and e.count > 0 for e in topics)]
    depth_topics = [t for t in live if is_depth(t, first_view.get(t))]
    color_topics = [t for t in live if t not in depth_topics]
    if opts.color_topic:
        color = find_topic(path, topics, opts.color_topic, what="an image", types=IMAGE_TYPES)
        if color in depth_topics:
            view = first_view.get(color)
            what = f"depth ({view.encoding})" if view is not None else "depth (by its name)"
            notes.append(f"{color} holds {what}, not colour; detections on it are unlikely to mean anything")
    elif len(color_topics) == 1:
        color = color_topics[0]
    elif not color_topics:
        if not live:
            raise InputError(path, f"image topics hold no messages: {names(images)}")
        raise InputError(path, f"no colour image topic, only depth: {names(depth_topics)}; "
                               "give --color-topic to read one as an image")
    else:
        raise InputError(path, f"several colour image topics: {names(color_topics)}; "
                               "choose one with --color-topic")
    depth: str | None
    if opts.depth_topic is not None and opts.depth_topic.strip().lower() in ("", "none"):
        depth = None
    elif opts.depth_topic:
        depth = find_topic(path, topics, opts.depth_topic, what="an image", types=IMAGE_TYPES)
        if depth == color:
            raise InputError(path, f"--depth-topic and the colour topic are both {color}")
    else:
        candidates = [t for t in depth_topics if t != color]
        if len(candidates) > 1:
            raise InputError(path, f"several depth image topics: {names(candidates)}; choose one "
                                   "with --depth-topic (or --depth-topic none)")
        depth = candidates[0] if candidates else None
    if depth is None and opts.require_depth:
        raise InputError(path, f"depth was asked for but the recording has no depth image topic; "
                               f"image topics: {names(images)}")
    info = find_topic(path, topics, opts.info_topic, what="a camera info", types=INFO_TYPES) \
        if opts.info_topic else None
    return TopicPlan(
        color=color, color_type=types[color], depth=depth,
        depth_type=types[depth] if depth else None, info=info,
        color_info=info_next_to(topics, color), depth_info=info_next_to(topics, depth),
    )
