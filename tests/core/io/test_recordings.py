"""Recording sources: the real files in ../shared/data/bags, and small bags written here with rosbags/mcap."""

from __future__ import annotations

import base64
import json
import struct
from pathlib import Path

import cv2
import numpy as np
import pytest

from harvestcli.core.errors import InputError
from harvestcli.core.io.sources import SourceOptions, open_source

pytest.importorskip("rosbags")
pytest.importorskip("mcap")

from rosbags.typesys import Stores, get_typestore  # noqa: E402

TS1 = get_typestore(Stores.ROS1_NOETIC)
TS2 = get_typestore(Stores.ROS2_HUMBLE)
IMAGE, COMPRESSED, INFO = "sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage", "sensor_msgs/msg/CameraInfo"
RNG = np.random.default_rng(3)
H, W = 6, 8
MS = 1_000_000
T0 = 1_700_000_000 * 1_000_000_000


# -- writing small bags with the libraries' own writers -----------------------------------------------------------

def _header(ts, stamp_ns: int, frame_id: str = "cam"):
    time = ts.types["builtin_interfaces/msg/Time"](sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9)
    if ts is TS1:
        return ts.types["std_msgs/msg/Header"](seq=0, stamp=time, frame_id=frame_id)
    return ts.types["std_msgs/msg/Header"](stamp=time, frame_id=frame_id)


def image(ts, stamp_ns, encoding, arr, *, step=None, bigendian=0, frame_id="cam"):
    h, w = arr.shape[:2]
    rowbytes = arr.reshape(h, -1).view(np.uint8).reshape(h, -1)
    step = step or rowbytes.shape[1]
    buf = np.zeros((h, step), np.uint8)
    buf[:, : rowbytes.shape[1]] = rowbytes
    return ts.types[IMAGE](header=_header(ts, stamp_ns, frame_id), height=h, width=w, encoding=encoding,
                           is_bigendian=bigendian, step=step, data=buf.reshape(-1))


def compressed(ts, stamp_ns, fmt, data: bytes):
    return ts.types[COMPRESSED](header=_header(ts, stamp_ns), format=fmt, data=np.frombuffer(data, np.uint8))


