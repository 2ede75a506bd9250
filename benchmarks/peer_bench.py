"""Benchmark: the bundled detector and `harvest train` against Ultralytics YOLO11n, same tiles, same machine, same
torch thread count, ratios printed in one run.

Ultralytics is not a dependency of the project: it lives in its own virtual environment and runs in a subprocess
(never imported into harvest's interpreter). Create that environment once (about 2 min, 5.5 GB: PyPI's torch
2.14.1 is the CUDA build; it runs on the CPU here):

    python3 -m venv /tmp/peer && /tmp/peer/bin/pip install torch==2.14.1 torchvision==0.29.1 \
        && /tmp/peer/bin/pip install ultralytics-opencv-headless

Without it (or with --peer pointing elsewhere) the script says so and exits 0. Offline: YOLO_OFFLINE=1 and
YOLO("yolo11n.yaml"), an untrained YOLO11n (it times as a trained one; few boxes pass its threshold, so its NMS
is cheap, which favours the peer).

Tiles: 640x640 JPEG tiles of /work/shared/data/orchard-rgb/applebbch81-dev (HARVEST_SHARED_DATA), or the 8
tiles of samples/orchard repeated when that is absent.

Detection, per 640 tile: `harvest detect`'s pipeline at its defaults (bundled weights, the checkpoint's
validation size, batch 4, conf 0.5, prefetch; `Detector.stream` over the folder, JPEG decode included) in this
process, against YOLO11n's own predict loop (`model.predict(folder, stream=True)`, batch 1, conf 0.25, JPEG
decode included) at 320 and at 640 in one long-lived peer process; each timed in-process, in alternating rounds,
median (and spread) of the rounds.

Training: `harvest train` (CLI defaults otherwise) against `yolo train` (YOLO11n from yolo11n.yaml, its
defaults otherwise, plots=False) at the same size (--imgsz 320), batch (--batch 16) and epochs (--epochs 2) on
the same --train-tiles (200) tiles of whole photos, validating on the same --val-tiles (40) tiles of other
photos; runs alternate. images/s = tiles x epochs / the training loops' seconds (harvest: metrics.csv's train_s;
Ultralytics: on_train_epoch_start -> on_train_epoch_end; validation left out), and, beside it, over the whole
command's wall time (validation, setup and checkpoints included).

Threads: both tools get --threads (default: the usable cores) torch threads and the same OMP_WAIT_POLICY
(PASSIVE unless set, as `harvest detect` uses: spinning OpenMP threads lose badly on a shared machine). Ultralytics by default trains and
predicts on min(8, cores - 1) threads (1 on a 2-core machine); --peer-default-threads leaves it there (as a
plain `yolo train` runs) and says so.

    python3 benchmarks/peer_bench.py [--peer /tmp/peer] [--frames 32] [--rounds 5] [--train-rounds 2]
                                     [--threads 2] [--skip-train | --skip-detect]
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
SHARED_TILES = Path(os.environ.get("HARVEST_SHARED_DATA", "/work/shared/data")) / "orchard-rgb" / "applebbch81-dev"
SAMPLES = ROOT / "samples" / "orchard"
CREATE = ("python3 -m venv /tmp/peer && /tmp/peer/bin/pip install torch==2.14.1 torchvision==0.29.1 && "
          "/tmp/peer/bin/pip install ultralytics-opencv-headless")

# runs in the peer's venv: `predict` serves timing rounds over stdin/stdout, `train` does one timed run
PEER_DRIVER = textwrap.dedent(r'''
    import json, os, sys, time
    mode, threads = sys.argv[1], int(sys.argv[2])
    if threads > 0:
        os.environ["OMP_NUM_THREADS"] = str(threads)
    import torch
    import ultralytics.utils.torch_utils as tu
    from ultralytics import YOLO
    if threads > 0:
        tu.NUM_THREADS = threads  # select_device() sets torch's threads to this (default min(8, cores - 1))
    def emit(obj):
        sys.stdout.write("PEER " + json.dumps(obj) + "\n")
        sys.stdout.flush()
    if mode == "predict":
        folder, sizes = sys.argv[3], [int(s) for s in sys.argv[4].split(",")]
        models = {}
        for s in sizes:
            torch.manual_seed(0)
            models[s] = YOLO("yolo11n.yaml")
        def run(s):
            t0 = time.perf_counter()
            n = boxes = 0
            for r in models[s].predict(source=folder, imgsz=s, stream=True, verbose=False, device="cpu"):
                n += 1
                boxes += len(r.boxes)
            return time.perf_counter() - t0, n, boxes
        for s in sizes:
            run(s)  # warm-up
        emit({"ready": True, "threads": torch.get_num_threads(), "torch": torch.__version__})
        for line in sys.stdin:
            s = int(line)
            dt, n, boxes = run(s)
            emit({"imgsz": s, "s": dt, "n": n, "boxes": boxes, "threads": torch.get_num_threads()})
    else:
        data, imgsz, batch, epochs, project = sys.argv[3], int(sys.argv[4]), int(sys.argv[5]), int(sys.argv[6]), sys.argv[7]
        torch.manual_seed(0)
        model = YOLO("yolo11n.yaml")
        marks = {"loop": 0.0}
        def start(trainer):
            marks["t"] = time.perf_counter()
        def end(trainer):
            marks["loop"] += time.perf_counter() - marks["t"]
            marks["threads"] = torch.get_num_threads()
        model.add_callback("on_train_epoch_start", start)
        model.add_callback("on_train_epoch_end", end)
        t0 = time.perf_counter()
        model.train(data=data, imgsz=imgsz, batch=batch, epochs=epochs, device="cpu", project=project, name="run",
                    exist_ok=True, plots=False, verbose=False, seed=0)
        emit({"wall": time.perf_counter() - t0, "loop": marks["loop"], "threads": marks.get("threads")})
''')

HARVEST_TRAIN = textwrap.dedent(r'''
    import sys, time
    from harvestcli.cli import main
    t0 = time.perf_counter()
    code = main(sys.argv[1:])
    print("WALL", time.perf_counter() - t0, flush=True)
    sys.exit(code)
''')


def peer_python(venv: Path) -> Path | None:
    py = venv / "bin" / "python"
    if not py.is_file():
        return None
    ok = subprocess.run([str(py), "-c", "import ultralytics"], capture_output=True, env=peer_env(0)).returncode == 0
    return py if ok else None


def peer_env(threads: int) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "OMP_NUM_THREADS")}  # OMP_WAIT_POLICY: as ours
    env.update({"YOLO_OFFLINE": "1", "YOLO_VERBOSE": "False"})
    return env


# -- tiles ----------------------------------------------------------------------------------------------------------

def load_tiles() -> tuple[list[dict[str, Any]], dict[int, list[list[float]]], Path, str]:
    """(images sorted by photo then name, boxes xywh by image id, image folder, description)."""
    src = SHARED_TILES if (SHARED_TILES / "annotations.json").is_file() else SAMPLES
    d = json.loads((src / "annotations.json").read_text())
    boxes: dict[int, list[list[float]]] = {}
    for a in d["annotations"]:
        boxes.setdefault(a["image_id"], []).append(a["bbox"])
    ims = sorted(d["images"], key=lambda im: (str(im.get("photo", "")), im["file_name"]))
    return ims, boxes, src / "images", f"{src} ({len(ims)} tiles)"


def pick(ims: list[dict[str, Any]], n_train: int, n_val: int) -> tuple[list[dict], list[dict]]:
    """n_train tiles of whole photos and n_val tiles of the next photos (repeating the list where it is short)."""
    photos: dict[str, list[dict]] = {}
    for im in ims:
        photos.setdefault(str(im.get("photo", im["file_name"])), []).append(im)
    groups = list(photos.values())
    train, val, i = [], [], 0
    while len(train) < n_train:
        train.extend(groups[i % len(groups)])
        i += 1
    train = train[:n_train]
    j = i
    while len(val) < n_val:
        val.extend(groups[j % len(groups)])
        j += 1
    return train, val[:n_val]


def write_split(root: Path, name: str, chosen: list[dict], boxes: dict, folder: Path) -> Path:
    """Tiles as root/images/NAME/*.jpg with YOLO labels in root/labels/NAME and a COCO root/NAME.json."""
    (root / "images" / name).mkdir(parents=True)
    (root / "labels" / name).mkdir(parents=True)
    images, anns = [], []
    for k, im in enumerate(chosen):
        fn = f"{name}_{k:04d}.jpg"
        shutil.copyfile(folder / Path(im["file_name"]).name, root / "images" / name / fn)
        w, h = im["width"], im["height"]
        images.append({"id": k + 1, "file_name": f"images/{name}/{fn}", "width": w, "height": h,
                       "photo": f"{im.get('photo', '')}#{k // 1000}"})
        lines = []
        for x, y, bw, bh in boxes.get(im["id"], []):
            anns.append({"id": len(anns) + 1, "image_id": k + 1, "category_id": 1, "bbox": [x, y, bw, bh],
                         "area": bw * bh, "iscrowd": 0})
            lines.append(f"0 {(x + bw / 2) / w:.6f} {(y + bh / 2) / h:.6f} {bw / w:.6f} {bh / h:.6f}")
        (root / "labels" / name / fn).with_suffix(".txt").write_text("\n".join(lines) + ("\n" if lines else ""))
    path = root / f"{name}.json"
    path.write_text(json.dumps({"images": images, "annotations": anns,
                                "categories": [{"id": 1, "name": "apple"}]}))
    return path


# -- detection ------------------------------------------------------------------------------------------------------

class PeerPredictor:
    def __init__(self, py: Path, folder: Path, sizes: list[int], threads: int) -> None:
        self.proc = subprocess.Popen([str(py), "-c", PEER_DRIVER, "predict", str(threads), str(folder),
                                      ",".join(map(str, sizes))], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True, env=peer_env(threads), cwd=folder.parent)
        self.info = self._read()

    def _read(self) -> dict[str, Any]:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            if line.startswith("PEER "):
                return json.loads(line[5:])
        err = self.proc.stderr.read() if self.proc.stderr else ""
        raise RuntimeError(f"the peer's predict process ended: {err.strip()[-2000:]}")

    def round(self, imgsz: int) -> dict[str, Any]:
        assert self.proc.stdin is not None
        self.proc.stdin.write(f"{imgsz}\n")
        self.proc.stdin.flush()
        return self._read()

    def close(self) -> None:
        if self.proc.stdin:
            self.proc.stdin.close()
        self.proc.wait(timeout=30)


def spread(xs: list[float]) -> str:
    return f"{min(xs):.1f}-{max(xs):.1f}"


def bench_detect(args: argparse.Namespace, py: Path, frames: Path, tiles: str) -> None:
    import torch

    from harvestcli.core.detect.predictor import Detector, PredictConfig
    from harvestcli.core.io.sources import open_source
    from harvestcli.core.nn.allocator import retain_freed_memory

    torch.set_num_threads(args.threads)
    malloc = retain_freed_memory()
    detector = Detector.load(ROOT / "harvestcli" / "data" / "lednet_lwnet.pt", config=PredictConfig(device="cpu"))

    def harvest_round() -> tuple[float, int, int]:
        t0 = time.perf_counter()
        n = boxes = 0
        for det in detector.stream(open_source(frames).frames()):
            n += 1
            boxes += len(det)
        return time.perf_counter() - t0, n, boxes

    harvest_round()  # warm-up
    sizes = [320, 640]
    peer = PeerPredictor(py, frames, sizes, 0 if args.peer_default_threads else args.threads)
    ms: dict[str, list[float]] = {"harvest": [], **{f"yolo{s}": [] for s in sizes}}
    nboxes: dict[str, float] = {}
    try:
        for _ in range(args.rounds):
            dt, n, b = harvest_round()
            ms["harvest"].append(dt / n * 1e3)
            nboxes["harvest"] = b / n
            for s in sizes:
                r = peer.round(s)
                ms[f"yolo{s}"].append(r["s"] / r["n"] * 1e3)
                nboxes[f"yolo{s}"] = r["boxes"] / r["n"]
    finally:
        peer.close()
    med = {k: statistics.median(v) for k, v in ms.items()}
    print(f"# detect, per 640x640 tile: {args.frames} tiles of {tiles}; medians of {args.rounds} alternating rounds "
          f"(range); harvest threads={torch.get_num_threads()} OMP_WAIT_POLICY="
          f"{os.environ.get('OMP_WAIT_POLICY', 'default')} malloc_raised={malloc}; peer threads={peer.info['threads']}"
          f" torch {peer.info['torch']}")
    print(f"harvest detect (bundled, imgsz {detector.imgsz}, batch 4, conf 0.5): {med['harvest']:.1f} ms/tile "
          f"({spread(ms['harvest'])}), {nboxes['harvest']:.1f} boxes/tile")
    for s in sizes:
        k = f"yolo{s}"
        print(f"YOLO11n predict at {s} (batch 1, conf 0.25, untrained): {med[k]:.1f} ms/tile ({spread(ms[k])}), "
              f"{nboxes[k]:.1f} boxes/tile")
    for s in sizes:
        k = f"yolo{s}"
        per_round = [y / h for y, h in zip(ms[k], ms["harvest"])]
        print(f"ratio YOLO11n@{s} / harvest detect time: {med[k] / med['harvest']:.2f}x (per round "
              f"{min(per_round):.2f}-{max(per_round):.2f}; > 1: harvest faster)")


# -- training -------------------------------------------------------------------------------------------------------

def harvest_train(args: argparse.Namespace, data: Path, train_json: Path, val_json: Path, out: Path) -> dict:
    cmd = [sys.executable, "-c", HARVEST_TRAIN, "train", str(train_json), "--val", str(val_json), "--out", str(out),
           "--imgsz", str(args.imgsz), "--batch", str(args.batch), "--epochs", str(args.epochs),
           "--threads", str(args.threads), "--no-progress", "--overwrite"]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    p = subprocess.run(cmd, capture_output=True, text=True, cwd=data, env=env)
    if p.returncode:
        raise RuntimeError(f"harvest train failed ({p.returncode}): {p.stderr.strip()[-2000:]}")
    wall = float(next(l for l in p.stdout.splitlines() if l.startswith("WALL")).split()[1])
    with open(out / "metrics.csv") as f:
        loop = sum(float(r["train_s"]) for r in csv.DictReader(f))
    return {"wall": wall, "loop": loop}


def peer_train(args: argparse.Namespace, py: Path, data: Path, out: Path) -> dict:
    threads = 0 if args.peer_default_threads else args.threads
    cmd = [str(py), "-c", PEER_DRIVER, "train", str(threads), str(data / "data.yaml"), str(args.imgsz),
           str(args.batch), str(args.epochs), str(out)]
    p = subprocess.run(cmd, capture_output=True, text=True, cwd=data, env=peer_env(threads))
    line = next((l for l in p.stdout.splitlines() if l.startswith("PEER ")), None)
    if p.returncode or line is None:
        raise RuntimeError(f"yolo train failed ({p.returncode}): {(p.stderr or p.stdout).strip()[-2000:]}")
    return json.loads(line[5:])


def bench_train(args: argparse.Namespace, py: Path, data: Path, train_json: Path, val_json: Path, tiles: str) -> None:
    runs: dict[str, list[dict]] = {"harvest": [], "yolo": []}
    for r in range(args.train_rounds):
        runs["harvest"].append(harvest_train(args, data, train_json, val_json, data / f"harvest{r}"))
        runs["yolo"].append(peer_train(args, py, data, data / f"yolo{r}"))
        shutil.rmtree(data / f"harvest{r}", ignore_errors=True)
        shutil.rmtree(data / f"yolo{r}", ignore_errors=True)
    n = args.train_tiles * args.epochs
    print(f"# train: {args.train_tiles} tiles (val {args.val_tiles} tiles of other photos) of {tiles}, imgsz "
          f"{args.imgsz}, batch {args.batch}, {args.epochs} epochs; {args.train_rounds} alternating runs each; harvest "
          f"threads={args.threads}, peer threads={runs['yolo'][0].get('threads')}")
    ips: dict[str, dict[str, list[float]]] = {}
    for tool, rs in runs.items():
        ips[tool] = {k: [n / x[k] for x in rs] for k in ("loop", "wall")}
        name = "harvest train" if tool == "harvest" else "yolo train (YOLO11n)"
        print(f"{name}: training loops {statistics.median([x['loop'] for x in rs]):.1f} s "
              f"-> {statistics.median(ips[tool]['loop']):.1f} images/s ({spread(ips[tool]['loop'])}); whole command "
              f"{statistics.median([x['wall'] for x in rs]):.1f} s -> {statistics.median(ips[tool]['wall']):.1f} "
              f"images/s ({spread(ips[tool]['wall'])})")
    for k, what in (("loop", "training loops"), ("wall", "whole command")):
        h, y = statistics.median(ips["harvest"][k]), statistics.median(ips["yolo"][k])
        per = [a / b for a, b in zip(ips["harvest"][k], ips["yolo"][k])]
        print(f"ratio harvest / yolo train images/s ({what}): {h / y:.2f}x (per run pair {min(per):.2f}-"
              f"{max(per):.2f}; target >= 3x)")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--peer", type=Path, default=Path(os.environ.get("HARVEST_PEER_VENV", "/tmp/peer")),
                    help="the Ultralytics virtual environment (default /tmp/peer, or $HARVEST_PEER_VENV)")
    ap.add_argument("--threads", type=int, default=len(os.sched_getaffinity(0)))
    ap.add_argument("--peer-default-threads", action="store_true",
                    help="leave Ultralytics at its own thread count (min(8, cores - 1))")
    ap.add_argument("--frames", type=int, default=32, help="tiles timed per detection round")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--train-rounds", type=int, default=2)
    ap.add_argument("--train-tiles", type=int, default=200)
    ap.add_argument("--val-tiles", type=int, default=40)
    ap.add_argument("--imgsz", type=int, default=320)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--epochs", type=int, default=2)
    ap.add_argument("--skip-train", action="store_true")
    ap.add_argument("--skip-detect", action="store_true")
    args = ap.parse_args()
    py = peer_python(args.peer)
    if py is None:
        print(f"peer_bench: skipped: no Ultralytics environment at {args.peer} (create it with: {CREATE}; or give "
              f"--peer DIR)")
        return 0
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as `harvest detect` (commands/_predict_loop.py)
    ims, boxes, folder, tiles = load_tiles()
    with tempfile.TemporaryDirectory(prefix="peer_bench_") as tmp:
        data = Path(tmp)
        train, val = pick(ims, args.train_tiles, args.val_tiles)
        frames_src, _ = pick(ims[len(ims) // 2:] + ims[:len(ims) // 2], args.frames, 0)
        frames = data / "frames"
        frames.mkdir()
        for k, im in enumerate(frames_src):
            shutil.copyfile(folder / Path(im["file_name"]).name, frames / f"tile_{k:04d}.jpg")
        if not args.skip_detect:
            bench_detect(args, py, frames, tiles)
        if not args.skip_train:
            train_json = write_split(data, "train", train, boxes, folder)
            val_json = write_split(data, "val", val, boxes, folder)
            (data / "data.yaml").write_text(f"path: {data}\ntrain: images/train\nval: images/val\n"
                                            f"names:\n  0: apple\n")
            bench_train(args, py, data, train_json, val_json, tiles)
    return 0


if __name__ == "__main__":
    sys.exit(main())
