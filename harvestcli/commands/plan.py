"""`harvest plan`: base-frame pick poses, collision and reachability checks, and the pick order → plan.json."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Optional

import typer

from harvestcli.commands._console import print_json_line, progress_fn, stdout_console
from harvestcli.commands._options import JsonFlag, NoProgress, Overwrite

app = typer.Typer()


@app.command("plan")
def plan(
    fruits: Annotated[Path, typer.Option("--fruits", help="fruits.json (model-fruits output, or synth's fruits_gt.json).",
                                         show_default=False)],
    robot: Annotated[Path, typer.Option("--robot", help="robot.yaml: camera mounting, flange pose per frame (or "
                                                        "tf_topic), arm, home joints, workspace.", show_default=False)],
    out: Annotated[Path, typer.Option("--out", "-o", help="plan.json to write.", show_default=False)],
    obstacles: Annotated[Optional[Path], typer.Option("--obstacles", help="octree.json of build-octree "
                                                      "(default: no obstacles).")] = None,
    recording: Annotated[Optional[Path], typer.Option("--recording", help="Recording whose tf topic gives the "
                                                      "flange poses (robot.yaml tf_topic).")] = None,
    mcap_out: Annotated[Optional[Path], typer.Option("--mcap-out", help="Also write the plan as a Foxglove "
                                                     "SceneUpdate MCAP (fruits, approaches, obstacles, "
                                                     "observation poses).")] = None,
    overwrite: Overwrite = False,
    no_progress: NoProgress = False,
    json_out: JsonFlag = False,
) -> None:
    """Plan the picks: every fruit to the robot's base frame (T_base_ee · T_ee_gripper · T_gripper_camera ·
    T_camera_fruit), its observation, pre-grasp and grasp poses, the gripper's swept capsule against the obstacle
    boxes (with alternative approaches within ±60° when its own is blocked), UR5 inverse kinematics and
    workspace limits, and the pick order (nearest neighbour + 2-opt, home after each pick).

    Example: harvest plan --fruits fruits.json --obstacles octree/octree.json --robot robot.yaml --out plan.json
    """
    from harvestcli.core.paths import claim_output_file
    from harvestcli.core.planning import run_plan

    claim_output_file(out, overwrite=overwrite)  # a wrong-kind or used output fails now, not after planning
    if mcap_out is not None:
        claim_output_file(mcap_out, overwrite=overwrite, option="--mcap-out")

    wrap = progress_fn("plan", enabled=not no_progress)
    run = run_plan(fruits=fruits, robot=robot, out=out, obstacles=obstacles, recording=recording, mcap_out=mcap_out,
                   progress=wrap)
    if json_out:
        print_json_line(run.summary.as_dict())
        return
    _render(run.result.doc, out=out, mcap_out=mcap_out)


def _fmt(v: Any, nd: int = 2) -> str:
    return "-" if v is None else f"{v:.{nd}f}"


def _render(doc: dict[str, Any], *, out: Path, mcap_out: Path | None) -> None:
    from rich.table import Table

    con = stdout_console()
    if not con.is_terminal:  # logs and pipes: never squeeze the columns
        con.width = 200
    s = doc["summary"]
    table = Table(show_edge=False, header_style="bold")
    for col in ("order", "frame", "fruit", "status", "reason", "x", "y", "z", "approach", "travel", "blocked by"):
        table.add_column(col, justify="right" if col in ("order", "fruit", "x", "y", "z", "travel") else "left")
    style = {"planned": "green", "skipped": "yellow"}
    for p in doc["picks"]:
        x, y, z = (row[3] for row in p["T_base_fruit"][:3])
        src = p["approach_source"] or "-"
        if src == "cone":
            src += f" {p['approach_deviation_rad'] * 57.29578:.0f}°"
        st = style.get(p["status"], "")
        table.add_row(str(p["order"] or "-"), p["key"], str(p["fruit_id"]), f"[{st}]{p['status']}[/{st}]",
                      p["reason"] or "", f"{x:.3f}", f"{y:.3f}", f"{z:.3f}", src, _fmt(p["travel"]),
                      ", ".join(str(b) for b in (p["blocked_by"] or p["own_blocked_by"])) or "")
    con.print(table)
    if s.get("frames_posed_by_fallback"):
        con.print(f"[yellow]note:[/yellow] {s['frames_posed_by_fallback']} of {s['frames']} frames are not listed "
                  "under robot.yaml's frames: and were planned with its top-level T_base_ee")
    unit = "rad" if s["arm"] == "ur5" else "m"
    reasons = ", ".join(f"{k} {v}" for k, v in s["by_reason"].items()) or "none"
    con.print(f"{s['planned']} of {s['fruits']} fruits planned ({s['approach_from_cone']} with an approach from the "
              f"cone); skipped: {reasons}; {s['obstacles']} obstacles; path "
              f"{s.get('path_length_' + unit, 0):.2f} {unit} → {out}" + (f" and {mcap_out}" if mcap_out else ""))
