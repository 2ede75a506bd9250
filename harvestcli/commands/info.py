"""`harvest info SOURCE`: what a source holds (format, duration, topics, types, counts, sizes, RGB-D pairing)."""

from __future__ import annotations

from typing import Annotated, Any

import typer

from harvestcli.commands._console import print_json_line, progress_fn, stdout_console
from harvestcli.commands._options import JsonFlag, NoProgress, SourceArg, SourceParams, source_params

app = typer.Typer()

GROUP_MIN = 8  # at least this many other topics under one prefix (and no image there) share one table row


@app.command("info")
@source_params("color_topic", "depth_topic", "info_topic", "max_dt", "depth_dir", "intrinsics", "extrinsics",
               "depth_scale", "recursive")
def info(
    source: SourceArg,
    src_params: SourceParams,
    all_topics: Annotated[bool, typer.Option("--all-topics", help="List every topic in the table (by default "
                                             f"{GROUP_MIN} or more non-image topics under one prefix with no image "
                                             "topic share a row, e.g. a RealSense bag's option topics).")] = False,
    images_only: Annotated[bool, typer.Option("--images-only", help="List only the image and CameraInfo topics.")] = False,
    no_progress: NoProgress = False,
    json_out: JsonFlag = False,
) -> None:
    """Show what SOURCE holds: format, duration, topics with types and message counts, image encodings and
    sizes, and which topics pair as RGB-D (colour + depth + CameraInfo). --json lists every topic.

    Example: harvest info recording.bag --json
    """
    from harvestcli.core.io.sources import open_source

    # image sources decode a sample of their images for the sizes
    wrap = progress_fn("info", enabled=not no_progress, unit="images", stages=True)
    data = open_source(source, src_params.options()).info(progress=wrap)
    if json_out:
        print_json_line(data)
    elif "topics" in data:
        _render_recording(data, all_topics=all_topics, images_only=images_only)
    else:
        _render_images(data)
    bad = data.get("unreadable") or []
    if bad:  # shown above with the good images' sizes; the exit code says the source holds bad input
        from harvestcli.core.errors import InputError

        first = "; ".join(f"{b['file']}: {b['problem']}" for b in bad[:3]) + ("; ..." if len(bad) > 3 else "")
        raise InputError(data["path"], f"{len(bad)} of {data['sample_size']} images unreadable: {first}")


def _size(row: dict[str, Any]) -> str:
    return f"{row['width']}x{row['height']}" if "width" in row else ""


def group_topics(rows: list[dict[str, Any]], *, min_size: int = GROUP_MIN) -> list[dict[str, Any]]:
    """The table's rows: other topics (not image, CameraInfo or undecodable) under one prefix with at least
    `min_size` of them and no image or CameraInfo topic become one row 'PREFIX/* (N topics)', deepest prefix first;
    its type lists the types ('std_msgs/String|Float32'), its count the messages. Sorted by topic."""
    def parts(name: str) -> tuple[str, ...]:
        return tuple(p for p in name.split("/") if p)

    other = [r for r in rows if r.get("role") == "other"]
    camera = [parts(r["topic"]) for r in rows if r.get("role") in ("color", "depth", "camera_info")]
    prefixes = {parts(r["topic"])[:k] for r in other for k in range(1, len(parts(r["topic"])))}
    grouped: dict[str, tuple[str, ...]] = {}  # topic -> the prefix of its row
    for prefix in sorted(prefixes, key=lambda p: (-len(p), p)):
        if any(c[:len(prefix)] == prefix for c in camera):
            continue
        members = [r["topic"] for r in other if r["topic"] not in grouped and parts(r["topic"])[:len(prefix)] == prefix]
        if len(members) >= min_size:
            grouped.update((m, prefix) for m in members)
    out = [r for r in rows if r["topic"] not in grouped]
    for prefix in sorted(set(grouped.values())):
        members = [r for r in other if grouped.get(r["topic"]) == prefix]
        types = sorted({r["type"] or "-" for r in members})
        pkgs = {t.split("/")[0] for t in types if "/" in t}
        if len(pkgs) == 1 and all("/" in t for t in types):  # 'std_msgs/String|Float32'
            type_text = f"{pkgs.pop()}/" + "|".join(t.split("/", 1)[1] for t in types)
        else:
            type_text = "|".join(types)
        lead = "/" if members[0]["topic"].startswith("/") else ""
        out.append({"topic": f"{lead}{'/'.join(prefix)}/* ({len(members)} topics)", "type": type_text,
                    "count": sum(int(r["count"]) for r in members), "role": "other", "group": len(members)})
    return sorted(out, key=lambda r: r["topic"].lstrip("/"))


