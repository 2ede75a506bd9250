import numpy as np
import pytest

from harvestcli.core.records import Annotation, CameraIntrinsics, Frame, ImageEntry


def _intr(**kw):
    base = dict(fx=615.0, fy=615.0, cx=319.5, cy=239.5, width=640, height=480)
    base.update(kw)
    return CameraIntrinsics(**base)


def test_intrinsics_validation_and_matrix():
    k = _intr()
    assert k.K.shape == (3, 3) and k.K[0, 0] == 615.0 and k.K[1, 2] == 239.5
    with pytest.raises(ValueError, match="focal"):
        _intr(fx=0)
    with pytest.raises(ValueError, match="size"):
        _intr(width=0)
    with pytest.raises(ValueError, match="finite"):
        _intr(cx=float("nan"))


def test_intrinsics_scaled_keeps_pixel_centres():
    k = _intr().scaled(width=320, height=240)
    assert k.fx == pytest.approx(307.5) and k.cx == pytest.approx(159.5) and (k.width, k.height) == (320, 240)


def test_frame_validation():
    color = np.zeros((4, 6, 3), np.uint8)
    f = Frame(key="a.png", stamp_ns=5, color=color, depth=np.ones((4, 6), np.float32))
    assert f.size_wh == (6, 4)
    with pytest.raises(ValueError, match="uint8 RGB"):
        Frame(key="a", stamp_ns=0, color=np.zeros((4, 6), np.uint8))
    with pytest.raises(ValueError, match="differ in size"):
        Frame(key="a", stamp_ns=0, color=color, depth=np.ones((5, 6), np.float32))
    with pytest.raises(ValueError, match="float32"):
        Frame(key="a", stamp_ns=0, color=color, depth=np.ones((4, 6), np.uint16))
    with pytest.raises(ValueError, match="intrinsics"):
        Frame(key="a", stamp_ns=0, color=color, intrinsics=_intr())
    with pytest.raises(ValueError, match="stamp_ns"):
        Frame(key="a", stamp_ns=1.5, color=color)


def test_annotation_validation():
    a = Annotation(id=1, image_id=1, category_id=1, bbox_xywh=(1, 2, 3, 4), score=0.5)
    assert a.box_xyxy == (1.0, 2.0, 4.0, 6.0) and a.area == 12.0
    with pytest.raises(ValueError, match="negative"):
        Annotation(id=1, image_id=1, category_id=1, bbox_xywh=(1, 2, -3, 4))
    with pytest.raises(ValueError, match="finite"):
        Annotation(id=1, image_id=1, category_id=1, bbox_xywh=(1, 2, 3, 4), score=float("nan"))
    with pytest.raises(ValueError):
        ImageEntry(id=1, file_name="", width=3, height=3)
