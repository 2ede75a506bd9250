"""`harvest build-octree`: the workspace's occupied space (branches, leaves) as an octree and obstacle boxes."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from harvestcli.commands._console import print_json_line, progress_fn, stdout_console
from harvestcli.commands._options import (
    JsonFlag,
    NoProgress,
    OutDir,
    Overwrite,
    SourceArg,
    SourceParams,
    finite,
    many_sources,
    positive,
    source_params,
)

app = typer.Typer()


@app.command("build-octree")
@many_sources("build-octree", per_source_files=("mcap_out",),
              per_source_inputs={"predictions": "predictions.json", "fruits": "fruits.json"})
@source_params()
def build_octree(
    source: SourceArg,
    predictions: Annotated[Path, typer.Option("--predictions", "-p", help="COCO predictions (or ground truth) with apple masks and semantic_file entries.", show_default=False)],
    out: OutDir,
    fruits: Annotated[Optional[Path], typer.Option("--fruits", help="fruits.json from model-fruits: fruit centres and radii for the clearance.")] = None,
    voxel: Annotated[float, typer.Option("--voxel", min=0.001, max=10.0, callback=finite, help="Leaf voxel edge in metres.")] = 0.05,
    min_points: Annotated[int, typer.Option("--min-points", min=1, help="Points a voxel needs in one frame to be occupied.")] = 50,
    clearance: Annotated[float, typer.Option("--clearance", min=0.0, callback=finite, help="Remove voxels within this many metres of a fruit's surface.")] = 0.10,
    mode: Annotated[str, typer.Option("--mode", help="count (the thesis's binary rule) or logodds (OctoMap sensor model with ray-cast free space).")] = "count",
    poses: Annotated[Optional[str], typer.Option("--poses", help="robot.yaml with per-frame T_base_ee (or tf_topic), or 'tf' for the recording's /tf: fuse all frames in the base frame.")] = None,
    base_frame: Annotated[str, typer.Option("--base-frame", help="Reference frame for --poses tf.")] = "base",
    max_range: Annotated[float, typer.Option("--max-range", callback=positive, help="Ignore depth beyond this many metres.")] = 1.5,
    canopy_band: Annotated[float, typer.Option("--canopy-band", min=0.0, callback=finite, help="Leaf points must lie within this many metres of the canopy's median depth (0: off).")] = 0.5,
    per_frame: Annotated[bool, typer.Option("--per-frame", help="One model per frame in DIR/frames/KEY/ (independent views, no poses).")] = False,
    mcap_out: Annotated[Optional[Path], typer.Option("--mcap-out", help="Write Foxglove SceneUpdate cubes (obstacles, voxels, fruit) to this MCAP file.")] = None,
    overwrite: Overwrite = False,
    src_params: SourceParams = SourceParams(),
    no_progress: NoProgress = False,
    json_out: JsonFlag = False,
) -> None:
    """Build the occupied-space model of branches and leaves from RGB-D frames and their masks: a 5 cm octree
    (a voxel is occupied with at least --min-points points), voxels near fruit removed, obstacle boxes merged.
    Writes octree.json, octree.ply, cloud.ply and octree.bt (OctoMap binary: octovis, octomap_server, MoveIt).

    Example: harvest build-octree samples/synth/annotations.json --predictions samples/synth/annotations.json
    --depth-dir samples/synth/depth --intrinsics samples/synth/camera.yaml --limit 1 --out ws
    """
    from harvestcli.core.octree.workspace import WorkspaceConfig, run_build_octree
    from harvestcli.core.paths import claim_output_dir, claim_output_file

    claim_output_dir(out, "build-octree", overwrite=overwrite)  # a wrong-kind or used output fails now, not later
    if mcap_out is not None:
        claim_output_file(mcap_out, overwrite=overwrite, option="--mcap-out")
    config = WorkspaceConfig(voxel_m=voxel, min_points=min_points, clearance_m=clearance, mode=mode,
                             max_range_m=max_range, canopy_band_m=canopy_band if canopy_band > 0 else None)
    opts = src_params.options(require_depth=True)
    args = {"source": str(source), "predictions": str(predictions), "fruits": str(fruits) if fruits else None,
            "out": str(out), **config.to_dict(), "poses": poses, "base_frame": base_frame, "per_frame": per_frame,
            "mcap_out": str(mcap_out) if mcap_out else None}

    wrap = progress_fn("build-octree", enabled=not no_progress)
    summary = run_build_octree(source=source, options=opts, predictions=predictions, fruits=fruits, out=out,
                               config=config, poses=poses, base_frame=base_frame, per_frame=per_frame,
                               mcap_out=mcap_out, args=args, progress=wrap)
    if json_out:
        print_json_line(summary.as_dict())
        return
    con = stdout_console()
    con.print(f"{summary.frames} frames → {summary.occupied} occupied {voxel:g} m voxels "
              f"({summary.removed_by_clearance} removed near {summary.fruits} fruit), "
              f"{summary.obstacles} obstacle boxes → {out}")
    if summary.skipped:
        con.print(f"skipped {summary.skipped} frames without an entry in {predictions}")
