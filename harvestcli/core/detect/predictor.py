"""Streaming batch detection over any SOURCE with a harvestcli checkpoint.

    detector = Detector.load("weights.pt", config=PredictConfig(conf_thr=0.5))
    for det in detector.stream(open_source("frames/").frames()):
        det.frame.key, det.boxes_xyxy, det.scores, det.category_ids

Pipeline per batch: letterbox each frame to its rectangular network shape (the train helper's `letterbox` and
`inference_shape`, so training, validation and detection see the same pixels) → one NHWC uint8 batch that
torch views as a channels_last NCHW tensor without a copy (normalisation is inside the model) → forward under
`torch.inference_mode` (optional bf16/fp16 autocast) → the model's own decode + NMS (`nn.postprocess`) → boxes
mapped back to the frame's pixels in one vectorised step. Consecutive frames of one network shape share a batch;
reading and letterboxing run one batch ahead on a thread (OpenCV and torch release the GIL).

Results are validated records: `Detections` (boxes, scores, category ids of one image; what `detect()` returns)
and `FrameDetections` (the same with its frame; what `stream()` yields). The package's other modules:
`tiling` (large frames in overlapping tiles), `batching` (batches of one input shape, read-ahead thread),
`writer` (the resumable predictions.json), `loop` (the frame loop detect and segment share), `run` (the
`harvest detect` run).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from harvestcli.core.detect.batching import Prefetched, shape_groups
from harvestcli.core.detect.tiling import TiledFrame, merge_tiles, tile_windows
from harvestcli.core.errors import ModelError, UsageError
from harvestcli.core.records import Frame

DEFAULT_IMGSZ = 640


@dataclass(frozen=True, kw_only=True)
class PredictConfig:
    """Detection settings. `imgsz` is the network input's longer side (None: the size the checkpoint was
    validated at, else 640); the shorter side is padded up to a multiple of 32 (640x480 → 640x480)."""

    conf_thr: float = 0.5
    iou_thr: float = 0.45
    imgsz: int | None = None
    batch: int = 4
    half: bool = False  # bf16 autocast on CPU, fp16 on CUDA
    device: str = "auto"
    max_det: int = 300
    prefetch: bool = True  # read + letterbox the next batch on a thread
    pipeline: bool = False  # forward (+ the torch part of decoding) on its own thread, one batch ahead
    tile: int | None = None  # frames larger than this (either side) are cut into overlapping tile x tile windows
    tile_overlap: float = 0.25  # fraction of the tile shared by neighbours

    def __post_init__(self) -> None:
        if not 0.0 <= self.conf_thr <= 1.0:
            raise UsageError(f"--conf must be within [0, 1], got {self.conf_thr}")
        if not 0.0 < self.iou_thr <= 1.0:
            raise UsageError(f"--iou must be within (0, 1], got {self.iou_thr}")
        if self.imgsz is not None and (self.imgsz < 32 or self.imgsz % 32):
            raise UsageError(f"--imgsz must be a positive multiple of 32, got {self.imgsz}")
        if self.batch < 1:
            raise UsageError(f"--batch must be at least 1, got {self.batch}")
        if self.tile is not None and self.tile < 32:
            raise UsageError(f"--tile must be at least 32 pixels, got {self.tile}")
        if not 0.0 <= self.tile_overlap < 0.9:
            raise UsageError(f"--tile-overlap must be within [0, 0.9), got {self.tile_overlap}")
        if self.max_det < 1:
            raise UsageError(f"--max-det must be at least 1, got {self.max_det}")
        if self.device not in ("auto", "cpu", "cuda") and not self.device.startswith("cuda:"):
            raise UsageError(f"--device must be auto, cpu or cuda, got {self.device!r}")


@dataclass(frozen=True, eq=False)
class Detections:
    """One image's detections: boxes (N, 4) xyxy float32 in the image's pixels, scores (N,) float32 best first,
    COCO category ids (N,) int64; checked on construction (ModelError: a decoder that broke the contract, caught
    where it happens, not in the writer). Unpacks as (boxes, scores, category_ids), the tuple `detect()` gave
    before it returned these."""

    boxes_xyxy: np.ndarray
    scores: np.ndarray
    category_ids: np.ndarray

    def __post_init__(self) -> None:
        s = self.scores
        n = s.shape[0] if isinstance(s, np.ndarray) and s.ndim == 1 else None
        problems = []
        if not _is(self.boxes_xyxy, np.float32, (n, 4)):
            problems.append(f"boxes_xyxy {_described(self.boxes_xyxy)}, expected (N, 4) float32")
        if n is None or s.dtype != np.float32:
            problems.append(f"scores {_described(s)}, expected (N,) float32")
        if not _is(self.category_ids, np.int64, (n,)):
            problems.append(f"category_ids {_described(self.category_ids)}, expected (N,) int64")
        if problems:
            raise ModelError("detections that do not fit together: " + "; ".join(problems))

    def __len__(self) -> int:
        return int(self.scores.shape[0])

    def __iter__(self) -> Iterator[np.ndarray]:
        return iter((self.boxes_xyxy, self.scores, self.category_ids))


def _is(a: Any, dtype: type, shape: tuple) -> bool:
    return isinstance(a, np.ndarray) and a.dtype == dtype and a.shape == shape


def _described(a: Any) -> str:
    return f"{tuple(a.shape)} {a.dtype}" if isinstance(a, np.ndarray) else type(a).__name__


@dataclass(frozen=True, eq=False)
class FrameDetections(Detections):
    """One frame and its detections (boxes in the frame's pixels); what `Detector.stream` yields."""

    frame: Frame = field(kw_only=True)


@dataclass
class Timings:
    """Seconds spent per stage (read: the source yielding frames; pre: letterbox + batching; forward: the
    network; post: decode, NMS and mapping back), and how many frames and batches."""

    read: float = 0.0
    pre: float = 0.0
    forward: float = 0.0
    post: float = 0.0
    frames: int = 0
    batches: int = 0

    def as_dict(self) -> dict[str, float]:
        return {k: round(v, 6) if isinstance(v, float) else v for k, v in asdict(self).items()}


def checkpoint_imgsz(ckpt: dict[str, Any]) -> int | None:
    """The size a training checkpoint was validated at (its train_config's val_imgsz), when it says."""
    raw = ckpt.get("train_config")
    if not isinstance(raw, str):
        return None
    try:
        cfg = json.loads(raw)
    except ValueError:
        return None
    size = cfg.get("val_imgsz") or None
    return int(size) if isinstance(size, (int, float)) and size > 0 and int(size) % 32 == 0 else None


class Detector:
    """A loaded detector: `detect(images)` for arrays in memory, `stream(frames)` for a SOURCE's frames."""

    def __init__(self, model, *, model_config, config: PredictConfig, weights: Path | None = None,
                 imgsz: int | None = None) -> None:
        import torch

        self.config = config
        self.model_config = model_config
        self.weights = weights
        self.device = next(model.parameters()).device
        self.model = model.eval().to(memory_format=torch.channels_last)
        self.imgsz = int(config.imgsz or imgsz or DEFAULT_IMGSZ)
        self.category_ids = np.asarray(model_config.category_ids, dtype=np.int64)
        self.timings = Timings()
        if config.half:
            self.amp_dtype = torch.float16 if self.device.type == "cuda" else torch.bfloat16
        else:
            self.amp_dtype = None

    @classmethod
    def load(cls, weights: str | Path, *, config: PredictConfig | None = None) -> Detector:
        """Load a harvestcli checkpoint (InputError naming the file if it is not one) onto config.device."""
        from harvestcli.core.nn.checkpoint import load_checkpoint, model_from_checkpoint
        from harvestcli.core.nn.device import resolve_device

        config = config or PredictConfig()
        device = resolve_device(config.device)
        ckpt = load_checkpoint(weights)
        model = model_from_checkpoint(ckpt, path=weights).to(device)
        return cls(model, model_config=ckpt["model_config"], config=config, weights=Path(weights),
                   imgsz=checkpoint_imgsz(ckpt))

    # -- stages -----------------------------------------------------------------------------------------------

    def input_shape(self, height: int, width: int) -> tuple[int, int]:
        """The network input (H, W) for a height x width image."""
        from harvestcli.core.nn.data.detection import inference_shape

        return inference_shape(height, width, imgsz=self.imgsz)

    def preprocess(self, images: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """(B, H, W, 3) uint8 letterboxed batch (all images must share one input shape) and the (B, 3)
        float32 (scale, pad_x, pad_y) that map it back: `x_image = (x_net - pad_x) / scale`."""
        from harvestcli.core.nn.data.detection import letterbox

        shape = self.input_shape(*images[0].shape[:2])
        params = np.empty((len(images), 3), np.float32)
        one = images[0]
        if len(images) == 1 and one.shape[:2] == shape and one.flags.c_contiguous and one.flags.writeable:
            params[0] = (1.0, 0.0, 0.0)  # already the network's size (640x480 at imgsz 640): no copy at all
            return one[None], params
        batch = np.empty((len(images), shape[0], shape[1], 3), np.uint8)
        for i, img in enumerate(images):
            if self.input_shape(*img.shape[:2]) != shape:
                raise ValueError("preprocess: images of one batch must share a network input shape")
            if img.shape[:2] == shape:
                batch[i] = img  # what letterbox would return (scale 1, no padding), without its extra copy
                params[i] = (1.0, 0.0, 0.0)
                continue
            lb, k, (px, py) = letterbox(img, size_hw=shape)
            batch[i] = lb
            params[i] = (k, px, py)
        return batch, params

    def _model_outputs(self, batch_nhwc: np.ndarray, *, part: str | None = None):
        """The model's outputs, as it returns them, for a (B, H, W, 3) uint8 batch (under `torch.inference_mode`,
        with the configured autocast). `part`: a method of the model that runs part of it where it has one (a
        DaSNet's `detect`: its detection path alone; DaSNet-v2's `instances`: all but the branch head)."""
        import torch

        x = torch.from_numpy(batch_nhwc).permute(0, 3, 1, 2)  # a channels_last view: no copy
        x = x.to(self.device, non_blocking=True).float()
        run = getattr(self.model, part, self.model) if part else self.model
        with torch.inference_mode():
            if self.amp_dtype is not None:
                with torch.autocast(self.device.type, dtype=self.amp_dtype):
                    return run(x)
            return run(x)

    def forward(self, batch_nhwc: np.ndarray):
        """Raw head outputs (float32, on the model's device) for a (B, H, W, 3) uint8 batch; a DaSNet's detection
        levels alone (its mask and branch paths are not run)."""
        raw = self._model_outputs(batch_nhwc, part="detect")
        raw = getattr(raw, "det", raw)
        return [r.float() for r in raw]

    def postprocess(self, raw, *, params: np.ndarray,
                    sizes_hw: Sequence[tuple[int, int]]) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """Per image (boxes (N, 4) xyxy in its pixels, scores (N,), COCO category ids (N,))."""
        import torch

        from harvestcli.core.nn.postprocess import postprocess

        cfg = self.config
        with torch.inference_mode():
            dets = postprocess(raw, anchors=self.model_config.anchors, strides=self.model_config.strides,
                               conf_thr=cfg.conf_thr, iou_thr=cfg.iou_thr, max_det=cfg.max_det)
        out = []
        for (b, s, lab), (k, px, py), (h, w) in zip(dets, params, sizes_hw):
            boxes = b.cpu().numpy().astype(np.float32, copy=False)
            boxes = (boxes - np.array([px, py, px, py], np.float32)) / np.float32(k)
            np.clip(boxes, 0.0, np.array([w, h, w, h], np.float32), out=boxes)
            out.append((boxes, s.cpu().numpy().astype(np.float32, copy=False),
                        self.category_ids[lab.cpu().numpy().astype(np.int64, copy=False)]))
        return out

    def postprocess_network(self, raw, *, params: np.ndarray, sizes_hw: Sequence[tuple[int, int]]) -> list:
        """The part of post-processing that runs torch (on the forward's thread when streaming pipelined);
        `postprocess_host` finishes it. A detector does it all here."""
        return self.postprocess(raw, params=params, sizes_hw=sizes_hw)

    def postprocess_host(self, net: list, *, sizes_hw: Sequence[tuple[int, int]]) -> list:
        """The numpy/OpenCV rest of post-processing, per image (a detector has none)."""
        return net

    def detect(self, images: Sequence[np.ndarray]) -> list[Detections]:
        """Detections for (H, W, 3) uint8 RGB images in memory (any sizes; batched by input shape)."""
        results: list[Detections] = []
        for group in shape_groups(list(images), key=lambda im: self.input_shape(*im.shape[:2]),
                                  size=self.config.batch):
            batch, params = self.preprocess(group)
            dets = self.postprocess(self.forward(batch), params=params, sizes_hw=[im.shape[:2] for im in group])
            results += [self._detections(det) for det in dets]
        return results

    def _detections(self, det: tuple) -> Detections:
        """An image's result from one item of `postprocess` (subclasses that return more build more)."""
        return Detections(*det)

    def needs_tiles(self, height: int, width: int) -> bool:
        t = self.config.tile
        return t is not None and (height > t or width > t)

    def detect_tiled(self, image: np.ndarray) -> Detections:
        """Detections on a large image from overlapping tile x tile windows, merged (see `merge_tiles`)."""
        h, w = image.shape[:2]
        windows = tile_windows(h, w, tile=int(self.config.tile), overlap=self.config.tile_overlap)
        crops = [image[y0:y1, x0:x1] for x0, y0, x1, y1 in windows]
        dets = self.detect(crops)
        return Detections(*merge_tiles(dets, windows=windows, size_hw=(h, w), iou_thr=self.config.iou_thr,
                                       max_det=self.config.max_det))

    # -- streaming --------------------------------------------------------------------------------------------

    def _batches(self, frames: Iterable[Frame], skip: Callable[[Frame], FrameDetections | None] | None = None,
                 ) -> Iterator[tuple[list[Frame], np.ndarray, np.ndarray] | FrameDetections]:
        """(frames, letterboxed batch, params), consecutive frames of one input shape per batch; frames that
        `skip` answers for pass through as their FrameDetections, in order."""
        t = self.timings
        pending: list[Frame] = []
        shape: tuple[int, int] | None = None
        it = iter(frames)
        while True:
            t0 = time.perf_counter()
            frame = next(it, None)
            t.read += time.perf_counter() - t0
            if frame is None:
                if pending:
                    yield self._prepared(pending)
                return
            done = skip(frame) if skip is not None else None
            if done is not None or self.needs_tiles(frame.height, frame.width):
                if pending:
                    yield self._prepared(pending)
                    pending = []
                yield done if done is not None else TiledFrame(frame)
                continue
            fshape = self.input_shape(frame.height, frame.width)
            if pending and (fshape != shape or len(pending) >= self.config.batch):
                yield self._prepared(pending)
                pending = []
            shape = fshape
            pending.append(frame)

    def _prepared(self, frames: list[Frame]) -> tuple[list[Frame], np.ndarray, np.ndarray]:
        t0 = time.perf_counter()
        batch, params = self.preprocess([f.color for f in frames])
        self.timings.pre += time.perf_counter() - t0
        return frames, batch, params

    def _result(self, frame: Frame, det: tuple) -> FrameDetections:
        """A frame's result from one item of `postprocess` (subclasses that return more build more)."""
        b, s, c = det
        return FrameDetections(boxes_xyxy=b, scores=s, category_ids=c, frame=frame)

    def _networked(self, batches: Iterable) -> Iterator[tuple]:
        """The torch stage of streaming: per batch ("batch", frames, the network's part of post-processing,
        forward seconds, post seconds); skipped frames pass as ("done", FrameDetections, 0.0), tiled frames (done
        whole here) as ("tiled", FrameDetections, seconds)."""
        for item in batches:
            if isinstance(item, FrameDetections):
                yield "done", item, 0.0
                continue
            if isinstance(item, TiledFrame):
                t0 = time.perf_counter()
                b, s, c = self.detect_tiled(item.frame.color)
                yield "tiled", FrameDetections(boxes_xyxy=b, scores=s, category_ids=c, frame=item.frame), \
                    time.perf_counter() - t0  # tiles: pre and post are counted with the forward
                continue
            group, batch, params = item
            t0 = time.perf_counter()
            raw = self.forward(batch)
            if self.device.type == "cuda":
                import torch

                torch.cuda.synchronize(self.device)
            t1 = time.perf_counter()
            net = self.postprocess_network(raw, params=params, sizes_hw=[(f.height, f.width) for f in group])
            yield "batch", group, net, t1 - t0, time.perf_counter() - t1

    def stream(self, frames: Iterable[Frame], *,
               skip: Callable[[Frame], FrameDetections | None] | None = None) -> Iterator[FrameDetections]:
        """Detections frame by frame, in source order; memory stays flat (one or two batches in flight).

        `skip(frame)` may return the frame's detections from an earlier run (resume): those frames are not run
        through the network but still come out in their place.

        Threads: with `prefetch`, reading and letterboxing run on one; with `pipeline`, the forward pass and the
        torch part of post-processing (`postprocess_network`) run on another, one batch ahead of the rest
        (`postprocess_host`) and of the consumer, which stay on the caller's thread.
        """
        batches = self._batches(frames, skip)
        if self.config.prefetch:
            batches = Prefetched(batches, depth=2)
        items = self._networked(batches)
        if self.config.pipeline:
            items = Prefetched(items, depth=1)
        t = self.timings
        try:
            for item in items:
                if item[0] != "batch":
                    kind, det, seconds = item
                    if kind == "tiled":
                        t.forward += seconds
                        t.frames += 1
                    yield det
                    continue
                _, group, net, t_forward, t_post = item
                t1 = time.perf_counter()
                dets = self.postprocess_host(net, sizes_hw=[(f.height, f.width) for f in group])
                t.forward += t_forward
                t.post += t_post + time.perf_counter() - t1
                t.frames += len(group)
                t.batches += 1
                for frame, det in zip(group, dets):
                    yield self._result(frame, det)
        finally:
            for it in (items, batches):
                close = getattr(it, "close", None)
                if close is not None:
                    close()


def model_summary(detector: Detector) -> dict[str, Any]:
    cfg = detector.model_config
    n = getattr(detector, "parameter_count", None) or sum(p.numel() for p in detector.model.parameters())
    return {"model": cfg.model, "backbone": cfg.backbone, "parameters": int(n), "imgsz": detector.imgsz,
            "device": str(detector.device), "dtype": "fp32" if detector.amp_dtype is None else str(detector.amp_dtype).split(".")[-1]}


__all__ = ["DEFAULT_IMGSZ", "Detections", "Detector", "FrameDetections", "PredictConfig", "Timings",
           "checkpoint_imgsz", "model_summary"]
