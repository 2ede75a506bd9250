"""`harvest train`'s settings: `TrainConfig` (validated on construction; saved with every checkpoint and in
args.yaml), where a run starts from (`resolve_init`), and what a `--resume` may change (`resume_config`,
`restore_resumed`): the settings that shape the network or its start (RESUME_FIXED) stay the run's.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from harvestcli.core.errors import InputError, UsageError
from harvestcli.core.nn.checkpoint import load_checkpoint
from harvestcli.core.nn.losses.detection import NEG_FORMS
from harvestcli.core.nn.modeling.backbone import BACKBONES
from harvestcli.core.nn.modeling.model import MODELS

LR_SCHEDULES = ("exp", "cos")  # train.schedule: the thesis's decay per epoch, a half cosine


@dataclass(kw_only=True)
class TrainConfig:
    """Every setting of a run (`harvest train`'s options); UsageError on construction for one that does not fit."""

    data: list[str]
    out: str
    val: list[str] = field(default_factory=list)
    images: str | None = None  # --images DIR: the folder the datasets' image files are looked up in first
    model: str = "lednet"
    backbone: str = "lwnet"
    width: float = 1.0
    pretrained: str | None = None
    init: str | None = None  # warm start: a harvestcli checkpoint's matching tensors (and its anchors); None:
    # the bundled weights where they fit (resolve_init), "none": from scratch, "bundled", or a checkpoint path
    epochs: int = 30
    batch: int = 8  # per process
    imgsz: int = 320
    val_imgsz: int | None = None  # default: imgsz
    lr: float = 1e-3
    lr_decay: float = 0.9
    lr_schedule: str = "exp"  # "exp": x lr_decay per epoch (the thesis's); "cos": a half cosine (train.schedule)
    ema: float = 0.0  # > 0: validate and release a moving average of the weights with this decay (train.ema)
    # lednet: a training image is a mosaic of four with this probability (nn.data.detection.mosaic), except in
    # the last close_mosaic epochs, which see single images as validation and inference do (Ultralytics' close_mosaic)
    mosaic: float = 0.0
    close_mosaic: int = 10
    warmup_iters: int = 100
    seed: int = 0
    workers: int = 0
    device: str = "auto"
    amp: str | None = None  # None (fp32) or "bf16"
    threads: int | None = None
    val_fraction: float = 0.15  # without `val`: this share of the training photos validates
    conf_thr: float = 0.5
    iou_thr: float = 0.5
    nms_iou: float = 0.45
    max_dets: int = 300
    val_conf: float = 0.01  # predictions kept for AP
    alpha: float = 1.0
    beta: float = 0.5
    gamma: float = 2.0
    neg_form: str = "square"
    box_weight: float = 2.0
    anchors: list[list[list[float]]] | None = None  # None: k-means on the training boxes
    neck_channels: int = 64
    category_ids: list[int] = field(default_factory=lambda: [1])
    max_train_images: int | None = None
    # DaSNet (train.segmenter): v1's sharing variant and schedule, v2's backbone-frozen epochs, loss weights
    variant: str = "B"
    schedule: str = "M1"
    freeze_epochs: int | None = None
    mask_weight: float = 1.0
    sem_weight: float = 2.0
    mask_only: bool = False  # dasnet-v2: train the mask path alone (train.segmenter.mask_only_frozen_modules)
    mask_lovasz: float = 0.0  # dasnet-v2: weight of each mask's Lovasz hinge beside its BCE (nn.losses.segmentation)
    # a box-only object cut by the augmentation's crop stays a target while this share of its box remains
    # (masked objects stay while any of their pixels does); lower where the labels box the visible part of fruit
    # cut by the image edge, as orchard tiles' do (nn.data.detection / nn.data.segmentation)
    min_visible: float = 0.4
    # also keep every epoch's weights as weights/epoch{N:03d}.pt, for choosing an epoch afterwards on figures
    # the validation set cannot give (other data, the threshold a later calibration fits)
    keep_epochs: bool = False

    def __post_init__(self) -> None:
        if self.model not in MODELS:
            raise UsageError(f"unknown --model {self.model!r}; choose one of {', '.join(MODELS)}")
        if not 0.0 <= self.min_visible <= 1.0:
            raise UsageError(f"--min-visible must lie in [0, 1], got {self.min_visible}")
        if (self.mask_only or self.mask_lovasz) and self.model != "dasnet-v2":
            raise UsageError("--mask-only and --mask-lovasz apply to dasnet-v2 (its mask decoder)")
        if self.model != "lednet":
            from harvestcli.core.train.segmenter import check_options

            check_options(self)
        if self.backbone not in BACKBONES:
            raise UsageError(f"unknown --backbone {self.backbone!r}; choose one of {', '.join(BACKBONES)}")
        if self.neg_form not in NEG_FORMS:
            raise UsageError(f"neg_form must be one of {', '.join(NEG_FORMS)}")
        if self.lr_schedule not in LR_SCHEDULES:
            raise UsageError(f"--lr-schedule must be one of {', '.join(LR_SCHEDULES)}, got {self.lr_schedule!r}")
        if not 0.0 <= self.mosaic <= 1.0:
            raise UsageError(f"--mosaic must lie in [0, 1], got {self.mosaic}")
        if self.close_mosaic < 0:
            raise UsageError(f"--close-mosaic must be 0 or more, got {self.close_mosaic}")
        if self.mosaic and self.model != "lednet":
            raise UsageError("--mosaic applies to lednet (box-only training)")
        if not 0.0 <= self.ema < 1.0:
            raise UsageError(f"--ema must lie in [0, 1) (0: off), got {self.ema}")
        if self.amp not in (None, "bf16"):
            raise UsageError(f"--amp must be bf16 (or omitted for fp32), got {self.amp!r}")
        if self.device not in ("auto", "cpu", "cuda") and not self.device.startswith("cuda:"):
            raise UsageError(f"--device must be auto, cpu or cuda, got {self.device!r}")
        if self.imgsz % 32:
            raise UsageError(f"--imgsz must be a multiple of 32, got {self.imgsz}")
        if not self.data:
            raise UsageError("give at least one training DATASET")
        if self.init not in (None, "none") and self.pretrained:
            raise UsageError("give --init (a whole harvestcli checkpoint) or --pretrained (backbone weights), not both")

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in data.items() if k in names})


