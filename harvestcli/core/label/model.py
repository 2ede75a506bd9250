"""The labeller model on disk: `labeller.npz` (arrays, no pickle) + `labeller.json` (metadata) + the ROI filter's
state dict `labeller_filter.pt` beside them."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from harvestcli.core.atomic import atomic_path, write_json
from harvestcli.core.errors import InputError
from harvestcli.core.label.features import LEVEL_SCALES
from harvestcli.core.label.pixels import PixelModel

FORMAT = "harvest-labeller"
# 2: class-normalised pixel likelihoods (the template and threshold of a version-1 model no longer fit)
# 3: the ROI filter regresses boxes and runs after the NCC refinement (a version-2 filter and thresholds no longer fit)
VERSION = 3
FILTER_NAME = "labeller_filter.pt"
_ARRAYS = ("feat_mean", "feat_std", "projection", "kernel_class", "kernel_mean", "kernel_var")


@dataclass(kw_only=True)
class LabellerParams:
    """Settings fixed at fit time (saved in the metadata)."""

    window_px: int = 6
    scales: tuple[int, ...] = LEVEL_SCALES
    patch_area_px: tuple[float, float] = (250.0, 2000.0)
    merge_iou: float = 0.7  # across levels; the refined boxes' final NMS (final_iou) removes the rest
    final_iou: float = 0.4
    filter_min_prob: float = 0.5

    def to_dict(self) -> dict[str, Any]:
        return {"window_px": self.window_px, "scales": list(self.scales), "patch_area_px": list(self.patch_area_px),
                "merge_iou": self.merge_iou, "final_iou": self.final_iou, "filter_min_prob": self.filter_min_prob}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> LabellerParams:
        return cls(window_px=int(d["window_px"]), scales=tuple(int(s) for s in d["scales"]),
                   patch_area_px=(float(d["patch_area_px"][0]), float(d["patch_area_px"][1])),
                   merge_iou=float(d["merge_iou"]), final_iou=float(d["final_iou"]),
                   filter_min_prob=float(d["filter_min_prob"]))


@dataclass(kw_only=True)
class LabellerModel:
    pixels: PixelModel
    template: np.ndarray  # (T, T) float32 average-apple foreground template
    params: LabellerParams = field(default_factory=LabellerParams)
    score_threshold: float = 0.5  # labels below this NCC score are dropped (chosen on the fit images)
    filter_state: Any = None  # the ROI filter's state dict, or None when the model has no filter
    info: dict[str, Any] = field(default_factory=dict)  # how it was fitted
    path: Path | None = None

    @property
    def has_filter(self) -> bool:
        return self.filter_state is not None or (self.path is not None and (self.path.parent / FILTER_NAME).is_file())


def save_model(model: LabellerModel, directory: str | os.PathLike[str]) -> Path:
    """Write DIR/labeller.npz, DIR/labeller.json and (with a filter) DIR/labeller_filter.pt; returns the .npz path."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    npz = d / "labeller.npz"
    arrays = {name: getattr(model.pixels, name) for name in _ARRAYS}
    arrays["template"] = model.template
    with atomic_path(npz) as tmp:
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, **arrays)
    meta = {
        "format": FORMAT, "version": VERSION, "class_names": list(model.pixels.class_names),
        "background_below": model.pixels.background_below, "params": model.params.to_dict(),
        "score_threshold": model.score_threshold, "filter": FILTER_NAME if model.filter_state is not None else None,
        "info": model.info,
    }
    write_json(d / "labeller.json", meta, indent=2)
    if model.filter_state is not None:
        from harvestcli.core.label.roi_filter import save_filter

        save_filter(d / FILTER_NAME, model.filter_state)
    model.path = npz
    return npz


def _metadata_path(npz: Path) -> Path:
    return npz.with_suffix(".json")


def load_model(path: str | os.PathLike[str]) -> LabellerModel:
    """Read a labeller model (the .npz, or the folder holding labeller.npz). The filter loads lazily."""
    p = Path(path)
    if p.is_dir():
        p = p / "labeller.npz"
    if not p.is_file():
        raise InputError(p, "no such labeller model (expected labeller.npz written by `harvest label --fit`)")
    meta_path = _metadata_path(p)
    if not meta_path.is_file():
        raise InputError(meta_path, "missing: a labeller model needs its .json metadata beside the .npz")
    try:
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise InputError(meta_path, f"malformed labeller metadata: {err}") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise InputError(meta_path, f"not a labeller model (format is {meta.get('format') if isinstance(meta, dict) else None!r}, "
                                    f"expected {FORMAT!r})")
    if meta.get("version") != VERSION:
        raise InputError(meta_path, f"labeller model version {meta.get('version')!r}; this harvest reads version {VERSION}: "
                                    "fit it again with `harvest label --fit`")
    try:
        with np.load(p, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError) as err:
        raise InputError(p, f"cannot read the labeller arrays: {err}") from None
    missing = [k for k in (*_ARRAYS, "template") if k not in arrays]
    if missing:
        raise InputError(p, f"labeller arrays lack {', '.join(missing)}")
    try:
        params = LabellerParams.from_dict(meta["params"])
        names = [str(n) for n in meta["class_names"]]
        pixels = PixelModel(class_names=names, background_below=float(meta.get("background_below", 0.3)),
                            **{k: arrays[k] for k in _ARRAYS})
        k, dim = pixels.kernel_mean.shape
        if pixels.projection.shape[1] != dim or pixels.kernel_var.shape != (k, dim) or pixels.kernel_class.shape != (k,):
            raise ValueError("array shapes disagree")
        if int(pixels.kernel_class.max()) >= len(names):
            raise ValueError("a kernel refers to an unknown class")
    except (KeyError, TypeError, ValueError, IndexError) as err:
        raise InputError(meta_path, f"inconsistent labeller model: {err}") from None
    return LabellerModel(pixels=pixels, template=arrays["template"].astype(np.float32), params=params,
                         score_threshold=float(meta.get("score_threshold", 0.5)),
                         filter_state=None, info=dict(meta.get("info", {})), path=p)


def default_model_path() -> Path:
    """The built-in model shipped in the package (harvestcli/data/labeller.npz)."""
    return Path(__file__).resolve().parents[2] / "data" / "labeller.npz"
