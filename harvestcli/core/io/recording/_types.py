"""Types every recording reader shares, like rosbags' `interfaces/`: what a reader lists and what it offers.

The readers (`rosbag.RosbagReader`, `mcap.McapLogReader`) import this module, never the dispatcher
(`source.py`) that picks between them, so no reader imports back what imports it.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, NamedTuple, Protocol


class TopicEntry(NamedTuple):
    """One topic of a recording; `msgtype` is normalised (`sensor_msgs/Image`, `foxglove.RawImage`, ...)."""

    name: str
    msgtype: str
    count: int


class RecordingReader(Protocol):
    """What `RecordingSource` asks of a reader: open with `with`, list topics, stream raw payloads in log-time
    order and decode them per topic. Payloads are opaque to the caller (each reader's own form). A reader may also
    list `undecodable` topics (topic -> why), as `RosbagReader` does; the caller reads it with getattr."""

    path: Path
    storage: str
    compression: str | None

    @property
    def message_count(self) -> int: ...

    @property
    def start_ns(self) -> int: ...

    @property
    def end_ns(self) -> int: ...

    def __enter__(self) -> RecordingReader: ...

    def __exit__(self, *exc: object) -> None: ...

    def topics(self) -> list[TopicEntry]: ...

    def messages(self, topics: list[str], *, start_ns: int | None = None,
                 stop_ns: int | None = None) -> Iterator[tuple[str, int, Any]]: ...

    def content_key(self, payload: Any) -> bytes | None: ...

    def decoder(self, topic: str) -> Callable[[Any], Any]: ...
