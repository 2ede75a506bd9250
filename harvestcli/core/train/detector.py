"""Training: `train(config, callback=...)` -> run folder with weights/{best,last}.pt, metrics.csv,
metrics.json and args.yaml. Resumes bit-for-bit; runs under torchrun as DistributedDataParallel.

Schedule (the thesis): Adam, lr `lr` multiplied by `lr_decay` after every epoch, with a linear warm-up over
the first `warmup_steps` steps (`warmup_iters` at most, scaled down to a small run). The learning rate is a pure
function of (epoch, step, warm-up length), so resuming needs only the counters and the warm-up length besides
the optimiser's moments.

Start (`init`): None (the default) warm-starts LedNet and DaSNet-v2 with the LW-net backbone at width 1 from the
bundled detector or segmenter, and trains anything else from scratch; "none" trains from scratch; "bundled" or a
checkpoint path starts from those weights. The resolved value is what the run saves.

Every epoch: the training losses and, on the validation images, the metrics of `harvestcli.core.metrics`
(thesis per-image F1, pooled F1, precision, recall at `conf_thr`; AP50/AP; best F1 over thresholds). The
best epoch by validation `f1` is `weights/best.pt` (for DaSNet-v1's M2, among the epochs after detection-only training).
"""

from __future__ import annotations

import csv
import io
import json
import os
import random
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from harvestcli.core.atomic import write_json, write_text
from harvestcli.core.errors import InputError, ModelError, UsageError
from harvestcli.core.nn.modeling.anchors import anchors_per_level, kmeans_anchors, mean_best_iou
from harvestcli.core.nn.modeling.backbone import BACKBONES, load_pretrained
from harvestcli.core.nn.checkpoint import load_checkpoint, model_from_checkpoint, save_checkpoint, warm_start
from harvestcli.core.nn.data.detection import (AugmentConfig, Sample, TrainDataset, collate, epoch_order, samples_from_dataset,
                                     split_by_photo, training_box_sizes)
from harvestcli.core.nn.inference import predict_samples, predictions_dataset
from harvestcli.core.nn.losses.detection import NEG_FORMS, LossConfig, yolo_loss
from harvestcli.core.nn.modeling.model import MODELS, ModelConfig, build_model, count_parameters
from harvestcli.core.train import plots
from harvestcli.core.records import Dataset

Callback = Callable[[dict[str, Any]], None]
CSV_COLUMNS = ("epoch", "lr", "loss", "loss_box", "loss_obj", "loss_cls", "f1", "precision", "recall", "f1_pooled",
               "ap50", "ap", "best_f1", "best_conf", "iou_box", "train_s", "val_s")


@dataclass(kw_only=True)
class TrainConfig:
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
    # DaSNet (nn.seg_train): v1's sharing variant and schedule, v2's backbone-frozen epochs, loss weights
    variant: str = "B"
    schedule: str = "M1"
    freeze_epochs: int | None = None
    mask_weight: float = 1.0
    sem_weight: float = 2.0
    mask_only: bool = False  # dasnet-v2: train the mask path alone (nn.seg_train.mask_only_frozen_modules)
    mask_lovasz: float = 0.0  # dasnet-v2: weight of each mask's Lovasz hinge beside its BCE (nn.seg_losses)
    # a box-only object cut by the augmentation's crop stays a target while this share of its box remains
    # (masked objects stay while any of their pixels does); lower where the labels box the visible part of fruit
    # cut by the image edge, as orchard tiles' do (nn.data / nn.seg_data)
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
    def from_dict(cls, data: dict[str, Any]) -> "TrainConfig":
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in data.items() if k in names})


# -- setup --------------------------------------------------------------------------------------------------------

def epoch_weights_path(out: str | Path, epoch: int) -> Path:
    """Where `--keep-epochs` keeps epoch `epoch`'s (1-based) weights."""
    return Path(out) / "weights" / f"epoch{epoch:03d}.pt"


