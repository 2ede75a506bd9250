"""core.render.workspace_view: a small constructed scene (a fruit, a box, a planned approach, a blocked approach and
the box that blocks it) drawn top and side; the expected colours appear where the geometry says."""

from __future__ import annotations

import numpy as np
import pytest

from harvestcli.core.render import workspace_view as wv

K = {"fx": 300.0, "fy": 300.0, "cx": 160.0, "cy": 120.0, "width": 320, "height": 240}


def _near(img: np.ndarray, xy: tuple[int, int], rgb, *, r: int = 2, tol: int = 40) -> bool:
    """Some pixel within `r` of `xy` is within `tol` (per channel) of `rgb`."""
    x, y = xy
    patch = img[max(0, y - r):y + r + 1, max(0, x - r):x + r + 1].astype(int)
    return bool((np.abs(patch - np.array(rgb)).max(axis=-1) <= tol).any())


@pytest.fixture(scope="module")
def view():
    scene = wv.WorkspaceScene(
        frame="camera", frame_name="cam",
        boxes=[wv.Box.from_min_max([0.15, 0.10, 0.55], [0.25, 0.20, 0.65], cls="branch", id=7, blocking=True),
               wv.Box.from_min_max([-0.35, 0.10, 0.85], [-0.25, 0.20, 0.95], cls="leaf", id=8)],
        voxels=np.array([[-0.3, 0.15, 0.9]]), voxel_size=0.05,
        fruits=[wv.Fruit([-0.1, 0.0, 0.7], 0.04, "planned", 1), wv.Fruit([0.2, 0.15, 0.8], 0.04, "skipped", 2)],
        approaches=[wv.Approach([-0.1, 0.0, 0.50], [-0.1, 0.0, 0.66]),
                    wv.Approach([0.2, 0.15, 0.45], [0.2, 0.15, 0.76], blocked=True)],
        cameras=[wv.Camera(np.eye(4), K)])
    return wv.draw_workspace(scene, panel_w=400, panel_h=360)


def test_image_size_and_two_panels(view):
    img = view.image
    assert img.dtype == np.uint8 and img.shape[2] == 3 and img.shape[1] == 800 and 360 < img.shape[0] < 480
    top, side = view.panels
    assert (top.h, top.v) == (0, 2) and (side.h, side.v) == (2, 1)
    assert top.x0 + top.w <= 400 <= side.x0  # side by side, no overlap
    assert top.px([0, 0, 0.7])[1] < top.px([0, 0, 0.5])[1]  # top view: z up the page
    assert side.px([0, 0.1, 0.5])[1] > side.px([0, 0, 0.5])[1]  # side view: y down the page


def test_colours_where_expected(view):
    img = view.image
    for p in view.panels:
        # the planned fruit is filled in the planned colour, the skipped one in the skipped colour
        assert _near(img, p.px([-0.1, 0.0, 0.7]), wv.FRUIT_RGB["planned"], tol=10)
        assert _near(img, p.px([0.2, 0.15, 0.8]), wv.FRUIT_RGB["skipped"], tol=10)
        # the planned approach: a dark arrow halfway between pre-grasp and the fruit's rim
        assert _near(img, p.px([-0.1, 0.0, 0.55]), wv.APPROACH_RGB, tol=60)
        # the blocked approach is red where it crosses the box, and the box's outline is red
        assert _near(img, p.px([0.2, 0.15, 0.50]), wv.BLOCKED_RGB, tol=40)
        assert _near(img, p.px([0.25, 0.20, 0.60]), wv.BLOCKED_RGB)  # top: its x edge; side: its y edge
        # the leaf box: translucent leaf green over white (a voxel shades its centre, so look off-centre)
        fill = np.array(wv.BACKGROUND_RGB) * (1 - wv.BOX_ALPHA) + np.array(wv.BOX_RGB["leaf"]) * wv.BOX_ALPHA
        assert _near(img, p.px([-0.34, 0.11, 0.94]), fill, r=1, tol=12)
        # the camera centre is marked in the frustum colour
        assert _near(img, p.px([0, 0, 0]), wv.FRUSTUM_RGB, tol=20)
        # no red near the planned approach or the planned fruit: only blocked things are red
        for q in ([-0.1, 0.0, 0.58], [-0.1, 0.0, 0.7]):
            assert not _near(img, p.px(q), wv.BLOCKED_RGB, r=6)


def test_frustum_reaches_the_farthest_depth(view):
    top = view.panels[0]
    pts = wv.frustum_points(wv.Camera(np.eye(4), K), 0.95)
    assert np.allclose(pts[0], 0) and np.allclose(pts[1:, 2], 0.95)
    assert np.allclose(pts[1, :2], [-160 / 300 * 0.95, -120 / 300 * 0.95])
    # the far edge is drawn at z = 0.95 (the leaf box's far side), from x = -0.507 to x = 0.507
    assert _near(view.image, top.px([0.0, 0.0, 0.95]), wv.FRUSTUM_RGB, tol=60)


def test_base_frame_axes_and_png(tmp_path):
    import cv2

    scene = wv.WorkspaceScene(frame="base", fruits=[wv.Fruit([0.5, 0.1, 0.6], 0.05, "rejected")],
                              cameras=[wv.Camera(np.array([[0, 0, 1, 0], [-1, 0, 0, 0], [0, -1, 0, 0.5], [0, 0, 0, 1.0]]), K)])
    v = wv.draw_workspace(scene, panel_w=300, panel_h=260)
    top, side = v.panels
    assert (top.h, top.v, side.h, side.v) == (0, 1, 0, 2)
    assert _near(v.image, top.px([0.5, 0.1, 0.6]), wv.FRUIT_RGB["rejected"], tol=10)
    wv.write_png(tmp_path / "v.png", v.image)
    back = cv2.cvtColor(cv2.imread(str(tmp_path / "v.png")), cv2.COLOR_BGR2RGB)
    assert np.array_equal(back, v.image)
    with pytest.raises(ValueError, match="frame"):
        wv.draw_workspace(wv.WorkspaceScene(frame="world"))
