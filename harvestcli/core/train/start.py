"""A new run's network: its ModelConfig (anchors from --anchors, the --init checkpoint's, or k-means on the
training boxes as augmentation sees them), freshly built, then --pretrained backbone weights or the --init
checkpoint's matching tensors copied in. A resumed run's network comes from its last.pt instead."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch

from harvestcli.core.errors import InputError
from harvestcli.core.nn.checkpoint import load_checkpoint, warm_start
from harvestcli.core.nn.data.detection import AugmentConfig, Sample, training_box_sizes
from harvestcli.core.nn.modeling.anchors import anchors_per_level, kmeans_anchors, mean_best_iou
from harvestcli.core.nn.modeling.backbone import load_pretrained
from harvestcli.core.nn.modeling.model import ModelConfig, build_model
from harvestcli.core.train.config import TrainConfig


def start_model(config: TrainConfig, *, task: Any, train_samples: list[Sample], aug: AugmentConfig,
                cb: Callable[[dict[str, Any]], None] | None) -> tuple[ModelConfig, torch.nn.Module]:
    """(model config, model) a new run starts from; `task`: the DaSNet side (train.segmenter.SegTask) or None;
    `cb` (rank 0) gets the "init" and "anchors" events. InputError naming --init when it cannot start this run."""
    anchors = config.anchors
    anchor_fit = None
    init_ckpt = load_checkpoint(config.init) if config.init != "none" else None
    if init_ckpt is not None:
        ic = init_ckpt["model_config"]
        if (ic.backbone, ic.width) != (config.backbone, config.width):
            raise InputError(config.init, f"is a {ic.backbone} (width {ic.width}) model; --backbone "
                             f"{config.backbone} --width {config.width} cannot start from it")
        if list(ic.category_ids) != list(config.category_ids):  # the class logits would change meaning
            raise InputError(config.init, f"predicts categories {list(ic.category_ids)}, this run "
                             f"{list(config.category_ids)}")
    if anchors is None and init_ckpt is not None:  # the warm-started head predicts relative to these
        anchors = ic.anchors
    if anchors is None:
        wh = (task.box_sizes(train_samples, seed=config.seed) if task else
              training_box_sizes(train_samples, imgsz=config.imgsz, seed=config.seed, aug=aug))
        if len(wh) >= 6:
            a = kmeans_anchors(wh, k=6, seed=config.seed)
            anchors = anchors_per_level(a)
            anchor_fit = mean_best_iou(wh, a)
    model_config = ModelConfig(model=config.model, backbone=config.backbone, width=config.width,
                               num_classes=len(config.category_ids), category_ids=list(config.category_ids),
                               category_names=[{1: "apple", 2: "branch"}.get(c, str(c)) for c in config.category_ids],
                               imgsz=config.imgsz, neck_channels=config.neck_channels,
                               **({"anchors": anchors} if anchors else {}), **(task.model_fields() if task else {}))
    model = build_model(model_config)
    if config.pretrained:
        load_pretrained(model.backbone, config.pretrained)
    if init_ckpt is not None:
        n_init = warm_start(model, init_ckpt, path=config.init)
        if task:
            task.check_init(init_ckpt["model_config"], copied=n_init, total=len(model.state_dict()))
        if cb:  # shapes match, hyperparameters may not (DaSNet-v2's ASPP dilations 1,2,4 vs LedNet's 1,3,6)
            cb({"event": "init", "path": config.init, "tensors": n_init, "of": len(model.state_dict()),
                "init_aspp_dilations": list(init_ckpt["model_config"].aspp_dilations),
                "aspp_dilations": list(model_config.aspp_dilations)})
    if cb:
        cb({"event": "anchors", "anchors": model_config.anchors, "mean_best_iou": anchor_fit})
    return model_config, model
