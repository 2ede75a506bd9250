"""`harvest demo`: `harvest run` on the bundled samples with the bundled weights; prints where the report is."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from harvestcli.commands._console import print_json_line, stdout_console
from harvestcli.commands._options import Device, JsonFlag, NoProgress, Overwrite

app = typer.Typer()


def samples_dir() -> Path:
    """The repository's samples/ folder beside the package (a source checkout or an editable install)."""
    import harvestcli

    return Path(harvestcli.__file__).resolve().parents[1] / "samples"


def demo_inputs(root: Path | None = None) -> dict[str, Path]:
    """The synthetic RGB-D sample (colour, depth, camera.yaml) and robot.yaml; InputError naming what is missing."""
    from harvestcli.core.errors import InputError

    root = root or samples_dir()
    paths = {"source": root / "synth" / "color", "depth_dir": root / "synth" / "depth",
             "intrinsics": root / "synth" / "camera.yaml", "robot": root / "robot.yaml"}
    missing = [p for p in paths.values() if not p.exists()]
    if missing:
        raise InputError(missing[0], "the bundled samples are not here (a wheel install has none): run harvest demo "
                                     "from a clone of the repository, or harvest run on your own RGB-D data")
    return paths


@app.command("demo")
def demo(
    out: Annotated[Path, typer.Option("--out", "-o", help="Output folder.")] = Path("runs/demo"),
    weights: Annotated[Optional[Path], typer.Option("--weights", "-w", help="A DaSNet checkpoint instead of the bundled one.")] = None,
    device: Device = "auto",
    overwrite: Overwrite = False,
    no_progress: NoProgress = False,
    json_out: JsonFlag = False,
) -> None:
    """Run the whole pipeline (segment → model-fruits → build-octree → plan) on the bundled synthetic RGB-D
    frames with the bundled DaSNet-v2 weights and robot.yaml, and print where the HTML report is.

    Example: harvest demo --out runs/demo
    """
    from harvestcli.commands.run import json_summary, print_summary, resolve_weights, run_command

    p = demo_inputs()
    weights = resolve_weights(weights)
    con = stdout_console()
    if not json_out:
        con.print(f"harvest demo: harvest run {p['source']} --depth-dir {p['depth_dir']} --intrinsics "
                  f"{p['intrinsics']} --robot {p['robot']} --weights {weights} --out {out}")
    summary = run_command(source=p["source"], robot=p["robot"], out=out, weights=weights, device=device,
                          overwrite=overwrite, resumable=False,
                          no_progress=no_progress, options={"depth_dir": p["depth_dir"], "intrinsics": p["intrinsics"]})
    if json_out:
        print_json_line(json_summary(summary))
        return
    print_summary(summary)
    report = (Path(summary.out) / summary.files["report"]).resolve()
    con.print(f"open the report: {report.as_uri()}")
