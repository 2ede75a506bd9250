"""`harvest synth`: synthetic RGB-D orchard frames with exact ground truth, as a folder or a recording."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from harvestcli.commands._console import print_json_line, progress_fn, stdout_console
from harvestcli.commands._options import MAX_SEED, MAX_WORKERS, JsonFlag, NoProgress, OutDir, Overwrite, Resume
from harvestcli.core.cores import DEFAULT_WORKERS

app = typer.Typer()


@app.command("synth")
def synth(
    out: OutDir,
    frames: Annotated[int, typer.Option("--frames", "-n", min=1, max=100000, help="How many frames.")] = 4,
    seed: Annotated[int, typer.Option("--seed", min=0, max=MAX_SEED, help="Random seed: the same seed gives the same files.")] = 0,
    fmt: Annotated[str, typer.Option("--format", help="folder, ros1 (.bag), ros2 (bag folder, mcap storage) or mcap.")] = "folder",
    size: Annotated[str, typer.Option("--size", help="Image size WIDTHxHEIGHT (D435-like intrinsics scaled to it).")] = "640x480",
    distance: Annotated[str, typer.Option("--distance", help="Canopy distance range in metres, LOW-HIGH.")] = "0.3-1.5",
    occlusion: Annotated[str, typer.Option("--occlusion", help="Leaf density in front of the fruit: low, medium or high.")] = "medium",
    look: Annotated[str, typer.Option("--look", help="default, or bright (experimental: sparser, brighter, pinker, "
                                                     "more sky; closer to the real orchard tiles).")] = "default",
    workers: Annotated[Optional[int], typer.Option("--workers", "-j", min=1, max=MAX_WORKERS, show_default=DEFAULT_WORKERS,
                                                   help="Processes rendering frames; the files do not depend "
                                                        "on it.")] = None,
    resume: Resume = False,
    overwrite: Overwrite = False,
    no_progress: NoProgress = False,
    json_out: JsonFlag = False,
) -> None:
    """Render synthetic RGB-D orchard frames (apples, leaves, branches; RealSense-like depth) with exact ground
    truth: COCO annotations with visible-part masks and 3D fruit centres, semantic PNGs, fruits_gt.json,
    occupancy_gt.json, camera.yaml and a UR5 robot.yaml. Same seed, same bytes.

    Example: harvest synth --out synth --frames 20 --seed 1 --format ros2 --occlusion high --workers 2
    """
    from harvestcli.core.cores import usable_cores
    from harvestcli.core.paths import claim_output_dir
    from harvestcli.core.synth import SynthConfig, parse_range, parse_size, run_synth

    out = claim_output_dir(out, "synth", resume=resume, overwrite=overwrite, resumable=True)
    width, height = parse_size(size)
    config = SynthConfig(frames=frames, seed=seed, format=fmt, width=width, height=height,
                         distance_m=parse_range(distance), occlusion=occlusion, look=look)
    summary = run_synth(config, Path(out), resume=resume, workers=workers or usable_cores(),
                        progress=progress_fn("synth", enabled=not no_progress))
    if json_out:
        print_json_line(summary)
        return
    con = stdout_console()
    where = summary["recording"] or summary["out"]
    con.print(f"wrote {summary['frames']} frames ({summary['skipped']} resumed) with {summary['apples']} apples "
              f"and {summary['voxels']} occupied voxels → {where}")
