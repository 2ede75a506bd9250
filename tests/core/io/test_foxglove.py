"""core.io.foxglove.FoxgloveMcapWriter: what it writes reads back (mcap's reader and our own sources), and the
scene writers of model-fruits, build-octree and plan go through it with their own schemas."""

import base64
import json

import numpy as np
import pytest

from harvestcli.core.errors import UsageError


def _read(path):
    from mcap.reader import make_reader

    with open(path, "rb") as fh:
        reader = make_reader(fh)
        header = reader.get_header()
        summary = reader.get_summary()
        msgs = list(reader.iter_messages())
    return header, summary, msgs


def test_writer_round_trip_registry_and_explicit_schemas(tmp_path):
    from harvestcli.core.io.writers import foxglove as fx

    rgb = np.random.default_rng(0).integers(0, 255, (6, 8, 3), dtype=np.uint8)
    own = {"title": "test.Thing", "type": "object", "properties": {"n": {"type": "integer"}}}
    path = tmp_path / "log.mcap"
    with fx.FoxgloveMcapWriter(path, library="harvestcli test") as log:
        for k in range(2):
            t = 1_000_000_000 * (k + 1) + 7
            log.write("/cam", fx.raw_image(rgb, stamp_ns=t, frame_id="camera"), schema_name="foxglove.RawImage",
                      stamp_ns=t)
            log.write("/thing", {"n": k, "timestamp": t}, schema_name="test.Thing", stamp_ns=t, schema=own)
        log.channel("/empty", "test.Thing", schema=own)
    assert log.messages == 4 and sorted(p.name for p in tmp_path.iterdir()) == ["log.mcap"]  # no temporary left
    header, summary, msgs = _read(path)
    assert header.library == "harvestcli test"
    schemas = {s.name: s for s in summary.schemas.values()}
    assert json.loads(schemas["test.Thing"].data) == own and schemas["test.Thing"].encoding == "jsonschema"
    assert json.loads(schemas["foxglove.RawImage"].data) == fx.JSON_SCHEMAS["foxglove.RawImage"]
    assert {c.topic for c in summary.channels.values()} == {"/cam", "/thing", "/empty"}
    assert all(c.message_encoding == "json" for c in summary.channels.values())
    by_topic = {}
    for _schema, channel, message in msgs:
        by_topic.setdefault(channel.topic, []).append(message)
    cam, thing = by_topic["/cam"], by_topic["/thing"]
    assert [m.sequence for m in cam] == [0, 1] and [m.log_time for m in thing] == [1_000_000_007, 2_000_000_007]
    img = json.loads(cam[1].data)
    assert img["timestamp"] == {"sec": 2, "nsec": 7} and (img["width"], img["height"], img["step"]) == (8, 6, 24)
    assert np.array_equal(np.frombuffer(base64.b64decode(img["data"]), np.uint8).reshape(6, 8, 3), rgb)
    assert [json.loads(m.data)["n"] for m in thing] == [0, 1]


def test_images_read_back_through_our_sources(tmp_path):
    from harvestcli.core.io.sources import open_source
    from harvestcli.core.io.writers import foxglove as fx

    frames = [np.full((4, 6, 3), 40 * k, np.uint8) for k in range(3)]
    path = tmp_path / "images.mcap"
    with fx.FoxgloveMcapWriter(path) as log:
        for k, rgb in enumerate(frames):
            t = 10 + k
            log.write("/camera/image", fx.compressed_image(rgb, stamp_ns=t, frame_id="c", fmt="png"),
                      schema_name="foxglove.CompressedImage", stamp_ns=t)
    got = list(open_source(path).frames())
    assert [f.stamp_ns for f in got] == [10, 11, 12]
    assert all(np.array_equal(f.color, rgb) for f, rgb in zip(got, frames))
    assert got[0].key == "/camera/image@10"


def test_nan_refused_on_request_and_aborted_log_leaves_nothing(tmp_path):
    from harvestcli.core.io.writers import foxglove as fx

    assert json.loads(fx.to_json_bytes({"x": float("nan")}).replace(b"NaN", b"null")) == {"x": None}
    with pytest.raises(ValueError):
        fx.to_json_bytes({"x": float("inf")}, allow_nan=False)
    path = tmp_path / "bad.mcap"
    with pytest.raises(ValueError):
        with fx.FoxgloveMcapWriter(path, allow_nan=False) as log:
            log.write("/t", {"x": float("nan")}, schema_name="foxglove.ImageAnnotations", stamp_ns=0)
    assert list(tmp_path.iterdir()) == []
    with fx.FoxgloveMcapWriter(tmp_path / "ok.mcap") as log:
        log.write("/t", fx.image_annotations(), schema_name="foxglove.ImageAnnotations", stamp_ns=0)
        with pytest.raises(UsageError, match="already carries"):
            log.channel("/t", "foxglove.RawImage")


def test_scene_writers_use_their_own_schemas(tmp_path):
    from harvestcli.core.fruits import export
    from harvestcli.core.octree import workspace
    from harvestcli.core.planning import scene
    from harvestcli.core.planning.collision import Obstacles

    w = export.SceneWriter(tmp_path / "fruits.mcap")  # no frames: the channel is there all the same
    w.close()
    workspace.write_scene_mcap(tmp_path / "octree.mcap", [])
    doc = {"frame_id": "base", "picks": []}
    obstacles = Obstacles(ids=(0,), classes=("branch",), min_m=[[0, 0, 0]], max_m=[[0.1, 0.2, 0.3]])
    scene.write_scene_mcap(tmp_path / "plan.mcap", doc, obstacles, stamp_ns=5)
    for name, topic, schema, n in (("fruits", export.SCENE_TOPIC, export._schema(), 0),
                                   ("octree", "/harvest/octree", workspace.SCENE_UPDATE_SCHEMA, 0),
                                   ("plan", scene.TOPIC, scene.scene_update_schema(), 1)):
        header, summary, msgs = _read(tmp_path / f"{name}.mcap")
        (s,) = summary.schemas.values()
        (c,) = summary.channels.values()
        assert (s.name, c.topic, c.message_encoding) == ("foxglove.SceneUpdate", topic, "json"), name
        assert json.loads(s.data) == schema, name
        assert len(msgs) == n, name
    msg = json.loads(msgs[0][2].data)
    assert msg == json.loads(json.dumps(scene.scene_update(doc, obstacles, stamp_ns=5)))
    assert msgs[0][2].log_time == 5
