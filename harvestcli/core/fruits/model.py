"""One fruit and one frame: points → denoise → fit → orientation → the fruits.json records (SPEC §2)."""

from __future__ import annotations

import math
import zlib
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from harvestcli.core.errors import GeometryError, UsageError
from harvestcli.core.fruits.orientation import CLAMP_MODES, MAP_MODES, MAX_ANGLE_RAD, approach_axis, fruit_pose
from harvestcli.core.fruits.points import background_rays, denoise, instance_pixels, voxel_downsample
from harvestcli.core.fruits.sphere import METHODS, POLISH_MODES, fit_sphere
from harvestcli.core.geometry.transforms import to_list
from harvestcli.core.records import Annotation, CameraIntrinsics

ORIENT_SURFACES = ("auto", "mask", "depth")


@dataclass(frozen=True, kw_only=True)
class FruitConfig:
    """Settings of the fruit modelling. Lengths in metres.

    - `radius_range_m`: apple radii searched (35–50 mm: 70–100 mm apples);
    - `inlier_radius_m`: denoising keeps points this close to the cloud's centre (default 1.5 x the largest radius);
    - `min_points`, `max_aspect`: rejection below that many points, or above that extent ratio (see `points.denoise`);
    - `voxel_m`, `max_fit_points`: the fit uses one point per voxel, at most that many (a seeded subsample);
    - `max_work_points`: after denoising, a larger cloud is thinned to every k-th point (and every k-th mask ray
      without depth) for the voxels and the orientation (the image-ordered rows make that an even pixel subset);
    - `depth_sigma_at_1m_m`: depth noise sigma at 1 m, scaled with z² (RealSense D4xx-like); sets the shell
      tolerance `max(min_tol_m, tol_sigmas · sigma(z))` and, with the depth step `depth_quant_m` (q²/12), each
      point's weight in the ray polish;
    - `clamp`, `max_angle_rad`: the approach limit (see `orientation`): "cone" (default: the axis within π/3 of +z),
      "angles" (the literal |θ|, |φ| <= π/3) or "none";
    - `use_rays`: mask pixels without depth join the orientation through their rays (see `approach_axis`);
    - `silhouette`: the Hough polish also fits the mask's outline: mask pixels without depth must meet the
      sphere, background pixels bordering the mask must pass it (`points.background_rays`, `polish.ray_polish`),
      to within `silhouette_px` pixels (the outline's uncertainty) for masks without a score (ground truth,
      synth) and `silhouette_px_scored` for scored predictions, whose outlines are off by a pixel or more;
    - `orient_map`: how pixels map onto the fitted sphere for C_Q: "ray" (every pixel's viewing ray meets the
      sphere; rays that miss are left out) or "radial" (points radially, within the shell tolerance for rays);
    - `orient_surface`: which pixels the approach axis is taken from: "mask" (the instance mask's pixels), "depth"
      (the pixels of the fitted sphere's projected disc whose depth lies on the sphere's near surface within
      the shell tolerance, plus the mask's pixels without depth: the fruit's visible surface found from the
      geometry, so a mask that misses part of the fruit or spills onto a leaf in front of it does not tilt the
      axis; the mask's pixels are kept when fewer than `min_points` pixels pass) or "auto" (the default: "depth"
      for scored predictions, "mask" for masks without a score: ground truth, synth);
    - `dedupe`: two fitted fruits of one frame whose centres lie closer than half the sum of their radii are one
      apple (real apples do not interpenetrate; a segmenter's overlapping partial masks of one large apple are
      not): the one with fewer depth points is rejected with reason "duplicate of fruit N", so the plan does not
      pick an apple twice;
    - `polish`: how the Hough cell is refined on the fit points: "ray" (robust along-ray depth residuals, the
      default), "radial" (least squares on the shell's radial residuals) or "none" (see `sphere.fit_hough`);
    - `seed`: seeds the subsampling and RANSAC per fruit (same input, same output).
    """

    method: str = "hough"
    radius_range_m: tuple[float, float] = (0.035, 0.05)
    inlier_radius_m: float | None = None
    min_points: int = 20
    max_aspect: float = 8.0
    voxel_m: float = 0.003
    max_fit_points: int = 300
    max_work_points: int = 8192
    depth_sigma_at_1m_m: float = 0.008
    tol_sigmas: float = 2.0
    min_tol_m: float = 0.0015
    clamp: str = "cone"
    use_rays: bool = True
    polish: str = "ray"
    orient_map: str = "ray"
    orient_surface: str = "auto"
    dedupe: bool = True
    silhouette: bool = True
    silhouette_px: float = 0.5
    silhouette_px_scored: float = 2.0
    depth_quant_m: float = 0.001
    max_angle_rad: float = MAX_ANGLE_RAD
    seed: int = 0

    def __post_init__(self) -> None:
        if isinstance(self.clamp, bool):
            object.__setattr__(self, "clamp", "cone" if self.clamp else "none")
        if self.clamp not in CLAMP_MODES:
            raise UsageError(f"--clamp must be one of {', '.join(CLAMP_MODES)}, got {self.clamp!r}")
        if isinstance(self.polish, bool):
            object.__setattr__(self, "polish", "ray" if self.polish else "none")
        if self.polish not in POLISH_MODES:
            raise UsageError(f"--polish must be one of {', '.join(POLISH_MODES)}, got {self.polish!r}")
        if self.orient_map not in MAP_MODES:
            raise UsageError(f"--orient-map must be one of {', '.join(MAP_MODES)}, got {self.orient_map!r}")
        if self.orient_surface not in ORIENT_SURFACES:
            raise UsageError(f"--orient-surface must be one of {', '.join(ORIENT_SURFACES)}, got {self.orient_surface!r}")
        if self.method not in METHODS:
            raise UsageError(f"--method must be one of {', '.join(METHODS)}, got {self.method!r}")
        lo, hi = self.radius_range_m
        if not (0 < lo <= hi < 1.0):
            raise UsageError(f"--radius-range must be LOW-HIGH metres with 0 < LOW <= HIGH < 1, got {lo}-{hi}")
        if self.min_points < 4:
            raise UsageError(f"min_points must be at least 4, got {self.min_points}")
        if not (self.silhouette_px > 0 and self.silhouette_px_scored > 0):
            raise UsageError(f"--silhouette-px must be positive, got {self.silhouette_px}, {self.silhouette_px_scored}")
        if self.max_aspect <= 1:
            raise UsageError(f"max_aspect must exceed 1, got {self.max_aspect}")
        if self.voxel_m < 0 or self.max_fit_points < 8 or self.max_work_points < 8:
            raise UsageError("voxel_m must be >= 0, max_fit_points and max_work_points >= 8")
        if not (0 < self.max_angle_rad <= math.pi / 2):
            raise UsageError(f"max_angle_rad must be in (0, π/2], got {self.max_angle_rad}")

    @property
    def inlier_radius(self) -> float:
        return self.inlier_radius_m if self.inlier_radius_m is not None else 1.5 * self.radius_range_m[1]

    def tolerance_m(self, z_m: float) -> float:
        return max(self.min_tol_m, self.tol_sigmas * self.depth_sigma_at_1m_m * z_m * z_m)

    def to_dict(self) -> dict[str, Any]:
        return {"method": self.method, "radius_range_m": list(self.radius_range_m),
                "inlier_radius_m": self.inlier_radius, "min_points": self.min_points, "max_aspect": self.max_aspect,
                "voxel_m": self.voxel_m, "max_fit_points": self.max_fit_points,
                "depth_sigma_at_1m_m": self.depth_sigma_at_1m_m, "tol_sigmas": self.tol_sigmas,
                "min_tol_m": self.min_tol_m, "depth_quant_m": self.depth_quant_m, "polish": self.polish,
                "max_work_points": self.max_work_points, "orient_map": self.orient_map,
                "orient_surface": self.orient_surface, "dedupe": self.dedupe,
                "silhouette": self.silhouette, "silhouette_px": self.silhouette_px,
                "silhouette_px_scored": self.silhouette_px_scored, "clamp": self.clamp,
                "max_angle_rad": self.max_angle_rad, "seed": self.seed}


