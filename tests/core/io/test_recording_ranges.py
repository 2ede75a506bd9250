"""--start/--end (and the --window units built on them) select colour frames by log time; the depth a frame at a
range's edge pairs with may be logged just outside the range, and must still pair, as in the whole recording."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from tests.commands.conftest import tree

SAMPLES = Path(__file__).resolve().parents[3] / "samples"
DEPTH = "/camera/aligned_depth_to_color/image_raw"


def _depth_logged_early(src: Path, dst: Path, *, early_ns: int) -> list[int]:
    """`src` (a ROS2 MCAP recording folder) copied to `dst` with each depth image logged `early_ns` before its
    colour frame (the header stamps unchanged, so they still pair); returns the colour log times."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    shutil.copytree(src, dst)
    colour = []
    with open(src / "recording.mcap", "rb") as f_in, open(dst / "recording.mcap", "wb") as f_out:
        reader = make_reader(f_in)
        writer = Writer(f_out)
        writer.start(profile="ros2")
        schemas, channels = {}, {}
        messages = []
        for schema, channel, message in reader.iter_messages():
            if schema.id not in schemas:
                schemas[schema.id] = writer.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channels:
                channels[channel.id] = writer.register_channel(channel.topic, channel.message_encoding,
                                                               schemas[schema.id], channel.metadata)
            shift = early_ns if channel.topic == DEPTH else 0
            if channel.topic == "/camera/color/image_raw":
                colour.append(message.log_time)
            messages.append((message.log_time - shift, channels[channel.id], message.data))
        for log_time, channel_id, data in sorted(messages, key=lambda m: m[0]):
            writer.add_message(channel_id, log_time=log_time, data=data, publish_time=log_time)
        writer.finish()
    return colour


def test_a_frame_at_a_range_edge_keeps_the_depth_logged_just_before_it(run_cli, tmp_path):
    rec = tmp_path / "rec"
    colour = _depth_logged_early(SAMPLES / "synth_ros2" / "recording", rec, early_ns=5_000_000)
    start_s = (colour[1] - colour[0]) / 1e9  # the second colour frame starts the range (metadata.yaml: its start)
    whole, ranged = tmp_path / "whole", tmp_path / "ranged"
    assert run_cli("extract", rec, "--out", whole, "--no-progress")[0] == 0
    code, _, err = run_cli("extract", rec, "--out", ranged, "--no-progress", "--start", f"{start_s:.9f}")
    assert code == 0, err
    w, r = tree(whole), tree(ranged)
    frames = json.loads((ranged / "images.json").read_text())
    depth_files = [k for k in r if k.startswith("depth/")]
    assert len(depth_files) == len(colour) - 1  # every frame of the range has its depth
    assert all(r[k] == w[k] for k in depth_files) and frames