def info(ts, stamp_ns, fx, *, w=W, h=H):
    roi = ts.types["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    k = np.array([fx, 0, w / 2, 0, fx, h / 2, 0, 0, 1], float)
    fields = dict(header=_header(ts, stamp_ns), height=h, width=w, distortion_model="plumb_bob", binning_x=0,
                  binning_y=0, roi=roi)
    if ts is TS1:
        fields.update(D=np.zeros(5), K=k, R=np.eye(3).ravel(), P=np.zeros(12))
    else:
        fields.update(d=np.zeros(5), k=k, r=np.eye(3).ravel(), p=np.zeros(12))
    return ts.types[INFO](**fields)


def write(path: Path, kind: str, messages, *, compression: str | None = None) -> Path:
    """messages: [(topic, msgtype, log_ns, msg)] for kind ros1 | ros2 | ros2-mcap | mcap-ros1 | mcap-ros2."""
    ts = TS1 if kind in ("ros1", "mcap-ros1") else TS2
    if kind == "ros1":
        from rosbags.rosbag1 import Writer

        with Writer(path) as w:
            conns = {}
            for topic, msgtype, log_ns, msg in messages:
                if topic not in conns:
                    conns[topic] = w.add_connection(topic, msgtype, typestore=ts)
                w.write(conns[topic], log_ns, ts.serialize_ros1(msg, msgtype))
        return path
    if kind in ("ros2", "ros2-mcap"):
        from rosbags.rosbag2 import StoragePlugin, Writer

        plugin = StoragePlugin.MCAP if kind == "ros2-mcap" else StoragePlugin.SQLITE3
        writer = Writer(path, version=9, storage_plugin=plugin)
        if compression == "zstd":
            from rosbags.rosbag2.enums import CompressionFormat, CompressionMode

            writer.set_compression(CompressionMode.MESSAGE, CompressionFormat.ZSTD)
        with writer as w:
            conns = {}
            for topic, msgtype, log_ns, msg in messages:
                if topic not in conns:
                    conns[topic] = w.add_connection(topic, msgtype, typestore=ts)
                data = ts.serialize_cdr(msg, msgtype)
                if compression == "lz4":
                    import lz4.frame

                    data = lz4.frame.compress(bytes(data))
                w.write(conns[topic], log_ns, data)
        if compression == "lz4":  # rosbags writes only zstd: declare the lz4 payloads in metadata.yaml
            meta = path / "metadata.yaml"
            text = meta.read_text()
            text = text.replace("compression_format: ''", "compression_format: lz4")
            text = text.replace("compression_mode: ''", "compression_mode: MESSAGE")
            assert "compression_format: lz4" in text
            meta.write_text(text)
        return path
    from mcap.writer import Writer

    ros1 = kind == "mcap-ros1"
    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start(profile="ros1" if ros1 else "ros2", library="test")
        chans = {}
        for topic, msgtype, log_ns, msg in messages:
            if topic not in chans:
                text = ts.generate_msgdef(msgtype)[0] if ros1 else ts.generate_msgdef(msgtype, ros_version=2)[0]
                name = msgtype.replace("/msg/", "/") if ros1 else msgtype
                sid = w.register_schema(name, "ros1msg" if ros1 else "ros2msg", text.encode())
                chans[topic] = w.register_channel(topic, "ros1" if ros1 else "cdr", sid)
            data = ts.serialize_ros1(msg, msgtype) if ros1 else ts.serialize_cdr(msg, msgtype)
            if compression == "zstd":
                import zstandard

                data = zstandard.ZstdCompressor().compress(bytes(data))
            w.add_message(chans[topic], log_time=log_ns, data=bytes(data), publish_time=log_ns)
        w.finish()
    return path


def suffix(kind: str) -> str:
    return {"ros1": ".bag", "ros2": "", "ros2-mcap": "", "mcap-ros1": ".mcap", "mcap-ros2": ".mcap"}[kind]


def rgbd_messages(ts, n=4, *, depth_offset_ns=3 * MS, with_info=True):
    colors = [RNG.integers(0, 256, (H, W, 3), dtype=np.uint8) for _ in range(n)]
    depths = [RNG.integers(0, 6000, (H, W)).astype(np.uint16) for _ in range(n)]
    msgs = []
    if with_info:
        msgs.append(("/camera/color/camera_info", INFO, T0 - MS, info(ts, T0 - MS, 50.0)))
    for i in range(n):
        t = T0 + i * 100 * MS
        msgs.append(("/camera/color/image_raw", IMAGE, t, image(ts, t, "rgb8", colors[i])))
        msgs.append(("/camera/depth/image_raw", IMAGE, t + depth_offset_ns,
                     image(ts, t + depth_offset_ns, "16UC1", depths[i])))
    return msgs, colors, depths


KINDS = ["ros1", "ros2", "ros2-mcap", "mcap-ros1", "mcap-ros2"]


@pytest.mark.parametrize("kind", KINDS)
def test_rgbd_round_trip_every_container(tmp_path, kind):
    ts = TS1 if kind in ("ros1", "mcap-ros1") else TS2
    msgs, colors, depths = rgbd_messages(ts)
    path = write(tmp_path / f"rec{suffix(kind)}", kind, msgs)
    src = open_source(path, SourceOptions(require_depth=True))
    assert src.count_hint() == 4
    frames = list(src.frames())
    assert len(frames) == 4
    for i, f in enumerate(frames):
        assert np.array_equal(f.color, colors[i])
        assert f.depth.dtype == np.float32 and np.array_equal(f.depth, depths[i].astype(np.float32) * np.float32(0.001))
        assert f.key == f"/camera/color/image_raw@{T0 + i * 100 * MS}" and f.stamp_ns == T0 + i * 100 * MS
        assert f.frame_id == "cam" and f.topic == "/camera/color/image_raw" and f.source == str(path)
        assert f.intrinsics is not None and f.intrinsics.fx == 50.0  # colour info, the depth topic has none
    meta = src.info()
    assert meta["rgbd"]["color_topic"] == "/camera/color/image_raw"
    assert meta["rgbd"]["depth_topic"] == "/camera/depth/image_raw"
    roles = {t["topic"]: (t["role"], t.get("encoding"), t.get("width")) for t in meta["topics"]}
    assert roles["/camera/depth/image_raw"] == ("depth", "16UC1", W)
    assert roles["/camera/color/image_raw"] == ("color", "rgb8", W)


@pytest.mark.parametrize("kind, compression", [("ros2", "zstd"), ("ros2", "lz4"), ("ros2-mcap", "zstd"),
                                               ("ros2-mcap", "lz4"), ("mcap-ros2", "zstd")])
def test_per_message_compression(tmp_path, kind, compression):
    msgs, colors, depths = rgbd_messages(TS2, n=2)
    path = write(tmp_path / f"rec{suffix(kind)}", kind, msgs, compression=compression)
    frames = list(open_source(path).frames())
    assert [np.array_equal(f.color, c) for f, c in zip(frames, colors)] == [True, True]
    assert np.array_equal(frames[1].depth, depths[1] * np.float32(0.001))


def test_ros2_storage_file_alone_and_split_files_without_metadata(tmp_path):
    msgs, colors, _ = rgbd_messages(TS2, n=3)
    bag = write(tmp_path / "bag", "ros2", msgs)
    db3 = next(bag.glob("*.db3"))
    assert len(list(open_source(db3).frames())) == 3
    (bag / "metadata.yaml").unlink()
    frames = list(open_source(bag).frames())
    assert np.array_equal(frames[2].color, colors[2])


def test_raw_encodings_step_padding_and_big_endian(tmp_path):
    rgb = RNG.integers(0, 256, (H, W, 3), dtype=np.uint8)
    mm = RNG.integers(1, 6000, (H, W)).astype(np.uint16)
    msgs = [
        ("/cam/image_raw", IMAGE, T0, image(TS1, T0, "bgr8", rgb[..., ::-1].copy(), step=W * 3 + 8)),
        ("/cam/depth", IMAGE, T0, image(TS1, T0, "16UC1", mm.astype(">u2"), bigendian=1, step=W * 2 + 4)),
    ]
    f = next(open_source(write(tmp_path / "a.bag", "ros1", msgs)).frames())
    assert np.array_equal(f.color, rgb) and np.array_equal(f.depth, mm * np.float32(0.001))


@pytest.mark.parametrize("encoding", ["mono16", "32FC1"])
def test_depth_encodings(tmp_path, encoding):
    rgb = RNG.integers(0, 256, (H, W, 3), dtype=np.uint8)
    metres = RNG.integers(1, 6000, (H, W)).astype(np.uint16)
    arr = metres if encoding == "mono16" else metres.astype(np.float32) * np.float32(0.001)
    msgs = [("/c/image", IMAGE, T0, image(TS2, T0, "rgb8", rgb)), ("/d/image", IMAGE, T0, image(TS2, T0, encoding, arr))]
    f = next(open_source(write(tmp_path / "b", "ros2", msgs)).frames())
    assert np.array_equal(f.depth, metres.astype(np.float32) * np.float32(0.001))


def test_compressed_colour_and_compressed_depth(tmp_path):
    rgb = RNG.integers(0, 256, (H, W, 3), dtype=np.uint8)
    mm = RNG.integers(1, 6000, (H, W)).astype(np.uint16)
    png = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))[1].tobytes()
    cdepth = struct.pack("<iff", 0, 0.0, 0.0) + cv2.imencode(".png", mm)[1].tobytes()
    msgs = [
        ("/cam/color/image_raw/compressed", COMPRESSED, T0, compressed(TS1, T0, "bgr8; png compressed bgr8", png)),
        ("/cam/depth/image_raw/compressedDepth", COMPRESSED, T0, compressed(TS1, T0, "16UC1; compressedDepth", cdepth)),
    ]
    f = next(open_source(write(tmp_path / "c.bag", "ros1", msgs)).frames())
    assert np.array_equal(f.color, rgb) and np.array_equal(f.depth, mm * np.float32(0.001))


