"""Join `harvest detect`'s outputs for windows of one recording (core/many_windows.py) into the folder a
whole-source run writes, byte for byte: DIR/predictions.json through one `PredictionsWriter.finish` (the
windows' frames in window order, ids numbered afresh), DIR/overlays/ renamed by the whole run's naming rule, each
MCAP log (--mcap-out) re-written through one `FoxgloveMcapWriter` (its messages in the order the windows wrote
them, which is log-time order, with one sequence count per topic), and DIR/args.yaml as the whole run writes it.
`harvest segment`'s windows merge the same way with its writer class (`writer`: `SegmentationWriter`, whose rows
carry the masks) and its per-frame files (`frame_dir`: semantic/, each image entry's `semantic_file`), which the
command hands in (this module imports nothing of core/segment, which builds on core/detect).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from harvestcli.core.atomic import link_or_copy
from harvestcli.core.detect.writer import PREDICTIONS_NAME, PredictionsWriter
from harvestcli.core.errors import InputError

ARGS_NAME = "args.yaml"
OVERLAYS = "overlays"


def merge_parts(*, parts: list[Path], out: Path, replace: dict[str, Any], writer: type = PredictionsWriter,
                frame_dir: str | None = None) -> dict[str, int]:
    """Merge the window folders `parts` (in frame order) into `out`; returns {"images", "annotations"}.
    `writer`: the command's PredictionsWriter class; `frame_dir`: a folder of per-frame files named by each
    image entry's `<frame_dir>_file` ("semantic" -> semantic_file: semantic/<stem>.png), renamed as overlays."""
    from harvestcli.core.io.formats.coco import IMAGE_ROOT_KEY

    if not parts:
        raise InputError(out, "no windows to merge")
    records: list[Any] = []
    keys: list[list[str]] = []
    settings: dict[str, Any] | None = None
    info: dict[str, Any] = {}
    for part in parts:
        path = part / PREDICTIONS_NAME
        try:
            head = json.loads(path.read_text(encoding="utf-8")).get("info") or {}
        except (OSError, ValueError) as err:
            raise InputError(path, f"a window's predictions cannot be read ({err})") from None
        if settings is None:
            settings = dict(head.get("settings") or {})
            info = {k: v for k, v in head.items() if k not in ("settings", IMAGE_ROOT_KEY)}
        loaded = writer(part, settings=settings, resume=True)  # checks the settings agree
        loaded.close()
        (part / loaded.part.name).unlink(missing_ok=True)
        records += loaded.records
        keys.append([r.image["file_name"] for r in loaded.records])
    if frame_dir is not None:
        _merge_frame_files(parts, out, keys, records, frame_dir)
    counts = writer(out, settings=settings or {}, records=records).finish(info=info)
    merge_overlays(parts, out, keys)
    for log in sorted(p.name for p in parts[0].glob("*.mcap")):
        _merge_mcap([p / log for p in parts], out / log)
    merge_args(parts, out, replace)
    return counts


def merge_overlays(parts: list[Path], out: Path, keys: list[list[str]]) -> None:
    """Each window's overlays/<stem>.jpg under the stem the whole run gives its frame (first come first served
    over all frames, so a name clash between windows resolves as in one run)."""
    from harvestcli.core.names import FrameNames

    if not any((p / OVERLAYS).is_dir() for p in parts):
        return
    whole = FrameNames()
    (out / OVERLAYS).mkdir(parents=True, exist_ok=True)
    for part, part_keys in zip(parts, keys):
        own = FrameNames()
        for key in part_keys:
            src = part / OVERLAYS / f"{own.stem(key)}.jpg"
            dst = out / OVERLAYS / f"{whole.stem(key)}.jpg"
            if src.is_file():
                link_or_copy(src, dst)


def _merge_frame_files(parts: list[Path], out: Path, keys: list[list[str]], records: list[Any], folder: str) -> None:
    """Each frame's file in `folder` (its image entry's `<folder>_file`) moved to the name the whole run gives it
    (first come first served over all frames), the entry updated."""
    from harvestcli.core.names import FrameNames

    field = f"{folder}_file"
    whole = FrameNames()
    (out / folder).mkdir(parents=True, exist_ok=True)
    at = 0
    for part, part_keys in zip(parts, keys):
        for key in part_keys:
            rec = records[at]
            at += 1
            rel = rec.image.get(field)
            if not isinstance(rel, str):
                continue
            new = f"{folder}/{whole.stem(key)}{Path(rel).suffix}"
            if not (part / rel).is_file():
                raise InputError(part / rel, "a window's frame file is missing")
            link_or_copy(part / rel, out / new)
            rec.image = {**rec.image, field: new}


def _merge_mcap(logs: list[Path], target: Path) -> None:
    """The windows' Foxglove logs as one, written as the whole run writes it: the same channels, schemas and
    message bytes in the same order (each log read in file order: the order it was written)."""
    from mcap.reader import make_reader

    from harvestcli.core.io.writers.foxglove import FoxgloveMcapWriter

    with FoxgloveMcapWriter(target) as writer:
        for log in logs:
            if not log.is_file():
                raise InputError(log, "a window's MCAP log is missing")
            with open(log, "rb") as fh:
                for schema, channel, message in make_reader(fh).iter_messages(log_time_order=False):
                    if schema is None or message.log_time != message.publish_time:
                        raise InputError(log, "not a log harvest detect wrote")
                    writer.write(channel.topic, json.loads(message.data), schema_name=schema.name,
                                 stamp_ns=message.log_time, schema=json.loads(schema.data))


def merge_args(parts: list[Path], out: Path, replace: dict[str, Any]) -> None:
    """The first window's args.yaml with the whole source's settings: `replace`'s, and every path under the
    window's folder moved to `out`."""
    import yaml

    from harvestcli.core.atomic import write_yaml

    path = parts[0] / ARGS_NAME
    try:
        args = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (OSError, yaml.YAMLError) as err:
        raise InputError(path, f"a window's settings cannot be read ({err})") from None
    if not isinstance(args, dict):
        raise InputError(path, "a window's settings are not a mapping")
    base = str(parts[0])
    for key, value in args.items():
        if isinstance(value, str) and (value == base or value.startswith(base + os.sep)):
            args[key] = str(out) + value[len(base):]
    args.update({k: v for k, v in replace.items() if k in args})
    write_yaml(out / ARGS_NAME, args)


__all__ = ["merge_args", "merge_overlays", "merge_parts"]
