"""What `train.detector.train` does differently for DaSNet-v1/v2 (`--model dasnet-v1|dasnet-v2`): one `SegTask` the
training loop asks for the model settings, the dataset and collate function, the per-epoch freezing and loss
switches (schedules M1/M2, `--freeze-epochs`), the loss, and the validation metrics.

Validation (rank 0): the validation images letterboxed to `val_imgsz`, decoded as `harvest segment` decodes
them; box metrics of `harvestcli.core.metrics` on every image (thesis per-image `f1`, `precision`, `recall`,
`ap50`, ... at `conf_thr`), `iou_mask` (mean mask IoU of the box-matched pairs at `conf_thr`) on the images
whose ground truth has masks, and the semantic IoUs (`iou_apple`, `iou_branch`, `miou`, pooled over pixels)
on the images with a semantic map.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from typing import Any

import numpy as np
import torch

from harvestcli.core.errors import InputError, UsageError
from harvestcli.core.nn.data.segmentation import (
    SegAugmentConfig,
    SegSample,
    SegTrainDataset,
    seg_collate,
    seg_samples_from_dataset,
)
from harvestcli.core.nn.losses.detection import LossConfig
from harvestcli.core.nn.losses.segmentation import SegLossConfig, dasnet_loss
from harvestcli.core.nn.modeling.dasnet import SCHEDULES, VARIANTS, frozen_modules, set_trainable
from harvestcli.core.records import Annotation, Dataset

Callback = Callable[[dict[str, Any]], None]
EXTRA_COLUMNS = ("loss_mask", "loss_sem", "iou_mask", "iou_apple", "iou_branch", "miou")
METRIC_KEYS = ("iou_mask", "iou_apple", "iou_branch", "miou")
MASK_BOX_CHANNELS = 16  # DaSNet-v2 trained here: its mask decoder also reads the box's pixels (nn.modeling.mask_head)
# ... inside the detected box scaled by this: room for the mask past a box that cuts the fruit short (the loss
# trains the decoder on the network's own boxes, nn.losses.segmentation)
MASK_BOX_SCALE = 1.15


def check_options(config) -> None:
    """UsageError for DaSNet options that do not fit (called from TrainConfig.__post_init__)."""
    if config.variant not in VARIANTS:
        raise UsageError(f"--variant must be one of {', '.join(VARIANTS)}, got {config.variant!r}")
    if config.schedule not in SCHEDULES:
        raise UsageError(f"--schedule must be one of {', '.join(SCHEDULES)}, got {config.schedule!r}")
    if config.model == "dasnet-v2" and config.schedule != "M1":
        raise UsageError("--schedule M2 applies to dasnet-v1; dasnet-v2 trains jointly with --freeze-epochs")
    if config.mask_only and config.init in (None, "none"):
        raise UsageError("--mask-only trains the mask path of a trained network: give it with --init")
    if config.mask_lovasz < 0:
        raise UsageError(f"--mask-lovasz must be at least 0, got {config.mask_lovasz}")
    if config.freeze_epochs is not None and not 0 <= config.freeze_epochs <= config.epochs:
        raise UsageError(f"--freeze-epochs must lie in 0..--epochs ({config.epochs}), got {config.freeze_epochs}")


class SegTask:
    """The DaSNet side of the training loop, for one TrainConfig."""

    csv_columns = EXTRA_COLUMNS
    loss_keys = ("box", "obj", "cls", "mask", "sem")
    metric_keys = METRIC_KEYS

    def __init__(self, config) -> None:
        self.config = config
        self.v2 = config.model == "dasnet-v2"
        self.detection_on = True
        self.segmentation_on = True
        self.semantics_on = True  # the semantic term within segmentation (off with --mask-only)
        self.mask_size = 28
        if config.freeze_epochs is None:  # resolved once and saved with the run, so --resume with more epochs
            config.freeze_epochs = self._default_freeze_epochs()  # keeps the schedule it started with

    # -- set-up -------------------------------------------------------------------------------------------------

    @property
    def freeze_epochs(self) -> int:
        return int(self.config.freeze_epochs)

    def _default_freeze_epochs(self) -> int:
        """v2: backbone-frozen epochs (default 2/3 of the epochs with --pretrained or --init, else 0: a random
        backbone is not worth freezing); v1 M2: the detection-only epochs (default 2/3)."""
        c = self.config
        if self.v2 and (c.mask_only or not (c.pretrained or c.init not in (None, "none"))):
            return 0
        return int(round(c.epochs * 2 / 3))

    def model_fields(self) -> dict[str, Any]:
        if self.v2:
            return {"aspp_dilations": [1, 2, 4], "mask_size": self.mask_size, "mask_box_channels": MASK_BOX_CHANNELS,
                    "mask_box_scale": MASK_BOX_SCALE}
        return {"variant": self.config.variant, "aspp_branch_channels": 64, "aspp_dilations": [1, 3, 6]}

    def loss_config(self) -> SegLossConfig:
        c = self.config
        alpha, neg = c.alpha, c.neg_form
        if self.v2 and alpha == 1.0 and neg == "square":  # LedNet's defaults untouched: DaSNet-v2's focal form
            alpha, neg = 8.0, "focal"
        det = LossConfig(alpha=alpha, beta=c.beta, gamma=c.gamma, neg_form=neg, box_weight=c.box_weight)
        return SegLossConfig(det=det, mask_weight=c.mask_weight, mask_lovasz=c.mask_lovasz, sem_weight=c.sem_weight,
                             branch_only=self.v2)

    @property
    def best_key(self) -> str:
        """The validation figure the best epoch maximises: box F1, or with --mask-only (whose boxes do not change)
        the instance masks' IoU."""
        return "iou_mask" if self.config.mask_only else "f1"

    def samples(self, ds: Dataset) -> list[SegSample]:
        """The training samples; with --mask-only only the frames with instance masks (the rest teach nothing)."""
        samples = seg_samples_from_dataset(ds, category_ids=self.config.category_ids)
        if self.config.mask_only:
            samples = [s for s in samples if s.has_masks]
            if not samples:
                raise InputError(self.config.data[0], "--mask-only: no training image has instance masks")
        return samples

    def check_init(self, init_config, *, copied: int, total: int) -> None:
        """--mask-only freezes all but the mask path where --init left it: every tensor and every setting that
        shapes the frozen outputs must be --init's (InputError naming it otherwise)."""
        if not self.config.mask_only:
            return
        if init_config.model != "dasnet-v2" or copied != total:
            raise InputError(self.config.init, f"--mask-only needs a DaSNet-v2 of this design to start from: "
                             f"it is a {init_config.model} and gives {copied} of the {total} tensors")
        want = self.model_fields()
        for name in ("aspp_dilations", "mask_size", "mask_box_channels", "mask_box_scale"):
            got = getattr(init_config, name, None)
            if (list(got) if isinstance(got, (list, tuple)) else got) != want[name]:
                raise InputError(self.config.init, f"--mask-only: its {name} is {got}, this run's {want[name]}")

    def box_sizes(self, samples: list[SegSample], *, seed: int, draws: int = 4) -> np.ndarray:
        """Box sizes (N, 2) as training sees them: native size times the crop's scale (0.5-1.5)."""
        rng = np.random.default_rng(seed)
        wh = [s.boxes[:, 2:] - s.boxes[:, :2] for s in samples if len(s.boxes)]
        if not wh:
            return np.zeros((0, 2))
        wh = np.concatenate(wh)
        return np.concatenate([wh * rng.uniform(0.5, 1.5, (len(wh), 1)) for _ in range(draws)])

    def dataset(self, samples: list[SegSample], *, imgsz: int, seed: int) -> SegTrainDataset:
        return SegTrainDataset(samples, imgsz=imgsz, seed=seed, mask_size=self.mask_size,
                               aug=SegAugmentConfig(min_visible=self.config.min_visible))

    collate = staticmethod(seg_collate)

    # -- per epoch ----------------------------------------------------------------------------------------------

    def begin_epoch(self, model: torch.nn.Module, epoch: int) -> None:
        """Freeze what this epoch freezes (after the loop's `train()`), switch the loss terms."""
        set_trainable([model], True)
        model.train()
        self.semantics_on = not self.config.mask_only
        if self.config.mask_only:
            frozen, self.detection_on, self.segmentation_on = mask_only_frozen_modules(model), False, True
        else:
            frozen, self.detection_on, self.segmentation_on = frozen_modules(
                model, epoch=epoch, schedule=self.config.schedule, freeze_epochs=self.freeze_epochs)
        set_trainable(frozen, False)

    def loss(self, out, labels: dict[str, torch.Tensor], *, model: torch.nn.Module, model_config,
             loss_config: SegLossConfig) -> tuple[torch.Tensor, dict[str, Any]]:
        # a run whose model predates mask_box_scale (1.0) trained its decoder on the ground-truth boxes: resumed,
        # it goes on that way; runs made since (MASK_BOX_SCALE) train it on the network's own boxes
        own_boxes = float(getattr(model_config, "mask_box_scale", 1.0)) != 1.0
        if loss_config.mask_on_predicted_boxes != own_boxes:
            loss_config = replace(loss_config, mask_on_predicted_boxes=own_boxes)
        return dasnet_loss(out, labels, decoder=getattr(model, "mask_decoder", None), anchors=model_config.anchors,
                           strides=model_config.strides, config=loss_config, detection=self.detection_on,
                           segmentation=self.segmentation_on, semantics=self.semantics_on)

    def best_eligible(self, epoch: int) -> bool:
        """Whether epoch (1-based) may become best.pt: in DaSNet-v1's M2 the segmentation heads train only after
        the detection-only epochs, and detection is frozen after them, so box F1 alone would keep an epoch whose
        semantic head is untrained."""
        return self.v2 or self.config.schedule != "M2" or epoch > self.freeze_epochs

    @staticmethod
    def tie_break(row: dict[str, Any]) -> float:
        """Between epochs of equal box F1 (M2's segmentation phase): the better validation segmentation."""
        miou = row.get("miou")
        return float(miou) if miou is not None else -1.0

    # -- validation ---------------------------------------------------------------------------------------------

    def validate(self, model: torch.nn.Module, *, gt: Dataset, model_config, callback: Callback | None = None,
                 keep: dict | None = None) -> dict[str, Any]:
        c = self.config
        return validate_segmentation(model, gt=gt, model_config=model_config, imgsz=c.val_imgsz or c.imgsz,
                                     batch=c.batch, conf_thr=c.conf_thr, iou_thr=c.iou_thr, nms_iou=c.nms_iou,
                                     val_conf=c.val_conf, max_dets=c.max_dets, amp=c.amp, callback=callback, keep=keep)


