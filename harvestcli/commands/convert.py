"""`harvest convert IN --to FORMAT --out DIR`: convert a label set between COCO, YOLO, VOC, LabelMe and CVAT."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from harvestcli.commands._console import print_json_line, progress_fn, stdout_console
from harvestcli.commands._options import JsonFlag, NoProgress, OutDir, Overwrite

app = typer.Typer()

FORMAT_CHOICES = ("coco", "yolo", "voc", "labelme", "cvat")


@app.command("convert")
def convert(
    input_path: Annotated[Path, typer.Argument(metavar="IN", show_default=False,
                                               help="Label set: COCO .json, YOLO folder/data.yaml, VOC folder, "
                                                    "LabelMe folder/.json or CVAT annotations.xml (auto-detected).")],
    to: Annotated[str, typer.Option("--to", help="Output format: coco, yolo, voc, labelme or cvat.",
                                    show_default=False)],
    out: OutDir,
    images: Annotated[str, typer.Option("--images", help="link (hard-link when possible, else copy), copy, or "
                                        "none (labels only; the output is then not self-contained); or the "
                                        "folder holding the input's image files (they are then linked from "
                                        "there).")] = "link",
    no_masks: Annotated[bool, typer.Option("--no-masks", help="Drop instance masks (YOLO: boxes, not polygons).")]
    = False,
    overwrite: Overwrite = False,
    no_progress: NoProgress = False,
    json_out: JsonFlag = False,
) -> None:
    """Convert a label set to another format, with its images, into a self-contained folder.

    Example: harvest convert samples/orchard/annotations.json --to yolo --out out/yolo

    Example: harvest convert runs/labels/labels.json --to cvat --out out/cvat --images photos/
    """
    from harvestcli.core.errors import UsageError
    from harvestcli.core.io.formats import IMAGE_MODES, detect_format, load_dataset, save_dataset

    fmt = to.strip().lower()
    if fmt not in FORMAT_CHOICES:
        raise UsageError(f"--to must be one of {', '.join(FORMAT_CHOICES)}, got {to!r}")
    images_dir = None
    if images not in IMAGE_MODES:
        if not Path(images).is_dir():
            raise UsageError(f"--images must be one of {', '.join(IMAGE_MODES)} or a folder of images, got {images!r}")
        images_dir, images = Path(images), "link"
    from harvestcli.core.paths import check_output_dir, claim_output_dir

    check_output_dir(out)  # a wrong-kind output fails now, not after loading the input
    in_fmt = detect_format(input_path)
    in_dir = input_path if input_path.is_dir() else input_path.parent
    if out.exists() and out.resolve() == in_dir.resolve():
        raise UsageError(f"--out {out} is the input's own folder; choose another folder")
    claim_output_dir(out, "convert", overwrite=overwrite)  # after the check above: never removes the input
    notes: list[str] = []

    # one display per per-image loop of the reader and the writer
    wrap = progress_fn("convert", enabled=not no_progress, unit="images", stages=True)

    ds = load_dataset(input_path, fmt=in_fmt, check_images=images != "none", notes=notes, progress=wrap,
                      images_dir=images_dir)
    result = save_dataset(ds, out, fmt=fmt, images=images, masks=not no_masks, progress=wrap)
    console = stdout_console()
    console.print(f"{input_path} ({in_fmt}: {len(ds.images)} images, {len(ds.annotations)} objects, "
                  f"{sum(a.rle is not None for a in ds.annotations)} masks) → {result.path} ({fmt})")
    console.print(f"  {result.files} label files, {result.images_linked} images linked, "
                  f"{result.images_copied} copied")
    for note in notes:
        console.print(f"  input: {note}")
    for note in result.notes:
        console.print(f"  output: {note}")
    if json_out:
        print_json_line({"input": str(input_path), "input_format": in_fmt, **result.to_dict(),
                         "input_notes": notes})
