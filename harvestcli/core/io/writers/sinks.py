"""Containers of recordings: each sink wraps one library writer, which writes every byte of the file.

`Rosbag1Sink` (rosbags.rosbag1.Writer), `Rosbag2Sink` (rosbags.rosbag2.Writer: sqlite3 or mcap storage, per-message
zstd/lz4) and `McapSink` (mcap.writer.Writer: a plain log with the codec's schemas). The libraries are imported
when a sink is made. `open_sink` picks one for a recording format.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from harvestcli.core.io.writers.codecs import Codec, RosCodec


class Sink:
    """A recording being written: topics registered on their first message, then serialised messages."""

    def add_topic(self, topic: str, kind: str) -> None:
        raise NotImplementedError

    def write(self, topic: str, stamp_ns: int, data: bytes) -> None:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError

    def abort(self) -> None:
        self.close()


class Rosbag1Sink(Sink):
    """A ROS1 bag through rosbags' rosbag1 Writer; `chunk_compression` None, 'lz4' or 'bz2'."""

    def __init__(self, path: Path, codec: RosCodec, *, chunk_compression: str | None) -> None:
        from rosbags.rosbag1 import Writer

        self._writer = Writer(path)
        if chunk_compression:
            self._writer.set_compression(Writer.CompressionFormat[chunk_compression.upper()])
        self._writer.open()
        self._codec = codec
        self._conns: dict[str, Any] = {}

    def add_topic(self, topic: str, kind: str) -> None:
        self._conns[topic] = self._writer.add_connection(topic, self._codec.type_name(kind),
                                                         typestore=self._codec.typestore)

    def write(self, topic: str, stamp_ns: int, data: bytes) -> None:
        self._writer.write(self._conns[topic], stamp_ns, data)

    def close(self) -> None:
        self._writer.close()

    def abort(self) -> None:
        self._writer.abort()


class Rosbag2Sink(Sink):
    """rosbags' rosbag2 writer; per-message zstd by rosbags itself, lz4 compressed here (rosbags writes zstd only).

    metadata.yaml then says `compression_mode: MESSAGE` as rosbag2's C++ writer spells it.
    """

    def __init__(self, path: Path, codec: RosCodec, *, storage: str, message_compression: str | None) -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer
        from rosbags.rosbag2.enums import CompressionFormat, CompressionMode

        self._path = path
        self._writer = Writer(path, version=Writer.VERSION_LATEST,
                              storage_plugin=StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3)
        self._compress: Callable[[bytes], bytes] | None = None
        self._message_compression = message_compression
        if message_compression == "zstd":
            self._writer.set_compression(CompressionMode.MESSAGE, CompressionFormat.ZSTD)
        elif message_compression == "lz4":
            import lz4.frame

            self._compress = lz4.frame.compress
        self._writer.open()
        self._codec = codec
        self._conns: dict[str, Any] = {}

    def add_topic(self, topic: str, kind: str) -> None:
        self._conns[topic] = self._writer.add_connection(topic, self._codec.type_name(kind),
                                                         typestore=self._codec.typestore)

    def write(self, topic: str, stamp_ns: int, data: bytes) -> None:
        self._writer.write(self._conns[topic], stamp_ns, self._compress(data) if self._compress else data)

    def close(self) -> None:
        self._writer.close()
        if self._message_compression:
            import yaml

            meta_path = self._path / "metadata.yaml"
            meta = yaml.safe_load(meta_path.read_text(encoding="utf-8"))
            info = meta["rosbag2_bagfile_information"]
            info["compression_format"] = self._message_compression
            info["compression_mode"] = "MESSAGE"
            meta_path.write_text(yaml.safe_dump(meta, sort_keys=False), encoding="utf-8")

    def abort(self) -> None:
        self._writer.abort()


class McapSink(Sink):
    """A plain MCAP log through mcap's Writer; schemas from the codec (ROS msgdefs, JSON Schema, protobuf)."""

    def __init__(self, path: Path, codec: Codec, *, chunk_compression: str | None) -> None:
        from mcap.writer import CompressionType, Writer

        self._stream = open(path, "wb")  # noqa: SIM115 - closed in close()/abort()
        compression = CompressionType[(chunk_compression or "none").upper()]
        self._writer = Writer(self._stream, compression=compression)
        self._codec = codec
        if isinstance(codec, RosCodec):
            profile = "ros1" if codec.ros_version == 1 else "ros2"
        else:
            profile = ""
        self._writer.start(profile=profile, library="harvestcli")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq: dict[str, int] = {}

    def add_topic(self, topic: str, kind: str) -> None:
        codec = self._codec
        type_name = codec.type_name(kind)
        if isinstance(codec, RosCodec):
            name = type_name.replace("/msg/", "/") if codec.ros_version == 1 else type_name
            schema_encoding = "ros1msg" if codec.ros_version == 1 else "ros2msg"
            message_encoding = "ros1" if codec.ros_version == 1 else "cdr"
            schema_data = codec.msgdef(kind)[0].encode()
        else:
            name = type_name
            schema_encoding = codec.schema_encoding  # type: ignore[attr-defined]
            message_encoding = codec.message_encoding  # type: ignore[attr-defined]
            schema_data = codec.schema(type_name)  # type: ignore[attr-defined]
        if name not in self._schemas:
            self._schemas[name] = self._writer.register_schema(name=name, encoding=schema_encoding, data=schema_data)
        self._channels[topic] = self._writer.register_channel(
            topic=topic, message_encoding=message_encoding, schema_id=self._schemas[name])
        self._seq[topic] = 0

    def write(self, topic: str, stamp_ns: int, data: bytes) -> None:
        self._writer.add_message(channel_id=self._channels[topic], log_time=stamp_ns, publish_time=stamp_ns,
                                 data=data, sequence=self._seq[topic])
        self._seq[topic] += 1

    def close(self) -> None:
        try:
            self._writer.finish()
        finally:
            self._stream.close()

    def abort(self) -> None:
        self._stream.close()


def open_sink(format: str, path: Path, codec: Codec, *, chunk_compression: str | None,  # noqa: A002
              message_compression: str | None) -> Sink:
    """The sink writing a recording `format` at `path` (a ROS2 bag folder's name is its storage file's)."""
    if format == "ros1":
        return Rosbag1Sink(path, codec, chunk_compression=chunk_compression)  # type: ignore[arg-type]
    if format in ("ros2", "ros2-mcap"):
        return Rosbag2Sink(path, codec, storage="mcap" if format == "ros2-mcap" else "sqlite3",  # type: ignore[arg-type]
                           message_compression=message_compression)
    return McapSink(path, codec, chunk_compression=chunk_compression)
