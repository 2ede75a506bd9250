"""Terminal output shared by commands: rich tables and progress, one-line JSON summaries."""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from typing import Any, TypeVar

from rich.console import Console

T = TypeVar("T")


def stdout_console() -> Console:
    # Created per call so output follows whatever sys.stdout is now (tests capture it).
    return Console(file=sys.stdout, highlight=False, soft_wrap=True)


def stderr_console() -> Console:
    return Console(file=sys.stderr, highlight=False, soft_wrap=True)


_json_sink: list[dict[str, Any]] | None = None  # set by capture_json: summaries are kept, not printed


def print_json_line(summary: dict[str, Any]) -> None:
    """The machine-readable summary: one line of JSON, the last line on stdout."""
    if _json_sink is not None:
        _json_sink.append(summary)
        return
    sys.stdout.write(json.dumps(summary, separators=(",", ":"), default=str) + "\n")
    sys.stdout.flush()


def progress(
    items: Iterable[T], *, total: int | None, description: str, enabled: bool = True, unit: str = "frames"
) -> Iterator[T]:
    """Iterate with a progress display on stderr.

    A live rich bar on a terminal; otherwise (CI, pipes, logs) one plain line per update, every 2 seconds or
    10 % of the total (at most two a second), plus a final line.
    """
    if not enabled:
        yield from items
        return
    err = stderr_console()
    if err.is_terminal:
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            ProgressColumn,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )
        from rich.text import Text

        class _Rate(ProgressColumn):
            def render(self, task):  # items per second, once rich has a speed estimate
                return Text(f"{task.speed:.1f}/s" if task.speed else "")

        columns = [TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), TextColumn(unit),
                   _Rate(), TimeElapsedColumn(), TimeRemainingColumn()]
        with Progress(*columns, console=err, transient=False) as bar:
            task = bar.add_task(description, total=total)
            for item in items:
                yield item
                bar.advance(task)
        return
    start = last = time.monotonic()
    done = 0
    step = max(1, (total or 0) // 10)
    for item in items:
        yield item
        done += 1
        now = time.monotonic()
        # a 10 % step prints only when the last line is 0.5 s old: a loop done in milliseconds gets its final line
        # alone, not eleven lines in a row
        if now - last >= 2.0 or (total and done % step == 0 and done != total and now - last >= 0.5):
            last = now
            rate = done / max(now - start, 1e-9)
            of = f"/{total}" if total else ""
            print(f"{description}: {done}{of} {unit} ({rate:.1f}/s)", file=sys.stderr, flush=True)
    elapsed = time.monotonic() - start
    print(f"{description}: {done} {unit} done in {elapsed:.1f} s", file=sys.stderr, flush=True)


def progress_fn(description: str, *, enabled: bool = True, unit: str = "frames", stages: bool = False):
    """The `core.progress.ProgressFn` a command hands to core: `progress(items, total, stage)` shown by
    `progress` above as `description`, or as 'description (stage)' with `stages` (a core function with several
    per-item loops, each named by its stage)."""

    def show(items, total, stage):
        text = f"{description} ({stage})" if stages else description
        return progress(items, total=total, description=text, enabled=enabled, unit=unit)

    return show


@contextmanager
def capture_json() -> Iterator[list[dict[str, Any]]]:
    """Inside: print_json_line keeps each summary in the yielded list instead of printing it (a many-source run
    collects each source's summary for its manifest)."""
    global _json_sink
    saved, _json_sink = _json_sink, []
    try:
        yield _json_sink
    finally:
        _json_sink = saved
