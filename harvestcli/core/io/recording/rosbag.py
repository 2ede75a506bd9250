"""ROS1 bags and ROS2 bags (sqlite3 or mcap storage) through rosbags' readers: the only module importing rosbags.

ROS2 specifics handled here: split storage files with no metadata.yaml, bags without embedded type
definitions (a default typestore), and per-message compression (`compression_mode: message`): rosbags
decompresses zstd itself in recent versions but not lz4, so payloads are checked for a zstd/lz4 frame
magic and decompressed before CDR decoding whatever the rosbags version did.

Type names: older writers name types `sensor_msgs/Image` where the typestore has `sensor_msgs/msg/Image`; every
lookup goes through `store_name`. A topic whose definition does not parse (e.g. a service event's `.srv` text) is
left out of the typestore and listed in `RosbagReader.undecodable` instead of failing the whole bag.
"""

from __future__ import annotations

import re
import struct
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from harvestcli.core.errors import BagError
from harvestcli.core.io.kinds import regular_file_problem
from harvestcli.core.io.recording._types import TopicEntry
from harvestcli.core.io.recording.compression import COMPRESSED_MAGICS, decompress_payload, stamp_free_key
from harvestcli.core.io.recording.image_msgs import normalize_type


def store_name(msgtype: str, fielddefs: Any) -> str:
    """`msgtype` as the typestore knows it: an old-style `pkg/Type` becomes `pkg/msg/Type` when only that exists."""
    if msgtype not in fielddefs and msgtype.count("/") == 1:
        pkg, name = msgtype.split("/")
        if f"{pkg}/msg/{name}" in fielddefs:
            return f"{pkg}/msg/{name}"
    return msgtype


def _old_style(msgtype: str) -> bool:
    return msgtype.count("/") == 1


def _natural_key(path: Path) -> list[Any]:
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", path.name)]


def _read_errors() -> tuple[type[BaseException], ...]:
    from rosbags.highlevel import AnyReaderError
    from rosbags.rosbag1 import ReaderError as ReaderError1
    from rosbags.rosbag2 import ReaderError as ReaderError2
    from rosbags.serde import SerdeError
    from rosbags.typesys import TypesysError

    errors: list[type[BaseException]] = [AnyReaderError, ReaderError1, ReaderError2, SerdeError, TypesysError,
                                         OSError, KeyError, ValueError, IndexError, struct.error, EOFError]
    try:
        import apsw

        errors.append(apsw.Error)
    except ImportError:  # pragma: no cover - rosbags depends on apsw
        pass
    return tuple(errors)


