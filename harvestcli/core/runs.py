"""One check for `--resume`: an output may only be continued with the settings it was started with.

Every stage that resumes (detect/segment's predictions writer, model-fruits, run) keeps the settings it was made
with beside its output and, on `--resume`, compares them with the ones asked for now: a run resumed with another
threshold or other weights would silently mix two kinds of result in one file.

    check_same_settings(previous, now, where=out / "predictions.json")
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from harvestcli.core.errors import UsageError


def settings_differ(previous: Mapping[str, Any] | None, now: Mapping[str, Any],
                    keys: Iterable[str] | None = None) -> list[str]:
    """`"name old (now new)"` for each setting both sides have and that differs; keys an older output lacks are not
    compared (files written before a setting existed still resume). `keys` limits the comparison."""
    if not previous:
        return []
    names = list(now) if keys is None else list(keys)
    return [f"{k} {previous[k]!r} (now {now[k]!r})" for k in names
            if k in previous and k in now and previous[k] != now[k]]


def check_same_settings(previous: Mapping[str, Any] | None, now: Mapping[str, Any], *, where: Path | str,
                        keys: Iterable[str] | None = None,
                        advice: str = "use the same settings or a new --out") -> None:
    """UsageError naming every setting that differs from the ones `where` was made with."""
    differ = settings_differ(previous, now, keys)
    if differ:
        raise UsageError(f"--resume: {where} was made with {', '.join(differ)}; {advice}")
