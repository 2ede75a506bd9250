"""Measuring a trained checkpoint on held-out datasets and packaging it as shipped weights + JSON sidecar."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from harvestcli.core.atomic import write_json

FIGURE_KEYS = ("f1", "precision", "recall", "f1_pooled", "ap50", "ap", "best_f1", "best_conf", "iou_box",
               "n_images", "n_pred")


def evaluate_weights(weights: str | Path, datasets: Sequence[str | Path], *, imgsz: int, conf_thr: float = 0.5,
                     iou_thr: float = 0.5, nms_iou: float = 0.45, max_dets: int = 300, batch: int = 8,
                     amp: str | None = None) -> dict[str, Any]:
    """Detection metrics (harvestcli.core.metrics: thesis per-image F1 at `conf_thr`, AP50, ...) of a checkpoint
    on the merged `datasets`, images letterboxed to `imgsz` exactly as in validation."""
    from harvestcli.core.io.formats import load_dataset
    from harvestcli.core.metrics import evaluate_detection
    from harvestcli.core.nn.checkpoint import load_model
    from harvestcli.core.nn.data.detection import merge_datasets, samples_from_dataset
    from harvestcli.core.nn.inference import predict_samples, predictions_dataset

    model, cfg = load_model(weights)
    gt = merge_datasets([load_dataset(d) for d in datasets])
    samples = samples_from_dataset(gt, category_ids=cfg.category_ids)
    dets = predict_samples(model, samples, config=cfg, imgsz=imgsz, batch=batch, conf_thr=0.01, iou_thr=nms_iou,
                           max_det=max_dets, amp=amp)
    ev = evaluate_detection(gt, predictions_dataset(gt, samples, dets, category_ids=cfg.category_ids),
                            iou_thr=iou_thr, conf_thr=conf_thr, max_dets=max_dets)
    out = {k: ev.metrics.get(k) for k in FIGURE_KEYS}
    out.update({"imgsz": imgsz, "conf_thr": conf_thr, "iou_thr": iou_thr, "datasets": [str(d) for d in datasets]})
    return out


def package_weights(src: str | Path, dst: str | Path, *, sidecar: dict[str, Any]) -> dict[str, Any]:
    """`dst` (float16 model-only checkpoint) and `dst` with suffix .json (the sidecar plus file facts)."""
    from harvestcli.core.nn.checkpoint import export_weights, load_checkpoint
    from harvestcli.core.nn.modeling.model import build_model, count_parameters

    export_weights(src, dst, half=True, meta={"sidecar": Path(dst).with_suffix(".json").name})
    ck = load_checkpoint(dst)
    info = dict(sidecar)
    info["file"] = {"name": Path(dst).name, "bytes": Path(dst).stat().st_size, "dtype": "float16",
                    "parameters": count_parameters(build_model(ck["model_config"])),
                    "model_config": json.loads(ck["model_config"].to_json())}
    write_json(Path(dst).with_suffix(".json"), info, indent=1)
    return info


def shift_objectness(src: str | Path, dst: str | Path, *, offset: float) -> None:
    """A copy of checkpoint `src` whose objectness logits are all shifted by `offset` (the objectness bias of
    every anchor of every level): a monotonic re-calibration of the scores (ranking, AP and NMS unchanged)
    that moves the operating point at a given score threshold."""
    import torch

    from harvestcli.core.nn.checkpoint import load_checkpoint, save_checkpoint

    ck = load_checkpoint(src)
    cfg = ck["model_config"]
    sd = dict(ck["model"])
    no = 5 + cfg.num_classes
    n = 0
    for key in list(sd):
        if key.startswith("head.preds.") and key.endswith(".bias"):
            b = sd[key].clone()
            idx = torch.arange(4, b.numel(), no)
            b[idx] = (b[idx].float() + offset).to(b.dtype)
            sd[key] = b
            n += 1
    if n != len(cfg.strides):
        raise ValueError(f"{src}: expected {len(cfg.strides)} head prediction biases, found {n}")
    extra = {k: v for k, v in ck.items() if k not in ("format", "version", "model_config", "model")}
    save_checkpoint(dst, model_config=cfg, model_state=sd, extra=extra)
