"""The workspace seen from above and from the side, drawn with OpenCV: where the fruits, the obstacle boxes and the
chosen approaches are in space (the report's workspace section; no matplotlib, Hershey fonts).

    scene = WorkspaceScene(frame="camera", frame_name="camera_color_optical_frame", boxes=[...], fruits=[...],
                           approaches=[...], cameras=[Camera(np.eye(4), intrinsics)])
    view = draw_workspace(scene)        # view.image: (H, W, 3) uint8 RGB; view.panels[i].px(point) → pixel
    write_png("workspace/000001.png", view.image)

Two panels side by side, each a metric grid with labels in metres and equal scale on both axes:
- camera frame (x right, y down, z forward): top view x–z (z up the page), side view z–y (y down the page);
- base frame (z up): top view x–y, side view x–z.
Drawn in order: grid, camera frustums (from the intrinsics, to the farthest depth in the scene), voxels (small faint
squares), obstacle boxes (translucent, by class), fruit spheres (circles by plan status), approach arrows
(pre-grasp → grasp; red when blocked), the boxes that block them (outlined in red), a legend underneath.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from harvestcli.core.render.segmentation import BRANCH_RGB

BACKGROUND_RGB = (255, 255, 255)
GRID_RGB = (226, 229, 234)
AXIS_RGB = (150, 156, 165)
TEXT_RGB = (40, 44, 52)
BOX_RGB = {"branch": BRANCH_RGB, "leaf": (46, 160, 67), "other": (110, 130, 170)}
VOXEL_RGB = (120, 120, 120)
FRUIT_RGB = {"planned": (30, 110, 235), "skipped": (245, 150, 0), "rejected": (165, 165, 165)}
APPROACH_RGB = (20, 20, 20)
BLOCKED_RGB = (225, 0, 0)
FRUSTUM_RGB = (95, 95, 200)
BOX_ALPHA = 0.28
VOXEL_ALPHA = 0.22
MAX_VOXELS = 60_000  # more are drawn as an even subsample (they only shade the picture)

FONT = 0  # cv2.FONT_HERSHEY_SIMPLEX


@dataclass(frozen=True)
class Box:
    """An obstacle: axis-aligned in its own frame, given by its 8 corners in the scene frame ((8, 3))."""

    corners: np.ndarray
    cls: str = "other"
    id: int | str | None = None
    blocking: bool = False  # blocks a fruit's approach: outlined in red

    @staticmethod
    def from_min_max(lo: Sequence[float], hi: Sequence[float], *, T: np.ndarray | None = None, **kw: Any) -> Box:
        """The box [lo, hi], moved by the 4x4 `T` (its frame → the scene frame) when given."""
        lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
        c = np.array([[(hi if i & 1 else lo)[0], (hi if i & 2 else lo)[1], (hi if i & 4 else lo)[2]] for i in range(8)])
        if T is not None:
            c = c @ np.asarray(T, np.float64)[:3, :3].T + np.asarray(T, np.float64)[:3, 3]
        return Box(corners=c, **kw)


@dataclass(frozen=True)
class Fruit:
    center: Sequence[float]
    radius: float
    status: str  # planned | skipped | rejected
    id: int | str | None = None


@dataclass(frozen=True)
class Approach:
    """Pre-grasp → grasp position of one pick."""

    start: Sequence[float]
    end: Sequence[float]
    blocked: bool = False


@dataclass(frozen=True)
class Camera:
    """A camera's pose in the scene frame (T_scene_camera, optical axes) and its intrinsics {fx, fy, cx, cy,
    width, height}."""

    T: np.ndarray
    intrinsics: dict[str, float]


@dataclass
class WorkspaceScene:
    frame: str = "camera"  # camera (optical: x right, y down, z forward) | base (z up)
    frame_name: str = ""
    boxes: list[Box] = field(default_factory=list)
    voxels: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # (N, 3) centres
    voxel_size: float = 0.05
    fruits: list[Fruit] = field(default_factory=list)
    approaches: list[Approach] = field(default_factory=list)
    cameras: list[Camera] = field(default_factory=list)
    title: str = ""


@dataclass(frozen=True)
class Panel:
    """One view: scene axes (h, v) drawn right and up (v_sign 1) or down (v_sign -1) at `scale` px per metre."""

    name: str
    h: int
    v: int
    v_sign: int
    x0: int  # the plot area in the image: left, top, width, height (px)
    y0: int
    w: int
    h_px: int
    lo: tuple[float, float]  # the metric window shown: (h, v) at the area's lower-left (v_sign 1) / upper-left
    scale: float

    def px(self, p: Sequence[float]) -> tuple[int, int]:
        """The pixel (column, row) of the scene point `p`."""
        u, v = self.uv(np.asarray(p, np.float64).reshape(1, 3))[0]
        return int(round(u)), int(round(v))

    def uv(self, pts: np.ndarray) -> np.ndarray:
        """(N, 2) float pixel coordinates of (N, 3) scene points."""
        pts = np.asarray(pts, np.float64).reshape(-1, 3)
        u = self.x0 + (pts[:, self.h] - self.lo[0]) * self.scale
        if self.v_sign > 0:
            v = self.y0 + self.h_px - (pts[:, self.v] - self.lo[1]) * self.scale
        else:
            v = self.y0 + (pts[:, self.v] - self.lo[1]) * self.scale
        return np.stack([u, v], axis=1)


@dataclass(frozen=True)
class WorkspaceView:
    image: np.ndarray  # (H, W, 3) uint8 RGB
    panels: tuple[Panel, ...]


AXES = {  # frame → ((name, h axis, v axis, v_sign), ...)
    "camera": (("top view (x-z), from above", 0, 2, 1), ("side view (z-y), from +x", 2, 1, -1)),
    "base": (("top view (x-y), from above", 0, 1, 1), ("side view (x-z), from -y", 0, 2, 1)),
}
AXIS_NAMES = "xyz"


def _far_depth(scene: WorkspaceScene, cam: Camera) -> float:
    """The farthest depth (camera z) of anything in the scene in front of the camera, at least 0.2 m."""
    pts = [scene.voxels.reshape(-1, 3)] + [b.corners for b in scene.boxes]
    pts += [np.asarray(f.center, np.float64).reshape(1, 3) + np.array([[0, 0, f.radius]]) for f in scene.fruits]
    pts += [np.asarray([a.start, a.end], np.float64) for a in scene.approaches]
    allp = np.concatenate([p.reshape(-1, 3) for p in pts]) if pts else np.zeros((0, 3))
    T = np.linalg.inv(np.asarray(cam.T, np.float64))
    z = allp @ T[2, :3] + T[2, 3] if len(allp) else np.zeros(0)
    z = z[np.isfinite(z) & (z > 0)]
    return float(max(0.2, z.max() if len(z) else 0.0))


def frustum_points(cam: Camera, far: float) -> np.ndarray:
    """(5, 3): the camera centre and the 4 image corners at depth `far`, in the scene frame."""
    k = cam.intrinsics
    fx, fy, cx, cy = (float(k[n]) for n in ("fx", "fy", "cx", "cy"))
    w, h = float(k["width"]), float(k["height"])
    corners = [((u - cx) / fx * far, (v - cy) / fy * far, far) for u, v in ((0, 0), (w, 0), (w, h), (0, h))]
    local = np.array([(0.0, 0.0, 0.0)] + corners)
    T = np.asarray(cam.T, np.float64)
    return local @ T[:3, :3].T + T[:3, 3]


def _nice_step(span: float, target: int = 6) -> float:
    raw = max(span, 1e-6) / target
    mag = 10 ** math.floor(math.log10(raw))
    for m in (1, 2, 2.5, 5, 10):
        if raw <= m * mag:
            return m * mag
    return 10 * mag  # pragma: no cover


def _label(v: float) -> str:
    s = f"{v:.3f}".rstrip("0").rstrip(".")
    return "0" if s in ("", "-0") else s


def _extent(scene: WorkspaceScene, fars: list[float]) -> np.ndarray:
    parts = [scene.voxels.reshape(-1, 3)] + [b.corners for b in scene.boxes]
    for f in scene.fruits:
        c = np.asarray(f.center, np.float64)
        parts.append(np.stack([c - f.radius, c + f.radius]))
    parts += [np.asarray([a.start, a.end], np.float64) for a in scene.approaches]
    parts += [frustum_points(c, far) for c, far in zip(scene.cameras, fars)]
    pts = np.concatenate([p.reshape(-1, 3) for p in parts]) if parts else np.zeros((0, 3))
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if not len(pts):
        return np.array([[-0.5, -0.5, 0.0], [0.5, 0.5, 1.0]])
    return np.stack([pts.min(axis=0), pts.max(axis=0)])


def _layout(scene: WorkspaceScene, ext: np.ndarray, *, panel_w: int, panel_h: int, top: int) -> list[Panel]:
    ml, mr, mt, mb = 72, 14, 26, 40  # margins inside a panel: tick labels left and below, title above
    out = []
    for i, (name, h, v, sign) in enumerate(AXES[scene.frame]):
        lo, hi = ext[0, [h, v]].astype(np.float64), ext[1, [h, v]].astype(np.float64)
        span = np.maximum(hi - lo, 0.05)
        pad = 0.06 * span.max()
        lo, span = lo - pad - (span - (hi - lo)) / 2, span + 2 * pad
        w, hp = panel_w - ml - mr, panel_h - mt - mb
        scale = min(w / span[0], hp / span[1])
        # centre the window in the area (equal scale on both axes)
        lo = lo - np.array([(w / scale - span[0]) / 2, (hp / scale - span[1]) / 2])
        out.append(Panel(name=name, h=h, v=v, v_sign=sign, x0=i * panel_w + ml, y0=top + mt, w=w, h_px=hp,
                         lo=(float(lo[0]), float(lo[1])), scale=float(scale)))
    return out


def _grid(img: np.ndarray, p: Panel) -> None:
    import cv2

    x1, y1 = p.x0 + p.w, p.y0 + p.h_px
    hi = (p.lo[0] + p.w / p.scale, p.lo[1] + p.h_px / p.scale)
    step = _nice_step(max(hi[0] - p.lo[0], hi[1] - p.lo[1]), 7)
    fs = 0.38
    for axis in (0, 1):
        k0 = math.ceil(p.lo[axis] / step - 1e-9)
        k1 = math.floor(hi[axis] / step + 1e-9)
        for k in range(k0, k1 + 1):
            val = k * step
            pt = [0.0, 0.0, 0.0]
            pt[p.h if axis == 0 else p.v] = val
            u, v = p.uv(np.array([pt]))[0]
            col = AXIS_RGB if abs(val) < 1e-9 else GRID_RGB
            text = _label(val)
            (tw, th), _ = cv2.getTextSize(text, FONT, fs, 1)
            if axis == 0:
                x = int(round(u))
                cv2.line(img, (x, p.y0), (x, y1), col, 1)
                cv2.putText(img, text, (x - tw // 2, y1 + th + 5), FONT, fs, TEXT_RGB, 1, cv2.LINE_AA)
            else:
                y = int(round(v))
                cv2.line(img, (p.x0, y), (x1, y), col, 1)
                cv2.putText(img, text, (p.x0 - tw - 5, y + th // 2), FONT, fs, TEXT_RGB, 1, cv2.LINE_AA)
    cv2.rectangle(img, (p.x0, p.y0), (x1, y1), AXIS_RGB, 1)
    text = f"{AXIS_NAMES[p.h]} (m)"
    (tw, _), _ = cv2.getTextSize(text, FONT, 0.45, 1)
    cv2.putText(img, text, (p.x0 + (p.w - tw) // 2, y1 + 33), FONT, 0.45, TEXT_RGB, 1, cv2.LINE_AA)
    # the vertical axis' name, written sideways (reading upwards) left of the tick labels
    text = f"{AXIS_NAMES[p.v]} (m), {'up' if p.v_sign > 0 else 'down'}"
    (tw, th), base = cv2.getTextSize(text, FONT, 0.45, 1)
    strip = np.empty((th + base + 4, tw + 4, 3), np.uint8)
    strip[:] = BACKGROUND_RGB
    cv2.putText(strip, text, (2, th + 2), FONT, 0.45, TEXT_RGB, 1, cv2.LINE_AA)
    strip = np.rot90(strip)
    y = max(0, p.y0 + (p.h_px - strip.shape[0]) // 2)
    x = max(0, p.x0 - 50 - strip.shape[1])
    img[y:y + strip.shape[0], x:x + strip.shape[1]] = strip[:img.shape[0] - y, :img.shape[1] - x]
    cv2.putText(img, p.name, (p.x0, p.y0 - 9), FONT, 0.5, TEXT_RGB, 1, cv2.LINE_AA)


def _blend(img: np.ndarray, mask: np.ndarray, rgb: Sequence[int], alpha: float) -> None:
    """Tint `img` towards `rgb` by `alpha` where the uint8 `mask` is set (in place)."""
    import cv2

    tint = np.empty_like(img)
    tint[:] = rgb
    img[:] = cv2.copyTo(cv2.addWeighted(img, 1 - alpha, tint, alpha, 0), mask, img.copy())


def _hull(p: Panel, corners: np.ndarray) -> np.ndarray:
    import cv2

    uv = np.round(p.uv(corners)).astype(np.int32)
    return cv2.convexHull(uv)


def _panel(img: np.ndarray, scene: WorkspaceScene, p: Panel, fars: list[float]) -> None:
    import cv2

    _grid(img, p)
    area = (slice(p.y0, p.y0 + p.h_px + 1), slice(p.x0, p.x0 + p.w + 1))
    sub = img[area].copy()  # the plot area: everything is drawn clipped to it
    h, w = sub.shape[:2]
    p = dataclasses.replace(p, x0=0, y0=0)

    # frustums
    for cam, far in zip(scene.cameras, fars):
        q = np.round(p.uv(frustum_points(cam, far))).astype(np.int32)
        for a, b in ((0, 1), (0, 2), (0, 3), (0, 4), (1, 2), (2, 3), (3, 4), (4, 1)):
            cv2.line(sub, tuple(q[a]), tuple(q[b]), FRUSTUM_RGB, 1, cv2.LINE_AA)
        cv2.circle(sub, tuple(q[0]), 4, FRUSTUM_RGB, cv2.FILLED, cv2.LINE_AA)

    # voxels: small faint squares
    vox = scene.voxels.reshape(-1, 3)
    if len(vox):
        if len(vox) > MAX_VOXELS:
            vox = vox[:: int(math.ceil(len(vox) / MAX_VOXELS))]
        mask = np.zeros((h, w), np.uint8)
        half = max(1, int(round(0.5 * scene.voxel_size * p.scale * 0.7)))
        for u, v in np.round(p.uv(vox)).astype(np.int64):
            cv2.rectangle(mask, (int(u) - half, int(v) - half), (int(u) + half, int(v) + half), 1, cv2.FILLED)
        _blend(sub, mask, VOXEL_RGB, VOXEL_ALPHA)

    # boxes: translucent fill by class, outline in the class colour
    hulls = [(b, _hull(p, b.corners)) for b in scene.boxes]
    for cls in ("other", "leaf", "branch"):
        mask = np.zeros((h, w), np.uint8)
        for b, hull in hulls:
            if (b.cls if b.cls in BOX_RGB else "other") == cls:
                cv2.fillConvexPoly(mask, hull, 1)
        if mask.any():
            _blend(sub, mask, BOX_RGB[cls], BOX_ALPHA)
    for b, hull in hulls:
        cv2.polylines(sub, [hull], True, BOX_RGB.get(b.cls, BOX_RGB["other"]), 1, cv2.LINE_AA)

    # fruits: filled circles by plan status, a dark rim
    for f in sorted(scene.fruits, key=lambda f: f.status == "planned"):
        c = np.asarray(f.center, np.float64)
        if not np.all(np.isfinite(c)):
            continue
        x, y = p.px(c)
        r = max(3, int(round(f.radius * p.scale)))
        col = FRUIT_RGB.get(f.status, FRUIT_RGB["rejected"])
        cv2.circle(sub, (x, y), r, col, cv2.FILLED, cv2.LINE_AA)
        cv2.circle(sub, (x, y), r, tuple(int(v * 0.6) for v in col), 1, cv2.LINE_AA)

    # approaches: pre-grasp → grasp; blocked ones in red, drawn last with the boxes that block them
    for a in sorted(scene.approaches, key=lambda a: a.blocked):
        s, e = p.px(a.start), p.px(a.end)
        col = BLOCKED_RGB if a.blocked else APPROACH_RGB
        length = math.hypot(e[0] - s[0], e[1] - s[1])
        tip = min(0.45, 9.0 / length) if length > 0 else 0.3
        cv2.arrowedLine(sub, s, e, col, 2 if a.blocked else 1, cv2.LINE_AA, tipLength=tip)
    for b, hull in hulls:
        if b.blocking:
            cv2.polylines(sub, [hull], True, BLOCKED_RGB, 2, cv2.LINE_AA)
    cv2.rectangle(sub, (0, 0), (w - 1, h - 1), AXIS_RGB, 1)
    img[area] = sub


def _legend(img: np.ndarray, y: int, width: int) -> None:
    import cv2

    items: list[tuple[str, str, tuple[int, int, int]]] = [
        ("box", "branch box", BOX_RGB["branch"]), ("box", "leaf box", BOX_RGB["leaf"]),
        ("box", "other box", BOX_RGB["other"]), ("square", "voxel", VOXEL_RGB),
        ("dot", "fruit planned", FRUIT_RGB["planned"]), ("dot", "skipped", FRUIT_RGB["skipped"]),
        ("dot", "rejected", FRUIT_RGB["rejected"]), ("arrow", "approach (pre-grasp to grasp)", APPROACH_RGB),
        ("arrow", "blocked approach, its box", BLOCKED_RGB), ("line", "camera frustum", FRUSTUM_RGB)]
    x, fs = 12, 0.42
    for kind, text, col in items:
        (tw, th), _ = cv2.getTextSize(text, FONT, fs, 1)
        need = 22 + tw + 16
        if x + need > width:
            x, y = 12, y + 20
        cy = y - 4
        if kind == "box":
            layer = img[cy - 6:cy + 7, x:x + 16].astype(np.float64)
            img[cy - 6:cy + 7, x:x + 16] = (layer * (1 - 0.45) + np.array(col) * 0.45).astype(np.uint8)
            cv2.rectangle(img, (x, cy - 6), (x + 15, cy + 6), col, 1)
        elif kind == "square":
            cv2.rectangle(img, (x + 4, cy - 4), (x + 11, cy + 3), (200, 200, 200), cv2.FILLED)
        elif kind == "dot":
            cv2.circle(img, (x + 8, cy), 6, col, cv2.FILLED, cv2.LINE_AA)
        elif kind == "arrow":
            cv2.arrowedLine(img, (x, cy), (x + 17, cy), col, 2 if col == BLOCKED_RGB else 1, cv2.LINE_AA, tipLength=0.45)
        else:
            cv2.line(img, (x, cy + 4), (x + 16, cy - 4), col, 1, cv2.LINE_AA)
        cv2.putText(img, text, (x + 22, y), FONT, fs, TEXT_RGB, 1, cv2.LINE_AA)
        x += need


def draw_workspace(scene: WorkspaceScene, *, panel_w: int = 580, panel_h: int = 500) -> WorkspaceView:
    """The top and side views of `scene` side by side, a title line above and a legend below (RGB uint8)."""
    import cv2

    if scene.frame not in AXES:
        raise ValueError(f"frame must be one of {sorted(AXES)}, got {scene.frame!r}")
    fars = [_far_depth(scene, c) for c in scene.cameras]
    ext = _extent(scene, fars)
    top, legend_h = 24, 52
    width, height = 2 * panel_w, top + panel_h + legend_h
    img = np.empty((height, width, 3), np.uint8)
    img[:] = BACKGROUND_RGB
    title = scene.title or f"{scene.frame} frame"
    if scene.frame_name:
        title += f" ({scene.frame_name})"
    cv2.putText(img, title, (12, 17), FONT, 0.5, TEXT_RGB, 1, cv2.LINE_AA)
    panels = _layout(scene, ext, panel_w=panel_w, panel_h=panel_h, top=top)
    for p in panels:
        _panel(img, scene, p, fars)
    _legend(img, top + panel_h + 18, width)
    return WorkspaceView(image=img, panels=tuple(panels))


def write_png(path: str | Path, image_rgb: np.ndarray) -> None:
    """Write an RGB image as PNG atomically."""
    import cv2

    from harvestcli.core.atomic import write_bytes

    ok, buf = cv2.imencode(".png", cv2.cvtColor(np.ascontiguousarray(image_rgb), cv2.COLOR_RGB2BGR),
                           [cv2.IMWRITE_PNG_COMPRESSION, 3])
    if not ok:  # pragma: no cover - OpenCV encodes any uint8 image
        raise ValueError("OpenCV could not encode the workspace view")
    write_bytes(path, buf.tobytes())


__all__ = ["Approach", "Box", "Camera", "Fruit", "Panel", "WorkspaceScene", "WorkspaceView", "draw_workspace",
           "frustum_points", "write_png"]
