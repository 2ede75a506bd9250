"""Fruit-model metrics: predicted fruits.json against a fruits ground truth (fruits.json schema, e.g. synth's
`fruits_gt.json`), as the thesis scores them (ch. 6 §IV-B).

- Frames are matched by `key` (exactly, else by unique path suffix: `000000.png` ↔ `color/000000.png`). Within
  a frame a GT fruit is matched to the predicted fruit with the same `annotation_id` (both set) when their
  centres lie within `match_dist_m` (0.10 m) — fruits modelled from the GT's own masks carry its ids, but a
  segmenter numbers its instances independently, so an id pair farther apart is no evidence — otherwise, one to
  one and nearest first, to the nearest unmatched predicted centre within `match_dist_m`. Only predictions with
  status "ok" take part.
- A GT fruit is "centre correct" when matched and its centre error (Euclidean, metres) is <= 0.05 m, and
  "orientation correct" when matched and the angle between the approach axes (third column of
  `T_camera_fruit`, or Rz(θ)·Ry(φ)·ẑ when only θ, φ are given) is <= 10°. A GT fruit that is missing from the
  prediction, or only rejected there, is wrong on both counts. Accuracies are fractions of the GT fruits.
- `..._in_cone` figures repeat the orientation scores over the GT fruits whose true approach axis lies within
  `CONE_LIMIT_RAD` (π/3) of the camera's +z: the axes model-fruits' default clamp can represent (SPEC §4). They
  are reported beside the all-fruits figures, never instead of them.
- Error means and SDs (sample SD, ddof=1; None below 2 values) are over the matched fruits; the radius error
  is |r_pred - r_gt|. Distance = norm of the GT centre; bins 0.3-0.5, 0.5-0.7, > 0.7 m (and < 0.3 m when
  present). GT fruits whose status is "rejected" are not scored.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from harvestcli.core.errors import InputError
from harvestcli.core.metrics.bins import DISTANCE_BINS, OCCLUSION_BINS, THESIS_DISTANCE_BINS, bin_of
from harvestcli.core.progress import ProgressFn, tracked
from harvestcli.core.records import MAX_MAGNITUDE, sane_number

CENTRE_TOL_M = 0.05
ORIENT_TOL_DEG = 10.0
CONE_LIMIT_RAD = math.pi / 3  # model-fruits' clamp (core.fruits.orientation.MAX_ANGLE_RAD)


@dataclass(frozen=True, kw_only=True)
class FruitRecord:
    index: int
    annotation_id: int | None
    ok: bool
    center_m: np.ndarray | None = None
    radius_m: float | None = None
    axis: np.ndarray | None = None  # unit approach axis in the camera frame
    occlusion: float | None = None


@dataclass(frozen=True, kw_only=True)
class FruitFrame:
    index: int
    key: str
    fruits: tuple[FruitRecord, ...]


def _finite_list(value: Any, n: int) -> bool:
    return (isinstance(value, (list, tuple)) and len(value) == n
            and all(sane_number(v) for v in value))


def approach_axis_from_angles(theta_rad: float, phi_rad: float) -> np.ndarray:
    """Third column of Rz(θ)·Ry(φ): the unit approach axis."""
    return np.array([math.cos(theta_rad) * math.sin(phi_rad), math.sin(theta_rad) * math.sin(phi_rad),
                     math.cos(phi_rad)])


def _parse_fruit(f: Any, *, where: str, path: Path) -> FruitRecord:
    if not isinstance(f, dict):
        raise InputError(path, f"{where}: expected an object, got {type(f).__name__}")
    status = f.get("status", "ok")
    if status not in ("ok", "rejected"):
        raise InputError(path, f"{where}: 'status' must be \"ok\" or \"rejected\", got {status!r}")
    ann_id = f.get("annotation_id")
    if ann_id is not None and (not isinstance(ann_id, int) or isinstance(ann_id, bool)):
        raise InputError(path, f"{where}: 'annotation_id' must be an integer or null, got {ann_id!r}")
    occlusion = f.get("occlusion")
    if occlusion is not None and not (isinstance(occlusion, (int, float)) and math.isfinite(occlusion)):
        raise InputError(path, f"{where}: 'occlusion' must be a number, got {occlusion!r}")
    if status == "rejected":
        return FruitRecord(index=0, annotation_id=ann_id, ok=False, occlusion=occlusion)
    for key in ("center_m", "radius_m"):
        if key not in f:
            raise InputError(path, f"{where}: missing key '{key}'")
    if not _finite_list(f["center_m"], 3):
        raise InputError(path, f"{where}: 'center_m' must be [x, y, z] finite numbers in metres (within "
                         f"±{MAX_MAGNITUDE:g}), got {f['center_m']!r}")
    r = f["radius_m"]
    if not (sane_number(r) and r > 0):
        raise InputError(path, f"{where}: 'radius_m' must be a positive number up to {MAX_MAGNITUDE:g}, got {r!r}")
    axis = None
    T = f.get("T_camera_fruit")
    if T is not None:
        flat = [v for row in T for v in row] if isinstance(T, list) and T and isinstance(T[0], list) else T
        if not _finite_list(flat, 16):
            raise InputError(path, f"{where}: 'T_camera_fruit' must be a 4x4 matrix of finite numbers")
        axis = np.asarray(flat, dtype=np.float64).reshape(4, 4)[:3, 2]
    elif "theta_rad" in f and "phi_rad" in f:
        if not _finite_list([f["theta_rad"], f["phi_rad"]], 2):
            raise InputError(path, f"{where}: 'theta_rad' and 'phi_rad' must be finite numbers")
        axis = approach_axis_from_angles(float(f["theta_rad"]), float(f["phi_rad"]))
    else:
        raise InputError(path, f"{where}: needs 'T_camera_fruit' (or 'theta_rad' and 'phi_rad') for its orientation")
    norm = float(np.linalg.norm(axis))
    if norm < 1e-9:
        raise InputError(path, f"{where}: the approach axis (third column of 'T_camera_fruit') is zero")
    return FruitRecord(index=0, annotation_id=ann_id, ok=True, center_m=np.asarray(f["center_m"], dtype=np.float64),
                       radius_m=float(r), axis=axis / norm, occlusion=occlusion)


def parse_fruits(data: Any, *, path: Path) -> list[FruitFrame]:
    """fruits.json (or fruits_gt.json) → frames, validated; InputError names the file, entry and problem."""
    if not isinstance(data, dict) or "frames" not in data:
        raise InputError(path, "not a fruits file: expected an object with 'frames'")
    if not isinstance(data["frames"], list):
        raise InputError(path, "'frames' must be a list")
    frames = []
    seen: dict[str, int] = {}
    for i, fr in enumerate(data["frames"]):
        where = f"frames[{i}]"
        if not isinstance(fr, dict):
            raise InputError(path, f"{where}: expected an object, got {type(fr).__name__}")
        for key in ("key", "fruits"):
            if key not in fr:
                raise InputError(path, f"{where}: missing key '{key}'")
        if not isinstance(fr["key"], str) or not fr["key"]:
            raise InputError(path, f"{where}: 'key' must be a non-empty string")
        if fr["key"] in seen:
            raise InputError(path, f"{where}: duplicate key {fr['key']!r} (also frames[{seen[fr['key']]}])")
        seen[fr["key"]] = i
        if not isinstance(fr["fruits"], list):
            raise InputError(path, f"{where}: 'fruits' must be a list")
        fruits = []
        for j, f in enumerate(fr["fruits"]):
            rec = _parse_fruit(f, where=f"{where}.fruits[{j}]", path=path)
            fruits.append(FruitRecord(index=j, annotation_id=rec.annotation_id, ok=rec.ok, center_m=rec.center_m,
                                      radius_m=rec.radius_m, axis=rec.axis, occlusion=rec.occlusion))
        frames.append(FruitFrame(index=i, key=fr["key"], fruits=tuple(fruits)))
    return frames


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Angle between two unit vectors in degrees (robust near 0 and 180)."""
    return math.degrees(math.atan2(float(np.linalg.norm(np.cross(a, b))), float(np.dot(a, b))))


