"""`harvest model-fruits`: fruit centre, radius and grasp orientation from RGB-D and instance masks."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from harvestcli.commands._console import print_json_line, progress_fn, stdout_console
from harvestcli.commands._options import (
    JsonFlag,
    NoProgress,
    Overwrite,
    Resume,
    SourceArg,
    SourceParams,
    finite,
    many_sources,
    positive,
    source_params,
)

app = typer.Typer()


def _parse_radius_range(text: str) -> tuple[float, float]:
    from harvestcli.core.errors import UsageError

    s = str(text).strip()
    try:
        i = s.index("-", 1)
        lo, hi = float(s[:i]), float(s[i + 1:])
    except ValueError:
        raise UsageError(f"--radius-range must look like 0.035-0.05 (metres), got {text!r}") from None
    return lo, hi


@app.command("model-fruits")
@many_sources("model-fruits", per_source_files=("ply", "mcap_out"), per_source_inputs={"predictions": "predictions.json"},
              out_file="fruits.json")
@source_params()
def model_fruits(
    source: SourceArg,
    predictions: Annotated[Path, typer.Option("--predictions", "-p", help="COCO predictions (segment's output or synth's annotations.json); file_name = frame key.", show_default=False, exists=True, dir_okay=False)],
    out: Annotated[Path, typer.Option("--out", "-o", help="fruits.json to write.", show_default=False)],
    method: Annotated[str, typer.Option("--method", help="hough (3D sphere Hough), ransac or lsq (plain least squares).")] = "hough",
    radius_range: Annotated[str, typer.Option("--radius-range", help="Apple radii searched, metres LOW-HIGH.")] = "0.035-0.05",
    conf: Annotated[float, typer.Option("--conf", min=0.0, max=1.0, callback=finite, help="Skip predictions scored below this (annotations without a score are kept).")] = 0.5,
    min_points: Annotated[int, typer.Option("--min-points", min=4, help="Reject fruits with fewer depth points.")] = 20,
    silhouette: Annotated[bool, typer.Option("--silhouette/--no-silhouette", help="Fit the mask's outline too (mask pixels without depth meet the sphere, background just outside passes it).")] = True,
    silhouette_px: Annotated[Optional[float], typer.Option("--silhouette-px", max=100.0, callback=positive, help="Outline uncertainty in pixels (default 0.5 for masks without a score, 2 for scored predictions).", show_default=False)] = None,
    orient_map: Annotated[str, typer.Option("--orient-map", help="How pixels map onto the fitted sphere for the approach axis: 'ray' (along each pixel's viewing ray) or 'radial' (points radially about the centre).")] = "ray",
    orient_surface: Annotated[str, typer.Option("--orient-surface", help="Pixels the approach axis is taken from: 'mask', 'depth' (the fitted sphere's disc where the depth lies on its surface: the visible fruit, whatever the mask missed or spilled) or 'auto' (depth for scored predictions, mask for ground-truth masks).")] = "auto",
    dedupe: Annotated[bool, typer.Option("--dedupe/--no-dedupe", help="Reject a fruit whose centre lies within half the radii's sum of one with more points (one apple found by two overlapping masks).")] = True,
    clamp: Annotated[str, typer.Option("--clamp", help="Approach limit: 'cone' (the axis within π/3 of the camera's +z), 'angles' (the literal |θ|, |φ| <= π/3, nearest allowed axis) or 'none'.")] = "cone",
    ply: Annotated[Optional[Path], typer.Option("--ply", help="Write each frame's fruit points and fitted spheres as PLY into this folder.")] = None,
    mcap_out: Annotated[Optional[Path], typer.Option("--mcap-out", help="Write Foxglove SceneUpdate spheres and approach arrows to this MCAP file.")] = None,
    resume: Resume = False,
    overwrite: Overwrite = False,
    src_params: SourceParams = SourceParams(),
    no_progress: NoProgress = False,
    json_out: JsonFlag = False,
) -> None:
    """Fit each fruit's centre and radius (3D sphere Hough transform over its mask's depth points) and its grasp
    orientation (approach axis, θ, φ, T_camera_fruit) → fruits.json. Needs depth and intrinsics.

    Example: harvest model-fruits synth/color --depth-dir synth/depth --intrinsics synth/camera.yaml
    --predictions synth/annotations.json --out fruits.json --ply fruits_ply
    """
    from harvestcli.core.errors import UsageError
    from harvestcli.core.fruits import FruitConfig
    from harvestcli.core.fruits.run import run_model_fruits
    from harvestcli.core.paths import claim_output_dir, claim_output_file

    # a wrong-kind output, or one holding results, fails now, not after the whole fit
    claim_output_file(out, resume=resume, overwrite=overwrite, resumable=True)
    if ply is not None:
        claim_output_dir(ply, "ply", resume=resume, overwrite=overwrite, resumable=True, option="--ply")
    if mcap_out is not None:
        claim_output_file(mcap_out, resume=resume, overwrite=overwrite, resumable=True, option="--mcap-out")
    if clamp not in ("angles", "cone", "none"):
        raise UsageError(f"--clamp must be angles, cone or none, got {clamp!r}")
    px = {} if silhouette_px is None else {"silhouette_px": silhouette_px, "silhouette_px_scored": silhouette_px}
    config = FruitConfig(method=method, radius_range_m=_parse_radius_range(radius_range), min_points=min_points,
                         clamp=clamp, silhouette=silhouette, orient_map=orient_map, orient_surface=orient_surface,
                         dedupe=dedupe, **px)
    options = src_params.options(require_depth=True)

    summary = run_model_fruits(source, predictions_path=predictions, out_path=out, config=config,
                               source_options=options, ply_dir=ply, mcap_out=mcap_out, resume=resume,
                               min_score=conf, progress=progress_fn("model-fruits", enabled=not no_progress))
    if json_out:
        print_json_line(summary)
        return
    con = stdout_console()
    timing = f", {summary['fit_ms_per_fruit']:.1f} ms per fruit" if summary["fit_ms_per_fruit"] is not None else ""
    con.print(f"{summary['frames']} frames ({summary['resumed']} resumed, {summary['unmatched_frames']} without "
              f"predictions): {summary['ok']} fruits modelled, {summary['rejected']} rejected "
              f"({summary['method']}{timing}) → {summary['out']}")
