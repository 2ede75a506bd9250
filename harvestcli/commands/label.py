"""`harvest label`: automatic apple labels → DIR/labels.json and DIR/review.csv. `--method model` (default): boxes
and masks from a harvest network (core/label/model_labeller.py; `--fit` fine-tunes it, core/label/fit_model.py);
`--method crcnn`: the thesis's C-RCNN labeller (core/label/pipeline.py). The run itself is core/label/run.py."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated, Optional

import typer

from harvestcli.commands import _options as opt
from harvestcli.commands._options import SourceParams
from harvestcli.core.cores import DEFAULT_WORKERS

app = typer.Typer()

FORMATS = ("coco", "yolo", "voc", "labelme", "cvat")
METHODS = ("model", "crcnn")


@app.command("label")
@opt.many_sources("label", window_merge="harvestcli.core.label.merge:merge_windows")
@opt.source_params("color_topic", "recursive", "every", "start", "end", "limit")
def label(
    source: opt.SourceArg,
    out: opt.OutDir,
    method: Annotated[Optional[str], typer.Option("--method", show_default="model", help="model: boxes and masks "
                                                  "from a network (the bundled DaSNet-v2, or --model); crcnn: the "
                                                  "thesis's classical labeller (chosen by itself for --no-filter or "
                                                  "a labeller.npz --model).")] = None,
    fit_seed: Annotated[Optional[Path], typer.Option("--fit", help="Adapt the labeller to a few images of your "
                                                    "orchard with their apples boxed (masks optional): a COCO file, "
                                                    "or (model) any labels harvest reads, e.g. a person's corrections "
                                                    "exported from CVAT, LabelMe, LabelImg/VOC or YOLO; saves "
                                                    "DIR/labeller.pt (crcnn: a COCO file; DIR/labeller.npz).")] = None,
    model: Annotated[Optional[Path], typer.Option("--model", help="A harvest checkpoint, or the folder of an "
                                                 "earlier --fit (labeller.pt; crcnn: labeller.npz). Default: the "
                                                 "bundled model.")] = None,
    no_filter: Annotated[bool, typer.Option("--no-filter", help="crcnn: skip the CNN ROI head: no fruit check, no box regression (no torch).")] = False,
    conf: Annotated[Optional[float], typer.Option("--conf", min=-1.0, max=1.0, callback=opt.finite, help="Keep labels scoring >= this "
                                                 "(model: a probability in [0, 1]; crcnn: an NCC value in [-1, 1]; "
                                                 "default: the threshold chosen when the model was fitted).")] = None,
    epochs: Annotated[Optional[int], typer.Option("--epochs", min=1, max=1000, show_default=False,
                                                  help="--fit --method model: training epochs (default: chosen "
                                                       "for the number of seed images).")] = None,
    fit_imgsz: Annotated[Optional[int], typer.Option("--fit-imgsz", min=32, max=2048, callback=opt.stride32,
                                                     show_default=False, help="--fit --method model: training "
                                                     "crop size, a multiple of 32 (default 320).")] = None,
    fmt: Annotated[str, typer.Option("--format", help="Also write this format into DIR/FORMAT/ (with the images "
                                     "linked beside it): " + ", ".join(FORMATS) + ".")] = "coco",
    workers: Annotated[Optional[int], typer.Option("--workers", min=1, max=opt.MAX_WORKERS, show_default=DEFAULT_WORKERS,
                                                   help="Label frames on this many processes (one thread each); "
                                                        "the labels are the same as with 1.")] = None,
    overlays: Annotated[bool, typer.Option("--overlays", help="Draw the labels (boxes and scores) into "
                                           "DIR/overlays/*.jpg, named as detect names its overlays.")] = False,
    json_out: opt.JsonFlag = False,
    no_progress: opt.NoProgress = False,
    resume: opt.Resume = False,
    overwrite: opt.Overwrite = False,
    src_params: SourceParams = SourceParams(),
) -> None:
    """Label apples automatically. --method model (default): boxes and instance masks from the bundled
    DaSNet-v2 (or --model), `--fit SEED.json` fine-tunes it on a few labelled images of your orchard first.
    --method crcnn: the thesis's labeller (pixel classes → patches + circle Hough → NCC refinement → CNN ROI
    head). Writes DIR/labels.json (COCO, `score` per label, masks as RLE where the method has them) and
    DIR/review.csv (one row per image, the ones most worth correcting first, with the reason).

    Example: harvest label samples/images --out runs/labels

    Example: harvest label photos/ --fit seed.json --out runs/labels   (then reuse: --model runs/labels)

    Example: harvest label recording.bag --out runs/labels --workers 2 --every 10
    """
    from harvestcli.commands._console import print_json_line, progress_fn, stdout_console
    from harvestcli.core.cores import usable_cores
    from harvestcli.core.errors import InputError, UsageError
    from harvestcli.core.label.run import LabelConfig, check_inputs, run_label

    workers = usable_cores() if workers is None else workers
    method = _resolve_method(method, no_filter=no_filter, model=model)
    if method == "model" and conf is not None and not 0.0 <= conf <= 1.0:
        raise UsageError(f"--conf must be within [0, 1] for --method model (a score), got {conf}")
    if method == "crcnn" and (epochs is not None or fit_imgsz is not None):
        raise UsageError("--epochs and --fit-imgsz apply to --method model")
    fmt = fmt.lower()
    if fmt not in FORMATS:
        raise UsageError(f"--format must be one of {', '.join(FORMATS)}, got {fmt!r}")
    if fit_seed is not None and model is not None and method == "crcnn":
        raise UsageError("give either --fit SEED.json (learn a new model) or --model M (reuse one), not both")
    if fit_seed is not None and not fit_seed.exists():
        raise InputError(fit_seed, "no such seed file or folder (--fit wants a few images' apple boxes: COCO, CVAT, "
                         "LabelMe, VOC or YOLO)")
    config = LabelConfig(method=method, fmt=fmt, fit_seed=fit_seed, model=model, use_filter=not no_filter, conf=conf,
                         epochs=epochs, fit_imgsz=fit_imgsz, workers=workers, overlays=overlays)
    check_inputs(config, out, resume=resume, overwrite=overwrite)
    console = stdout_console()

    def on_fit(f) -> None:
        console.print(f"fitted the labeller on {f.images} images ({f.boxes} boxes) in {f.seconds:.1f} s → "
                      f"{f.weights}; score threshold {f.threshold:.2f}"
                      + (f" (cross-validated per-image F1 {f.cv_f1:.3f})" if f.cv_f1 is not None else ""))
        if f.kept:
            console.print(f"kept the {f.kept}")

    summary = run_label(source, src_params.options(depth_topic="none"), out, config, resume=resume,
                        progress=progress_fn("label", enabled=not no_progress),
                        fit_progress=_FitBar() if not no_progress and not json_out else False,
                        on_fit=None if json_out else on_fit)
    if json_out:
        print_json_line(summary.as_dict())
    else:
        console.print(f"labelled {summary.images} images ({summary.skipped} already done): {summary.annotations} "
                      f"apples → {summary.labels}; review list → {summary.review}")
        if summary.overlays is not None:
            console.print(f"overlays → {summary.overlays}")


def _resolve_method(method: str | None, *, no_filter: bool, model: Path | None) -> str:
    """--method as given, else crcnn for crcnn's own options (--no-filter, a labeller.npz --model), else model."""
    from harvestcli.core.errors import UsageError

    if method is not None:
        method = method.lower()
        if method not in METHODS:
            raise UsageError(f"--method must be one of {', '.join(METHODS)}, got {method!r}")
        if method == "model" and no_filter:
            raise UsageError("--no-filter applies to --method crcnn (its CNN ROI head)")
        return method
    if no_filter:
        return "crcnn"
    if model is not None:
        m = Path(model)
        if m.suffix == ".npz" or (m.is_dir() and (m / "labeller.npz").is_file() and not (m / "labeller.pt").is_file()):
            return "crcnn"
    return "model"


class _FitBar:
    """Progress of `label --fit` (method model) on stderr: a rich bar on a terminal, else a line every 10 s."""

    def __init__(self) -> None:
        from harvestcli.commands._console import stderr_console

        self.err = stderr_console()
        self.bar = self.task = None
        self.last = 0.0
        self.t0 = time.monotonic()

    def __call__(self, fraction: float, stage: str) -> None:
        now = time.monotonic()
        if self.err.is_terminal:
            if self.bar is None:
                from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

                self.bar = Progress(TextColumn("[bold]fit"), BarColumn(), TextColumn("{task.percentage:>3.0f}%"),
                                    TextColumn("{task.fields[stage]}"), TimeElapsedColumn(), TimeRemainingColumn(),
                                    console=self.err)
                self.bar.start()
                self.task = self.bar.add_task("fit", total=1.0, stage=stage)
            self.bar.update(self.task, completed=fraction, stage=stage)
            if fraction >= 1.0:
                self.bar.stop()
        elif now - self.last >= 10.0 or fraction >= 1.0:
            self.last = now
            self.err.print(f"fit: {fraction:.0%} ({stage}, {now - self.t0:.0f} s)")
