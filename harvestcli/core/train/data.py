"""The datasets a run trains and validates on: every DATASET loaded and merged (`merge_datasets`, fresh ids,
absolute file names), its images checked to exist, and without --val whole photos split off for validation."""

from __future__ import annotations

from harvestcli.core.nn.data.detection import merge_datasets, split_by_photo
from harvestcli.core.records import Dataset
from harvestcli.core.train.config import TrainConfig

__all__ = ["merge_datasets", "prepare_data"]


def _load(paths: list[str], images: str | None = None) -> list[tuple[str, Dataset]]:
    from harvestcli.core.io.formats import load_dataset

    return [(p, load_dataset(p, images_dir=images)) for p in paths]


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