def test_nearest_depth_wins_even_when_logged_first(tmp_path):
    rgb = RNG.integers(0, 256, (H, W, 3), dtype=np.uint8)
    near, far = (np.full((H, W), v, np.uint16) for v in (1000, 2000))
    msgs = [
        ("/d/image", IMAGE, T0 - 15 * MS, image(TS1, T0 - 15 * MS, "16UC1", far)),  # 15 ms before
        ("/d/image", IMAGE, T0 - 4 * MS, image(TS1, T0 - 4 * MS, "16UC1", near)),  # 4 ms before, logged first
        ("/c/image", IMAGE, T0, image(TS1, T0, "rgb8", rgb)),
        ("/d/image", IMAGE, T0 + 9 * MS, image(TS1, T0 + 9 * MS, "16UC1", far)),
    ]
    f = next(open_source(write(tmp_path / "n.bag", "ros1", msgs)).frames())
    assert float(f.depth[0, 0]) == pytest.approx(1.0)


def test_no_depth_within_max_dt(tmp_path):
    msgs, _, _ = rgbd_messages(TS1, n=2, depth_offset_ns=50 * MS)
    path = write(tmp_path / "far.bag", "ros1", msgs)
    src = open_source(path)
    frames = list(src.frames())
    assert [f.depth for f in frames] == [None, None] and src.unpaired == 2
    assert all(f.depth is not None for f in open_source(path, SourceOptions(max_dt_s=0.06)).frames())
    with pytest.raises(InputError, match=r"far\.bag: colour frame /camera/color/image_raw@\d+ has no depth on "
                                         r"/camera/depth/image_raw within 20 ms \(the nearest is 50\.0 ms away\)"):
        list(open_source(path, SourceOptions(require_depth=True)).frames())


