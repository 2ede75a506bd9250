"""Reading recordings (ROS1 bags, ROS2 bags, MCAP logs) as frame sources.

Start at `source.open_recording` / `source.RecordingSource` (the dispatcher: it imports the readers, they never
import it). Readers: `rosbag.RosbagReader`, `mcap.McapLogReader`, both speaking `_types.RecordingReader`, sharing
`compression` (per-message zstd/lz4) and `image_msgs` (image and CameraInfo messages → arrays and intrinsics).
`topics` chooses the colour/depth/CameraInfo topics, `pairing` streams colour paired with depth, `tf` reads /tf.
"""
