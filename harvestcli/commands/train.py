"""`harvest train`: train a detector (LedNet with an LW-net/ResNet/Darknet backbone) on labelled datasets."""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Annotated, Any, Optional

import typer

from harvestcli.commands._console import print_json_line, stderr_console, stdout_console
from harvestcli.commands._options import (
    MAX_IMGSZ,
    MAX_SEED,
    MAX_WORKERS,
    Device,
    JsonFlag,
    NoProgress,
    OutDir,
    Overwrite,
    finite,
    positive,
    stride32,
)
from harvestcli.core.cores import DEFAULT_WORKERS

app = typer.Typer()


class _Reporter:
    """Renders the trainer's events: a rich bar on a terminal, else one plain line per update (at most every
    10 s) and one line per epoch, on stderr."""

    def __init__(self, *, enabled: bool) -> None:
        self.enabled = enabled
        self.err = stderr_console()
        self.bar = None
        self.task = None
        self.last = 0.0

    def __call__(self, ev: dict[str, Any]) -> None:
        if not self.enabled:
            return
        kind = ev["event"]
        if kind == "start":
            self.err.print(f"train: {ev['train_images']} training / {ev['val_images']} validation images, "
                           f"{ev['parameters'] / 1e6:.2f} M parameters, {ev['device']}"
                           f"{' x' + str(ev['world_size']) if ev['world_size'] > 1 else ''}, epochs "
                           f"{ev['start_epoch'] + 1}-{ev['epochs']}, {ev['batches']} batches each")
            if self.err.is_terminal:
                from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

                self.bar = Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                                    TextColumn("{task.fields[info]}"), TimeRemainingColumn(), console=self.err)
                self.bar.start()
        elif kind == "init":
            dil = ("" if ev["init_aspp_dilations"] == ev["aspp_dilations"] else
                   f" (its ASPP dilations {ev['init_aspp_dilations']} into this model's {ev['aspp_dilations']})")
            self.err.print(f"warm start: {ev['tensors']} of {ev['of']} tensors from {ev['path']}{dil}")
        elif kind == "anchors":
            fit = ev.get("mean_best_iou")
            self.err.print(f"anchors: {ev['anchors']}" + (f" (mean best IoU {fit:.3f})" if fit else ""))
        elif kind == "batch":
            if self.bar is not None:
                if self.task is None or ev["batch"] == 1:
                    if self.task is not None:
                        self.bar.remove_task(self.task)
                    self.task = self.bar.add_task(f"epoch {ev['epoch']}", total=ev["batches"], info="")
                self.bar.update(self.task, completed=ev["batch"], info=f"loss {ev['loss']:.3f}")
            else:
                now = time.monotonic()
                if now - self.last >= 10 or ev["batch"] == ev["batches"]:
                    self.last = now
                    print(f"epoch {ev['epoch']}: batch {ev['batch']}/{ev['batches']} loss {ev['loss']:.4f} "
                          f"lr {ev['lr']:.2e}", file=sys.stderr, flush=True)
        elif kind == "epoch":
            r = ev["row"]

            def f(k: str) -> str:
                v = r.get(k)
                return "-" if v is None else f"{v:.3f}"

            line = (f"epoch {r['epoch']}/{ev['epochs']}: loss {r['loss']:.4f} (box {r['loss_box']:.3f} obj "
                    f"{r['loss_obj']:.3f} cls {r['loss_cls']:.3f})  val F1 {f('f1')} P {f('precision')} "
                    f"R {f('recall')} AP50 {f('ap50')} best-F1 {f('best_f1')}@{f('best_conf')}  "
                    f"[{r['train_s']:.0f}+{r.get('val_s', 0):.0f} s] best epoch {ev['best_epoch']}")
            if "loss_mask" in r:  # DaSNet
                line += (f"  mask {r['loss_mask']:.3f} sem {r['loss_sem']:.3f}  IoU mask {f('iou_mask')} "
                         f"branch {f('iou_branch')}")
            if self.bar is not None:
                self.bar.console.print(line)
            else:
                print(line, file=sys.stderr, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.stop()


def _show(value: Any) -> str:
    return ", ".join(map(str, value)) if isinstance(value, list) else str(value)


@app.command("train")
def train(
    ctx: typer.Context,
    out: OutDir,
    val: Annotated[Optional[list[Path]], typer.Option("--val", help="Validation dataset (repeatable). Default: "
                                                      "15% of the training photos, split by photo.")] = None,
    val_fraction: Annotated[float, typer.Option("--val-fraction", min=0.0, max=0.9, callback=finite, help="Without "
                                                "--val: this share of the training photos validates; 0 trains "
                                                "on every image without validation (then use last.pt).")] = 0.15,
    images: Annotated[Optional[Path], typer.Option("--images", file_okay=False, help="Folder holding the datasets' "
                                                   "image files, when their labels do not say where they are.")] = None,
    model: Annotated[str, typer.Option("--model", help="lednet (boxes), dasnet-v1 or dasnet-v2 (boxes, apple masks, "
                                       "branches; trains on synth frames and box-only tiles alike).")] = "lednet",
    variant: Annotated[str, typer.Option("--variant", help="dasnet-v1: A shares GFPN+ASPP between the tasks, B the GFPN "
                                         "only, C nothing.")] = "B",
    schedule: Annotated[str, typer.Option("--schedule", help="dasnet-v1: M1 joint; M2 detection first, then "
                                          "segmentation with backbone and detection frozen.")] = "M1",
    freeze_epochs: Annotated[Optional[int], typer.Option("--freeze-epochs", min=0, max=10000, help="dasnet-v2: backbone frozen "
                                                         "for the first N epochs (default 2/3 of --epochs with "
                                                         "--pretrained, else 0); dasnet-v1 M2: detection-only epochs "
                                                         "(default 2/3).")] = None,
    mask_only: Annotated[bool, typer.Option("--mask-only", help="dasnet-v2, with --init: train the mask path alone "
                                            "(embeddings, decoder) on the frames with masks; boxes, scores and "
                                            "branch logits stay --init's, bit for bit; best epoch by mask IoU.")] = False,
    mask_lovasz: Annotated[float, typer.Option("--mask-lovasz", min=0.0, max=1000.0, callback=finite, help="dasnet-v2: add this weight times "
                                               "each mask's Lovasz hinge (the IoU's surrogate) to its BCE.")] = 0.0,
    min_visible: Annotated[float, typer.Option("--min-visible", min=0.0, max=1.0, callback=finite, help="Augmentation: a box-only "
                                               "object cut by the random crop stays a target while this share of "
                                               "its box remains (masked objects: while any pixel does). Lower it "
                                               "when the labels box the visible part of fruit cut by the image "
                                               "edge, as tiles cut from larger photos do.")] = 0.4,
    mosaic: Annotated[float, typer.Option("--mosaic", min=0.0, max=1.0, callback=finite, help="lednet: this share "
                                          "of training images is a mosaic of four photos (more scenes per step, "
                                          "fruit at 0.5-1.5x), except in the last --close-mosaic epochs.")] = 0.0,
    close_mosaic: Annotated[int, typer.Option("--close-mosaic", min=0, max=10000, help="With --mosaic: the last N "
                                              "epochs train on single images, as inference sees them.")] = 10,
    keep_epochs: Annotated[bool, typer.Option("--keep-epochs", help="Also keep every epoch's weights as "
                                              "OUT/weights/epochNNN.pt (beside best.pt and last.pt), to choose "
                                              "an epoch afterwards on other data.")] = False,
    backbone: Annotated[str, typer.Option("--backbone", help="lwnet, resnet18, resnet50, resnet101 or darknet53.")] = "lwnet",
    pretrained: Annotated[Optional[Path], typer.Option("--pretrained", help="Local backbone weights (a torchvision "
                                                       "ResNet state dict); never downloaded.")] = None,
    init: Annotated[Optional[str], typer.Option("--init", show_default=False, help="Start: a harvestcli checkpoint "
                                                "PATH (every tensor whose name and shape the new model shares, e.g. "
                                                "the default detector into a DaSNet-v2's backbone, neck and "
                                                "detection head, and its anchors), 'bundled' (the bundled detector, "
                                                "or segmenter for dasnet-v2) or 'none' (from scratch). Default: "
                                                "bundled for lednet and dasnet-v2 with --backbone lwnet at --width "
                                                "1 (without --pretrained or --mask-only), else from scratch. "
                                                "args.yaml records the resolved start.")] = None,
    epochs: Annotated[int, typer.Option("--epochs", min=1, max=10000, help="Epochs.")] = 30,
    batch: Annotated[int, typer.Option("--batch", min=1, max=1024, help="Images per step (per process).")] = 8,
    imgsz: Annotated[int, typer.Option("--imgsz", min=32, max=MAX_IMGSZ, callback=stride32, help="Training size in pixels (square).")] = 320,
    val_imgsz: Annotated[Optional[int], typer.Option("--val-imgsz", min=32, max=MAX_IMGSZ, callback=stride32, help="Validation size (default: --imgsz).")] = None,
    lr: Annotated[float, typer.Option("--lr", max=1.0, callback=positive, help="Adam learning rate (x0.9 per epoch; see --lr-schedule).")] = 1e-3,
    lr_schedule: Annotated[str, typer.Option("--lr-schedule", help="exp: x0.9 per epoch (the thesis's); cos: a half "
                                             "cosine from --lr to 1% of it at the last epoch.")] = "exp",
    ema: Annotated[float, typer.Option("--ema", min=0.0, max=0.999999, callback=finite, help="Validate and save a "
                                       "moving average of the weights with this decay (e.g. 0.998; 0: off); "
                                       "best.pt and last.pt hold the average.")] = 0.0,
    seed: Annotated[int, typer.Option("--seed", min=0, max=MAX_SEED, help="Random seed: the same seed gives the same run.")] = 0,
    workers: Annotated[Optional[int], typer.Option("--workers", min=0, max=MAX_WORKERS, show_default=DEFAULT_WORKERS,
                                                   help="DataLoader worker processes (0: load in the training "
                                                        "process; by default torchrun's processes share the "
                                                        "cores); the run does not depend on it.")] = None,
    threads: Annotated[Optional[int], typer.Option("--threads", min=1, max=MAX_WORKERS, help="torch CPU threads.")] = None,
    amp: Annotated[Optional[str], typer.Option("--amp", help="bf16 autocast (faster on CPUs with bf16); default fp32.")] = None,
    width: Annotated[float, typer.Option("--width", max=4.0, callback=positive, help="LW-net channel multiplier.")] = 1.0,
    resume: Annotated[bool, typer.Option("--resume", help="Continue RUN from weights/last.pt, bit-for-bit, with "
                                         "the run's settings; an option given again replaces the saved one "
                                         "(printed as 'resume: NAME OLD -> NEW').")] = False,
    overwrite: Overwrite = False,
    device: Device = "auto",
    no_progress: NoProgress = False,
    json_out: JsonFlag = False,
    # last, as it has a default (with --resume the run's); the only argument, so still the first on the command line
    datasets: Annotated[Optional[list[Path]], typer.Argument(help="Training datasets: COCO .json, YOLO/VOC/LabelMe/CVAT "
                                                             "folders, or folders written by `harvest synth`/`harvest "
                                                             "label` (with --resume: the run's unless given).",
                                                             metavar="DATASETS", show_default=False)] = None,
) -> None:
    """Train a detector; writes RUN/weights/{best,last}.pt, metrics.csv (one row per epoch), metrics.json,
    args.yaml and pictures: results.png (losses and validation metrics by epoch, with results.csv) each epoch,
    and at the end pr_curve.png, f1_conf.png and val_batch.jpg on the validation set with the best weights.
    Under `torchrun --nproc-per-node N` the same command trains with DistributedDataParallel.

    Example: harvest train synth/labels.json --out runs/apples --epochs 30 --imgsz 320

    Example: harvest train synth/annotations.json tiles.json --model dasnet-v2 --out runs/seg --epochs 12

    Example: harvest train synth/annotations.json --model dasnet-v2 --init runs/seg/weights/best.pt --mask-only
    --mask-lovasz 3 --out runs/seg-masks --epochs 16 --lr 3e-4
    """
    import os

    from harvestcli.core.errors import UsageError
    from harvestcli.core.train.run import run_train

    if mask_only and freeze_epochs is not None:  # checked here, not in core: a saved run's resolved value is fine
        raise UsageError("--freeze-epochs does not apply to --mask-only (everything but the mask path is frozen)")
    settings = dict(data=[str(d) for d in datasets or []], val=[str(v) for v in (val or [])], out=str(out),
                    images=str(images) if images else None, val_fraction=val_fraction,
                    model=model, backbone=backbone, width=width,
                    pretrained=str(pretrained) if pretrained else None, init=init,
                    epochs=epochs, batch=batch,
                    imgsz=imgsz, val_imgsz=val_imgsz, lr=lr, lr_schedule=lr_schedule, ema=ema, seed=seed, workers=workers, device=device,
                    amp=amp, threads=threads, variant=variant, schedule=schedule, freeze_epochs=freeze_epochs,
                    mask_only=mask_only, mask_lovasz=mask_lovasz, min_visible=min_visible, mosaic=mosaic, close_mosaic=close_mosaic,
                    keep_epochs=keep_epochs)
    # with --resume, the options given again (by name: typer's ParameterSource need not be the installed click's)
    given = {{"datasets": "data"}.get(n, n) for n in ctx.params
             if getattr(ctx.get_parameter_source(n), "name", "DEFAULT") not in ("DEFAULT", "DEFAULT_MAP")}

    def on_change(name: str, old: Any, new: Any) -> None:
        print(f"resume: {name.replace('_', '-')} {_show(old)} -> {_show(new)}", file=sys.stderr, flush=True)

    rank = int(os.environ.get("RANK", 0))
    reporter = _Reporter(enabled=not no_progress and rank == 0)
    try:
        summary = run_train(settings, resume=resume, overwrite=overwrite, given=given, callback=reporter,
                            on_change=on_change)
    finally:
        reporter.close()
    if rank != 0:
        return
    if json_out:
        print_json_line(summary)
        return
    f1 = summary.get("best_f1")
    stdout_console().print(f"trained {summary['epochs']} epochs → {summary['out']} (best epoch "
                           f"{summary['best_epoch']}, val F1 {'-' if f1 is None else f'{f1:.3f}'})")
    if summary.get("plots"):
        stdout_console().print("pictures: " + ", ".join(summary["plots"]), soft_wrap=True)