def test_selection_every_start_end_limit(tmp_path):
    msgs = [("/c/image", IMAGE, T0 + i * 100 * MS,
             image(TS1, T0 + i * 100 * MS, "mono8", np.full((H, W), i, np.uint8))) for i in range(10)]
    path = write(tmp_path / "s.bag", "ros1", msgs)

    def ids(**kw):
        return [int(f.color[0, 0, 0]) for f in open_source(path, SourceOptions(**kw)).frames()]

    assert ids() == list(range(10))
    assert ids(every=3) == [0, 3, 6, 9]
    assert ids(start_s=0.25, end_s=0.65) == [3, 4, 5, 6]
    assert ids(limit=2) == [0, 1] and ids(every=2, limit=3) == [0, 2, 4]
    assert ids(start_s=0.25, every=2, limit=2) == [3, 5]
    assert open_source(path, SourceOptions(every=3)).count_hint() == 4


def test_stream_reads_ahead_only_a_little(tmp_path, monkeypatch):
    msgs, _, _ = rgbd_messages(TS1, n=30)
    path = write(tmp_path / "long.bag", "ros1", msgs)
    from harvestcli.core.io.recording import rosbag

    pulled = []
    original = rosbag.RosbagReader.messages

    def counting(self, *args, **kwargs):
        for item in original(self, *args, **kwargs):
            pulled.append(item[0])
            yield item

    src = open_source(path)
    monkeypatch.setattr(rosbag.RosbagReader, "messages", counting)
    stream = src.frames()
    first = next(stream)
    # info, colour 0, depth 0, colour 1, depth 1 (which closes colour 0's depth window) of 61 messages
    assert first.depth is not None and len(pulled) <= 6
    stream.close()


def test_camera_info_latest_before_frame_or_first(tmp_path):
    msgs = [
        ("/cam/image_raw", IMAGE, T0, image(TS1, T0, "mono8", np.zeros((H, W), np.uint8))),
        ("/cam/camera_info", INFO, T0 + 50 * MS, info(TS1, T0 + 50 * MS, 100.0)),
        ("/cam/image_raw", IMAGE, T0 + 100 * MS, image(TS1, T0 + 100 * MS, "mono8", np.zeros((H, W), np.uint8))),
        ("/cam/camera_info", INFO, T0 + 350 * MS, info(TS1, T0 + 350 * MS, 200.0)),
        ("/cam/image_raw", IMAGE, T0 + 400 * MS, image(TS1, T0 + 400 * MS, "mono8", np.zeros((H, W), np.uint8))),
    ]
    fx = [f.intrinsics.fx for f in open_source(write(tmp_path / "i.bag", "ros1", msgs)).frames()]
    assert fx == [100.0, 100.0, 200.0]


