"""Labelling a stream of frames on several processes (`harvest label --workers N`), results in frame order.

Each worker loads the labeller from its file once and runs with one thread for BLAS, OpenCV and torch: the
labeller's work is many small array operations, which run slower split over threads than side by side in
processes. At most 2 frames per worker are in flight, so a long recording is never read into memory ahead."""

from __future__ import annotations

import collections
import multiprocessing
from collections.abc import Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from harvestcli.core.label.pipeline import Label, Labeller
from harvestcli.core.records import Frame

_WORKER: dict[str, Any] = {}


def _single_threaded() -> list[Any]:
    """Limit BLAS/OpenMP, OpenCV and torch to one thread in this process; returns what must stay alive."""
    import cv2

    cv2.setNumThreads(1)
    keep: list[Any] = []
    try:
        from threadpoolctl import threadpool_limits

        keep.append(threadpool_limits(limits=1))
    except ImportError:  # pragma: no cover - a dependency; without it only the speed differs
        pass
    return keep


def _init_worker(model_path: str, use_filter: bool) -> None:
    from harvestcli.core.label.model import load_model

    _WORKER["keep"] = _single_threaded()
    _WORKER["labeller"] = Labeller(load_model(model_path), use_filter=use_filter, threads=1)


def _label_one(image_rgb: np.ndarray, min_score: float | None) -> list[Label]:
    return _WORKER["labeller"].label(image_rgb, min_score=min_score)


def label_frames(frames: Iterable[Frame], *, labeller: Labeller, model_path: Path, min_score: float | None,
                 workers: int = 1) -> Iterator[tuple[Frame, list[Label]]]:
    """(frame, labels) for each frame, in order; `workers` > 1 labels on that many processes with the model at
    `model_path` (the same model `labeller` holds), 1 labels here with `labeller`."""
    if workers <= 1:
        for frame in frames:
            yield frame, labeller.label(frame.color, min_score=min_score)
        return
    # forkserver: workers do not inherit this process's threads (progress display, torch's pools after --fit)
    ctx = multiprocessing.get_context("forkserver")
    pending: collections.deque = collections.deque()
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_init_worker,
                             initargs=(str(model_path), labeller.use_filter)) as pool:
        try:
            for frame in frames:
                pending.append((frame, pool.submit(_label_one, frame.color, min_score)))
                if len(pending) >= 2 * workers:
                    done_frame, future = pending.popleft()
                    yield done_frame, future.result()
            while pending:
                done_frame, future = pending.popleft()
                yield done_frame, future.result()
        finally:
            for _, future in pending:
                future.cancel()
