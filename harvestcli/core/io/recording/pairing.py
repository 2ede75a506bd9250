"""The frame stream of a recording: colour messages paired with the depth message nearest in header stamp.

Depth pairs with colour by the nearest stamp within `max_dt_ns`, looking ahead only a few messages (at most
MAX_PENDING colour frames wait, MAX_DEPTHS depth messages are kept, LOOKAHEAD_NS of log time), so memory stays
flat however long the recording is. Messages are decoded into image views here; pixels are decoded by the
caller's `make_frame`, once per yielded frame.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any, NamedTuple

from harvestcli.core.records import Frame

MAX_PENDING = 16  # colour frames waiting for a later depth message
MAX_DEPTHS = 32  # depth messages kept for pairing
LOOKAHEAD_NS = 1_000_000_000  # wait at most this much log time for depth after a colour frame


class Pending(NamedTuple):
    """A colour frame waiting for its depth."""

    view: Any
    stamp_ns: int
    log_ns: int
    info: tuple[Any, Any] | None  # (decoder, payload) of the newest CameraInfo when the frame arrived


@dataclass
class StreamState:
    """What a pass has seen that its frames' intrinsics may need."""

    first_info: tuple[Any, Any] | None = None  # the first CameraInfo of this pass: for frames that came before it


# `make_frame(item, match)`: match is None without a depth topic, else `nearest_depth`'s (view or None, |dt|)
MakeFrame = Callable[[Pending, "tuple[Any, int | None] | None"], Frame]


def nearest_depth(depths: deque[tuple[int, Any]], stamp_ns: int, max_dt_ns: int) -> tuple[Any, int | None]:
    """(view, |dt|) of the depth message nearest `stamp_ns`; view None when beyond max_dt or none at all."""
    best_dt, best = None, None
    for dstamp, view in depths:
        dt = abs(dstamp - stamp_ns)
        if best_dt is None or dt < best_dt:
            best_dt, best = dt, view
    if best_dt is None or best_dt > max_dt_ns:
        return None, best_dt
    return best, best_dt


def paired_frames(messages: Iterator[tuple[str, int, Any]], *, color: str, color_type: str,
                  depth: str | None, depth_type: str | None, info_topic: str | None,
                  decode: dict[str, Callable[[Any], Any]], content_key: Callable[[Any], bytes | None] | None,
                  every: int, limit: int | None, max_dt_ns: int, state: StreamState,
                  make_frame: MakeFrame, color_range: tuple[int | None, int | None] = (None, None)) -> Iterator[Frame]:
    """Frames from `messages` (topic, log time, payload), every `every`-th colour message, at most `limit`.
    `color_range` [lo, hi) in log time: colour messages outside it are left out, while the depth and CameraInfo
    messages around it still pair (a --start/--end range, or a --window, reads a margin around itself so that
    its edge frames pair as in the whole recording).

    A colour frame is finalised once no later depth can pair better (depth stamps grow: once one at or after
    the colour stamp has come, every later one is farther away), or when too many wait, or after LOOKAHEAD_NS.
    """
    from harvestcli.core.io.recording.image_msgs import image_view

    color_decode = decode[color]
    depth_decode = decode.get(depth)
    info_decode = decode.get(info_topic)
    latest_info = None  # (decode, payload) of the newest CameraInfo, parsed only when a frame uses it
    latest_key = None  # its bytes less the stamp: a repeat of an unchanged CameraInfo is not parsed again
    state.first_info = None
    pending: deque[Pending] = deque()
    depths: deque[tuple[int, Any]] = deque()
    newest_depth = newest_color = None
    index = -1
    emitted = 0
    lookahead_ns = max(LOOKAHEAD_NS, 4 * max_dt_ns)
    lo, hi = color_range
    for topic, log_ns, payload in messages:
        if topic == color:
            if (lo is not None and log_ns < lo) or (hi is not None and log_ns >= hi):
                continue
            index += 1
            if index % every or (limit is not None and emitted + len(pending) >= limit):
                if not pending and limit is not None and emitted >= limit:
                    return
                continue
            view = image_view(color_decode(payload), msgtype=color_type)
            stamp = view.stamp_ns or log_ns
            item = Pending(view, stamp, log_ns, latest_info)
            newest_color = stamp
            if depth_decode is None:
                yield make_frame(item, None)
                emitted += 1
                if limit is not None and emitted >= limit:
                    return
                continue
            pending.append(item)
        elif topic == info_topic:
            key = content_key(payload) if content_key is not None else None
            if key is None or key != latest_key:
                latest_info, latest_key = (info_decode, payload), key
            if state.first_info is None:
                state.first_info = latest_info
            continue
        else:
            view = image_view(depth_decode(payload), msgtype=depth_type)
            dstamp = view.stamp_ns or log_ns
            depths.append((dstamp, view))
            if newest_depth is None or dstamp > newest_depth:
                newest_depth = dstamp
            if len(depths) > MAX_DEPTHS:
                depths.popleft()
        while pending and (
            len(pending) > MAX_PENDING
            or (newest_depth is not None and newest_depth >= pending[0].stamp_ns)
            or log_ns - pending[0].log_ns > lookahead_ns
        ):
            item = pending.popleft()
            frame = make_frame(item, nearest_depth(depths, item.stamp_ns, max_dt_ns))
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
        yield make_frame(item, nearest_depth(depths, item.stamp_ns, max_dt_ns))
        emitted += 1
        if limit is not None and emitted >= limit:
            return
