"""`harvest model-fruits`: an RGB-D SOURCE and a COCO predictions file → fruits.json (SPEC §2), with optional
per-frame PLY clouds and a Foxglove MCAP log, resumable.

Frames are matched to the predictions' image entries by key (SPEC §1: a frame's key is its path relative to the
source folder, or TOPIC@STAMP_NS): first `file_name == key`; then, for image sources, the same file on disk
(`source folder / key` against `predictions folder / file_name`: synth's `color/000000.png` beside
annotations.json matches the key `000000.png` of the source `DIR/color`); then, for recordings, the entry's
`topic` and `stamp_ns`; then a unique entry whose `file_name` ends with `/KEY` (or the key with `/file_name`).
Frames with no entry are skipped and counted. A frame is written under its entry's `file_name` (the frame key
whenever the predictions were made from the same source; otherwise the frame's own key is kept as `frame_key`),
so fruits.json joins with the predictions and their ground truth by key.
"""

from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from harvestcli.core.atomic import write_json
from harvestcli.core.errors import InputError, UsageError
from harvestcli.core.fruits.model import FruitConfig, FruitResult, model_instances
from harvestcli.core.progress import ProgressFn
from harvestcli.core.records import Annotation, Dataset, Frame, ImageEntry
from harvestcli.core.runs import settings_differ

CHECKPOINT_S = 10.0


def _norm(path: Path) -> str:
    return os.path.normcase(os.path.normpath(os.path.abspath(path)))


class PredictionIndex:
    """Finds the predictions' image entry of a frame (see the module docstring for the order of the rules)."""

    def __init__(self, ds: Dataset) -> None:
        self.ds = ds
        self.by_name: dict[str, ImageEntry] = {}
        self.by_path: dict[str, ImageEntry] = {}
        self.by_stamp: dict[tuple[str, int], ImageEntry] = {}
        for im in ds.images:
            self.by_name.setdefault(im.file_name, im)
            if ds.root is not None and "@" not in im.file_name:
                self.by_path.setdefault(_norm(ds.root / im.file_name), im)
            topic, stamp = im.extra.get("topic"), im.extra.get("stamp_ns")
            if isinstance(topic, str) and isinstance(stamp, int):
                self.by_stamp.setdefault((topic.lstrip("/"), stamp), im)
        self.annotations = ds.annotations_by_image()

    def find(self, frame: Frame, *, base: Path | None) -> ImageEntry | None:
        key = frame.key
        if key in self.by_name:
            return self.by_name[key]
        if base is not None and "@" not in key:
            hit = self.by_path.get(_norm(base / key))
            if hit is not None:
                return hit
        if frame.topic or "@" in key:
            topic = (frame.topic or key.rsplit("@", 1)[0]).lstrip("/")
            hit = self.by_stamp.get((topic, frame.stamp_ns))
            if hit is not None:
                return hit
        k = key.replace("\\", "/")
        matches = [im for name, im in self.by_name.items()
                   if name.replace("\\", "/").endswith("/" + k) or k.endswith("/" + name.replace("\\", "/"))]
        return matches[0] if len(matches) == 1 else None


def _source_base(source: Any) -> Path | None:
    path = Path(source.path)
    kind = getattr(source, "kind", "")
    if kind == "images":
        return path if path.is_dir() else path.parent
    if kind == "coco":
        return path.parent
    return None


def _instances(index: PredictionIndex, im: ImageEntry, frame: Frame, *, predictions_path: Path,
               min_score: float) -> list[tuple[Annotation, np.ndarray]]:
    from harvestcli.core.io.formats.coco import mask_from_rle

    H, W = frame.depth.shape
    out = []
    for ann in index.annotations.get(im.id, []):
        if ann.category_id != 1 or (ann.score is not None and ann.score < min_score):
            continue
        if ann.rle is not None:
            h, w = (int(v) for v in ann.rle["size"])
            if (h, w) != (H, W):
                raise InputError(predictions_path, f"annotation id {ann.id} (image {im.file_name!r}): mask is "
                                 f"{w}x{h} but the frame's depth is {W}x{H}")
            mask = mask_from_rle(ann.rle)
        else:  # boxes only: the box's pixels, the denoising keeps the fruit
            x, y, w, h = ann.bbox_xywh
            mask = np.zeros((H, W), dtype=bool)
            mask[max(int(y), 0):min(int(math.ceil(y + h)), H), max(int(x), 0):min(int(math.ceil(x + w)), W)] = True
        out.append((ann, mask))
    return out