def resolve_init(config: TrainConfig) -> str:
    """The start `config.init` asks for: a checkpoint path, or "none" (from scratch). The default (None) is the
    bundled weights for LedNet and DaSNet-v2 with the LW-net backbone at width 1 (the bundle's design) without
    --pretrained or --mask-only, where the bundle is installed; else from scratch."""
    from harvestcli.core.nn.checkpoint import BUNDLED_INIT, bundled_weights

    if config.init == "none":
        return "none"
    if config.init == "bundled":
        if config.model not in BUNDLED_INIT:
            raise UsageError(f"--init bundled: no bundled weights for --model {config.model}")
        path = bundled_weights(BUNDLED_INIT[config.model])
        if not path.is_file():
            raise InputError(path, "the bundled weights are not installed; give --init PATH or --init none")
        return str(path)
    if config.init is not None:
        return config.init
    if (config.model in ("lednet", "dasnet-v2") and config.backbone == "lwnet" and config.width == 1.0
            and not config.pretrained and not config.mask_only and list(config.category_ids) == [1]):
        path = bundled_weights(BUNDLED_INIT[config.model])
        if path.is_file():
            return str(path)
    return "none"


# settings that shape the network or its start: fixed for the life of a run
RESUME_FIXED = ("model", "backbone", "width", "variant", "neck_channels", "anchors", "category_ids", "pretrained",
                "init", "mask_only")


def resume_config(out: str | Path, given: dict[str, Any]) -> tuple[TrainConfig, list[tuple[str, Any, Any]]]:
    """The settings to resume run `out` with: those it saved, except `given` (TrainConfig field -> value, what
    the user gave again); with the list of (field, saved value, new value) that `given` changes. UsageError for
    a change to a RESUME_FIXED setting or --epochs below the epochs done; InputError naming last.pt when there is
    nothing to resume."""
    from dataclasses import replace

    ckpt = resume_checkpoint(Path(out) / "weights" / "last.pt")
    saved = TrainConfig.from_dict(json.loads(ckpt["train_config"]))
    given = dict(given)
    if "init" in given and given["init"] is not None:
        given["init"] = resolve_init(replace(saved, init=given["init"]))
    changes = []
    for name, value in given.items():
        old = getattr(saved, name)
        if value is None and name in ("init", "val_imgsz", "freeze_epochs", "threads", "amp", "pretrained"):
            continue  # "the default": the run's own
        if value != old:
            if name in RESUME_FIXED:
                raise UsageError(f"--{name.replace('_', '-')} cannot change on --resume (the run has {old!r})")
            changes.append((name, old, value))
    config = replace(saved, **{k: v for k, _, v in changes}, out=str(out))
    check_resume_epochs(config, ckpt)
    return config, changes


def resume_checkpoint(last_path: Path) -> dict[str, Any]:
    if not last_path.is_file():
        raise InputError(last_path, "nothing to resume: no last.pt in the run folder")
    ckpt = load_checkpoint(last_path)
    if "train_config" not in ckpt or "optimizer" not in ckpt:
        raise InputError(last_path, "holds no training state (exported weights?); cannot resume from it")
    return ckpt


def check_resume_epochs(config: TrainConfig, ckpt: dict[str, Any]) -> None:
    if config.epochs < int(ckpt["epoch"]):
        raise UsageError(f"--epochs {config.epochs}: the run already has {int(ckpt['epoch'])} epochs")


def restore_resumed(config: TrainConfig, last_path: Path) -> dict[str, Any]:
    """Fill the settings `config` leaves at their default (None) from the run's last.pt, as `--resume` trains with
    them; UsageError for a RESUME_FIXED setting that differs from the run's. Returns the checkpoint."""
    ckpt = resume_checkpoint(last_path)
    saved = TrainConfig.from_dict(json.loads(ckpt["train_config"]))
    for name in ("init", "val_imgsz", "freeze_epochs", "anchors"):
        if getattr(config, name) is None:
            setattr(config, name, getattr(saved, name))
    if config.init is not None:  # "bundled" is the path the run saved
        config.init = resolve_init(config)
    for name in RESUME_FIXED:
        if getattr(config, name) != getattr(saved, name):
            raise UsageError(f"--{name.replace('_', '-')} cannot change on --resume (the run has "
                             f"{getattr(saved, name)!r})")
    check_resume_epochs(config, ckpt)
    return ckpt