@pytest.mark.parametrize("kind", KINDS)
def test_repeated_camera_info_is_parsed_once_per_content(tmp_path, kind, monkeypatch):
    ts = TS1 if kind in ("ros1", "mcap-ros1") else TS2
    msgs = []
    for i in range(6):  # the same calibration, new stamp (and ROS1 seq) each time; changed from frame 3 on
        t = T0 + i * 100 * MS
        msgs.append(("/cam/camera_info", INFO, t, info(ts, t, 100.0 if i < 3 else 200.0)))
        msgs.append(("/cam/image_raw", IMAGE, t, image(ts, t, "mono8", np.zeros((H, W), np.uint8))))
    path = write(tmp_path / f"r{suffix(kind)}", kind, msgs)
    from harvestcli.core.io.recording import image_msgs

    parsed = []
    original = image_msgs.intrinsics_from_info
    monkeypatch.setattr(image_msgs, "intrinsics_from_info", lambda msg, **kw: parsed.append(1) or original(msg, **kw))
    fx = [f.intrinsics.fx for f in open_source(path).frames()]
    assert fx == [100.0] * 3 + [200.0] * 3
    assert len(parsed) == 2


def test_camera_info_matched_without_leading_slash_and_scaled(tmp_path):
    msgs = [
        ("/robot/cam/camera_info", INFO, T0, info(TS1, T0, 100.0, w=2 * W, h=2 * H)),
        ("robot/cam/image/compressed", COMPRESSED, T0,
         compressed(TS1, T0, "jpeg", cv2.imencode(".jpg", np.zeros((H, W, 3), np.uint8))[1].tobytes())),
    ]
    path = write(tmp_path / "j.bag", "ros1", msgs)
    f = next(open_source(path).frames())
    assert f.intrinsics.fx == pytest.approx(50.0) and f.intrinsics.width == W
    f2 = next(open_source(path, SourceOptions(color_topic="/robot/cam/image/compressed",
                                              info_topic="robot/cam/camera_info")).frames())
    assert f2.topic == "robot/cam/image/compressed"