def frame_record(frame: Frame, fruits: list[FruitResult], *, key: str | None = None) -> dict[str, Any]:
    """A fruits.json frame. `key`: the predictions' file_name when it differs from the frame's own key (which is
    then kept as `frame_key`), so fruits.json joins with the predictions and their ground truth by key."""
    rec: dict[str, Any] = {"key": key or frame.key, "stamp_ns": int(frame.stamp_ns), "frame_id": frame.frame_id,
                           "intrinsics": frame.intrinsics.to_dict(), "fruits": [f.record() for f in fruits]}
    if key and key != frame.key:
        rec["frame_key"] = frame.key
    return rec


def result_from_record(rec: dict[str, Any]) -> FruitResult:
    """A fruits.json fruit back as a FruitResult (no points): what --resume feeds to the MCAP writer."""
    ok = rec.get("status") == "ok"
    return FruitResult(
        id=int(rec.get("id", 0)), annotation_id=rec.get("annotation_id"), status="ok" if ok else "rejected",
        reason=rec.get("reason", ""), center=np.asarray(rec["center_m"], dtype=np.float64) if ok else None,
        radius=float(rec["radius_m"]) if ok else None, theta=float(rec.get("theta_rad") or 0.0),
        phi=float(rec.get("phi_rad") or 0.0),
        T_camera_fruit=np.asarray(rec["T_camera_fruit"], dtype=np.float64) if ok else None,
        n_points=int(rec.get("n_points", 0)), votes=int(rec.get("votes", 0)))


def load_previous(path: Path, *, expect: dict[str, Any] | None = None) -> list[dict[str, Any]]:
    """The frames of an earlier fruits.json (for --resume); InputError when it is not one, UsageError when it was
    made from other inputs or settings than `expect` ({"config": ..., "inputs": ...}; keys an older file lacks are
    not checked)."""
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as err:
        raise InputError(path, f"cannot resume: malformed JSON at line {err.lineno} column {err.colno}: {err.msg}") from None
    except (OSError, UnicodeDecodeError) as err:
        raise InputError(path, f"cannot resume: {err}") from None
    if not isinstance(data, dict) or not isinstance(data.get("frames"), list):
        raise InputError(path, "cannot resume: not a fruits.json (expected an object with a 'frames' list)")
    for i, fr in enumerate(data["frames"]):
        if not isinstance(fr, dict) or not isinstance(fr.get("key"), str) or not isinstance(fr.get("fruits"), list):
            raise InputError(path, f"cannot resume: frames[{i}] needs 'key' and a 'fruits' list")
    differ = []  # one message for every section (config, inputs), as runs.check_same_settings words it
    for section, now in (expect or {}).items():
        before = data.get(section)
        if isinstance(before, dict) and isinstance(now, dict):
            differ += settings_differ(before, now)
    if differ:
        raise UsageError(f"--resume: {path} was made with {', '.join(differ)}; use the same inputs and settings "
                         "or a new --out")
    return data["frames"]