@dataclass
class FruitResult:
    """A fitted (or rejected) fruit; `record()` is its fruits.json entry. Points are kept for PLY/MCAP output."""

    id: int
    annotation_id: int | None
    status: str
    reason: str = ""
    center: np.ndarray | None = None
    radius: float | None = None
    theta: float = 0.0
    phi: float = 0.0
    T_camera_fruit: np.ndarray | None = None
    n_points: int = 0
    votes: int = 0
    clamped: bool = False
    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))

    def record(self) -> dict[str, Any]:
        ok = self.status == "ok"
        rec: dict[str, Any] = {
            "id": self.id, "annotation_id": self.annotation_id, "status": self.status, "reason": self.reason,
            "center_m": [round(float(v), 6) for v in self.center] if ok else None,
            "radius_m": round(float(self.radius), 6) if ok else None,
            "theta_rad": round(self.theta, 6) if ok else None,
            "phi_rad": round(self.phi, 6) if ok else None,
            "T_camera_fruit": [[round(v, 9) for v in row] for row in to_list(self.T_camera_fruit)] if ok else None,
            "n_points": int(self.n_points), "votes": int(self.votes),
        }
        if ok:
            rec["approach"] = [round(float(v), 6) for v in self.T_camera_fruit[:3, 2]]
            rec["clamped"] = bool(self.clamped)
        return rec


