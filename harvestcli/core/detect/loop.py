"""The frame loop `harvest detect` and `harvest segment` share: stream predictions into a resumable writer, draw
overlays, log Foxglove frames, and close or abort everything together."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from harvestcli.core.progress import ProgressFn

IMAGE_SOURCE_PERIOD_NS = 100_000_000  # image folders have no stamps: frames are laid 0.1 s apart in the MCAP


@dataclass
class LoopResult:
    images: int  # frames predicted in this run
    skipped: int  # frames already in the writer (--resume)
    found: int  # instances in the new frames
    seconds: float
    counts: dict[str, Any]  # the writer's totals after finishing


def predict_frames(stream: Iterable[Any], *, writer, total: int | None, stage: str, info: dict[str, Any],
                   progress: ProgressFn | None = None, overlay_dir: Path | None = None,
                   draw: Callable[[Any], Any] | None = None, mcap_out: Path | None = None,
                   log_frame: Callable[..., None] | None = None) -> LoopResult:
    """Each prediction (with `.frame.key`, `len()`) goes to `writer` unless already done; `draw(pred)` gives its
    overlay image; `log_frame(log, pred, index=i)` writes it to the Foxglove log at `mcap_out`. `progress` gets
    the stream, `total` (None when the source cannot tell) and `stage`."""
    log = None
    if mcap_out is not None:
        from harvestcli.core.io.writers.foxglove import FoxgloveMcapWriter  # noqa: PLC0415 - mcap only when asked

        log = FoxgloveMcapWriter(mcap_out)
    n_new = n_skipped = n_found = 0
    overlay_names = None
    t0 = time.perf_counter()
    try:
        items = stream if progress is None else progress(stream, total, stage)  # type: ignore[arg-type]
        for index, pred in enumerate(items):
            is_new = pred.frame.key not in writer.done
            if is_new:
                writer.add(pred)
                n_new += 1
                n_found += len(pred)
            else:
                n_skipped += 1
            if overlay_dir is not None and draw is not None:
                from harvestcli.core.names import FrameNames  # noqa: PLC0415
                from harvestcli.core.render import write_overlay  # noqa: PLC0415

                # every frame of the stream claims its name, done or not, so a resumed run names them as before
                overlay_names = overlay_names or FrameNames()
                path = overlay_dir / f"{overlay_names.stem(pred.frame.key)}.jpg"
                if is_new or not path.is_file():
                    write_overlay(path, draw(pred))
            if log is not None and log_frame is not None:
                log_frame(log, pred, index=index)
        elapsed = time.perf_counter() - t0
        counts = writer.finish(info=info)
        if log is not None:
            log.close()
    except BaseException:
        writer.close()
        if log is not None:
            log.abort()
        raise
    return LoopResult(images=n_new, skipped=n_skipped, found=n_found, seconds=elapsed, counts=counts)


def log_image(log, frame, *, index: int, image_format: str = "jpeg") -> tuple[str, int]:
    """Write a frame's image to the Foxglove log (RawImage for "raw", else CompressedImage jpeg/png); returns
    (its topic, its stamp): a recording's own, an image folder's laid `IMAGE_SOURCE_PERIOD_NS` apart."""
    from harvestcli.core.io.writers import foxglove as fx

    stamp = frame.stamp_ns if frame.topic else index * IMAGE_SOURCE_PERIOD_NS
    topic = frame.topic or "/camera/image"
    frame_id = frame.frame_id or "camera"
    if image_format == "raw":
        log.write(topic, fx.raw_image(frame.color, stamp_ns=stamp, frame_id=frame_id), schema_name="foxglove.RawImage",
                  stamp_ns=stamp)
    else:
        log.write(topic, fx.compressed_image(frame.color, stamp_ns=stamp, frame_id=frame_id, fmt=image_format),
                  schema_name="foxglove.CompressedImage", stamp_ns=stamp)
    return topic, stamp


__all__ = ["IMAGE_SOURCE_PERIOD_NS", "LoopResult", "log_image", "predict_frames"]
