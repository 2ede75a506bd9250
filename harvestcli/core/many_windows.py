"""Windows of frames of long recordings as work units (issue #26: `--engine ray --window SECONDS`).

A recording source is cut into half-open time windows [start, end) of its log times, from the recording's own
first stamp (the origin --start/--end count from), so every message falls in exactly one window: the readers
select `start <= log time < end`. The edges fall on colour messages that start a batch of the whole run (see
`cut`); finding them reads the colour topic's messages once in the driver, without decoding them. The first window keeps the run's own --start (none: from the beginning), the
last its own --end (none: to the end), so together they read what the whole source reads. Each window runs the
command with --start/--end into a private folder, DIR/.windows/<name>/<k>/, as a unit of its own (a Ray worker
that dies retries it, resuming that folder); when all windows of a source are done the driver merges them, in
window order (which is frame order), into DIR/<name>/ with the command's merge (`register_merge`), e.g.
`core.detect.merge.merge_parts` (detect; segment hands it its writer), and the source is one manifest entry as
a whole-source unit would be.

Image folders and COCO sources stay whole units (they have no stamps), and so does a recording shorter than one
window. --every and --limit count over the whole recording, which a window cannot know, so the command refuses
them with --window (see `check_window_options`); the commands whose later frames depend on earlier ones
(model-fruits, build-octree, run) offer no --window, nor does `label --fit` (it would fit once per window). Merges:
detect and segment (core/detect/merge.py), extract (core/io/extract.py), label (core/label/merge.py).

This module imports nothing of core/many.py (which imports it) nor of the stage packages (their merges are
registered by name and imported when a merge runs).
"""

from __future__ import annotations

import importlib
import json
import math
import shutil
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from harvestcli.core.errors import HarvestError, UsageError

WINDOWS_DIR = ".windows"  # DIR/.windows/<name>/<k>/: one window's outputs until the merge
PLAN_NAME = "windows.json"  # DIR/.windows/<name>/windows.json: the cut, so --resume reuses parts of the same cut

_MERGES: dict[str, str] = {}  # command -> "module:function"


def register_merge(command: str, target: str) -> None:
    """`target` ("module:function"): `fn(parts=[Path], out=Path, replace={key: value}) -> {"images", ...}`,
    which joins the windows' folders `parts` (in frame order) into `out`; `replace`: the args.yaml settings of
    the whole source (its --start, --end, resume) in place of each window's (paths under a part become `out`'s)."""
    _MERGES[command] = target


def merge_function(command: str) -> Callable[..., dict[str, Any]]:
    if command not in _MERGES:
        raise UsageError(f"--window: {command} cannot cut a recording into windows")
    module, _, name = _MERGES[command].partition(":")
    return getattr(importlib.import_module(module), name)


def check_window_options(command: str, window: float | None, *, engine: str, options: dict[str, Any]) -> None:
    """UsageError for --window where it cannot give the bytes of a whole-source run."""
    if window is None:
        return
    if engine != "ray":
        raise UsageError("--window spreads a recording's windows over Ray workers: it needs --engine ray "
                         "(--engine local runs each source whole)")
    if options.get("every", 1) != 1 or options.get("limit") is not None:
        raise UsageError("--window cannot be combined with --every or --limit: they count frames over the whole "
                         "recording, which a window does not see; drop --window (or --every/--limit)")
    if options.get("fit_seed") is not None:  # label --fit
        raise UsageError("--window cannot be combined with --fit: each window would fit a labeller of its own; fit "
                         "once (harvest label SEED --fit SEED --out FIT), then label with --model FIT --window")
    if command not in _MERGES:
        raise UsageError(f"--window: {command} cannot cut a recording into windows")


