"""Plain MCAP logs through the mcap library: the only module importing mcap.

Message encodings: `ros1` (mcap-ros1-support), `cdr` with `ros2msg` schemas (mcap-ros2-support; per-message
zstd/lz4 payloads are decompressed first), `json` (Foxglove JSON schemas, bytes as base64) and `protobuf`
(the message class is built from the schema's FileDescriptorSet).
"""

from __future__ import annotations

import json
import struct
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, BinaryIO

from harvestcli.core.errors import BagError
from harvestcli.core.io.recording._types import TopicEntry
from harvestcli.core.io.recording.compression import COMPRESSED_MAGICS, decompress_payload, stamp_free_key
from harvestcli.core.io.recording.image_msgs import normalize_type


def _mcap_errors() -> tuple[type[BaseException], ...]:
    from mcap.exceptions import McapError

    return (McapError, OSError, ValueError, KeyError, IndexError, struct.error, EOFError, RuntimeError)


def protobuf_class(schema_name: str, descriptor_set: bytes) -> type:
    """The message class for `schema_name` from a serialized FileDescriptorSet (as Foxglove writes it)."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    fds = descriptor_pb2.FileDescriptorSet.FromString(descriptor_set)
    pool = descriptor_pool.DescriptorPool()
    by_name = {f.name: f for f in fds.file}
    added: set[str] = set()

    def add(fd: Any) -> None:
        if fd.name in added:
            return
        added.add(fd.name)
        for dep in fd.dependency:
            if dep in by_name:
                add(by_name[dep])
            elif dep not in added:  # a well-known type left out of the set
                added.add(dep)
                proto = descriptor_pb2.FileDescriptorProto()
                descriptor_pool.Default().FindFileByName(dep).CopyToProto(proto)
                pool.Add(proto)
        pool.Add(fd)

    for fd in fds.file:
        add(fd)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))


class McapLogReader:
    """An open MCAP file: topics, counts, time range, raw message stream and decoding."""

    format = "mcap"
    storage = "mcap"
    compression: str | None = None

    def __init__(self, path: Path) -> None:
        self.path = path
        self._errors = _mcap_errors()
        self._fh: BinaryIO | None = None
        self._decoders: dict[int, Callable[[bytes], Any]] = {}

    def __enter__(self) -> McapLogReader:
        from mcap.exceptions import InvalidMagic
        from mcap.reader import make_reader

        if self.path.stat().st_size == 0:
            raise BagError(self.path, "empty file (0 bytes), not an MCAP log")
        self._fh = open(self.path, "rb")
        try:
            try:
                self._reader = make_reader(self._fh)
                self.header = self._reader.get_header()
            except InvalidMagic:
                raise BagError(self.path, "not an MCAP file or damaged: bad magic bytes at the start") from None
            except self._errors as err:
                raise BagError(self.path, f"damaged MCAP header: {_clean(err)}") from None
            try:
                summary = self._reader.get_summary()
            except self._errors:
                summary = None  # no usable footer/summary (e.g. a recording cut short): scan the file
            self._indexed = bool(summary is not None and summary.chunk_indexes)
            self._load_topics(summary)
        except BaseException:
            self.__exit__()
            raise
        if not self._channels:
            self.__exit__()
            raise BagError(self.path, "empty MCAP log: it holds no channels")
        if self.message_count <= 0:
            self.__exit__()
            raise BagError(self.path, "empty MCAP log: it holds no messages")
        return self

    def __exit__(self, *exc: object) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None

    def _load_topics(self, summary: Any) -> None:
        counts: dict[int, int] = {}
        if summary is not None and summary.statistics is not None and summary.channels:
            self._channels = dict(summary.channels)
            self._schemas = dict(summary.schemas)
            st = summary.statistics
            counts = dict(st.channel_message_counts)
            self._start, self._end, self.message_count = st.message_start_time, st.message_end_time, st.message_count
        else:  # unindexed: one streaming pass over the records
            from mcap.records import Channel, Message, Schema
            from mcap.stream_reader import StreamReader

            self._channels, self._schemas = {}, {}
            start, end, total = None, 0, 0
            self._fh.seek(0)
            try:
                for record in StreamReader(self._fh, skip_magic=False).records:
                    if isinstance(record, Schema):
                        self._schemas[record.id] = record
                    elif isinstance(record, Channel):
                        self._channels[record.id] = record
                    elif isinstance(record, Message):
                        counts[record.channel_id] = counts.get(record.channel_id, 0) + 1
                        start = record.log_time if start is None else min(start, record.log_time)
                        end = max(end, record.log_time)
                        total += 1
            except self._errors as err:
                raise BagError(self.path, f"damaged or truncated MCAP (no summary, and reading failed: "
                                          f"{_clean(err)})") from None
            self._start, self._end, self.message_count = start or 0, end, total
        self._counts = counts

    # -- what is inside -----------------------------------------------------------------------------------

    @property
    def start_ns(self) -> int:
        return int(self._start)

    @property
    def end_ns(self) -> int:
        return int(self._end) + 1

    def _type(self, channel: Any) -> str:
        schema = self._schemas.get(channel.schema_id)
        return normalize_type(schema.name) if schema is not None else ""

    def topics(self) -> list[TopicEntry]:
        out: dict[str, TopicEntry] = {}
        for cid, ch in sorted(self._channels.items()):
            count = self._counts.get(cid, 0)
            prev = out.get(ch.topic)
            out[ch.topic] = (TopicEntry(ch.topic, self._type(ch), count) if prev is None
                             else prev._replace(count=prev.count + count))
        return list(out.values())

    # -- reading ------------------------------------------------------------------------------------------

    def messages(self, topics: list[str], *, start_ns: int | None = None,
                 stop_ns: int | None = None) -> Iterator[tuple[str, int, Any]]:
        """(topic, log time ns, payload) in log-time order (file order for unindexed files)."""
        try:
            it = self._reader.iter_messages(
                topics=list(topics), starting_at=start_ns, ending_before=stop_ns,
                # an unindexed file would be loaded whole to sort it: stream in file order instead
                log_time_order=self._indexed,
            )
            for schema, channel, message in it:
                yield channel.topic, message.log_time, (schema, channel, message.data)
        except self._errors as err:
            raise BagError(self.path, f"corrupt data while reading: {_clean(err)}") from None

    def content_key(self, payload: Any) -> bytes | None:
        """The bytes of a ros1/cdr message less its stamp (see `compression.stamp_free_key`); None for other encodings."""
        schema, channel, data = payload
        enc = channel.message_encoding
        if schema is None or enc not in ("ros1", "cdr"):
            return None
        return stamp_free_key(data, msgtype=normalize_type(schema.name), ros1=enc == "ros1")

    def decoder(self, topic: str) -> Callable[[Any], Any]:
        path = self.path
        errors = self._errors

        def decode(payload: Any) -> Any:
            schema, channel, data = payload
            fn = self._decoders.get(channel.id)
            if fn is None:
                fn = self._decoders[channel.id] = self._make_decoder(schema, channel)
            try:
                return fn(data)
            except BagError:
                raise
            except (*errors, TypeError, AttributeError, UnicodeDecodeError) as err:
                raise BagError(path, f"topic {topic}: cannot decode a {channel.message_encoding} message: "
                                     f"{_clean(err)}") from None

        return decode

    def _make_decoder(self, schema: Any, channel: Any) -> Callable[[bytes], Any]:
        enc = channel.message_encoding
        where = f"topic {channel.topic}"
        if enc == "json":
            return lambda data: json.loads(bytes(data))
        if schema is None:
            raise BagError(self.path, f"{where}: {enc} messages without a schema cannot be decoded")
        try:
            if enc == "protobuf":
                cls = protobuf_class(schema.name, schema.data)
                return cls.FromString
            if enc == "ros1":
                from mcap_ros1.decoder import DecoderFactory as Ros1Factory

                fn = Ros1Factory().decoder_for(enc, schema)
            elif enc == "cdr":
                from mcap_ros2.decoder import DecoderFactory as Ros2Factory

                inner = Ros2Factory().decoder_for(enc, schema)
                if inner is None:
                    raise BagError(self.path, f"{where}: schema encoding {schema.encoding!r} is not supported "
                                              "for CDR (ros2msg only)")

                def fn(data: bytes, _inner: Callable[[bytes], Any] = inner) -> Any:
                    if data[:4] in COMPRESSED_MAGICS:
                        data = decompress_payload(data)
                    return _inner(data)
            else:
                fn = None
        except BagError:
            raise
        except Exception as err:  # noqa: BLE001 - schema parsers raise assorted errors on bad schemas
            raise BagError(self.path, f"{where}: cannot parse schema {schema.name!r}: {_clean(err)}") from None
        if fn is None:
            raise BagError(self.path, f"{where}: message encoding {enc!r} (schema {schema.encoding!r}) "
                                      "is not supported (ros1, cdr, json, protobuf)")
        return fn


def _clean(err: BaseException) -> str:
    return (" ".join(str(err).split()) or type(err).__name__).rstrip(".")
