"""Streaming batch detection over any SOURCE with a harvestcli checkpoint, and the predictions file it writes.

    detector = Detector.load("weights.pt", config=PredictConfig(conf_thr=0.5))
    for det in detector.stream(open_source("frames/").frames()):
        det.frame.key, det.boxes_xyxy, det.scores, det.category_ids

Pipeline per batch: letterbox each frame to its rectangular network shape (the train helper's `letterbox` and
`inference_shape`, so training, validation and detection see the same pixels) → one NHWC uint8 batch that
torch views as a channels_last NCHW tensor without a copy (normalisation is inside the model) → forward under
`torch.inference_mode` (optional bf16/fp16 autocast) → the model's own decode + NMS (`nn.postprocess`) → boxes
mapped back to the frame's pixels in one vectorised step. Consecutive frames of one network shape share a batch;
reading and letterboxing run one batch ahead on a thread (OpenCV and torch release the GIL).

`PredictionsWriter` keeps the output resumable: every finished frame is appended to
`predictions.part.jsonl` (flushed), and `finish()` writes the COCO dataset-form `predictions.json` atomically
and removes the part file; `resume=True` skips the frames either file already holds.
"""

from __future__ import annotations

import json
import math
import queue
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Sequence

import numpy as np

from harvestcli.core.errors import InputError, UsageError
from harvestcli.core.records import CATEGORIES, Frame

DEFAULT_IMGSZ = 640
PREDICTIONS_NAME = "predictions.json"
PART_NAME = "predictions.part.jsonl"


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
class FrameDetections:
    """One frame and its detections: boxes (N, 4) xyxy float32 in the frame's pixels, scores (N,) float32 best
    first, COCO category ids (N,) int64."""

    frame: Frame
    boxes_xyxy: np.ndarray
    scores: np.ndarray
    category_ids: np.ndarray

    def __len__(self) -> int:
        return int(self.scores.shape[0])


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