def run_model_fruits(
    source_path: str | os.PathLike[str], *, predictions_path: str | os.PathLike[str], out_path: str | os.PathLike[str],
    config: FruitConfig, source_options: Any = None, ply_dir: str | os.PathLike[str] | None = None,
    mcap_out: str | os.PathLike[str] | None = None, resume: bool = False, min_score: float = 0.5,
    progress: ProgressFn | None = None,
) -> dict[str, Any]:
    """Model the fruits of every frame of SOURCE that the predictions list; write fruits.json; return a summary."""
    from dataclasses import replace

    from harvestcli.core.fruits.export import SceneWriter, write_frame_ply
    from harvestcli.core.io.formats.coco import load_coco
    from harvestcli.core.io.sources import SourceOptions, open_source
    from harvestcli.core.names import file_safe

    predictions_path, out_path = Path(predictions_path), Path(out_path)
    ds = load_coco(predictions_path)
    index = PredictionIndex(ds)
    options = replace(source_options or SourceOptions(), require_depth=True)
    source = open_source(source_path, options)
    base = _source_base(source)
    previous: dict[str, dict[str, Any]] = {}
    # what a resumed file must have been made from: the same source, predictions and fitting settings
    inputs = {"source": str(Path(source_path).resolve()), "predictions": str(predictions_path.resolve())}
    if resume and out_path.exists():
        previous = {fr["key"]: fr for fr in load_previous(out_path, expect={"config": json.loads(json.dumps(
            config.to_dict())), "inputs": inputs})}
    scene = SceneWriter(mcap_out) if mcap_out else None
    records: list[dict[str, Any]] = []
    seen: set[str] = set()
    counts = {"frames": 0, "resumed": 0, "unmatched": 0, "fruits": 0, "ok": 0, "rejected": 0, "clamped": 0}
    fit_s = fit_cpu_s = 0.0
    last_save = time.monotonic()
    wrap = progress or (lambda it, total, stage: it)

    def save() -> None:
        rest = [fr for k, fr in previous.items() if k not in seen]
        write_json(out_path, {"frames": records + rest, "config": config.to_dict(), "inputs": inputs})

    try:
        for n, frame in enumerate(wrap(source.frames(), source.count_hint(), "model-fruits")):
            im = index.find(frame, base=base)
            if im is None:
                counts["unmatched"] += 1
                continue
            key = im.file_name
            if key in seen:
                continue
            seen.add(key)
            log_ns = frame.stamp_ns if frame.stamp_ns > 0 else n * 100_000_000
            if key in previous:
                rec = previous[key]
                records.append(rec)
                counts["resumed"] += 1
                if scene is not None:
                    scene.write([result_from_record(f) for f in rec["fruits"]], stamp_ns=log_ns,
                                frame_id=rec.get("frame_id", ""), key=key)
                continue
            if frame.depth is None:
                raise InputError(frame.source or source_path, f"frame {frame.key!r} has no depth: model-fruits needs "
                                 "RGB-D (give --depth-dir for image folders, or --depth-topic for recordings)")
            if frame.intrinsics is None:
                raise InputError(frame.source or source_path, f"frame {frame.key!r} has no camera intrinsics: give "
                                 "--intrinsics (camera_info YAML or JSON) or --info-topic")
            inst = _instances(index, im, frame, predictions_path=predictions_path, min_score=min_score)
            t0, c0 = time.perf_counter(), time.process_time()
            fruits = model_instances(frame.depth, frame.intrinsics, inst, config=config, key=frame.key)
            fit_s += time.perf_counter() - t0
            fit_cpu_s += time.process_time() - c0
            records.append(frame_record(frame, fruits, key=key))
            counts["frames"] += 1
            counts["fruits"] += len(fruits)
            counts["ok"] += sum(f.status == "ok" for f in fruits)
            counts["rejected"] += sum(f.status != "ok" for f in fruits)
            counts["clamped"] += sum(f.clamped for f in fruits)
            if ply_dir is not None:
                write_frame_ply(Path(ply_dir) / f"{file_safe(key)}.ply", fruits)
            if scene is not None:
                scene.write(fruits, stamp_ns=log_ns, frame_id=frame.frame_id, key=key)
            if time.monotonic() - last_save > CHECKPOINT_S:
                save()
                last_save = time.monotonic()
    except BaseException:
        if scene is not None:
            scene.abort()
        if records:
            save()  # what is done so far, for --resume
        raise
    if not records and not previous:
        names = ", ".join(repr(im.file_name) for im in ds.images[:3])
        raise InputError(predictions_path, f"no frame of {source_path} matches an image of the predictions "
                         f"(file_name {names}{', ...' if len(ds.images) > 3 else ''}): the file_names must be the "
                         "frame keys (paths relative to the source folder, or TOPIC@STAMP_NS)")
    save()
    if scene is not None:
        scene.close()
    return {
        "out": str(out_path), "method": config.method, "frames": counts["frames"] + counts["resumed"],
        "resumed": counts["resumed"], "unmatched_frames": counts["unmatched"], "fruits": counts["fruits"],
        "ok": counts["ok"], "rejected": counts["rejected"], "clamped": counts["clamped"],
        "fit_ms_per_fruit": round(1000.0 * fit_s / counts["fruits"], 3) if counts["fruits"] else None,
        "fit_cpu_ms_per_fruit": round(1000.0 * fit_cpu_s / counts["fruits"], 3) if counts["fruits"] else None,
        "ply_dir": str(ply_dir) if ply_dir else None, "mcap_out": str(mcap_out) if mcap_out else None,
    }