def _fruit_rng(config: FruitConfig, mask: np.ndarray, index: int) -> np.random.Generator:
    # Seeded by the mask's content, not the frame key, so the same frame read from a folder, a bag or an MCAP
    # log (different keys, same pixels) gives the same fruit.
    tag = zlib.crc32(np.packbits(mask.astype(bool)).tobytes(), index)
    return np.random.default_rng(np.random.SeedSequence([config.seed, tag]))


def model_points(points: np.ndarray, *, config: FruitConfig, fruit_id: int = 1, annotation_id: int | None = None,
                 rays: np.ndarray | None = None, outside_rays: np.ndarray | None = None,
                 pixel_rad: float = 0.5 / 615.0, rng: np.random.Generator | None = None) -> FruitResult:
    """Model one fruit from its (N, 3) camera-frame points, the (M, 3) viewing rays of its mask pixels without
    depth (`rays`: orientation, and the silhouette's inside) and of the background pixels bordering its mask
    (`outside_rays`, `points.background_rays`: the silhouette's outside); `pixel_rad`: the outline's
    uncertainty as an angle (`silhouette_px` / fx)."""
    rng = rng or np.random.default_rng(config.seed)
    den = denoise(points, inlier_radius_m=config.inlier_radius, min_points=config.min_points,
                  max_aspect=config.max_aspect)
    if not den.ok:
        return FruitResult(id=fruit_id, annotation_id=annotation_id, status="rejected", reason=den.reason,
                           n_points=len(den.points), points=den.points)
    pts = den.points
    step = -(-len(pts) // config.max_work_points)  # large clouds: every step-th point (and mask ray) from here on
    work = pts[::step] if step > 1 else pts
    if rays is not None and step > 1:
        rays = rays[::step]
    fit_pts = voxel_downsample(work, config.voxel_m)
    if len(fit_pts) > config.max_fit_points:
        fit_pts = fit_pts[np.sort(rng.choice(len(fit_pts), size=config.max_fit_points, replace=False))]
    if len(fit_pts) < 4:
        return FruitResult(id=fruit_id, annotation_id=annotation_id, status="rejected",
                           reason=f"too few points: {len(fit_pts)} after voxel down-sampling", n_points=len(pts),
                           points=pts)
    z = float(np.median(fit_pts[:, 2]))
    tol = config.tolerance_m(z)
    try:
        sil = config.silhouette and config.method == "hough"
        fit = fit_sphere(fit_pts, method=config.method, radius_range_m=config.radius_range_m, tol_m=tol, rng=rng,
                         polish=config.polish, sigma_at_1m_m=config.depth_sigma_at_1m_m, quant_m=config.depth_quant_m,
                         inside_rays=rays if sil else None, outside_rays=outside_rays if sil else None,
                         pixel_rad=pixel_rad)
    except GeometryError as err:
        return FruitResult(id=fruit_id, annotation_id=annotation_id, status="rejected", reason=f"fit failed: {err}",
                           n_points=len(pts), points=pts)
    if not (np.all(np.isfinite(fit.center)) and math.isfinite(fit.radius) and fit.radius > 0):
        return FruitResult(id=fruit_id, annotation_id=annotation_id, status="rejected",
                           reason="fit failed: non-finite sphere", n_points=len(pts), points=pts)
    axis = approach_axis(work, fit.center, fit.radius, rays=rays if config.use_rays else None,
                         max_miss_m=0.0 if config.orient_map == "ray" else tol, map_points=config.orient_map)
    theta, phi, T, clamped = fruit_pose(fit.center, axis, clamp=config.clamp, limit_rad=config.max_angle_rad)
    return FruitResult(id=fruit_id, annotation_id=annotation_id, status="ok", center=fit.center, radius=fit.radius,
                       theta=theta, phi=phi, T_camera_fruit=T, n_points=len(pts), votes=fit.votes, clamped=clamped,
                       points=pts)


def visible_surface(depth_m: np.ndarray, intrinsics: CameraIntrinsics, center: np.ndarray, radius: float, *,
                    tol_m: float) -> np.ndarray:
    """(N, 3) camera-frame points of the pixels inside the sphere's projected disc whose depth lies within
    `tol_m` of where their viewing ray meets the sphere's near surface: the fruit's visible surface."""
    H, W = depth_m.shape
    k = intrinsics
    c = np.asarray(center, dtype=np.float64)
    if c[2] <= radius:
        return np.zeros((0, 3))
    # the disc lies inside the projection of the sphere's bounding cube (all of it in front of the camera)
    corners = c + radius * np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
    us, vs = k.fx * corners[:, 0] / corners[:, 2] + k.cx, k.fy * corners[:, 1] / corners[:, 2] + k.cy
    x0, x1 = max(int(np.floor(us.min())) - 1, 0), min(int(np.ceil(us.max())) + 2, W)
    y0, y1 = max(int(np.floor(vs.min())) - 1, 0), min(int(np.ceil(vs.max())) + 2, H)
    if x1 <= x0 or y1 <= y0:
        return np.zeros((0, 3))
    z = depth_m[y0:y1, x0:x1].astype(np.float64)
    vv, uu = np.mgrid[y0:y1, x0:x1]
    rays = np.stack([(uu - k.cx) / k.fx, (vv - k.cy) / k.fy, np.ones_like(z)], axis=-1)  # z-component 1
    a = np.einsum("...i,...i->...", rays, rays)
    b = rays @ c
    disc = b * b - a * (float(c @ c) - radius * radius)
    hit = disc >= 0
    z_near = np.where(hit, (b - np.sqrt(np.maximum(disc, 0.0))) / a, np.nan)  # depth where the ray meets it
    ok = hit & np.isfinite(z) & (z > 1e-3) & (np.abs(z - z_near) <= tol_m)
    return rays[ok] * z[ok][:, None]


def model_instances(depth_m: np.ndarray, intrinsics: CameraIntrinsics, instances: Sequence[tuple[Annotation, np.ndarray]],
                    *, config: FruitConfig, key: str = "") -> list[FruitResult]:
    """Model every (annotation, (H, W) bool mask) of one frame; ids 1.. in the given order."""
    out = []
    for i, (ann, mask) in enumerate(instances):
        pts, rays = instance_pixels(depth_m, intrinsics, mask, box_xywh=ann.bbox_xywh)
        outside = background_rays(depth_m, intrinsics, mask, box_xywh=ann.bbox_xywh) \
            if config.silhouette and config.method == "hough" else None
        px = config.silhouette_px if ann.score is None else config.silhouette_px_scored
        res = model_points(pts, config=config, fruit_id=i + 1, annotation_id=ann.id, rays=rays,
                           outside_rays=outside, pixel_rad=px / intrinsics.fx, rng=_fruit_rng(config, mask, i))
        surface = config.orient_surface
        if surface == "auto":
            surface = "mask" if ann.score is None else "depth"
        if surface == "depth" and res.status == "ok":
            _orient_by_surface(res, depth_m, intrinsics, rays=rays, config=config)
        out.append(res)
    if config.dedupe:
        reject_duplicates(out, radius_range_m=config.radius_range_m)
    return out


def reject_duplicates(fruits: Sequence[FruitResult], *, radius_range_m: tuple[float, float] | None = None) -> None:
    """Reject (in place) every ok fruit whose centre lies within half the radii's sum of a better ok fruit: one
    apple found by two overlapping masks. Better = a radius inside `radius_range_m` rather than on its bounds (a
    mask spilling onto a neighbour has more points but drives the fit to the largest radius), then more depth
    points, then the lower id."""
    ok = [f for f in fruits if f.status == "ok"]
    if len(ok) < 2:
        return

    def at_bound(f: FruitResult) -> bool:
        if radius_range_m is None:
            return False
        lo, hi = radius_range_m
        return not (lo + 1e-4 < float(f.radius) < hi - 1e-4)

    order = sorted(ok, key=lambda f: (at_bound(f), -f.n_points, f.id))
    kept: list[FruitResult] = []
    for f in order:
        for k in kept:
            d = float(np.linalg.norm(f.center - k.center))
            if d < 0.5 * (float(f.radius) + float(k.radius)):
                f.status, f.reason = "rejected", f"duplicate of fruit {k.id} (centres {100 * d:.1f} cm apart)"
                break
        else:
            kept.append(f)


def _orient_by_surface(res: FruitResult, depth_m: np.ndarray, intrinsics: CameraIntrinsics, *, rays: np.ndarray,
                       config: FruitConfig) -> None:
    """Re-take `res`'s approach axis from the visible surface (`visible_surface`) plus the mask's rays."""
    tol = config.tolerance_m(float(res.center[2]) - float(res.radius))
    vis = visible_surface(depth_m, intrinsics, res.center, float(res.radius), tol_m=tol)
    if len(vis) < config.min_points:
        return
    step = -(-len(vis) // config.max_work_points)
    if step > 1:
        vis, rays = vis[::step], rays[::step]
    axis = approach_axis(vis, res.center, float(res.radius), rays=rays if config.use_rays else None,
                         max_miss_m=0.0 if config.orient_map == "ray" else tol, map_points=config.orient_map)
    res.theta, res.phi, res.T_camera_fruit, res.clamped = fruit_pose(res.center, axis, clamp=config.clamp,
                                                                     limit_rad=config.max_angle_rad)
