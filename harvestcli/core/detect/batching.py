"""Batching and read-ahead for streaming prediction: consecutive items of one key grouped into batches, and a
generator run one or two items ahead on a daemon thread (OpenCV and torch release the GIL, so reading and
letterboxing the next batch overlaps the forward pass)."""

from __future__ import annotations

import queue
import threading
from collections.abc import Iterator
from typing import Any


def shape_groups(items: list, *, key, size: int) -> Iterator[list]:
    """Consecutive items with the same `key(item)` (a network input shape), at most `size` per group, in order."""
    group: list = []
    current = None
    for item in items:
        k = key(item)
        if group and (k != current or len(group) >= size):
            yield group
            group = []
        current = k
        group.append(item)
    if group:
        yield group


_END = object()


class Prefetched:
    """Run a generator one or two items ahead on a daemon thread; its exceptions re-raise in the consumer."""

    def __init__(self, gen: Iterator, *, depth: int) -> None:
        self._gen = gen
        self._q: queue.Queue = queue.Queue(maxsize=depth)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="harvest-prefetch", daemon=True)
        self._thread.start()

    def _put(self, item: Any) -> bool:
        while not self._stop.is_set():
            try:
                self._q.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def _run(self) -> None:
        try:
            for item in self._gen:
                if not self._put((True, item)):
                    return
            self._put((True, _END))
        except BaseException as err:  # noqa: BLE001 - handed to the consumer, which re-raises it
            self._put((False, err))

    def __iter__(self) -> Prefetched:
        return self

    def __next__(self):
        ok, item = self._q.get()
        if not ok:
            raise item
        if item is _END:
            raise StopIteration
        return item

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
        if not self._thread.is_alive():
            close = getattr(self._gen, "close", None)
            if close is not None:
                close()



__all__ = ["Prefetched", "shape_groups"]
