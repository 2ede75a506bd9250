"""The recording writers, checked with the libraries' own readers (rosbags AnyReader, mcap), not harvest's."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest

from harvestcli.core.errors import UsageError
from harvestcli.core.io.writers.encoders import COLOR_ENCODINGS, bayer_mosaic, encode_color, encode_depth
from harvestcli.core.io.writers.foxglove_proto import foxglove_file_descriptor_set
from harvestcli.core.io.writers.recording import StampedTransform, write_recording
from harvestcli.core.records import CameraIntrinsics, Frame

W, H = 8, 6
T0 = 1_700_000_000_123_456_789
K = CameraIntrinsics(fx=20.0, fy=21.0, cx=3.5, cy=2.5, width=W, height=H, distortion=(0.1, -0.01, 0.0, 0.0, 0.0))


def make_frames(n: int = 3, *, depth: bool = True, intrinsics: bool = True) -> list[Frame]:
    rng = np.random.default_rng(7)
    out = []
    for i in range(n):
        color = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
        d = rng.integers(1, 4000, (H, W)).astype(np.float32) * np.float32(0.001) if depth else None
        out.append(Frame(key=f"f{i}", stamp_ns=T0 + i * 50_000_000, color=color, depth=d,
                         intrinsics=K if intrinsics else None, frame_id="" if i else "cam"))
    return out


def read_rosbag(path):
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    msgs = []
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
        for conn, stamp, raw in reader.messages():
            msgs.append((conn.topic, conn.msgtype, stamp, reader.deserialize(raw, conn.msgtype)))
    return msgs


# --- pixel payloads ---------------------------------------------------------------------------------------------


def test_encode_color_raw_layouts():
    rgb = make_frames(1)[0].color
    assert encode_color(rgb, "rgb8").data == rgb.tobytes()
    assert encode_color(rgb, "bgr8").data == rgb[..., ::-1].tobytes()
    assert encode_color(rgb, "8UC3").data == rgb[..., ::-1].tobytes()
    rgba = np.frombuffer(encode_color(rgb, "rgba8").data, np.uint8).reshape(H, W, 4)
    assert (rgba[..., :3] == rgb).all() and (rgba[..., 3] == 255).all()
    bgra = np.frombuffer(encode_color(rgb, "bgra8").data, np.uint8).reshape(H, W, 4)
    assert (bgra[..., :3] == rgb[..., ::-1]).all() and (bgra[..., 3] == 255).all()
    p = encode_color(rgb, "mono8")
    assert (p.step, len(p.data)) == (W, W * H)
    assert encode_color(rgb, "rgba8").step == 4 * W


@pytest.mark.parametrize(
    ("pattern", "tile"),
    [("rggb", ((0, 1), (1, 2))), ("bggr", ((2, 1), (1, 0))), ("gbrg", ((1, 2), (0, 1))), ("grbg", ((1, 0), (2, 1)))],
)
def test_bayer_mosaic_tiles(pattern, tile):
    rgb = make_frames(1)[0].color
    mosaic = bayer_mosaic(rgb, pattern)
    for dy in (0, 1):
        for dx in (0, 1):
            assert (mosaic[dy::2, dx::2] == rgb[dy::2, dx::2, tile[dy][dx]]).all()
    assert encode_color(rgb, f"bayer_{pattern}8").data == mosaic.tobytes()


def test_encode_compressed_color_formats():
    import cv2

    rgb = make_frames(1)[0].color
    png = encode_color(rgb, "png")
    assert png.compressed and png.format == "rgb8; png compressed bgr8"
    back = cv2.cvtColor(cv2.imdecode(np.frombuffer(png.data, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    assert (back == rgb).all()
    assert encode_color(rgb, "jpeg", legacy_format=True).format == "jpeg"
    assert encode_color(rgb, "jpeg").data[:3] == b"\xff\xd8\xff"


def test_encode_depth_forms():
    import cv2

    depth = make_frames(1)[0].depth
    mm = np.rint(depth * 1000).astype(np.uint16)
    assert encode_depth(depth, "16UC1").data == mm.tobytes()
    assert encode_depth(depth, "mono16").encoding == "mono16"
    assert encode_depth(depth, "32FC1").data == depth.astype("<f4").tobytes()
    p = encode_depth(depth, "compressedDepth")
    assert p.format == "16UC1; compressedDepth png"
    fmt, a, b = struct.unpack("<iff", p.data[:12])
    assert (fmt, a, b) == (0, 0.0, 0.0)
    assert (cv2.imdecode(np.frombuffer(p.data[12:], np.uint8), cv2.IMREAD_UNCHANGED) == mm).all()
    depth = np.clip(depth, np.float32(0.3), None)  # nearer than ~0.16 m overflows its uint16 inverse depth
    q = encode_depth(depth, "compressedDepth-32FC1")
    _, a, b = struct.unpack("<iff", q.data[:12])
    inv = cv2.imdecode(np.frombuffer(q.data[12:], np.uint8), cv2.IMREAD_UNCHANGED).astype(np.float32)
    back = np.float32(a) / (inv - np.float32(b))
    assert np.allclose(back, depth, rtol=0.02)  # inverse-depth quantisation is lossy by design


# --- bags -------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("fmt", "name"), [("ros1", "x.bag"), ("ros2", "x"), ("ros2-mcap", "x")])
def test_bag_topics_stamps_and_fields(tmp_path, fmt, name):
    frames = make_frames()
    T = np.eye(4)
    T[:3, 3] = [0.1, 0.2, 0.3]
    T[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]  # 90 degrees about z
    tf = [[StampedTransform(parent_frame_id="base", child_frame_id="cam", T_parent_child=T)]] * len(frames)
    written = write_recording(tmp_path / name, frames, format=fmt, transforms=tf)
    assert written.frames == 3
    assert written.topics["/camera/color/image_raw"] == {"type": "sensor_msgs/msg/Image", "count": 3}
    msgs = read_rosbag(tmp_path / name)
    by_topic: dict[str, list] = {}
    for topic, msgtype, stamp, msg in msgs:
        by_topic.setdefault(topic, []).append((msgtype, stamp, msg))
    assert set(by_topic) == {"/camera/color/image_raw", "/camera/aligned_depth_to_color/image_raw",
                             "/camera/color/camera_info", "/camera/aligned_depth_to_color/camera_info", "/tf"}
    for i, (msgtype, stamp, msg) in enumerate(by_topic["/camera/color/image_raw"]):
        assert msgtype == "sensor_msgs/msg/Image"
        assert stamp == frames[i].stamp_ns
        assert msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec == frames[i].stamp_ns
        assert msg.header.frame_id == ("cam" if i == 0 else "camera_color_optical_frame")
        assert (msg.encoding, msg.width, msg.height, msg.step) == ("rgb8", W, H, 3 * W)
        assert bytes(msg.data) == frames[i].color.tobytes()
    _, _, depth = by_topic["/camera/aligned_depth_to_color/image_raw"][1]
    assert depth.encoding == "16UC1"
    assert (np.frombuffer(bytes(depth.data), "<u2").reshape(H, W) == np.rint(frames[1].depth * 1000)).all()
    _, _, info = by_topic["/camera/color/camera_info"][0]
    k = getattr(info, "k", None)
    k = info.K if k is None else k
    assert list(k) == [20.0, 0.0, 3.5, 0.0, 21.0, 2.5, 0.0, 0.0, 1.0]
    assert (info.width, info.height, info.distortion_model) == (W, H, "plumb_bob")
    _, _, tfm = by_topic["/tf"][0]
    t = tfm.transforms[0]
    assert (t.header.frame_id, t.child_frame_id) == ("base", "cam")
    assert (t.transform.translation.x, t.transform.translation.y, t.transform.translation.z) == (0.1, 0.2, 0.3)
    q = t.transform.rotation
    assert np.allclose([q.x, q.y, q.z, q.w], [0, 0, np.sqrt(0.5), np.sqrt(0.5)])


def test_ros1_bag_chunk_compression_and_old_type_names(tmp_path):
    from rosbags.rosbag1 import Reader

    write_recording(tmp_path / "x.bag", make_frames(), format="ros1", chunk_compression="lz4")
    with Reader(tmp_path / "x.bag") as reader:
        assert {c.msgtype for c in reader.connections} == {"sensor_msgs/msg/Image", "sensor_msgs/msg/CameraInfo"}
        assert reader.message_count == 12
    assert b"sensor_msgs/Image" in (tmp_path / "x.bag").read_bytes()  # ROS1 spelling on disk
    assert b"compression=lz4" in (tmp_path / "x.bag").read_bytes()


@pytest.mark.parametrize("storage", ["ros2", "ros2-mcap"])
@pytest.mark.parametrize("compression", ["zstd", "lz4"])
def test_ros2_per_message_compression(tmp_path, storage, compression):
    import yaml

    frames = make_frames(2)
    write_recording(tmp_path / "bag", frames, format=storage, message_compression=compression)
    meta = yaml.safe_load((tmp_path / "bag" / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["compression_format"] == compression
    assert meta["compression_mode"] == "MESSAGE"  # as rosbag2's C++ writer spells it
    storage_file = tmp_path / "bag" / meta["relative_file_paths"][0]
    assert storage_file.suffix == (".mcap" if storage == "ros2-mcap" else ".db3")
    # The stored payloads are compressed: decompress one by hand and decode it.
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    if compression == "zstd":
        import zstandard

        def decompress(b):
            return zstandard.ZstdDecompressor().decompress(b)
    else:
        import lz4.frame

        decompress = lz4.frame.decompress
    typestore = get_typestore(Stores.ROS2_HUMBLE)
    meta_copy = (tmp_path / "bag" / "metadata.yaml").read_text()
    (tmp_path / "bag" / "metadata.yaml").write_text(
        meta_copy.replace(f"compression_format: {compression}", "compression_format: ''")
        .replace("compression_mode: MESSAGE", "compression_mode: ''"))
    with Reader(tmp_path / "bag") as reader:
        conns = [c for c in reader.connections if c.topic == "/camera/color/image_raw"]
        raws = [raw for _, _, raw in reader.messages(connections=conns)]
    assert len(raws) == 2
    msg = typestore.deserialize_cdr(decompress(raws[1]), "sensor_msgs/msg/Image")
    assert bytes(msg.data) == frames[1].color.tobytes()


def test_zstd_message_bag_reads_with_rosbags(tmp_path):
    """rosbags itself decompresses zstd message-mode bags: the metadata we rewrite stays valid."""
    frames = make_frames(2)
    write_recording(tmp_path / "bag", frames, format="ros2-mcap", message_compression="zstd")
    msgs = [m for t, _, _, m in read_rosbag(tmp_path / "bag") if t == "/camera/color/image_raw"]
    assert [bytes(m.data) for m in msgs] == [f.color.tobytes() for f in frames]


# --- plain MCAP -------------------------------------------------------------------------------------------------


def read_mcap(path):
    from mcap.reader import make_reader

    with open(path, "rb") as fh:
        reader = make_reader(fh)
        header = reader.get_header()
        return header.profile, [(s, c, m) for s, c, m in reader.iter_messages()]


@pytest.mark.parametrize(
    ("encoding", "profile", "schema_encoding", "message_encoding", "image_schema"),
    [
        ("ros1", "ros1", "ros1msg", "ros1", "sensor_msgs/Image"),
        ("ros2", "ros2", "ros2msg", "cdr", "sensor_msgs/msg/Image"),
        ("foxglove-json", "", "jsonschema", "json", "foxglove.RawImage"),
        ("foxglove-protobuf", "", "protobuf", "protobuf", "foxglove.RawImage"),
    ],
)
def test_plain_mcap_schemas(tmp_path, encoding, profile, schema_encoding, message_encoding, image_schema):
    frames = make_frames(2)
    write_recording(tmp_path / "x.mcap", frames, format="mcap", mcap_encoding=encoding, chunk_compression="lz4")
    got_profile, msgs = read_mcap(tmp_path / "x.mcap")
    assert got_profile == profile
    images = [(s, c, m) for s, c, m in msgs if c.topic == "/camera/color/image_raw"]
    assert [m.log_time for _, _, m in images] == [f.stamp_ns for f in frames]
    schema, channel, _ = images[0]
    assert (schema.name, schema.encoding, channel.message_encoding) == (image_schema, schema_encoding, message_encoding)


def test_foxglove_json_message_fields(tmp_path):
    import base64

    frames = make_frames(1)
    write_recording(tmp_path / "x.mcap", frames, format="mcap", mcap_encoding="foxglove-json")
    _, msgs = read_mcap(tmp_path / "x.mcap")
    by_topic = {c.topic: json.loads(m.data) for _, c, m in msgs}
    img = by_topic["/camera/color/image_raw"]
    assert img["timestamp"] == {"sec": T0 // 10**9, "nsec": T0 % 10**9}
    assert (img["encoding"], img["width"], img["height"], img["step"], img["frame_id"]) == ("rgb8", W, H, 3 * W, "cam")
    assert base64.b64decode(img["data"]) == frames[0].color.tobytes()
    cal = by_topic["/camera/color/camera_info"]
    assert cal["K"] == [20.0, 0.0, 3.5, 0.0, 21.0, 2.5, 0.0, 0.0, 1.0]


# Field numbers of Foxglove's published schemas/proto/foxglove/*.proto.
FOXGLOVE_FIELDS = {
    "foxglove.RawImage": {"timestamp": 1, "frame_id": 7, "width": 2, "height": 3, "encoding": 4, "step": 5, "data": 6},
    "foxglove.CompressedImage": {"timestamp": 1, "frame_id": 4, "data": 2, "format": 3},
    "foxglove.CameraCalibration": {"timestamp": 1, "frame_id": 9, "width": 2, "height": 3, "distortion_model": 4,
                                   "D": 5, "K": 6, "R": 7, "P": 8},
    "foxglove.FrameTransforms": {"transforms": 1},
    "foxglove.FrameTransform": {"timestamp": 1, "parent_frame_id": 2, "child_frame_id": 3, "translation": 4,
                                "rotation": 5},
}


@pytest.mark.parametrize("type_name", ["foxglove.RawImage", "foxglove.CompressedImage", "foxglove.CameraCalibration",
                                       "foxglove.FrameTransforms"])
def test_foxglove_descriptor_sets(type_name):
    from google.protobuf import descriptor_pb2, descriptor_pool

    fds = descriptor_pb2.FileDescriptorSet.FromString(foxglove_file_descriptor_set(type_name))
    pool = descriptor_pool.DescriptorPool()
    for f in fds.file:  # dependencies come first, as MCAP readers expect
        pool.Add(f)
    desc = pool.FindMessageTypeByName(type_name)
    assert {f.name: f.number for f in desc.fields} == FOXGLOVE_FIELDS[type_name]
    if type_name == "foxglove.FrameTransforms":
        inner = pool.FindMessageTypeByName("foxglove.FrameTransform")
        assert {f.name: f.number for f in inner.fields} == FOXGLOVE_FIELDS["foxglove.FrameTransform"]


def test_foxglove_protobuf_messages_decode(tmp_path):
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    frames = make_frames(1)
    write_recording(tmp_path / "x.mcap", frames, format="mcap", mcap_encoding="foxglove-protobuf",
                    color_encoding="jpeg", transforms=lambda f: [("base", "cam", np.eye(4))])
    _, msgs = read_mcap(tmp_path / "x.mcap")
    decoded = {}
    for schema, channel, message in msgs:
        pool = descriptor_pool.DescriptorPool()
        for f in descriptor_pb2.FileDescriptorSet.FromString(schema.data).file:
            pool.Add(f)
        cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))
        decoded[channel.topic] = cls.FromString(message.data)
    img = decoded["/camera/color/image_raw/compressed"]
    assert img.format == "jpeg" and img.frame_id == "cam" and img.data[:3] == b"\xff\xd8\xff"
    assert img.timestamp.seconds * 10**9 + img.timestamp.nanos == T0
    depth = decoded["/camera/aligned_depth_to_color/image_raw"]
    assert (depth.encoding, depth.width, depth.height, depth.step) == ("16UC1", W, H, 2 * W)
    assert list(decoded["/camera/color/camera_info"].K) == [20.0, 0.0, 3.5, 0.0, 21.0, 2.5, 0.0, 0.0, 1.0]
    tf = decoded["/tf"].transforms[0]
    assert (tf.parent_frame_id, tf.child_frame_id, tf.rotation.w) == ("base", "cam", 1.0)


# --- options and errors -----------------------------------------------------------------------------------------


def test_compressed_topics_default_to_image_transport_names(tmp_path):
    written = write_recording(tmp_path / "x.bag", make_frames(1), format="ros1", color_encoding="png",
                              depth_encoding="compressedDepth")
    assert set(written.topics) >= {"/camera/color/image_raw/compressed",
                                   "/camera/aligned_depth_to_color/image_raw/compressedDepth"}
    assert written.topics["/camera/color/image_raw/compressed"]["type"] == "sensor_msgs/msg/CompressedImage"


def test_depth_offset_missing_depth_and_no_info(tmp_path):
    frames = make_frames(2, intrinsics=False)
    frames[1] = Frame(key="f1", stamp_ns=frames[1].stamp_ns, color=frames[1].color)  # no depth
    written = write_recording(tmp_path / "x", frames, format="ros2", depth_stamp_offset_ns=7_000_000)
    assert written.topics["/camera/aligned_depth_to_color/image_raw"]["count"] == 1
    assert "/camera/color/camera_info" not in written.topics
    stamps = {t: s for t, _, s, _ in read_rosbag(tmp_path / "x") if "depth" in t}
    assert stamps == {"/camera/aligned_depth_to_color/image_raw": T0 + 7_000_000}


def test_streams_a_generator_and_counts(tmp_path):
    def gen():
        yield from make_frames(4, depth=False)

    written = write_recording(tmp_path / "x.mcap", gen(), format="mcap", depth_encoding=None)
    assert written.frames == 4 and written.start_ns == T0 and written.end_ns == T0 + 150_000_000
    assert set(written.topics) == {"/camera/color/image_raw", "/camera/color/camera_info"}


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"format": "rosbag"}, "unknown recording format"),
        ({"format": "ros1", "color_encoding": "yuv422"}, "unsupported colour encoding"),
        ({"format": "ros1", "depth_encoding": "16UC3"}, "unsupported depth encoding"),
        ({"format": "ros1", "message_compression": "zstd"}, "ROS2 bags"),
        ({"format": "ros2", "message_compression": "bz2"}, "message_compression must be"),
        ({"format": "ros2", "chunk_compression": "lz4"}, "does not apply"),
        ({"format": "mcap", "mcap_encoding": "cbor"}, "unknown mcap_encoding"),
        ({"format": "mcap", "mcap_encoding": "foxglove-json", "depth_encoding": "compressedDepth"}, "compressedDepth"),
    ],
)
def test_bad_options(tmp_path, kwargs, match):
    with pytest.raises(UsageError, match=match):
        write_recording(tmp_path / "x", make_frames(1), **kwargs)
    assert list(tmp_path.iterdir()) == []


def test_existing_path_and_overwrite(tmp_path):
    write_recording(tmp_path / "x", make_frames(1), format="ros2")
    with pytest.raises(UsageError, match="exists already"):
        write_recording(tmp_path / "x", make_frames(1), format="ros2")
    write_recording(tmp_path / "x", make_frames(2), format="ros2", overwrite=True)
    assert len([m for m in read_rosbag(tmp_path / "x") if m[0] == "/camera/color/image_raw"]) == 2


def test_failure_midway_leaves_nothing(tmp_path):
    def gen():
        yield from make_frames(2)
        raise RuntimeError("camera unplugged")

    for fmt, name in (("ros1", "x.bag"), ("ros2-mcap", "y"), ("mcap", "z.mcap")):
        with pytest.raises(RuntimeError, match="unplugged"):
            write_recording(tmp_path / name, gen(), format=fmt)
    assert list(tmp_path.iterdir()) == []


def test_every_color_encoding_writes(tmp_path):
    for i, enc in enumerate(COLOR_ENCODINGS):
        written = write_recording(tmp_path / f"{i}.mcap", make_frames(1, depth=False), format="mcap", color_encoding=enc)
        assert written.frames == 1


@pytest.mark.parametrize(("fmt", "name"), [("ros1", "x.bag"), ("ros2-mcap", "y"), ("mcap", "z.mcap")])
def test_memory_stays_flat(tmp_path, fmt, name):
    """Writing streams: peak Python memory does not grow with the number of frames (~100 kB each here)."""
    import tracemalloc

    rng = np.random.default_rng(1)
    color = rng.integers(0, 256, (120, 160, 3), dtype=np.uint8)
    depth = rng.integers(1, 4000, (120, 160)).astype(np.float32) * np.float32(0.001)

    def gen(n):
        for i in range(n):
            yield Frame(key=f"f{i}", stamp_ns=T0 + i * 10_000_000, color=color, depth=depth)

    write_recording(tmp_path / ("warm" + name), gen(2), format=fmt)  # imports and type stores outside the trace
    peaks = []
    for n, sub in ((15, "a"), (60, "b")):
        (tmp_path / sub).mkdir()
        tracemalloc.start()
        write_recording(tmp_path / sub / name, gen(n), format=fmt)
        peaks.append(tracemalloc.get_traced_memory()[1])
        tracemalloc.stop()
    # 60 frames are ~6 MB of messages; buffering them would show. Chunks of ~1 MB are expected.
    assert peaks[1] < peaks[0] + 1_000_000 and peaks[1] < 4_000_000, peaks