def mask_only_frozen_modules(model: torch.nn.Module) -> list[torch.nn.Module]:
    """`--mask-only`: everything but DaSNet-v2's mask path (embeddings, the box maps' projection, the shared
    decoder) is frozen, batch norms included, so the boxes, scores and branch logits stay those of `--init` (the
    semantic map's apple pixels, painted from the instance masks, follow the new masks)."""
    keep = {id(m) for m in model.segmentation_modules() if m is not model.branch_head}
    return [m for m in model.children() if id(m) not in keep]


def validate_segmentation(model: torch.nn.Module, *, gt: Dataset, model_config, imgsz: int, batch: int = 8,
                          conf_thr: float = 0.5, iou_thr: float = 0.5, nms_iou: float = 0.45, val_conf: float = 0.01,
                          max_dets: int = 300, amp: str | None = None,
                          callback: Callback | None = None, keep: dict | None = None) -> dict[str, Any]:
    """Box, mask and semantic metrics of `model` on `gt` (see the module docstring); `keep` gets the
    predictions ("pred")."""
    from harvestcli.core.detect.predictor import PredictConfig
    from harvestcli.core.io.formats.coco import rle_from_mask
    from harvestcli.core.metrics import evaluate_detection
    from harvestcli.core.metrics.semantic import confusion, iou_from_confusion
    from harvestcli.core.nn.data.detection import read_rgb
    from harvestcli.core.nn.data.segmentation import read_semantic
    from harvestcli.core.segment import Segmenter, decode_outputs

    was_training = model.training
    samples = seg_samples_from_dataset(gt, category_ids=model_config.category_ids)
    seg = Segmenter(model, model_config=model_config, imgsz=imgsz,
                    config=PredictConfig(conf_thr=val_conf, iou_thr=nms_iou, imgsz=imgsz, batch=batch,
                                         half=amp == "bf16", max_det=max_dets, prefetch=False))
    cats = model_config.category_ids
    anns: list[Annotation] = []
    cm = np.zeros((3, 3), np.int64)
    n_batches = (len(samples) + batch - 1) // batch
    try:
        for bi in range(n_batches):
            group = samples[bi * batch:(bi + 1) * batch]
            images = [read_rgb(s.path) for s in group]
            shapes: dict[tuple[int, int], list[int]] = {}
            for j, im in enumerate(images):
                shapes.setdefault(seg.input_shape(*im.shape[:2]), []).append(j)
            for idx in shapes.values():
                arr, params = seg.preprocess([images[j] for j in idx])
                dets = decode_outputs(seg.forward(arr), model=seg.model, model_config=model_config, params=params,
                                      sizes_hw=[images[j].shape[:2] for j in idx], conf_thr=val_conf, iou_thr=nms_iou,
                                      max_det=max_dets, masks_from=conf_thr)
                for j, (b, s, lab, masks, sem) in zip(idx, dets):
                    smp = group[j]
                    for k in range(len(s)):
                        x1, y1, x2, y2 = (float(v) for v in b[k])
                        anns.append(Annotation(id=len(anns) + 1, image_id=smp.image_id, category_id=int(cats[int(lab[k])]),
                                               bbox_xywh=(x1, y1, max(x2 - x1, 0.0), max(y2 - y1, 0.0)), score=float(s[k]),
                                               rle=rle_from_mask(masks[k]) if s[k] >= conf_thr else None))
                    if smp.semantic_path is not None and sem is not None:  # always, from a full forward
                        cm += confusion(read_semantic(smp.semantic_path, size_hw=sem.shape), sem)
            if callback:
                callback({"event": "val_batch", "batch": bi + 1, "batches": n_batches})
    finally:
        model.train(was_training)
    pred = Dataset(images=list(gt.images), annotations=anns, categories=list(gt.categories), root=gt.root)
    if keep is not None:
        keep["pred"] = pred
    metrics = dict(evaluate_detection(gt, pred, iou_thr=iou_thr, conf_thr=conf_thr, max_dets=max_dets).metrics)
    masked = {im.id for im in gt.images}
    for a in gt.annotations:
        if a.rle is None:
            masked.discard(a.image_id)
    masked &= {s.image_id for s in samples if s.semantic_path is not None or s.has_masks}
    if masked:
        gt_m = Dataset(images=[im for im in gt.images if im.id in masked],
                       annotations=[a for a in gt.annotations if a.image_id in masked], categories=list(gt.categories))
        pred_m = Dataset(images=gt_m.images, annotations=[a for a in anns if a.image_id in masked and a.rle is not None],
                         categories=list(gt.categories))
        ev = evaluate_detection(gt_m, pred_m, task="segment", iou_thr=iou_thr, conf_thr=conf_thr, max_dets=max_dets,
                                curves=False)
        metrics["iou_mask"] = ev.metrics.get("iou_mask")
    if cm.sum():
        ious = iou_from_confusion(cm)
        metrics.update({"iou_background": ious[0], "iou_apple": ious[1], "iou_branch": ious[2]})
        vals = [v for v in ious if v is not None]
        metrics["miou"] = float(np.mean(vals)) if vals else None
    return metrics