def colour_times(source: str | Path, options: dict[str, Any]) -> list[int] | None:
    """Log times (ns from the recording's first stamp, the origin of --start/--end) of the colour messages the
    run selects, in order; None for image folders, COCO files, a source that cannot be opened or planned (the
    unit then runs whole, and says what is wrong) and one whose frames come out of log-time order. Reads the colour topic's messages, without decoding them."""
    from harvestcli.core.io.recording.source import RecordingSource
    from harvestcli.core.io.sources import SourceOptions, open_source

    try:
        src = open_source(source, SourceOptions(color_topic=options.get("color_topic"), depth_topic="none"))
    except (HarvestError, OSError):
        return None
    if not isinstance(src, RecordingSource):
        return None
    try:
        color = src.plan().color
        start = options.get("start")
        end = options.get("end")
        lo = src.start_ns + int(round(start * 1e9)) if start is not None else None
        hi = src.start_ns + int(round(end * 1e9)) if end is not None else None
        reader = src._open().__enter__()  # noqa: SLF001 - the same reader the frames come from
        try:
            times = [log_ns - src.start_ns for _, log_ns, _ in reader.messages([color], start_ns=lo, stop_ns=hi)]
        finally:
            reader.__exit__(None, None, None)
        # an unindexed MCAP streams in file order: where log times go back, windows would reorder frames
        return times if all(a <= b for a, b in zip(times, times[1:])) else None
    except (HarvestError, OSError):
        return None
    finally:
        src.close()


def _seconds(ns: int) -> float:
    """`ns` as the seconds --start/--end take, such that the reader's int(round(s * 1e9)) gives `ns` back."""
    s = ns / 1e9
    while int(round(s * 1e9)) != ns:  # pragma: no cover - exact below about 100 days
        s = math.nextafter(s, math.inf if int(round(s * 1e9)) < ns else -math.inf)
    return s


