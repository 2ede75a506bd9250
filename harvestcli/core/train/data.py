"""The datasets a run trains and validates on: every DATASET loaded and merged (`merge_datasets`, fresh ids,
absolute file names), its images checked to exist, and without --val whole photos split off for validation."""

from __future__ import annotations

from harvestcli.core.errors import InputError
from harvestcli.core.nn.data.detection import merge_datasets, split_by_photo
from harvestcli.core.records import Dataset
from harvestcli.core.train.config import TrainConfig

__all__ = ["merge_datasets", "prepare_data"]


def _load(paths: list[str], images: str | None = None) -> list[tuple[str, Dataset]]:
    from harvestcli.core.io.formats import load_dataset

    return [(p, load_dataset(p, images_dir=images)) for p in paths]


def _check_images(ds: Dataset, label: str, *, category_ids: list[int]) -> None:
    """InputError naming `label` for missing images, a declared size that is not the file's (the boxes are in
    the declared pixels), or boxes none of which is of a category this run learns (they would all be left out,
    and the model would learn that there is nothing to find)."""
    from harvestcli.core.io.formats._common import check_images_exist

    check_images_exist(ds, label_file=label, sizes=True)  # names the folders searched; frames: `harvest extract`
    theirs = {a.category_id for a in ds.annotations if not a.iscrowd}
    semantic = any(im.extra.get("semantic_file") for im in ds.images)  # a segmenter learns its branches too
    if theirs and not theirs & set(category_ids) and not semantic:
        names = {c["id"]: c.get("name") for c in ds.categories}
        shown = ", ".join(f"{c} ({names.get(c) or '?'})" for c in sorted(theirs)[:4])
        raise InputError(label, f"has no box of category {', '.join(map(str, category_ids))} (apple), the one "
                         f"harvest train learns; its boxes are of category {shown}")


def prepare_data(config: TrainConfig) -> tuple[Dataset, Dataset | None]:
    """(train, val) datasets, merged over the given paths; without `val`, whole photos of the training data
    (`val_fraction`) are split off (seeded)."""
    trains = _load(config.data, config.images)
    for p, ds in trains:
        _check_images(ds, p, category_ids=list(config.category_ids))
    if config.val:
        vals = _load(config.val, config.images)
        for p, ds in vals:
            _check_images(ds, p, category_ids=list(config.category_ids))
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