def _dist_env() -> tuple[int, int, int]:
    return int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1)), int(os.environ.get("LOCAL_RANK", 0))


def resolve_device(name: str, *, local_rank: int = 0) -> torch.device:
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name.startswith("cuda"):
        if not torch.cuda.is_available():
            raise UsageError("--device cuda: no CUDA device is available (use --device cpu or auto)")
        return torch.device(f"cuda:{local_rank}") if name == "cuda" else torch.device(name)
    return torch.device("cpu")


def _load(paths: list[str], images: str | None = None) -> list[tuple[str, Dataset]]:
    from harvestcli.core.io.formats import load_dataset

    return [(p, load_dataset(p, images_dir=images)) for p in paths]


def merge_datasets(parts: list[Dataset]) -> Dataset:
    """One Dataset with fresh image/annotation ids; file names made absolute (the parts' roots differ)."""
    from dataclasses import replace

    from harvestcli.core.io.formats._common import image_source_path

    images, anns = [], []
    for ds in parts:
        root = ds.root or Path(".")
        new_id = {}
        for im in ds.images:
            new_id[im.id] = len(images) + 1
            extra = im.extra
            if isinstance(extra.get("semantic_file"), str) and extra["semantic_file"]:  # DaSNet's semantic maps
                extra = {**extra, "semantic_file": str((root / extra["semantic_file"]).resolve())}
            images.append(replace(im, id=new_id[im.id], file_name=str(image_source_path(ds, im).resolve()),
                                  extra=extra))
        for a in ds.annotations:
            if a.image_id in new_id:
                anns.append(replace(a, id=len(anns) + 1, image_id=new_id[a.image_id]))
    cats = parts[0].categories if parts else []
    return Dataset(images=images, annotations=anns, categories=list(cats), root=Path("/"))


def _check_images(ds: Dataset, label: str) -> None:
    from harvestcli.core.io.formats._common import check_images_exist

    check_images_exist(ds, label_file=label)  # names the folders searched; recording frames: use `harvest extract`


def prepare_data(config: TrainConfig) -> tuple[Dataset, Dataset | None]:
    """(train, val) datasets, merged over the given paths; without `val`, whole photos of the training data
    (`val_fraction`) are split off (seeded)."""
    trains = _load(config.data, config.images)
    for p, ds in trains:
        _check_images(ds, p)
    if config.val:
        vals = _load(config.val, config.images)
        for p, ds in vals:
            _check_images(ds, p)
        return merge_datasets([d for _, d in trains]), merge_datasets([d for _, d in vals])
    tr, va = [], []
    for _, ds in trains:
        if config.val_fraction > 0:
            parts = split_by_photo(ds, fractions={"train": 1 - config.val_fraction, "val": config.val_fraction},
                                   seed=config.seed)
            if not parts["train"].images:
                parts = {"train": ds, "val": parts["train"]}
            tr.append(parts["train"])
            va.append(parts["val"])
        else:
            tr.append(ds)
    train = merge_datasets(tr)
    val = merge_datasets(va) if va and any(v.images for v in va) else None
    return train, val


WARMUP_EPOCHS = 3  # the warm-up spans at most this many epochs' steps (Ultralytics' warmup_epochs) ...
WARMUP_SHARE = 0.1  # ... and at most this share of the run's steps


def warmup_steps(config: TrainConfig, *, batches: int) -> int:
    """The linear warm-up's length in optimiser steps: `warmup_iters`, but no more than WARMUP_EPOCHS epochs nor
    WARMUP_SHARE of the run (a fixed 100 steps is 50 epochs of a 20-image set at 2 batches each, whose learning
    rate then peaks at a fraction of `lr` while the decay has already begun)."""
    return max(0, min(config.warmup_iters, WARMUP_EPOCHS * batches, int(WARMUP_SHARE * config.epochs * batches)))