class RosbagReader:
    """An open ROS1/ROS2 bag: topics, counts, time range, raw message stream and decoding."""

    def __init__(self, path: Path, *, kind: str) -> None:
        self.path = path
        self.format = kind
        self._errors = _read_errors()
        self.compression: str | None = None
        self._paths, self.storage = self._storage_paths(path, kind)
        self._reader: Any = None
        self.undecodable: dict[str, str] = {}  # topic -> why its messages cannot be decoded (set when opened)

    # -- opening ------------------------------------------------------------------------------------------

    def _storage_paths(self, path: Path, kind: str) -> tuple[list[Path], str]:
        if kind == "ros1":
            return [path], "bag"
        if path.is_file():
            return [path], "sqlite3" if path.suffix == ".db3" else "mcap"
        meta = path / "metadata.yaml"
        if meta.is_file():
            import yaml

            try:
                loader = getattr(yaml, "CSafeLoader", yaml.SafeLoader)  # libyaml's parser when PyYAML has it
                info = (yaml.load(meta.read_text(encoding="utf-8"), Loader=loader) or {}).get(  # noqa: S506
                    "rosbag2_bagfile_information", {})
            except (yaml.YAMLError, OSError, UnicodeDecodeError, AttributeError) as err:
                raise BagError(meta, f"unreadable ROS2 metadata.yaml: {' '.join(str(err).split())}") from None
            storage = str(info.get("storage_identifier", "") or "")
            mode = str(info.get("compression_mode", "") or "").lower()
            fmt = str(info.get("compression_format", "") or "").lower()
            files = [path / Path(str(p)).name for p in info.get("relative_file_paths") or []]
            missing = [f for f in files if not f.is_file()]
            if missing:
                raise BagError(path, f"{len(missing)} of {len(files)} bag files listed in metadata.yaml are "
                                     f"missing, first: {missing[0].name}")
            types = [str(((t or {}).get("topic_metadata") or {}).get("type", "")) if isinstance(t, dict) else ""
                     for t in info.get("topics_with_message_count") or []]
            direct = False  # read the storage files themselves, not through metadata.yaml
            if mode and mode != "none":
                self.compression = f"{mode}:{fmt}"
                if fmt not in ("zstd", "lz4"):
                    raise BagError(meta, f"compression format {fmt!r} is not supported (zstd or lz4)")
                if mode == "file" and fmt != "zstd":
                    raise BagError(meta, f"whole-file {fmt} compression is not supported (only zstd)")
                # rosbags refuses lz4 in the metadata: payloads are decompressed here
                direct = mode == "message" and fmt != "zstd"
            if mode != "file" and any(_old_style(t) for t in types):
                # old type names (`sensor_msgs/Image`): rosbags matches metadata.yaml's types to the storage
                # file's by name, and finds no messages when only one of them says `/msg/`
                direct = True
            if direct:
                if not files:
                    raise BagError(meta, "metadata.yaml lists no bag files (relative_file_paths)")
                return files, storage or "sqlite3"
            return [path], storage or "sqlite3"
        files = sorted(path.glob("*.db3"), key=_natural_key)
        if not files:
            files = sorted(path.glob("*.mcap"), key=_natural_key)
        if not files:
            raise BagError(path, "not a ROS2 bag: no metadata.yaml and no .db3/.mcap storage files")
        return files, "sqlite3" if files[0].suffix == ".db3" else "mcap"

    def __enter__(self) -> RosbagReader:
        from rosbags.typesys import Stores, get_typestore

        what = "ROS1 bag" if self.format == "ros1" else "ROS2 bag"
        for p in self._paths:
            if not p.is_dir() and (problem := regular_file_problem(p)):
                raise BagError(p, problem)
            if p.is_file() and p.stat().st_size == 0:
                raise BagError(p, f"empty file (0 bytes), not a {what}")
        default = get_typestore(Stores.ROS1_NOETIC if self.format == "ros1" else Stores.LATEST)
        try:
            reader = _Bag(self._paths, ros1=self.format == "ros1", default_typestore=default)
            reader.open()
        except self._errors as err:
            raise BagError(self.path, f"cannot read as a {what}: {_clean(err)}") from None
        self._reader = reader
        if reader.message_count <= 0 or reader.duration < 0:
            self.__exit__(None, None, None)
            raise BagError(self.path, f"empty {what}: it holds no messages")
        self._deser = reader.typestore.deserialize_ros1 if self.format == "ros1" else reader.typestore.deserialize_cdr
        self._fielddefs = reader.typestore.fielddefs
        self.undecodable = dict(reader.undecodable)
        return self

    def __exit__(self, *exc: object) -> None:
        if self._reader is not None:
            try:
                self._reader.close()
            except Exception:  # noqa: BLE001 - best effort (a generator closed at interpreter exit, a half-open reader)
                pass
            self._reader = None

    # -- what is inside -----------------------------------------------------------------------------------

    @property
    def start_ns(self) -> int:
        return int(self._reader.start_time)

    @property
    def end_ns(self) -> int:
        return int(self._reader.end_time)

    @property
    def message_count(self) -> int:
        return int(self._reader.message_count)

    def topics(self) -> list[TopicEntry]:
        out: dict[str, TopicEntry] = {}
        for conn in self._reader.connections:
            prev = out.get(conn.topic)
            count = max(int(conn.msgcount), 0)
            if prev is None:
                out[conn.topic] = TopicEntry(conn.topic, normalize_type(conn.msgtype), count)
            else:
                out[conn.topic] = prev._replace(count=prev.count + count)
        return list(out.values())

    # -- reading ------------------------------------------------------------------------------------------

    def messages(self, topics: list[str], *, start_ns: int | None = None,
                 stop_ns: int | None = None) -> Iterator[tuple[str, int, Any]]:
        """(topic, log time ns, payload) in log-time order; decode payloads with `decode`."""
        wanted = set(topics)
        conns = [c for c in self._reader.connections if c.topic in wanted]
        if not conns:
            return
        try:
            for conn, log_ns, raw in self._reader.messages(conns, start=start_ns, stop=stop_ns):
                yield conn.topic, log_ns, (conn.msgtype, raw)
        except self._errors as err:
            raise BagError(self.path, f"corrupt data while reading: {_clean(err)}") from None

    def content_key(self, payload: Any) -> bytes | None:
        """The message bytes less its leading stamp: equal keys mean equal content but for the stamp (see
        `stamp_free_key`). Lets a stream of unchanged CameraInfo messages be deserialised once."""
        msgtype, raw = payload
        return stamp_free_key(raw, msgtype=normalize_type(msgtype), ros1=self.format == "ros1")

    def decoder(self, topic: str) -> Callable[[Any], Any]:
        """A function payload → message object for messages of `topic`."""
        deser = self._deser
        is2 = self.format != "ros1"
        errors = self._errors
        path = self.path
        if topic in self.undecodable:
            problem = f"topic {topic} cannot be decoded: {self.undecodable[topic]}"

            def refuse(payload: Any) -> Any:
                raise BagError(path, problem)

            return refuse
        names: dict[str, str] = {}

        def decode(payload: Any) -> Any:
            msgtype, raw = payload
            try:
                name = names.get(msgtype)
                if name is None:
                    name = names[msgtype] = store_name(msgtype, self._fielddefs)
                if is2:
                    if raw[:4] in COMPRESSED_MAGICS:
                        raw = decompress_payload(raw)
                    # CDR decoding slices off the 4-byte encapsulation header: on bytes that copies the whole
                    # payload (an image), on a memoryview it does not; arrays then view the payload itself
                    raw = memoryview(raw)
                return deser(raw, name)
            except errors as err:
                raise BagError(path, f"topic {topic}: cannot decode a {msgtype} message: {_clean(err)}") from None
            except Exception as err:  # noqa: BLE001 - zstd/lz4 raise their own classes
                if type(err).__module__.split(".")[0] in ("zstandard", "lz4", "_lz4"):
                    raise BagError(path, f"topic {topic}: cannot decompress a message: {err}") from None
                raise

        return decode