def resolve_device(name: str):
    """torch.device for auto/cpu/cuda[:N]; UsageError when CUDA is asked for and absent."""
    import torch

    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name.startswith("cuda"):
        if not torch.cuda.is_available():
            raise UsageError("--device cuda: no CUDA device is available (use --device cpu or auto)")
        return torch.device(name)
    return torch.device("cpu")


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
    def load(cls, weights: str | Path, *, config: PredictConfig | None = None) -> "Detector":
        """Load a harvestcli checkpoint (InputError naming the file if it is not one) onto config.device."""
        from harvestcli.core.nn.checkpoint import load_checkpoint, model_from_checkpoint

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

    def forward(self, batch_nhwc: np.ndarray):
        """Raw head outputs (float32, on the model's device) for a (B, H, W, 3) uint8 batch."""
        import torch

        x = torch.from_numpy(batch_nhwc).permute(0, 3, 1, 2)  # a channels_last view: no copy
        x = x.to(self.device, non_blocking=True).float()
        with torch.inference_mode():
            if self.amp_dtype is not None:
                with torch.autocast(self.device.type, dtype=self.amp_dtype):
                    raw = self.model(x)
            else:
                raw = self.model(x)
        raw = getattr(raw, "det", raw)  # a DaSNet's outputs: its detection levels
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

    def detect(self, images: Sequence[np.ndarray]) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """Detections for (H, W, 3) uint8 RGB images in memory (any sizes; batched by input shape)."""
        results: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        for group in _shape_groups(list(images), key=lambda im: self.input_shape(*im.shape[:2]),
                                   size=self.config.batch):
            batch, params = self.preprocess(group)
            results += self.postprocess(self.forward(batch), params=params, sizes_hw=[im.shape[:2] for im in group])
        return results

    def needs_tiles(self, height: int, width: int) -> bool:
        t = self.config.tile
        return t is not None and (height > t or width > t)

    def detect_tiled(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Detections on a large image from overlapping tile x tile windows, merged (see `merge_tiles`)."""
        h, w = image.shape[:2]
        windows = tile_windows(h, w, tile=int(self.config.tile), overlap=self.config.tile_overlap)
        crops = [image[y0:y1, x0:x1] for x0, y0, x1, y1 in windows]
        dets = self.detect(crops)
        return merge_tiles(dets, windows=windows, size_hw=(h, w), iou_thr=self.config.iou_thr,
                           max_det=self.config.max_det)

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
                yield done if done is not None else _Tiled(frame)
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
        return FrameDetections(frame=frame, boxes_xyxy=b, scores=s, category_ids=c)

    def _networked(self, batches: Iterable) -> Iterator[tuple]:
        """The torch stage of streaming: per batch ("batch", frames, the network's part of post-processing,
        forward seconds, post seconds); skipped frames pass as ("done", FrameDetections, 0.0), tiled frames (done
        whole here) as ("tiled", FrameDetections, seconds)."""
        for item in batches:
            if isinstance(item, FrameDetections):
                yield "done", item, 0.0
                continue
            if isinstance(item, _Tiled):
                t0 = time.perf_counter()
                b, s, c = self.detect_tiled(item.frame.color)
                yield "tiled", FrameDetections(frame=item.frame, boxes_xyxy=b, scores=s, category_ids=c), \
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
            batches = _prefetched(batches, depth=2)
        items = self._networked(batches)
        if self.config.pipeline:
            items = _prefetched(items, depth=1)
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


@dataclass(frozen=True, eq=False)
class _Tiled:
    frame: Frame


def tile_windows(height: int, width: int, *, tile: int, overlap: float) -> list[tuple[int, int, int, int]]:
    """(x0, y0, x1, y1) windows of at most tile x tile covering the image, neighbours sharing at least
    `overlap` x tile pixels, evenly spread, row-major."""

    def starts(length: int) -> list[int]:
        if length <= tile:
            return [0]
        step = tile * (1.0 - overlap)
        n = int(math.ceil((length - tile) / step)) + 1
        return [int(round(v)) for v in np.linspace(0, length - tile, n)]

    return [(x, y, min(x + tile, width), min(y + tile, height)) for y in starts(height) for x in starts(width)]


def merge_tiles(dets: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]], *,
                windows: Sequence[tuple[int, int, int, int]], size_hw: tuple[int, int], iou_thr: float,
                max_det: int, edge_px: float = 2.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Tile detections → image detections: shift each tile's boxes by its origin, drop boxes cut by a tile edge
    that lies inside the image (a neighbouring tile sees that object whole), then class-aware NMS over all."""
    import torch

    from harvestcli.core.nn.postprocess import batched_nms

    h, w = size_hw
    boxes, scores, cats = [], [], []
    for (b, s, c), (x0, y0, x1, y1) in zip(dets, windows):
        b = b + np.array([x0, y0, x0, y0], np.float32)
        cut = np.zeros(len(b), bool)
        if x0 > 0:
            cut |= b[:, 0] <= x0 + edge_px
        if y0 > 0:
            cut |= b[:, 1] <= y0 + edge_px
        if x1 < w:
            cut |= b[:, 2] >= x1 - edge_px
        if y1 < h:
            cut |= b[:, 3] >= y1 - edge_px
        boxes.append(b[~cut])
        scores.append(s[~cut])
        cats.append(c[~cut])
    b, s, c = np.concatenate(boxes), np.concatenate(scores), np.concatenate(cats)
    if not len(b):
        return b.reshape(0, 4).astype(np.float32), s.astype(np.float32), c.astype(np.int64)
    keep = batched_nms(torch.from_numpy(b), torch.from_numpy(s), torch.from_numpy(c), iou_thr=iou_thr)[:max_det]
    keep = keep.numpy()
    return b[keep], s[keep], c[keep]


def _shape_groups(items: list, *, key, size: int) -> Iterator[list]:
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


class _prefetched:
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

    def __iter__(self) -> "_prefetched":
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


# ---------------------------------------------------------------------------------------------------------------
# The predictions file


def image_record(frame: Frame) -> dict[str, Any]:
    """The COCO image entry of a frame (without id): file_name = the frame key; recordings add source, topic,
    stamp_ns."""
    rec: dict[str, Any] = {"file_name": frame.key, "width": frame.width, "height": frame.height}
    if frame.topic:
        rec.update({"source": frame.source, "topic": frame.topic, "stamp_ns": int(frame.stamp_ns)})
    return rec


def detections_rows(det: FrameDetections) -> list[list[float]]:
    """[[x, y, w, h, score, category_id], ...] rounded to 0.01 px and 1e-5."""
    if not len(det):
        return []
    b = det.boxes_xyxy.astype(np.float64)
    xywh = np.round(np.concatenate([b[:, :2], b[:, 2:] - b[:, :2]], 1), 2)
    scores = np.round(det.scores.astype(np.float64), 5)
    return [[*map(float, r), float(s), int(c)] for r, s, c in zip(xywh, scores, det.category_ids)]


@dataclass
class _Done:
    image: dict[str, Any]
    dets: list[list[float]]


@dataclass
class PredictionsWriter:
    """Writes DIR/predictions.json through a JSON-lines part file, so an interrupted run loses at most the
    frame in flight and `resume=True` continues it."""

    out_dir: Path
    settings: dict[str, Any]
    resume: bool = False
    records: list[_Done] = field(default_factory=list)
    image_dir: Path | None = None  # the source's image folder (`Source.image_dir`), recorded as info.image_root

    def __post_init__(self) -> None:
        self.out_dir = Path(self.out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.path = self.out_dir / PREDICTIONS_NAME
        self.part = self.out_dir / PART_NAME
        self.done: set[str] = set()
        self._by_key: dict[str, _Done] = {}
        self.resumed = 0
        if self.resume:
            self._load_previous()
        else:
            self.part.unlink(missing_ok=True)
        with open(self.part, "w", encoding="utf-8") as fh:
            fh.write(json.dumps({"settings": self.settings}, sort_keys=True) + "\n")
            for rec in self.records:
                fh.write(json.dumps({"image": rec.image, "dets": rec.dets}) + "\n")
        self._fh = open(self.part, "a", encoding="utf-8")  # noqa: SIM115 - closed in finish()/close()
        self.resumed = len(self.records)

    def _check_settings(self, previous: dict[str, Any] | None, where: Path) -> None:
        if not previous:
            return
        differ = [k for k in ("source", "weights", "conf", "iou", "imgsz", "half", "tile")
                  if k in previous and k in self.settings and previous[k] != self.settings[k]]
        if differ:
            said = ", ".join(f"{k} {previous[k]!r} (now {self.settings[k]!r})" for k in differ)
            raise UsageError(f"--resume: {where} was made with {said}; use the same settings or a new --out")

    def _add_loaded(self, image: dict[str, Any], dets: list[list[float]]) -> None:
        key = image["file_name"]
        if key in self.done:
            return
        self.done.add(key)
        self.records.append(_Done(image=image, dets=dets))
        self._by_key[key] = self.records[-1]

    @staticmethod
    def _det_row(ann: Any) -> list[Any]:
        """One stored detection as the part file holds it: [x, y, w, h, score, category_id]."""
        return [*ann.bbox_xywh, float(ann.score if ann.score is not None else 1.0), ann.category_id]

    def _load_previous(self) -> None:
        if self.path.is_file():
            from harvestcli.core.io.formats.coco import load_coco

            ds = load_coco(self.path)
            info = ds.info.get("info")
            self._check_settings(info.get("settings") if isinstance(info, dict) else None, self.path)
            by_image = ds.annotations_by_image()
            for im in ds.images:
                image = {"file_name": im.file_name, "width": im.width, "height": im.height, **dict(im.extra)}
                self._add_loaded(image, [self._det_row(a) for a in by_image.get(im.id, [])])
        if self.part.is_file():
            with open(self.part, encoding="utf-8") as fh:
                lines = fh.read().splitlines()
            for n, line in enumerate(lines):
                try:
                    obj = json.loads(line)
                except ValueError:
                    if n == len(lines) - 1:
                        break  # the line being written when the run stopped
                    raise InputError(self.part, f"line {n + 1}: not JSON; delete the file to start afresh") from None
                if "settings" in obj:
                    self._check_settings(obj["settings"], self.part)
                elif isinstance(obj.get("image"), dict) and isinstance(obj.get("dets"), list):
                    self._add_loaded(obj["image"], obj["dets"])
                else:
                    raise InputError(self.part, f"line {n + 1}: expected {{image, dets}}; delete the file to start afresh")

    def previous(self, frame: Frame) -> FrameDetections | None:
        """The detections an earlier run stored for this frame (None when it is still to do)."""
        if frame.key not in self.done:
            return None
        rec = self._by_key[frame.key]
        d = np.asarray(rec.dets, np.float64).reshape(-1, 6)
        boxes = np.concatenate([d[:, :2], d[:, :2] + d[:, 2:4]], 1).astype(np.float32)
        return FrameDetections(frame=frame, boxes_xyxy=boxes, scores=d[:, 4].astype(np.float32),
                               category_ids=d[:, 5].astype(np.int64))

    def add(self, det: FrameDetections) -> None:
        image = image_record(det.frame)
        rows = detections_rows(det)
        self.done.add(image["file_name"])
        self.records.append(_Done(image=image, dets=rows))
        self._by_key[image["file_name"]] = self.records[-1]
        self._fh.write(json.dumps({"image": image, "dets": rows}) + "\n")
        self._fh.flush()

    def dataset_dict(self, *, info: dict[str, Any] | None = None) -> dict[str, Any]:
        images, annotations = [], []
        for i, rec in enumerate(self.records, 1):
            images.append({"id": i, **rec.image})
            for x, y, w, h, score, cat in rec.dets:
                annotations.append({"id": len(annotations) + 1, "image_id": i, "category_id": int(cat),
                                    "bbox": [x, y, w, h], "area": round(w * h, 4), "iscrowd": 0,
                                    "score": score})
        from harvestcli.core.io.formats.coco import with_image_root

        data = {"info": {**(info or {}), "settings": self.settings}, "images": images, "annotations": annotations,
                "categories": [dict(c) for c in CATEGORIES]}
        return with_image_root(data, self.image_dir, self.path)  # file_name = the frame key, found from there

    def finish(self, *, info: dict[str, Any] | None = None) -> dict[str, Any]:
        """Write predictions.json atomically, remove the part file; returns counts."""
        from harvestcli.core.atomic import write_json

        data = self.dataset_dict(info=info)
        write_json(self.path, data)
        self.close()
        self.part.unlink(missing_ok=True)
        return {"images": len(data["images"]), "annotations": len(data["annotations"])}

    def close(self) -> None:
        if not self._fh.closed:
            self._fh.close()


def model_summary(detector: Detector) -> dict[str, Any]:
    cfg = detector.model_config
    n = getattr(detector, "parameter_count", None) or sum(p.numel() for p in detector.model.parameters())
    return {"model": cfg.model, "backbone": cfg.backbone, "parameters": int(n), "imgsz": detector.imgsz,
            "device": str(detector.device), "dtype": "fp32" if detector.amp_dtype is None else str(detector.amp_dtype).split(".")[-1]}


__all__ = ["DEFAULT_IMGSZ", "Detector", "FrameDetections", "PredictConfig", "PredictionsWriter", "Timings",
           "checkpoint_imgsz", "image_record", "model_summary", "resolve_device"]