def lr_at(config: TrainConfig, *, epoch: int, step: int, warmup: int | None = None) -> float:
    """The learning rate of step `step` (0-based, counted over the run) in epoch `epoch`; `warmup` steps of
    linear warm-up (default `warmup_iters`)."""
    warmup = config.warmup_iters if warmup is None else warmup
    warm = min(1.0, 0.1 + 0.9 * (step + 1) / warmup) if warmup > 0 else 1.0
    return config.lr * config.lr_decay ** epoch * warm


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

    ckpt = _resume_checkpoint(Path(out) / "weights" / "last.pt")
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
    _check_resume_epochs(config, ckpt)
    return config, changes


def _resume_checkpoint(last_path: Path) -> dict[str, Any]:
    if not last_path.is_file():
        raise InputError(last_path, "nothing to resume: no last.pt in the run folder")
    ckpt = load_checkpoint(last_path)
    if "train_config" not in ckpt or "optimizer" not in ckpt:
        raise InputError(last_path, "holds no training state (exported weights?); cannot resume from it")
    return ckpt


def _check_resume_epochs(config: TrainConfig, ckpt: dict[str, Any]) -> None:
    if config.epochs < int(ckpt["epoch"]):
        raise UsageError(f"--epochs {config.epochs}: the run already has {int(ckpt['epoch'])} epochs")


def _rng_state() -> dict[str, Any]:
    np_state = np.random.get_state()
    st: dict[str, Any] = {"torch": torch.get_rng_state(),
                          "numpy_keys": torch.from_numpy(np_state[1].astype(np.int64)),
                          "numpy_pos": int(np_state[2]), "python": json.dumps(random.getstate())}
    if torch.cuda.is_available():
        st["cuda"] = torch.cuda.get_rng_state_all()
    return st


def _set_rng_state(st: dict[str, Any]) -> None:
    torch.set_rng_state(st["torch"])
    np.random.set_state(("MT19937", st["numpy_keys"].numpy().astype(np.uint32), st["numpy_pos"], 0, 0.0))
    py = json.loads(st["python"])
    random.setstate((py[0], tuple(py[1]), py[2]))
    if "cuda" in st and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(st["cuda"])


def _seed_all(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % (2 ** 32))
    torch.manual_seed(seed)


def _write_csv(path: Path, rows: list[dict[str, Any]], *, columns: tuple[str, ...] = CSV_COLUMNS) -> None:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(columns), extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: ("" if r.get(k) is None else (f"{r[k]:.6g}" if isinstance(r.get(k), float) else r[k]))
                    for k in columns})
    write_text(path, buf.getvalue())


def _write_yaml(path: Path, obj: Any) -> None:
    import yaml

    write_text(path, yaml.safe_dump(obj, sort_keys=False))


# -- validation ---------------------------------------------------------------------------------------------------

def validate(model: torch.nn.Module, *, gt: Dataset, samples: list[Sample], model_config: ModelConfig,
             config: TrainConfig, callback: Callback | None = None, keep: dict | None = None) -> dict[str, Any]:
    """Metrics of `model` on the validation images (rank 0 only); `keep` gets the predictions ("pred")."""
    from harvestcli.core.metrics import evaluate_detection

    def on_batch(i: int, n: int) -> None:
        if callback:
            callback({"event": "val_batch", "batch": i, "batches": n})

    dets = predict_samples(model, samples, config=model_config, imgsz=config.val_imgsz or config.imgsz,
                           batch=config.batch, conf_thr=config.val_conf, iou_thr=config.nms_iou,
                           max_det=config.max_dets, workers=config.workers, amp=config.amp, on_batch=on_batch)
    pred = predictions_dataset(gt, samples, dets, category_ids=model_config.category_ids)
    if keep is not None:
        keep["pred"] = pred
    ev = evaluate_detection(gt, pred, iou_thr=config.iou_thr, conf_thr=config.conf_thr, max_dets=config.max_dets)
    return dict(ev.metrics)


# -- the loop -----------------------------------------------------------------------------------------------------

