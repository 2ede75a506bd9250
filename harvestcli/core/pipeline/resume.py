"""`harvest run --resume`: what an earlier run left in DIR, and keeping fruits.json's annotation ids in step with
predictions.json's when frames are done again.

An interrupted run left DIR/run.part.jsonl (a settings line, then one record per finished frame); a finished one
left summary.json (its `frames`) and fruits.json, joined by frame key. Either way the records come back keyed by
frame, after `core.runs.check_same_settings` has refused other settings. The part file is then rewritten with the
settings and those records, and every frame finished from now on is appended to it.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Any, TextIO

from harvestcli.core.errors import InputError
from harvestcli.core.pipeline.config import PART_NAME, SUMMARY_NAME
from harvestcli.core.runs import check_same_settings

if TYPE_CHECKING:
    from harvestcli.core.detect import PredictionsWriter


def read_part(path: Path) -> tuple[dict[str, Any] | None, list[dict[str, Any]]]:
    """The settings and the frame records of an interrupted run's part file (a torn last line is dropped)."""
    settings, records = None, []
    lines = path.read_text(encoding="utf-8").splitlines()
    for n, line in enumerate(lines):
        try:
            obj = json.loads(line)
        except ValueError:
            if n == len(lines) - 1:
                break  # the line being written when the run stopped
            raise InputError(path, f"line {n + 1}: not JSON; delete the file (or use a new --out) to start afresh") from None
        if "settings" in obj:
            settings = obj["settings"]
        elif isinstance(obj.get("key"), str) and isinstance(obj.get("fruits"), dict):
            records.append(obj)
        else:
            raise InputError(path, f"line {n + 1}: expected a frame record {{key, fruits, ...}}; delete the file "
                                   "to start afresh")
    return settings, records


def read_finished(out: Path) -> tuple[dict[str, Any] | None, list[dict[str, Any]]]:
    """The per-frame records of a finished run: summary.json's `frames` joined with fruits.json by key."""
    spath, fpath = out / SUMMARY_NAME, out / "fruits.json"
    if not spath.is_file() or not fpath.is_file():
        return None, []
    try:
        summary = json.loads(spath.read_text(encoding="utf-8"))
        fruits = json.loads(fpath.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as err:
        raise InputError(out, f"cannot resume from {SUMMARY_NAME} and fruits.json: {err}") from None
    by_key = {fr.get("key"): fr for fr in fruits.get("frames", []) if isinstance(fr, dict)}
    records = []
    for rec in summary.get("frames", []):
        if isinstance(rec, dict) and rec.get("key") in by_key:
            records.append({**rec, "fruits": by_key[rec["key"]]})
    return summary.get("settings"), records


def previous_records(out: Path, settings: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """The records of the run in `out` by frame key: its part file's, else a finished run's; UsageError when it
    was made with other `settings`."""
    part = out / PART_NAME
    prev_settings, prev_records = read_part(part) if part.is_file() else read_finished(out)
    check_same_settings(prev_settings, settings, where=part if part.is_file() else out / SUMMARY_NAME)
    return {r["key"]: r for r in prev_records}


def open_part(out: Path, settings: dict[str, Any], previous: dict[str, dict[str, Any]]) -> TextIO:
    """DIR/run.part.jsonl rewritten with `settings` and the `previous` records, open for appending frames."""
    part = out / PART_NAME
    with open(part, "w", encoding="utf-8") as fh:
        fh.write(json.dumps({"settings": settings}, sort_keys=True) + "\n")
        for rec in previous.values():
            fh.write(json.dumps(rec) + "\n")
    return open(part, "a", encoding="utf-8")  # noqa: SIM115 - the caller closes it


def annotation_base(writer: PredictionsWriter, key: str) -> int:
    """How many annotations predictions.json holds before frame `key` (all of them when it has no such frame)."""
    n = 0
    for r in writer.records:
        if r.image.get("file_name") == key:
            return n
        n += len(r.dets)
    return n


def fix_annotation_ids(records: list[dict[str, Any]], writer: PredictionsWriter) -> None:
    """predictions.json numbers annotations in its image order; a frame re-done on resume moves to the end, so
    the frames after its old place get new ids: shift their fruits' annotation_id to match."""
    base, n = {}, 0
    for r in writer.records:
        base[r.image.get("file_name")] = n
        n += len(r.dets)
    for rec in records:
        new = base.get(rec["key"])
        if new is None or new == rec.get("ann_base"):
            continue
        delta = new - int(rec.get("ann_base") or 0)
        for f in rec["fruits"]["fruits"]:
            if isinstance(f.get("annotation_id"), int):
                f["annotation_id"] += delta
        rec["ann_base"] = new


__all__ = ["annotation_base", "fix_annotation_ids", "open_part", "previous_records", "read_finished", "read_part"]