def cut(times: list[int], window_s: float, *, start: float | None, end: float | None,
        batch: int = 1) -> list[tuple[float | None, float | None]]:
    """Half-open windows [start, end) (seconds from the recording's first stamp) over the selected colour
    messages at log times `times` (ns, sorted): about `window_s` long, each edge on the log time of a colour
    message that starts a batch of the whole run (its index a multiple of `batch`), so every window runs the
    batches the whole run runs (a network's float sums depend on what is batched together). The first window
    keeps `start` and the last `end` as given (None: open), so together they read the whole selection."""
    step = max(1, int(round(min(window_s, 1e9) * 1e9)))  # 1e9 s (31 years) is one window: no int overflow
    lo = int(round(start * 1e9)) if start is not None else 0
    batch = max(1, batch)
    edges: list[int] = []
    n, i, k = len(times), 0, 1
    while True:
        t = lo + k * step
        while i < n and times[i] < t:
            i += 1
        i = -(-i // batch) * batch
        while 0 < i < n and times[i - 1] == times[i]:  # an edge between two messages of the same stamp cannot be
            i += batch
        if i >= n:
            break
        if not edges or times[i] > edges[-1]:
            edges.append(times[i])
        k = (times[i] - lo) // step + 1
    bounds: list[float | None] = [start, *(_seconds(e) for e in edges), end]
    return list(zip(bounds[:-1], bounds[1:]))


@dataclass
class Task:
    """One run of the unit function: a whole source (`window` None) or window k of it, (k, start, end)."""

    unit: Any  # core.many.Unit
    window: tuple[int, float | None, float | None] | None = None
    resume: bool = False


def plan_tasks(units: list[Any], out: Path, *, window_s: float | None, options: dict[str, Any]) -> list[Task]:
    """The tasks of `units`: windows for recordings longer than one window, whole units for the rest (and for a
    source continuing a partial whole-source folder). A windowed source's parts from an earlier cut are kept
    (--resume continues them) only when the cut is the same."""
    if window_s is None:
        return [Task(u, None, u.resume) for u in units]
    tasks = []
    for u in units:
        parts = out / WINDOWS_DIR / u.name
        if u.resume and not parts.is_dir():  # an earlier whole-source run's folder: continue it whole
            tasks.append(Task(u, None, True))
            continue
        times = colour_times(u.source, options)
        windows = (cut(times, window_s, start=options.get("start"), end=options.get("end"),
                       batch=int(options.get("batch") or 1)) if times else [])
        if len(windows) < 2:
            shutil.rmtree(parts, ignore_errors=True)
            tasks.append(Task(u, None, u.resume))
            continue
        plan = {"source": u.source, "windows": [list(w) for w in windows]}
        try:
            same = u.resume and json.loads((parts / PLAN_NAME).read_text(encoding="utf-8")) == plan
        except (OSError, ValueError):
            same = False
        if not same:
            shutil.rmtree(parts, ignore_errors=True)
            parts.mkdir(parents=True)
            (parts / PLAN_NAME).write_text(json.dumps(plan) + "\n", encoding="utf-8")
        tasks += [Task(u, (k, s, e), same and (parts / str(k)).is_dir()) for k, (s, e) in enumerate(windows)]
    return tasks


def window_out(out: Path, name: str, k: int) -> Path:
    return out / WINDOWS_DIR / name / str(k)


@dataclass
class Collector:
    """Gathers task results into unit results: a whole unit's result goes straight to `finished(unit, result)`;
    a windowed unit's once all its windows are done, merged (or at its first failed window). `finished` returns
    True to stop the run (--fail-fast)."""

    out: Path
    command: str
    tasks: list[Task]
    finished: Callable[[Any, dict[str, Any]], bool]
    _results: dict[str, dict[int, dict[str, Any]]] = field(default_factory=dict)
    _closed: set[str] = field(default_factory=set)

    def wanted(self, task: Task) -> bool:
        """False for a window of a unit that already failed (its other windows need not run)."""
        return task.unit.name not in self._closed

    def done(self, task: Task, result: dict[str, Any]) -> bool:
        u = task.unit
        if task.window is None:
            self._closed.add(u.name)
            return self.finished(u, result)
        if u.name in self._closed:
            return False
        k, start, end = task.window
        if result["status"] != "done":
            self._closed.add(u.name)
            span = f"{start or 0:g}-{end:g} s" if end is not None else f"{start or 0:g} s-end"
            return self.finished(u, {**result, "reason": f"window {k} ({span}): {result['reason']}"})
        got = self._results.setdefault(u.name, {})
        got[k] = result
        n = sum(1 for t in self.tasks if t.unit is u)
        if len(got) < n:
            return False
        self._closed.add(u.name)
        return self.finished(u, self._merge(u, [got[i] for i in range(n)]))

    def _merge(self, u: Any, results: list[dict[str, Any]]) -> dict[str, Any]:
        import time

        t0 = time.perf_counter()
        parts = [window_out(self.out, u.name, k) for k in range(len(results))]
        target = self.out / u.name
        windows = [t.window for t in self.tasks if t.unit is u and t.window is not None]
        replace: dict[str, Any] = {"start": windows[0][1], "end": windows[-1][2], "resume": u.resume}
        try:
            if target.exists():
                shutil.rmtree(target)  # a merge that stopped half-way: the parts are all still there
            merged = merge_function(self.command)(parts=parts, out=target, replace=replace)
        except Exception as err:  # noqa: BLE001 - one bad source must not stop the others; named in the manifest
            import os

            if os.environ.get("HARVEST_DEBUG", "") not in ("", "0"):
                raise  # the traceback, as run_unit gives it
            what = str(err) if isinstance(err, (HarvestError, OSError)) else f"{type(err).__name__}: {err}"
            return {"status": "failed", "reason": " ".join(f"merging the windows: {what}".split()), "counts": {},
                    "seconds": None}
        counts: dict[str, Any] = {}
        for r in results:
            for key, v in r["counts"].items():
                counts[key] = counts.get(key, 0) + v
        for key in counts:
            if key.startswith("total_") and key[len("total_"):] in merged:
                counts[key] = merged[key[len("total_"):]]
        shutil.rmtree(self.out / WINDOWS_DIR / u.name, ignore_errors=True)
        seconds = sum(r["seconds"] or 0 for r in results) + time.perf_counter() - t0
        return {"status": "done", "reason": None, "counts": counts, "seconds": round(seconds, 3)}


__all__ = ["PLAN_NAME", "WINDOWS_DIR", "Collector", "Task", "check_window_options", "cut", "merge_function",
           "colour_times", "plan_tasks", "register_merge", "window_out"]