def train(config: TrainConfig, *, resume: bool = False, callback: Callback | None = None) -> dict[str, Any]:
    """Train (or resume) into `config.out`; returns a summary. Under torchrun (WORLD_SIZE > 1) every process
    calls this; rank 0 writes the outputs."""
    rank, world, local_rank = _dist_env()
    out = Path(config.out)
    last_path, best_path = out / "weights" / "last.pt", out / "weights" / "best.pt"
    ckpt = None
    if resume:  # `config` as given (resume_config: the saved one with the user's changes); its defaults the run's
        ckpt = _resume_checkpoint(last_path)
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
        _check_resume_epochs(config, ckpt)
    else:
        config.init = resolve_init(config)
    if config.val_imgsz is None:
        config.val_imgsz = config.imgsz
    if config.threads:
        torch.set_num_threads(config.threads)
    device = resolve_device(config.device, local_rank=local_rank)
    dist = world > 1
    if dist:
        import torch.distributed as tdist

        if not tdist.is_initialized():
            tdist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
        if device.type == "cuda":
            torch.cuda.set_device(device)
    _seed_all(config.seed)
    cb = callback if rank == 0 else None
    task = None
    if config.model != "lednet":  # DaSNet-v1/v2: its data, freezing, loss and validation (nn.seg_train)
        from harvestcli.core.train.segmenter import SegTask

        task = SegTask(config)
    columns = CSV_COLUMNS + (task.csv_columns if task else ())

    train_ds, val_ds = prepare_data(config)
    train_samples = task.samples(train_ds) if task else samples_from_dataset(train_ds, category_ids=config.category_ids)
    if config.max_train_images:
        train_samples = train_samples[: config.max_train_images]
    if not train_samples:
        raise InputError(config.data[0], "no training images")
    val_samples = samples_from_dataset(val_ds, category_ids=config.category_ids) if val_ds else []
    aug = AugmentConfig(min_visible=config.min_visible)

    if ckpt is not None:
        model_config: ModelConfig = ckpt["model_config"]
        model = model_from_checkpoint(ckpt, path=last_path)
    else:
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
    model = model.to(device).to(memory_format=torch.channels_last)
    net: torch.nn.Module = model
    if dist:
        net = torch.nn.parallel.DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None,
                                                        find_unused_parameters=task is not None)
    opt = torch.optim.Adam(model.parameters(), lr=config.lr)
    start_epoch, step = 0, 0
    rows: list[dict[str, Any]] = []
    best_f1, best_epoch = -1.0, None
    best_pred = None  # the best epoch's validation predictions, for the pictures at the end (nn.plots)
    if ckpt is not None:
        opt.load_state_dict(ckpt["optimizer"])
        start_epoch, step = int(ckpt["epoch"]), int(ckpt["step"])
        hist = json.loads(ckpt["metrics"])
        rows, best_f1, best_epoch = hist["rows"], hist["best_f1"], hist["best_epoch"]
        _set_rng_state(ckpt["rng"])
    loss_cfg = LossConfig(alpha=config.alpha, beta=config.beta, gamma=config.gamma, neg_form=config.neg_form,
                          box_weight=config.box_weight)
    if task:
        loss_cfg = task.loss_config()
        dataset = task.dataset(train_samples, imgsz=config.imgsz, seed=config.seed)
    else:
        dataset = TrainDataset(train_samples, imgsz=config.imgsz, seed=config.seed, aug=aug)
    per_rank = len(dataset) // world
    n_batches = max(1, per_rank // config.batch) if per_rank >= config.batch else 1
    # a run saved before the warm-up scaled to the run resumes with its fixed `warmup_iters`
    warmup = (int(ckpt.get("warmup_steps", config.warmup_iters)) if ckpt is not None else
              warmup_steps(config, batches=n_batches))
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
        _write_yaml(out / "args.yaml", {**asdict(config), "resume": resume, "world_size": world,
                                        "model_config": json.loads(model_config.to_json())})
    if cb:
        cb({"event": "start", "epochs": config.epochs, "start_epoch": start_epoch, "batches": n_batches,
            "train_images": len(train_samples), "val_images": len(val_samples), "device": str(device),
            "world_size": world, "parameters": count_parameters(model)})
    for epoch in range(start_epoch, config.epochs):
        t0 = time.monotonic()
        net.train()
        if task:
            task.begin_epoch(model, epoch)
        dataset.set_epoch(epoch)
        order = epoch_order(len(dataset), seed=config.seed, epoch=epoch)[rank * per_rank:(rank + 1) * per_rank]
        sampler = [order[i * config.batch:(i + 1) * config.batch] for i in range(n_batches)]
        loader = torch.utils.data.DataLoader(dataset, batch_sampler=sampler, num_workers=config.workers,
                                             collate_fn=task.collate if task else collate,
                                             pin_memory=device.type == "cuda")
        sums = {"loss": 0.0, **{k: 0.0 for k in (task.loss_keys if task else ("box", "obj", "cls"))}}
        for bi, (imgs, targets) in enumerate(loader):
            lr = lr_at(config, epoch=epoch, step=step, warmup=warmup)
            for g in opt.param_groups:
                g["lr"] = lr
            x = imgs.to(device, non_blocking=True).float().contiguous(memory_format=torch.channels_last)
            if config.amp == "bf16":
                with torch.autocast(device.type, dtype=torch.bfloat16):
                    raw = net(x)
            else:
                raw = net(x)
            if task:
                loss, parts = task.loss(raw, targets, model=model, model_config=model_config, loss_config=loss_cfg)
            else:
                loss, parts = yolo_loss([r.float() for r in raw], targets.to(device), anchors=model_config.anchors,
                                        strides=model_config.strides, config=loss_cfg)
            if not torch.isfinite(loss):
                raise ModelError(f"training diverged at epoch {epoch + 1}, batch {bi + 1} (loss {float(loss)}); "
                                 "try a lower --lr")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
            opt.step()
            step += 1
            sums["loss"] += float(loss.detach())
            for k in sums:
                if k != "loss":
                    sums[k] += parts[k]
            if cb:
                cb({"event": "batch", "epoch": epoch + 1, "batch": bi + 1, "batches": n_batches,
                    "loss": float(loss.detach()), "lr": lr})
        means = {k: v / n_batches for k, v in sums.items()}
        if dist:
            import torch.distributed as tdist

            t = torch.tensor([means[k] for k in ("loss", "box", "obj", "cls")], dtype=torch.float64, device=device)
            tdist.all_reduce(t)
            means = dict(zip(("loss", "box", "obj", "cls"), (t / world).tolist()))
        train_s = time.monotonic() - t0
        row: dict[str, Any] = {"epoch": epoch + 1, "lr": lr_at(config, epoch=epoch, step=step - 1, warmup=warmup),
                               "loss": means["loss"], "loss_box": means["box"], "loss_obj": means["obj"],
                               "loss_cls": means["cls"], "train_s": round(train_s, 2)}
        if task:
            row.update({"loss_mask": means["mask"], "loss_sem": means["sem"]})
        if rank == 0:
            t1 = time.monotonic()
            keep: dict[str, Any] = {}
            if task:
                metrics = (task.validate(model, gt=val_ds, model_config=model_config, callback=cb, keep=keep)
                           if val_samples else {})
                row.update({k: metrics.get(k) for k in task.metric_keys})
            else:
                metrics = validate(model, gt=val_ds, samples=val_samples, model_config=model_config, config=config,
                                   callback=cb, keep=keep) if val_samples else {}
            row.update({k: metrics.get(k) for k in ("f1", "precision", "recall", "f1_pooled", "ap50", "ap",
                                                    "best_f1", "best_conf", "iou_box")})
            row["val_s"] = round(time.monotonic() - t1, 2)
            rows.append(row)
            f1 = row.get("f1")
            best_row = next((r for r in rows if r["epoch"] == best_epoch), None)
            improved = _improves(row, best_row, task=task)
            if improved:
                best_f1, best_epoch = (f1 if f1 is not None else -1.0), epoch + 1
                best_pred = keep.get("pred")
            state = {k: v.detach().clone() for k, v in model.state_dict().items()}
            extra = {"optimizer": opt.state_dict(), "epoch": epoch + 1, "step": step, "rng": _rng_state(),
                     "warmup_steps": warmup,
                     "train_config": json.dumps(asdict(config), sort_keys=True),
                     "metrics": json.dumps({"rows": rows, "best_f1": best_f1, "best_epoch": best_epoch})}
            save_checkpoint(last_path, model_config=model_config, model_state=state, extra=extra)
            if improved:
                save_checkpoint(best_path, model_config=model_config, model_state=state, extra=extra)
            if config.keep_epochs:
                save_checkpoint(epoch_weights_path(out, epoch + 1), model_config=model_config, model_state=state,
                                extra=extra)
            _write_csv(out / "metrics.csv", rows, columns=columns)
            best_row = next(r for r in rows if r["epoch"] == best_epoch)
            write_json(out / "metrics.json", _metrics_json(best_row, rows, config=config, columns=columns), indent=2)
            plots.write_results(out, rows, best_epoch=best_epoch, dasnet=task is not None)
            if cb:
                cb({"event": "epoch", "row": row, "best_epoch": best_epoch, "epochs": config.epochs})
        else:
            rows.append(row)
        if dist:
            import torch.distributed as tdist

            tdist.barrier()
    summary = {"out": str(out), "epochs": config.epochs, "best_epoch": best_epoch,
               "best": str(best_path), "last": str(last_path), "train_images": len(train_samples),
               "val_images": len(val_samples), "world_size": world}
    if rank == 0:  # results.png each epoch; at the end the validation set's pictures with the best weights
        summary["plots"] = plots.final_plots(model, best_pred=best_pred, best_path=best_path, gt=val_ds,
                                             samples=val_samples, model_config=model_config, config=config, task=task)
    if rows:
        summary.update({k: rows[-1].get(k) for k in ("loss", "f1", "ap50")})
        summary["best_f1"] = best_f1 if best_f1 >= 0 else None
    if dist:
        import torch.distributed as tdist

        tdist.destroy_process_group()
    return summary


def _improves(row: dict[str, Any], best_row: dict[str, Any] | None, *, task: Any) -> bool:
    """Whether this epoch's row replaces the best one: higher validation F1 (or the task's `best_key`: the mask
    IoU with --mask-only, whose boxes do not change). With a task that limits which epochs may be best (DaSNet-v1
    M2: only the segmentation phase, where detection is frozen so F1 ties), the first eligible epoch replaces an
    ineligible best, and a tie goes to the task's tie-break (segmentation mIoU)."""
    if best_row is None:
        return True
    eligible = task.best_eligible(row["epoch"]) if task else True
    best_eligible = task.best_eligible(best_row["epoch"]) if task else True
    if eligible != best_eligible:
        return eligible
    key = getattr(task, "best_key", "f1") if task else "f1"
    f1, best = row.get(key), best_row.get(key)
    if f1 is None:
        return False
    if best is None or f1 > best:
        return True
    tie_break = getattr(task, "tie_break", None)
    return f1 == best and tie_break is not None and tie_break(row) > tie_break(best_row)


def _metrics_json(best_row: dict[str, Any], rows: list[dict[str, Any]], *, config: TrainConfig,
                  columns: tuple[str, ...] = CSV_COLUMNS) -> dict[str, Any]:
    out = {k: best_row.get(k) for k in columns if k not in ("train_s", "val_s")}
    out.update({"best_epoch": best_row["epoch"], "epochs_done": len(rows), "iou_thr": config.iou_thr,
                "conf_thr": config.conf_thr, "max_dets": config.max_dets,
                "val_imgsz": config.val_imgsz or config.imgsz, "imgsz": config.imgsz})
    del out["epoch"]
    return out
