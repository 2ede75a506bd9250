import math

import numpy as np
import pytest

from harvestcli.core.errors import BagError, GeometryError
from harvestcli.core.geometry.transforms import rot_x, rot_z, transform_from
from harvestcli.core.io.recording.tf import TfBuffer, buffer_from_samples, read_tf, slerp_xyzw
from harvestcli.core.records import Frame


def test_interpolation_linear_translation_and_slerp_rotation():
    T0 = transform_from(rot_z(0.0), [0.0, 0.0, 0.0])
    T1 = transform_from(rot_z(math.pi / 2), [1.0, 2.0, 0.0])
    buf = buffer_from_samples([("base", "tool0", 1_000, T0), ("base", "tool0", 3_000, T1)])
    mid = buf.lookup("base", "tool0", 2_000)
    assert np.allclose(mid[:3, 3], [0.5, 1.0, 0.0])
    assert np.allclose(mid[:3, :3], rot_z(math.pi / 4), atol=1e-12)
    quarter = buf.lookup("base", "tool0", 1_500)
    assert np.allclose(quarter[:3, :3], rot_z(math.pi / 8), atol=1e-12)
    assert np.allclose(buf.lookup("base", "tool0", 3_000), T1)
    # inverse direction
    assert np.allclose(buf.lookup("tool0", "base", 2_000), np.linalg.inv(mid))


def test_slerp_takes_the_short_arc():
    q0 = np.array([0.0, 0.0, 0.0, 1.0])
    q1 = -np.array([0.0, 0.0, math.sin(math.pi / 4), math.cos(math.pi / 4)])  # the same rotation, negated
    q = slerp_xyzw(q0, q1, 0.5)
    angle = 2 * math.acos(min(1.0, abs(q[3])))
    assert angle == pytest.approx(math.pi / 4)


def test_chains_frames_and_static_edges():
    buf = TfBuffer()
    A = transform_from(rot_x(0.3), [0.1, 0.2, 0.3])
    B = transform_from(rot_z(-0.4), [0.0, 0.0, 0.15])
    C = transform_from(np.eye(3), [0.0, -0.07, -0.06])
    buf.add(parent="base", child="tool0", stamp_ns=10, T_parent_child=A)
    buf.add(parent="/tool0", child="gripper", stamp_ns=0, T_parent_child=B, static=True)
    buf.add(parent="gripper", child="camera", stamp_ns=0, T_parent_child=C, static=True)
    assert np.allclose(buf.lookup("base", "camera", 10), A @ B @ C)
    assert np.allclose(buf.lookup("camera", "tool0", 10), np.linalg.inv(B @ C))
    with pytest.raises(GeometryError, match="unknown frame world"):
        buf.lookup("world", "camera", 10)
    with pytest.raises(GeometryError, match="extrapolating"):
        buf.lookup("base", "camera", 10 + 10**9)
    assert np.allclose(buf.lookup("base", "camera", 10 + 10**7), A @ B @ C)  # within 0.1 s: nearest sample


@pytest.mark.parametrize("fmt, name, enc", [("ros1", "rec.bag", "ros2"), ("ros2-mcap", "rec", "ros2"),
                                            ("mcap", "rec.mcap", "ros2"), ("mcap", "rec.mcap", "foxglove-json"),
                                            ("mcap", "rec.mcap", "foxglove-protobuf")])
def test_read_tf_from_recordings(tmp_path, fmt, name, enc):
    from harvestcli.core.io.writers.recording import StampedTransform, write_recording

    frames = [Frame(key=str(i), stamp_ns=1_000_000_000 + i * 100_000_000,
                    color=np.full((8, 8, 3), 40 * i, np.uint8)) for i in range(3)]
    poses = [transform_from(rot_z(0.1 * i), [0.1 * i, 0.0, 0.5]) for i in range(3)]
    fixed = transform_from(np.eye(3), [0.0, 0.0, 0.15])
    it = iter(poses)
    write_recording(tmp_path / name, frames, format=fmt, mcap_encoding=enc, depth_encoding=None,
                    transforms=lambda fr: [StampedTransform(parent_frame_id="base", child_frame_id="tool0",
                                                            T_parent_child=next(it))],
                    static_transforms=[StampedTransform(parent_frame_id="tool0", child_frame_id="gripper",
                                                        T_parent_child=fixed, stamp_ns=0)])
    buf = read_tf(tmp_path / name)
    for fr, T in zip(frames, poses):
        assert np.allclose(buf.lookup("base", "tool0", fr.stamp_ns), T, atol=1e-9)
        assert np.allclose(buf.lookup("base", "gripper", fr.stamp_ns), T @ fixed, atol=1e-9)
    half = buf.lookup("base", "tool0", 1_050_000_000)
    assert np.allclose(half[:3, 3], [0.05, 0.0, 0.5], atol=1e-9)
    with pytest.raises(BagError, match="no transform topic"):
        read_tf(tmp_path / name, tf_topic="/other_tf")
