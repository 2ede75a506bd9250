"""Progress hooks for core loops. Core never prints: a command passes a wrapper that shows the progress.

The contract, one for every core function that takes `progress=`: a `ProgressFn` is called as
`progress(items, total, stage)`, always with the three arguments, and returns an iterable over the same items, in
the same order (the command's `_console.progress_fn(...)`). `total` is the item count, None (or 0) when unknown;
`stage` names the loop ('placing images', 'writing labels', 'label', ...) so that a function with several per-item
loops shows each. A core loop calls it through `tracked` (or, where `total` may be None and must stay None,
directly as `progress(items, total, stage)` when it is not None).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sized
from typing import Any, TypeVar

T = TypeVar("T")

ProgressFn = Callable[[Iterable[Any], int | None, str], Iterable[Any]]


def tracked(items: Iterable[T], *, progress: ProgressFn | None, stage: str, total: int | None = None) -> Iterable[T]:
    """`items` through `progress` (`total` defaults to `len(items)`), or `items` themselves when it is None."""
    if progress is None:
        return items
    n = total if total is not None else len(items) if isinstance(items, Sized) else 0
    return progress(items, n, stage)