def test_foxglove_json_and_protobuf_mcap(tmp_path):
    from google.protobuf import descriptor_pb2, timestamp_pb2
    from mcap.writer import Writer

    rgb = RNG.integers(0, 256, (H, W, 3), dtype=np.uint8)
    jpg_rgb = np.full((H, W, 3), 128, np.uint8)
    jpg = cv2.imencode(".png", jpg_rgb)[1].tobytes()

    # foxglove.RawImage / CompressedImage as a FileDescriptorSet (field numbers as in Foxglove's .proto files)
    F = descriptor_pb2.FieldDescriptorProto
    ts_file = descriptor_pb2.FileDescriptorProto()
    timestamp_pb2.DESCRIPTOR.CopyToProto(ts_file)

    def fds(name, fields):
        f = descriptor_pb2.FileDescriptorProto(name=f"foxglove/{name}.proto", package="foxglove", syntax="proto3",
                                               dependency=["google/protobuf/timestamp.proto"])
        m = f.message_type.add(name=name)
        for fname, num, ftype, tname in fields:
            m.field.add(name=fname, number=num, type=ftype, label=F.LABEL_OPTIONAL, **({"type_name": tname} if tname else {}))
        return descriptor_pb2.FileDescriptorSet(file=[ts_file, f])

    raw_set = fds("RawImage", [("timestamp", 1, F.TYPE_MESSAGE, ".google.protobuf.Timestamp"),
                               ("frame_id", 7, F.TYPE_STRING, None), ("width", 2, F.TYPE_FIXED32, None),
                               ("height", 3, F.TYPE_FIXED32, None), ("encoding", 4, F.TYPE_STRING, None),
                               ("step", 5, F.TYPE_FIXED32, None), ("data", 6, F.TYPE_BYTES, None)])
    comp_set = fds("CompressedImage", [("timestamp", 1, F.TYPE_MESSAGE, ".google.protobuf.Timestamp"),
                                       ("frame_id", 4, F.TYPE_STRING, None), ("data", 2, F.TYPE_BYTES, None),
                                       ("format", 3, F.TYPE_STRING, None)])
    from harvestcli.core.io.recording.mcap import protobuf_class

    RawImage = protobuf_class("foxglove.RawImage", raw_set.SerializeToString())
    Compressed = protobuf_class("foxglove.CompressedImage", comp_set.SerializeToString())

    for encoding in ("json", "protobuf"):
        path = tmp_path / f"fox_{encoding}.mcap"
        with open(path, "wb") as fh:
            w = Writer(fh)
            w.start(profile="", library="test")
            if encoding == "json":
                s1 = w.register_schema("foxglove.RawImage", "jsonschema", b"{}")
                s2 = w.register_schema("foxglove.CompressedImage", "jsonschema", b"{}")
            else:
                s1 = w.register_schema("foxglove.RawImage", "protobuf", raw_set.SerializeToString())
                s2 = w.register_schema("foxglove.CompressedImage", "protobuf", comp_set.SerializeToString())
            c1 = w.register_channel("/cam/raw", encoding, s1)
            c2 = w.register_channel("/cam/jpeg", encoding, s2)
            for i in range(2):
                t = T0 + i * 100 * MS
                stamp = {"sec": t // 10**9, "nsec": t % 10**9}
                if encoding == "json":
                    a = json.dumps({"timestamp": stamp, "frame_id": "fox", "width": W, "height": H, "encoding": "rgb8",
                                    "step": W * 3, "data": base64.b64encode(rgb.tobytes()).decode()}).encode()
                    b = json.dumps({"timestamp": stamp, "frame_id": "fox", "format": "png",
                                    "data": base64.b64encode(jpg).decode()}).encode()
                else:
                    ra = RawImage(frame_id="fox", width=W, height=H, encoding="rgb8", step=W * 3, data=rgb.tobytes())
                    rb = Compressed(frame_id="fox", format="png", data=jpg)
                    for m in (ra, rb):
                        m.timestamp.seconds, m.timestamp.nanos = t // 10**9, t % 10**9
                    a, b = ra.SerializeToString(), rb.SerializeToString()
                w.add_message(c1, log_time=t, data=a, publish_time=t)
                w.add_message(c2, log_time=t + MS, data=b, publish_time=t)
            w.finish()
        with pytest.raises(InputError, match="several colour image topics: /cam/raw, /cam/jpeg"):
            list(open_source(path).frames())
        frames = list(open_source(path, SourceOptions(color_topic="/cam/raw")).frames())
        assert len(frames) == 2 and np.array_equal(frames[1].color, rgb)
        assert frames[1].frame_id == "fox" and frames[1].stamp_ns == T0 + 100 * MS
        f = next(open_source(path, SourceOptions(color_topic="cam/jpeg")).frames())
        assert np.array_equal(f.color, jpg_rgb)


# -- bad input ----------------------------------------------------------------------------------------------------

def test_bad_data_in_messages(tmp_path):
    rgb = np.zeros((H, W, 3), np.uint8)
    short = TS1.types[IMAGE](header=_header(TS1, T0), height=H, width=W, encoding="rgb8", is_bigendian=0,
                             step=W * 3, data=np.zeros(10, np.uint8))
    path = write(tmp_path / "short.bag", "ros1", [("/c/image", IMAGE, T0, short)])
    with pytest.raises(InputError, match=rf"short\.bag: topic /c/image at stamp {T0}: image data is 10 bytes"):
        list(open_source(path).frames())
    odd = image(TS1, T0, "yuv422", np.zeros((H, W, 2), np.uint8))
    with pytest.raises(InputError, match="unsupported image encoding 'yuv422'"):
        list(open_source(write(tmp_path / "odd.bag", "ros1", [("/c/image", IMAGE, T0, odd)])).frames())
    big = [("/c/image", IMAGE, T0, image(TS1, T0, "rgb8", rgb)),
           ("/d/image", IMAGE, T0, image(TS1, T0, "16UC1", np.zeros((H + 2, W), np.uint16)))]
    with pytest.raises(InputError, match=r"depth on /d/image is 8x8 but colour on /c/image is 8x6"):
        list(open_source(write(tmp_path / "big.bag", "ros1", big)).frames())


def test_ambiguous_and_missing_topics(tmp_path):
    z = np.zeros((H, W, 3), np.uint8)
    d = np.zeros((H, W), np.uint16)
    msgs = [("/a/image", IMAGE, T0, image(TS1, T0, "rgb8", z)), ("/b/image", IMAGE, T0, image(TS1, T0, "bgr8", z)),
            ("/a/depth", IMAGE, T0, image(TS1, T0, "16UC1", d)), ("/b/depth", IMAGE, T0, image(TS1, T0, "16UC1", d))]
    path = write(tmp_path / "amb.bag", "ros1", msgs)
    with pytest.raises(InputError, match="several colour image topics: /a/image, /b/image; choose one with --color-topic"):
        list(open_source(path).frames())
    with pytest.raises(InputError, match="several depth image topics: /a/depth, /b/depth"):
        list(open_source(path, SourceOptions(color_topic="/a/image")).frames())
    f = next(open_source(path, SourceOptions(color_topic="a/image", depth_topic="/b/depth")).frames())
    assert f.depth is not None
    assert next(open_source(path, SourceOptions(color_topic="/a/image", depth_topic="none")).frames()).depth is None
    with pytest.raises(InputError, match=r"no topic '/x' in this recording \(wanted an image topic\)"):
        open_source(path, SourceOptions(color_topic="/x")).plan()
    assert open_source(path).info()["problem"].startswith("several colour image topics")


def test_not_a_bag_and_damaged_mcap(tmp_path):
    mcap_as_bag = write(tmp_path / "log.mcap", "mcap-ros1", rgbd_messages(TS1, n=1)[0])
    fake = tmp_path / "fake.bag"
    fake.write_bytes(mcap_as_bag.read_bytes())
    with pytest.raises(InputError, match=r"fake\.bag: this is an MCAP file, not a ROS1 bag: rename it to \.mcap"):
        open_source(fake)
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"\x89MCAP0\n\x01" + b"\0" * 64)
    with pytest.raises(InputError, match=r"bad\.mcap: not an MCAP file or damaged: bad magic"):
        open_source(bad)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(mcap_as_bag.read_bytes()[:-200])  # footer and summary lost
    try:
        frames = list(open_source(cut).frames())
    except InputError as err:
        assert "cut.mcap" in str(err)
    else:
        assert len(frames) <= 1