def match_fruits(gt: Sequence[FruitRecord], pred: Sequence[FruitRecord], *, match_dist_m: float) -> dict[int, int]:
    """GT position → prediction position: by annotation_id (centres within match_dist_m), then nearest centre
    within match_dist_m."""
    out: dict[int, int] = {}
    used: set[int] = set()
    by_id: dict[int, int] = {}
    for k, p in enumerate(pred):
        if p.annotation_id is not None and p.annotation_id not in by_id:
            by_id[p.annotation_id] = k
    for i, g in enumerate(gt):
        k = by_id.get(g.annotation_id) if g.annotation_id is not None else None
        if k is not None and k not in used and \
                float(np.linalg.norm(pred[k].center_m - g.center_m)) <= match_dist_m:
            out[i] = k
            used.add(k)
    rest_g = [i for i in range(len(gt)) if i not in out]
    rest_p = [k for k in range(len(pred)) if k not in used]
    if rest_g and rest_p:
        gc = np.array([gt[i].center_m for i in rest_g])
        pc = np.array([pred[k].center_m for k in rest_p])
        d = np.linalg.norm(gc[:, None, :] - pc[None, :, :], axis=2)
        order = np.argsort(d, axis=None, kind="mergesort")
        gi_used: set[int] = set()
        for flat in order:
            a, b = divmod(int(flat), len(rest_p))
            if d[a, b] > match_dist_m:
                break
            if a in gi_used or rest_p[b] in used:
                continue
            out[rest_g[a]] = rest_p[b]
            gi_used.add(a)
            used.add(rest_p[b])
    return out