def _render_recording(data: dict[str, Any], *, all_topics: bool = False, images_only: bool = False) -> None:
    import sys

    from rich.console import Console
    from rich.table import Table

    con = stdout_console()
    storage = f" ({data['storage']}" + (f", {data['compression']} compression" if data.get("compression") else "") + ")"
    con.print(f"[bold]{data['path']}[/bold]: {data['format']}{storage}, {data['duration_s']:.3f} s, "
              f"{data['message_count']} messages, {len(data['topics'])} topics")
    table = Table(show_edge=False, header_style="bold")
    for col in ("topic", "type", "count", "role", "encoding", "size"):
        table.add_column(col, justify="right" if col == "count" else "left", no_wrap=not con.is_terminal)
    role_style = {"color": "green", "depth": "cyan", "camera_info": "magenta"}
    rows = sorted(data["topics"], key=lambda r: r["topic"].lstrip("/"))
    if images_only:
        rows = [r for r in rows if r.get("role") in ("color", "depth", "camera_info")]
    elif not all_topics:
        rows = group_topics(rows)
    for row in rows:
        role = row.get("role", "")
        style = role_style.get(role)
        table.add_row(row["topic"], row["type"] or "-", str(row["count"]),
                      f"[{style}]{role}[/{style}]" if style else role, row.get("encoding", ""), _size(row))
    if con.is_terminal:
        con.print(table)
    else:  # logs and pipes: never truncate a topic name
        need = sum(max([len(c)] + [len(str(r.get(k, ""))) for r in rows]) + 3
                   for c, k in (("topic", "topic"), ("type", "type"), ("count", "count"), ("role", "role"),
                                ("encoding", "encoding"), ("size", "width"))) + 12
        wide = Console(file=sys.stdout, highlight=False, soft_wrap=True, width=max(con.width, need))
        wide.print(table)
    groups = [r["group"] for r in rows if "group" in r]
    if images_only and len(rows) < len(data["topics"]):
        con.print(f"({len(data['topics']) - len(rows)} other topics not listed: --images-only)")
    elif groups:
        con.print(f"({sum(groups)} topics in {len(groups)} rows ending in /*; --all-topics lists each)")
    undecodable = data.get("undecodable") or {}
    if undecodable:
        reasons = sorted(set(undecodable.values()))
        con.print(f"[yellow]note:[/yellow] {_counted(list(undecodable))} skipped: cannot be decoded "
                  f"({'; '.join(reasons[:3])}{'; ...' if len(reasons) > 3 else ''})", markup=True, highlight=False)
    if data.get("problem"):
        con.print(f"[yellow]frames:[/yellow] {data['problem']}")
        return
    rgbd = data.get("rgbd")
    info_topic = data.get("info_topic") or "none (no CameraInfo found: give --info-topic or --intrinsics)"
    if rgbd:
        con.print(f"[bold]RGB-D:[/bold] colour {rgbd['color_topic']} + depth {rgbd['depth_topic']} "
                  f"(nearest stamp within {rgbd['max_dt_s'] * 1000:g} ms), intrinsics from {info_topic}")
        reg = rgbd.get("registration")
        if reg:  # depth from another camera: moved into the colour camera's pixels, or refused without extrinsics
            con.print(f"[bold]depth:[/bold] registered into the colour camera (depth intrinsics from "
                      f"{reg['depth_info_topic']}, extrinsics from {reg['extrinsics']})" if reg["extrinsics"] else
                      f"[yellow]depth:[/yellow] another camera (intrinsics from {reg['depth_info_topic']}) and no "
                      "extrinsics in the recording: frames are refused unless --extrinsics FILE is given")
        gap = rgbd.get("first_stamp_dt_s")
        if gap is not None and gap > rgbd["max_dt_s"]:
            con.print(f"[yellow]note:[/yellow] the first colour and depth stamps are {gap * 1000:.1f} ms apart, "
                      f"beyond --max-dt {rgbd['max_dt_s']:g}; frames may come without depth "
                      f"(try --max-dt {max(gap * 1.2, 0.001):.3g})")
    else:
        con.print(f"[bold]frames:[/bold] colour {data['color_topic']} (no depth topic), intrinsics from {info_topic}")
    con.print(f"{data['frames']} frames")


def _counted(names: list[str], limit: int = 20) -> str:
    """'3 topics (a, b, c)', naming the first `limit`."""
    more = len(names) - limit
    listed = ", ".join(names[:limit]) + (f", and {more} more" if more > 0 else "")
    return f"{len(names)} topic{'' if len(names) == 1 else 's'} ({listed})"


def _render_images(data: dict[str, Any]) -> None:
    from rich.table import Table

    con = stdout_console()
    con.print(f"[bold]{data['path']}[/bold]: {data['format']}, {data['images']} images")
    table = Table(show_edge=False, header_style="bold")
    table.add_column("size")
    table.add_column("images", justify="right")
    for size, n in sorted(data.get("image_sizes", {}).items(), key=lambda kv: -kv[1]):
        table.add_row(size, str(n))
    bad = data.get("unreadable") or []
    if bad:
        table.add_row("[red]unreadable[/red]", str(len(bad)))
    con.print(table)
    for b in bad:
        con.print(f"[red]unreadable:[/red] {b['file']}: {b['problem']}", markup=True, highlight=False)
    for entry in (data.get("skipped") or [])[:20]:
        con.print(f"[yellow]skipped:[/yellow] {entry['file']}: {entry['problem']}", highlight=False)
    if len(data.get("skipped") or []) > 20:
        con.print(f"[yellow]skipped:[/yellow] and {len(data['skipped']) - 20} more")
    if data.get("sample_size") and data["sample_size"] < data["images"]:
        con.print(f"(sizes from the first {data['sample_size']} images)")
    if data.get("depth_dir"):
        con.print(f"[bold]RGB-D:[/bold] depth from {data['depth_dir']}")
    if data.get("intrinsics"):
        k = data["intrinsics"]
        con.print(f"intrinsics: fx {k['fx']:g} fy {k['fy']:g} cx {k['cx']:g} cy {k['cy']:g} "
                  f"({k['width']}x{k['height']})")
