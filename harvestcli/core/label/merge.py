"""Join `harvest label`'s outputs for windows of one recording (core/many_windows.py, `--engine ray --window`)
into the folder a whole-source run writes: DIR/labels.json (the windows' images and labels in window order, which
is frame order, numbered afresh as one run numbers them), DIR/review.csv ranked over all of them (each image's
review signals are kept in labels.json, so the ranking needs no window), DIR/overlays/ and DIR/args.yaml as
`harvest detect`'s merge joins them, and the --format export written once from the merged labels.
"""

from __future__ import annotations

from dataclasses import replace as with_fields
from pathlib import Path
from typing import Any

from harvestcli.core.errors import HarvestError, InputError

LABELS_NAME = "labels.json"


def merge_windows(*, parts: list[Path], out: Path, replace: dict[str, Any]) -> dict[str, int]:
    """Merge the window folders `parts` (in frame order) into `out`; returns {"images", "annotations"}."""
    import yaml

    from harvestcli.core.detect.merge import ARGS_NAME, merge_args, merge_overlays
    from harvestcli.core.io.formats.coco import load_coco, save_coco
    from harvestcli.core.label.review import REVIEW_NAME, write_review
    from harvestcli.core.label.run import review_rows
    from harvestcli.core.records import Annotation, Dataset, ImageEntry

    if not parts:
        raise InputError(out, "no windows to merge")
    images: list[ImageEntry] = []
    annotations: list[Annotation] = []
    keys: list[list[str]] = []
    first: Dataset | None = None
    for part in parts:
        path = part / LABELS_NAME
        try:
            ds = load_coco(path)
        except (HarvestError, OSError, ValueError) as err:
            raise InputError(path, f"a window's labels cannot be read ({err})") from None
        first = first or ds
        new_id: dict[int, int] = {}
        for im in ds.images:
            new_id[im.id] = len(images) + 1
            images.append(with_fields(im, id=len(images) + 1))
        annotations += [with_fields(a, id=len(annotations) + i + 1, image_id=new_id[a.image_id])
                        for i, a in enumerate(ds.annotations)]
        keys.append([im.file_name for im in ds.images])
    assert first is not None
    # windows are cut from recordings only, whose labels name no image folder (root None, as the whole run's)
    merged = Dataset(images=images, annotations=annotations, categories=list(first.categories),
                     info={k: v for k, v in first.info.items() if k != "image_root"}, root=None)
    out.mkdir(parents=True, exist_ok=True)
    save_coco(out / LABELS_NAME, merged)
    write_review(out / REVIEW_NAME, review_rows(merged))
    merge_overlays(parts, out, keys)
    merge_args(parts, out, replace)
    fmt = (yaml.safe_load((out / ARGS_NAME).read_text(encoding="utf-8")) or {}).get("format") or "coco"
    if fmt != "coco":
        from harvestcli.core.io.formats import save_dataset

        save_dataset(merged, out / fmt, fmt=fmt, images="none")
    return {"images": len(images), "annotations": len(annotations)}


__all__ = ["merge_windows"]