@dataclass
class FruitOutcome:
    """One scored GT fruit."""

    key: str
    index: int
    distance_m: float
    occlusion: float | None
    matched: bool
    in_cone: bool = True  # the true approach axis within CONE_LIMIT_RAD of +z
    centre_err_m: float | None = None
    radius_err_m: float | None = None
    orient_err_deg: float | None = None

    @property
    def centre_ok(self) -> bool:
        return self.centre_err_m is not None and self.centre_err_m <= CENTRE_TOL_M

    @property
    def orient_ok(self) -> bool:
        return self.orient_err_deg is not None and self.orient_err_deg <= ORIENT_TOL_DEG


def _sd(values: Sequence[float]) -> float | None:
    return float(np.std(values, ddof=1)) if len(values) >= 2 else None


def _mean(values: Sequence[float]) -> float | None:
    return float(np.mean(values)) if len(values) else None


def summarise_outcomes(outcomes: Sequence[FruitOutcome], suffix: str = "") -> dict[str, Any]:
    n = len(outcomes)
    matched = [o for o in outcomes if o.matched]
    ce = [o.centre_err_m for o in matched]
    re = [o.radius_err_m for o in matched]
    oe = [o.orient_err_deg for o in matched]
    cone = [o for o in outcomes if o.in_cone]
    oe_cone = [o.orient_err_deg for o in cone if o.matched]
    return {
        f"n_fruits{suffix}": n,
        f"n_matched{suffix}": len(matched),
        f"centre_acc_5cm{suffix}": (sum(o.centre_ok for o in outcomes) / n) if n else None,
        f"orient_acc_10deg{suffix}": (sum(o.orient_ok for o in outcomes) / n) if n else None,
        f"centre_err_mean_m{suffix}": _mean(ce),
        f"centre_err_sd_m{suffix}": _sd(ce),
        f"radius_err_mean_m{suffix}": _mean(re),
        f"radius_err_sd_m{suffix}": _sd(re),
        f"orient_err_mean_deg{suffix}": _mean(oe),
        f"orient_err_sd_deg{suffix}": _sd(oe),
        f"n_fruits_in_cone{suffix}": len(cone),
        f"orient_acc_10deg_in_cone{suffix}": (sum(o.orient_ok for o in cone) / len(cone)) if cone else None,
        f"orient_err_mean_deg_in_cone{suffix}": _mean(oe_cone),
        f"orient_err_sd_deg_in_cone{suffix}": _sd(oe_cone),
    }


@dataclass
class FruitResult:
    metrics: dict[str, Any]
    per_frame: list[dict[str, Any]]
    outcomes: list[FruitOutcome] = field(default_factory=list)
    by_rows: list[dict[str, Any]] = field(default_factory=list)