# -- the real recordings in ../shared/data/bags -------------------------------------------------------------------

REALSENSE = "ros1/librealsense_single_depth_color_640x480.bag"


def test_realsense_rgbd_frame(shared_data):
    path = shared_data / "bags" / REALSENSE
    src = open_source(path)
    # colour at 360.7135 s, depth at 360.8151 s and 360.9818 s (header stamps): none within the default 20 ms
    (frame,) = list(src.frames())
    assert frame.depth is None and src.unpaired == 1 and frame.color.shape == (480, 640, 3)
    with pytest.raises(InputError, match="the nearest is 101.6 ms away"):
        list(open_source(path, SourceOptions(require_depth=True)).frames())
    (frame,) = list(open_source(path, SourceOptions(max_dt_s=0.15, require_depth=True)).frames())
    assert frame.key == "/device_0/sensor_1/Color_0/image/data@360713523000" and frame.frame_id == "0"
    assert frame.color.shape == (480, 640, 3) and frame.depth.shape == (480, 640)
    from rosbags.highlevel import AnyReader

    with AnyReader([path]) as reader:  # the nearer of the two mono16 depth messages, in millimetres
        conn = next(c for c in reader.connections if c.topic == "/device_0/sensor_0/Depth_0/image/data")
        first = reader.deserialize(next(reader.messages([conn]))[2], conn.msgtype)
    mm = np.frombuffer(first.data, "<u2").reshape(480, 640)
    # Depth_0 is another camera than Color_0: its depth is registered into the colour camera with the recording's
    # extrinsics (Depth_0/tf/0, Color_0/tf/0), and the frame carries Color_0's intrinsics
    from harvestcli.core.geometry.registration import register_depth
    from harvestcli.core.geometry.transforms import transform_from_pq_xyzw
    from harvestcli.core.io.recording.image_msgs import intrinsics_from_info

    with AnyReader([path]) as reader:
        conn = next(c for c in reader.connections if c.topic == "/device_0/sensor_0/Depth_0/info/camera_info")
        depth_intr = intrinsics_from_info(reader.deserialize(next(reader.messages([conn]))[2], conn.msgtype))
    T = transform_from_pq_xyzw([0.01431131362915039, 0.000602306448854506, 0.000610804301686585],
                               [-5.319880231421298e-05, 0.0064634308469817235, 0.005154853722821664, 0.9999658465385437])
    expected = register_depth(mm.astype(np.float32) * np.float32(0.001), depth_intr, frame.intrinsics, T)
    assert np.allclose(frame.depth, expected, atol=1e-6)
    assert 0.2 < float(np.median(frame.depth[frame.depth > 0])) < 5.0
    assert frame.intrinsics.fx == pytest.approx(613.2, abs=0.1) and frame.intrinsics.width == 640
    assert frame.intrinsics.distortion_model == "Brown Conrady"
    meta = src.info()
    assert meta["rgbd"]["depth_topic"] == "/device_0/sensor_0/Depth_0/image/data"
    assert meta["rgbd"]["first_stamp_dt_s"] == pytest.approx(0.1016, abs=1e-4)
    assert len(meta["topics"]) == 70 and meta["message_count"] == 135


