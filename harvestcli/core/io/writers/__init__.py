"""Writing recordings and Foxglove logs; every byte of a file through the libraries' own writers.

Start at `recording.write_recording` (frames → ROS1/ROS2 bag or MCAP log), built from `encoders` (pixels →
image payloads), `codecs` (payloads → ROS / Foxglove JSON / Foxglove protobuf messages, with `foxglove_proto`'s
descriptors), `sinks` (one library writer each) and `transforms` (/tf beside the frames). `foxglove` holds the
Foxglove JSON schemas and message builders and `FoxgloveMcapWriter`, the annotation and scene log writer.
"""
