"""`harvest export --weights W --format onnx --out FILE`: an ONNX file plus a PyTorch/onnxruntime parity check."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from harvestcli.commands._console import print_json_line, stdout_console
from harvestcli.commands._options import MAX_IMGSZ, JsonFlag, Overwrite, stride32

app = typer.Typer()


@app.command("export")
def export(
    weights: Annotated[Optional[Path], typer.Option("--weights", "-w", help="A harvestcli checkpoint (default: the bundled detector).")] = None,
    fmt: Annotated[str, typer.Option("--format", help="Export format: onnx.")] = "onnx",
    out: Annotated[Optional[Path], typer.Option("--out", "-o", help="Output file (default: the weights' name with .onnx).")] = None,
    imgsz: Annotated[Optional[int], typer.Option("--imgsz", min=32, max=MAX_IMGSZ, callback=stride32, help="Example input size (square; height and width stay dynamic).")] = None,
    opset: Annotated[int, typer.Option("--opset", min=7, max=23, help="ONNX opset.")] = 17,
    no_check: Annotated[bool, typer.Option("--no-check", help="Skip the onnxruntime parity check.")] = False,
    overwrite: Overwrite = False,
    json_out: JsonFlag = False,
) -> None:
    """Export a detector to ONNX (raw head outputs; decode + NMS stay outside) and check that onnxruntime gives
    the same outputs as PyTorch on random inputs (max abs difference printed). The check needs the optional
    onnxruntime package: pip install 'harvestcli\\[export]' (from a clone: pip install -e '.\\[export]').

    Example:

        harvest export --weights runs/train/weights/best.pt --format onnx --out lednet.onnx
    """
    from harvestcli.commands.detect import default_weights
    from harvestcli.core.detect.onnx_export import FORMATS, export_onnx
    from harvestcli.core.detect.run import weights_or_bundled
    from harvestcli.core.errors import UsageError

    if fmt not in FORMATS:
        raise UsageError(f"--format must be one of {', '.join(FORMATS)}, got {fmt!r}")
    weights = weights_or_bundled(weights, bundled=default_weights(),
                                 missing="the bundled default detector is not installed; pass --weights W")
    if out is None:
        out = Path(weights).with_suffix(".onnx")
    from harvestcli.core.paths import claim_output_file

    claim_output_file(out, overwrite=overwrite)  # a wrong-kind or used output fails now, not after the export
    report = export_onnx(weights, out, imgsz=imgsz, opset=opset, check=not no_check)
    summary = {"command": "export", "format": fmt, "weights": str(weights), **report}
    if json_out:
        print_json_line(summary)
        return
    con = stdout_console()
    con.print(f"exported {weights} → {out} ({report['bytes'] / 1e6:.2f} MB, opset {opset}, example input "
              f"{report['imgsz']}x{report['imgsz']}, dynamic batch/height/width)")
    if report.get("max_abs_diff") is not None:
        for p in report["parity"]:
            diffs = ", ".join(f"{k} {v:.2e}" for k, v in p["max_abs_diff"].items())
            con.print(f"parity {p['input']}: max abs diff {diffs} (outputs up to {p['max_abs_output']:.1f})")
        con.print(f"parity: max abs diff {report['max_abs_diff']:.2e} (onnxruntime {report['onnxruntime']})")
    elif not no_check:
        con.print(f"parity check skipped: {report.get('parity_skipped')}", markup=False)  # keeps '[export]'
