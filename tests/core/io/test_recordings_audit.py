"""Field-audit defects in opening recordings (issue #23): hostile bags built here with rosbags' and mcap's writers."""

from __future__ import annotations

import os
import shutil
import sqlite3
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from harvestcli.core.errors import InputError
from harvestcli.core.io.sources import open_source

pytest.importorskip("rosbags")
pytest.importorskip("mcap")

from tests.core.io.test_recordings import IMAGE, INFO, MS, T0, TS1, TS2, image, info, rgbd_messages, write  # noqa: E402


def _old_names(text: str) -> str:
    return text.replace("sensor_msgs/msg/", "sensor_msgs/")


def _rename_mcap_schemas(src: Path, dst: Path) -> None:
    """Copy an MCAP file with its schemas named the old way (`sensor_msgs/Image`), as older rosbag2 writers did."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    with open(src, "rb") as fh, open(dst, "wb") as out:
        w = Writer(out)
        w.start(profile="ros2", library="old rosbag2")
        schemas, channels = {}, {}
        for schema, ch, msg in make_reader(fh).iter_messages():
            if ch.id not in channels:
                if schema.id not in schemas:
                    schemas[schema.id] = w.register_schema(_old_names(schema.name), schema.encoding, schema.data)
                channels[ch.id] = w.register_channel(ch.topic, ch.message_encoding, schemas[schema.id], ch.metadata)
            w.add_message(channels[ch.id], log_time=msg.log_time, data=msg.data, publish_time=msg.publish_time)
        w.finish()


# -- 2: old type names (`sensor_msgs/Image`) and missing split files ---------------------------------------------

@pytest.mark.parametrize("storage", ["mcap", "mcap-metadata-only", "sqlite3"])
def test_old_type_names_read_as_the_typestore_names(tmp_path, storage):
    msgs, colors, depths = rgbd_messages(TS2, n=3)
    bag = write(tmp_path / "bag", "ros2" if storage == "sqlite3" else "ros2-mcap", msgs)
    meta = bag / "metadata.yaml"
    meta.write_text(_old_names(meta.read_text()))
    if storage == "mcap":  # the storage file names them the old way too
        (log,) = bag.glob("*.mcap")
        _rename_mcap_schemas(log, tmp_path / "old.mcap")
        shutil.move(tmp_path / "old.mcap", log)
    elif storage == "sqlite3":
        (db,) = bag.glob("*.db3")
        with sqlite3.connect(db) as con:
            con.execute("UPDATE topics SET type = replace(type, 'sensor_msgs/msg/', 'sensor_msgs/')")
    storage_file = next(p for p in bag.iterdir() if p.suffix in (".mcap", ".db3"))
    for source in (bag, storage_file):
        frames = list(open_source(source).frames())
        assert len(frames) == 3, source
        assert np.array_equal(frames[0].color, colors[0]) and frames[2].depth is not None
        assert frames[0].intrinsics is not None and frames[0].intrinsics.fx == 50.0


def test_missing_split_files_counted_and_first_named(tmp_path, run_cli):
    msgs, _, _ = rgbd_messages(TS2, n=1)
    bag = write(tmp_path / "x", "ros2-mcap", msgs)
    (log,) = bag.glob("*.mcap")
    names = [f"x_{i}.mcap" for i in range(12)]
    for name in names[:9]:
        shutil.copy(log, bag / name)
    log.unlink()
    meta = bag / "metadata.yaml"
    text = meta.read_text()
    head, rest = text.split("  relative_file_paths:\n", 1)
    rest = rest.split("\n", 1)[1]  # drop the one listed file
    meta.write_text(head + "  relative_file_paths:\n" + "".join(f"  - {n}\n" for n in names) + rest)
    code, _, err = run_cli("info", bag)
    assert code == 3
    assert err.strip().endswith("3 of 12 bag files listed in metadata.yaml are missing, first: x_9.mcap")
    assert err.count(str(tmp_path)) == 1 and len(err) < 200


# -- 3: service-event topics whose definitions rosbags cannot parse -----------------------------------------------

SRV_DEF = "=" * 80 + "\nSRV: example_interfaces/srv/AddTwoInts\nint64 a\nint64 b\n---\nint64 sum\n"
EVENT = "example_interfaces/srv/AddTwoInts_Event"


def _bag_with_service_events(path: Path, storage: str) -> Path:
    from rosbags.rosbag2 import StoragePlugin, Writer

    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    with Writer(path, version=9, storage_plugin=plugin) as w:
        conn_info = w.add_connection("/camera/camera_info", INFO, typestore=TS2)
        conn_image = w.add_connection("/camera/image_raw", IMAGE, typestore=TS2)
        conn_text = w.add_connection("/chatter", "std_msgs/msg/String", typestore=TS2)
        events = [w.add_connection(f"/{name}/_service_event", EVENT, msgdef=SRV_DEF, rihs01="RIHS01_" + "0" * 64)
                  for name in ("add_two_ints", "sub_two_ints")]
        w.write(conn_info, T0, TS2.serialize_cdr(info(TS2, T0, 50.0), INFO))
        for i in range(3):
            t = T0 + i * 100 * MS
            w.write(conn_image, t, TS2.serialize_cdr(image(TS2, t, "rgb8", np.full((6, 8, 3), i, np.uint8)), IMAGE))
            w.write(conn_text, t, TS2.serialize_cdr(TS2.types["std_msgs/msg/String"](data="hi"),
                                                    "std_msgs/msg/String"))
            for conn in events:
                w.write(conn, t, b"\x00\x01\x00\x00" + bytes(60))
    return path


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_service_event_topics_listed_and_skipped(tmp_path, run_cli, storage):
    bag = _bag_with_service_events(tmp_path / "bag", storage)
    for source in (bag, next(p for p in bag.iterdir() if p.suffix in (".mcap", ".db3"))):
        code, out, err = run_cli("info", source)
        assert code == 0, err
        for topic in ("/camera/camera_info", "/camera/image_raw", "/chatter", "/add_two_ints/_service_event",
                      "/sub_two_ints/_service_event"):
            assert topic in out
        note = next(line for line in out.splitlines() if line.startswith("note:"))
        assert "2 topics (/add_two_ints/_service_event, /sub_two_ints/_service_event) skipped" in note
        assert len(note) < 200 and "int64" not in out
        src = open_source(source)
        meta = src.info()
        assert len(meta["topics"]) == 5 and set(meta["undecodable"]) == {"/add_two_ints/_service_event",
                                                                         "/sub_two_ints/_service_event"}
        frames = list(src.frames())
        assert [int(f.color[0, 0, 0]) for f in frames] == [0, 1, 2] and frames[0].intrinsics.fx == 50.0


# -- 4: a long list of topics in a message ------------------------------------------------------------------------

def test_topic_list_in_a_message_is_capped(tmp_path, run_cli):
    from mcap.writer import Writer

    text = TS2.generate_msgdef("std_msgs/msg/String", ros_version=2)[0]
    path = tmp_path / "many.mcap"
    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start(profile="ros2", library="test")
        sid = w.register_schema("std_msgs/msg/String", "ros2msg", text.encode())
        for i in range(649):
            cid = w.register_channel(f"/sensor_{i:03d}/status", "cdr", sid)
            data = bytes(TS2.serialize_cdr(TS2.types["std_msgs/msg/String"](data="ok"), "std_msgs/msg/String"))
            w.add_message(cid, log_time=T0 + i, data=data, publish_time=T0 + i)
        w.finish()
    with pytest.raises(InputError) as err:
        open_source(path).plan()
    assert err.value.problem.startswith("no image topic") and err.value.problem.endswith(", and 629 more")
    assert "/sensor_019/status" in err.value.problem and "/sensor_020/status" not in err.value.problem
    assert len(str(err.value)) < 2000
    code, out, _ = run_cli("extract", path, "--out", tmp_path / "out")
    assert code == 3


# -- 5: a recording whose suffix says another kind ----------------------------------------------------------------

def test_recording_named_as_another_kind(tmp_path, run_cli):
    msgs, _, _ = rgbd_messages(TS2, n=1)
    bag = write(tmp_path / "db", "ros2", msgs)
    (db,) = bag.glob("*.db3")
    shutil.copy(db, tmp_path / "sqlite.bag")
    write(tmp_path / "log.mcap", "mcap-ros2", msgs)
    shutil.copy(tmp_path / "log.mcap", tmp_path / "mcap.bag")
    write(tmp_path / "ros1.bag", "ros1", rgbd_messages(TS1, n=1)[0])
    shutil.copy(tmp_path / "ros1.bag", tmp_path / "ros1.mcap")
    for name, says in [
        ("sqlite.bag", "this is a ROS2 SQLite bag file, not a ROS1 bag: rename it to .db3 (or pass the bag folder"),
        ("mcap.bag", "this is an MCAP file, not a ROS1 bag: rename it to .mcap"),
        ("ros1.mcap", "this is a ROS1 bag, not an MCAP file: rename it to .bag"),
    ]:
        code, _, err = run_cli("info", tmp_path / name)
        assert code == 3 and f"{name}: {says}" in err and len(err.strip().splitlines()) == 1, err
        assert "codec" not in err


# -- 11: FIFOs and other non-regular files ------------------------------------------------------------------------

@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="no FIFOs here")
@pytest.mark.parametrize("name", ["x.bag", "x.mcap", "x.db3", "x.jpg", "x.json"])
def test_fifo_refused_by_name_never_opened(tmp_path, name):
    fifo = tmp_path / name
    os.mkfifo(fifo)
    try:  # a subprocess with a timeout: were the FIFO opened, the test fails instead of hanging
        run = subprocess.run([sys.executable, "-m", "harvestcli", "info", str(fifo)], capture_output=True,
                             text=True, timeout=20, cwd=Path(__file__).resolve().parents[3])
    except subprocess.TimeoutExpired:
        pytest.fail(f"harvest info {name} (a FIFO) hung")
    assert run.returncode == 3, run.stderr
    assert run.stderr.strip().endswith(f"{name}: not a regular file (a FIFO)")


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="no FIFOs here")
def test_fifo_in_an_image_folder_is_named(tmp_path, run_cli):
    import cv2

    folder = tmp_path / "imgs"
    folder.mkdir()
    os.mkfifo(folder / "x.jpg")
    code, _, err = run_cli("info", folder)
    assert code == 3 and "folder holds no images" in err and "x.jpg: not a regular file (a FIFO)" in err
    cv2.imwrite(str(folder / "a.png"), np.zeros((4, 6, 3), np.uint8))
    code, out, err = run_cli("info", folder)
    assert code == 0 and "1 images" in out and "skipped: x.jpg: not a regular file (a FIFO)" in out
    src = open_source(folder)
    assert [f.key for f in src.frames()] == ["a.png"]
    assert src.info()["skipped"] == [{"file": "x.jpg", "problem": "not a regular file (a FIFO)"}]