def evaluate_fruits(gt: Sequence[FruitFrame], pred: Sequence[FruitFrame], *, pred_path: Path,
                    ignore_extra: bool = False, by: str | None = None, gt_path: Path | None = None,
                    match_dist_m: float = 0.10, progress: ProgressFn | None = None) -> FruitResult:
    """Score predicted fruits against the ground truth (see the module's conventions). `progress` wraps the
    per-frame loop (see `core.progress`)."""
    from harvestcli.core.metrics.keys import align_keys

    key_map = align_keys([fr.key for fr in pred], [f.key for f in gt], pred_path=pred_path, gt_path=gt_path)
    pred_by_key: dict[str, FruitFrame] = {}
    n_extra = 0
    for fr in pred:
        if fr.key not in key_map:
            if ignore_extra:
                n_extra += 1
                continue
            raise InputError(pred_path, f"frames[{fr.index}]: key {fr.key!r} is not in the ground truth "
                             "(use --ignore-extra to skip it)")
        pred_by_key[key_map[fr.key]] = fr
    outcomes: list[FruitOutcome] = []
    rows = []
    n_pred_ok = n_rejected = 0
    for fr in tracked(gt, progress=progress, stage="matching"):
        g_ok = [f for f in fr.fruits if f.ok]
        p_fr = pred_by_key.get(fr.key)
        p_all = list(p_fr.fruits) if p_fr else []
        p_ok = [f for f in p_all if f.ok]
        n_pred_ok += len(p_ok)
        n_rejected += len(p_all) - len(p_ok)
        m = match_fruits(g_ok, p_ok, match_dist_m=match_dist_m)
        frame_out = []
        for i, g in enumerate(g_ok):
            dist = float(np.linalg.norm(g.center_m))
            if by == "occlusion" and g.occlusion is None:
                raise InputError(gt_path, f"frames[{fr.index}].fruits[{g.index}]: no 'occlusion' (needed by --by occlusion)")
            tilt = math.acos(max(-1.0, min(1.0, float(g.axis[2]))))
            o = FruitOutcome(key=fr.key, index=g.index, distance_m=dist, occlusion=g.occlusion, matched=i in m,
                             in_cone=tilt <= CONE_LIMIT_RAD + 1e-9)
            if i in m:
                p = p_ok[m[i]]
                o.centre_err_m = float(np.linalg.norm(p.center_m - g.center_m))
                o.radius_err_m = abs(float(p.radius_m) - float(g.radius_m))
                o.orient_err_deg = angle_deg(p.axis, g.axis)
            frame_out.append(o)
        outcomes.extend(frame_out)
        ce = [o.centre_err_m for o in frame_out if o.matched]
        rows.append({
            "key": fr.key, "predicted": p_fr is not None, "n_gt": len(g_ok), "n_pred_ok": len(p_ok),
            "n_rejected": len(p_all) - len(p_ok), "n_matched": len(m),
            "centre_ok": sum(o.centre_ok for o in frame_out), "orient_ok": sum(o.orient_ok for o in frame_out),
            "centre_err_mean_m": _mean(ce),
            "orient_err_mean_deg": _mean([o.orient_err_deg for o in frame_out if o.matched]),
        })
    metrics = summarise_outcomes(outcomes)
    for label, low, high in DISTANCE_BINS:
        sel = [o for o in outcomes if low <= o.distance_m < high]
        if sel or (label, low, high) in THESIS_DISTANCE_BINS:
            metrics.update(summarise_outcomes(sel, suffix=f"_{label}"))
    metrics.update({"n_frames": len(gt), "n_pred_ok": n_pred_ok, "n_rejected": n_rejected,
                    "n_frames_extra_ignored": n_extra, "match_dist_m": match_dist_m})
    by_rows = []
    if by in ("distance", "occlusion"):
        bins = DISTANCE_BINS if by == "distance" else OCCLUSION_BINS
        for label, _low, _high in bins:
            sel = [o for o in outcomes if bin_of(o.distance_m if by == "distance" else o.occlusion, bins) == label]
            if not sel:
                continue
            s = summarise_outcomes(sel)
            by_rows.append({"bin": label, **s})
            if by == "occlusion":
                metrics.update(summarise_outcomes(sel, suffix=f"_{label}"))
    return FruitResult(metrics=metrics, per_frame=rows, outcomes=outcomes, by_rows=by_rows)