class _Bag:
    """One ROS2 bag (a folder or its storage files) or ROS1 bag files, opened with rosbags' readers, messages
    merged in log-time order, as rosbags' AnyReader does; but its typestore is built topic by topic: a topic whose
    definition does not parse, or whose type is not defined, lands in `undecodable` (topic -> why) rather than
    making the whole bag unreadable."""

    def __init__(self, paths: list[Path], *, ros1: bool, default_typestore: Any) -> None:
        from rosbags.rosbag1 import Reader as Reader1
        from rosbags.rosbag2 import Reader as Reader2

        self.ros1 = ros1
        self.default_typestore = default_typestore
        self.readers = [(Reader1 if ros1 else Reader2)(p) for p in paths]
        self.connections: list[Any] = []
        self.undecodable: dict[str, str] = {}
        self.typestore: Any = None
        self._opened: list[Any] = []

    def open(self) -> None:
        try:
            for reader in self.readers:
                reader.open()
                self._opened.append(reader)
            self.connections = [c for r in self.readers for c in r.connections]
            self.typestore = self._typestore()
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        while self._opened:
            try:
                self._opened.pop().close()
            except Exception:  # noqa: BLE001 - best effort
                pass

    def _typestore(self) -> Any:
        from rosbags.interfaces import MessageDefinitionFormat as Fmt
        from rosbags.typesys import Stores, TypesysError, get_types_from_idl, get_types_from_msg, get_typestore

        store = get_typestore(Stores.EMPTY)
        defined = [c for c in self.connections if c.msgdef.format != Fmt.NONE]
        if not defined:
            store.register(self.default_typestore.fielddefs)
        per_conn: list[tuple[Any, dict[str, Any]]] = []
        for conn in defined:
            try:
                if conn.msgdef.format == Fmt.MSG:
                    typs = get_types_from_msg(conn.msgdef.data, conn.msgtype)
                else:
                    sep = "=" * 80 + "\n"
                    text = conn.msgdef.data
                    typs = {}
                    for part in (text.split(sep)[1:] if text.startswith(f"{sep}IDL: ") else [text]):
                        typs.update(get_types_from_idl(part.split("\n", 1)[1] if part.startswith("IDL: ") else part))
            except Exception:  # noqa: BLE001 - the parsers raise assorted errors on text they cannot read
                self.undecodable[conn.topic] = "its message definition does not parse"
            else:
                per_conn.append((conn, typs))
        try:
            store.register({k: v for _, typs in per_conn for k, v in typs.items()})
        except TypesysError:  # one definition clashes with another: register them one by one
            for conn, typs in per_conn:
                try:
                    store.register(typs)
                except TypesysError:
                    self.undecodable[conn.topic] = "its message definition clashes with another topic's"
        for conn in self.connections:
            if conn.topic in self.undecodable:
                continue
            name = store_name(conn.msgtype, store.fielddefs)
            if name not in store.fielddefs:
                self.undecodable[conn.topic] = f"type {conn.msgtype} is not defined in the bag" if defined else \
                    f"type {conn.msgtype} is unknown (the bag holds no message definitions)"
                continue
            if conn.digest:
                try:
                    have = store.generate_msgdef(name)[1] if self.ros1 else store.hash_rihs01(name)
                except Exception:  # noqa: BLE001 - a definition that refers to an undefined type
                    have = None
                if have != conn.digest:
                    self.undecodable[conn.topic] = f"its definition does not match its type hash {conn.digest}"
        return store

    @property
    def start_time(self) -> int:
        return min(r.start_time for r in self.readers)

    @property
    def end_time(self) -> int:
        return max(r.end_time for r in self.readers)

    @property
    def duration(self) -> int:
        return self.end_time - self.start_time

    @property
    def message_count(self) -> int:
        return sum(r.message_count for r in self.readers)

    def messages(self, connections: list[Any], start: int | None = None,
                 stop: int | None = None) -> Iterator[tuple[Any, int, Any]]:
        import heapq

        streams = []
        for reader in self.readers:
            own = {id(c) for c in reader.connections}
            conns = [c for c in connections if id(c) in own]
            if conns:
                streams.append(reader.messages(connections=conns, start=start, stop=stop))
        yield from heapq.merge(*streams, key=lambda m: m[1])


def _clean(err: BaseException, limit: int = 200) -> str:
    text = (" ".join(str(err).split()) or type(err).__name__).rstrip(".")
    return text if len(text) <= limit else text[: limit - 1] + "…"