@pytest.mark.parametrize("rel, topic, size, fx", [
    ("ros1/fiducials_aruco_images.bag", "/raspicam_node/image/compressed", (1280, 960), 1014.34),
    ("ros1/fiducials_board_611.bag", "raspicam_node/camera/image/compressed", (1280, 720), 1276.70),
])
def test_fiducials_jpeg_with_camera_info(shared_data, rel, topic, size, fx):
    (frame,) = list(open_source(shared_data / "bags" / rel).frames())
    assert frame.topic == topic and frame.size_wh == size and frame.depth is None
    assert frame.intrinsics.fx == pytest.approx(fx, abs=0.01) and frame.intrinsics.width == size[0]
    assert frame.frame_id == "raspicam" and frame.color.std() > 10


@pytest.mark.parametrize("rel, counts", [
    ("ros1/rosbagjs_example-lz4.bag", {"/tf": 2688, "/turtle1/pose": 1344, "/rosout": 10}),
    ("ros2_db3/rosbag2_talker", {"/topic": 10, "/rosout": 10, "/parameter_events": 0}),
    ("ros2_db3/rosbag2_talker/talker.db3", {"/topic": 10}),
    ("ros2_mcap/rosbag2_talker_mcap", {"/topic": 10, "/rosout": 10}),
    ("ros2_mcap/rosbag2_talker_mcap/talker.mcap", {"/topic": 10, "/rosout": 10}),
    ("ros2_db3/rosbag2_reindex_multiple_files_no_metadata", {"/chatter": 3177}),
])
def test_real_recordings_without_images(shared_data, rel, counts):
    src = open_source(shared_data / "bags" / rel)
    meta = src.info()
    got = {t["topic"]: t["count"] for t in meta["topics"]}
    assert {k: got[k] for k in counts} == counts
    assert meta["problem"].startswith("no image topic") and meta["rgbd"] is None
    with pytest.raises(InputError, match=r"no image topic .*; topics: .*" + list(counts)[0]):
        list(src.frames())


@pytest.mark.parametrize("rel, problem", [
    ("ros1/rosbagjs_empty-file.bag", "empty file (0 bytes), not a ROS1 bag"),
    ("ros2_db3/rosbag2_empty_bag", "empty ROS2 bag: it holds no messages"),
    ("ros2_db3/rosbag2_empty_bag/empty_bag_0.db3", "empty ROS2 bag: it holds no messages"),
    ("mcap/keelson_test_empty.mcap", "empty MCAP log: it holds no channels"),
    ("mcap/keelson_klog_2024-05-15_crlf_damaged.mcap", "not an MCAP file or damaged: bad magic"),
])
def test_real_bad_recordings(shared_data, rel, problem):
    path = shared_data / "bags" / rel
    with pytest.raises(InputError) as err:
        open_source(path)
    assert err.value.path == str(path) and problem in err.value.problem


def test_folder_with_one_mcap_log_and_no_metadata(tmp_path):
    (tmp_path / "logs").mkdir()
    msgs, colors, _ = rgbd_messages(TS2, n=2)
    write(tmp_path / "logs" / "only.mcap", "mcap-ros2", msgs)
    src = open_source(tmp_path / "logs")
    assert src.kind == "mcap" and np.array_equal(next(src.frames()).color, colors[0])
