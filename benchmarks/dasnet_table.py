"""Benchmark: the thesis's Table 2 on this machine: DaSNet-v1 variants A/B/C x schedules M1/M2 and DaSNet-v2
(LW-net), trained on the same frames for the same epochs with the same seed, scored on the same test frames.

Setting (defaults; every number is an option):
- data: the first `--train-frames` (160) synthetic 640x480 frames of seed 1001, the first `--val-frames` (8) of
  seed 1002 (per-epoch validation only), the first `--test-frames` (100) of seed 1003 (never trained on), medium
  occlusion, from `--data` (a folder with train/, val/, test/ made by `harvest synth`, as
  scripts/train_default_segmenter.sh makes them; made here when missing). The subsets are COCO files in
  RUN/data/* beside links to the frames' color/ and semantic/ folders.
- training, identical for all 7: `harvest train --backbone lwnet --pretrained` (the LW-net of the bundled
  detector, as the default segmenter's recipe), `--epochs 6 --batch 8 --imgsz 320 --val-imgsz 640 --lr 1e-3
  --seed 0 --threads 1 --workers 0 --amp bf16`; OMP_NUM_THREADS=1, OMP_WAIT_POLICY=PASSIVE; one run after
  another (v2 and v1 B+M2, the thesis's pick, first). Schedules: M1 trains detection and segmentation jointly all epochs; M2 spends the same total
  epochs as round(2/3 E) detection-only epochs then E - round(2/3 E) segmentation-only epochs with backbone and
  detection frozen (`--freeze-epochs`; 4 + 2 of 6). DaSNet-v2 freezes its backbone for the same round(2/3 E)
  epochs (its recipe's default with --pretrained) and trains all heads jointly throughout.
- scored: the LAST epoch's weights (weights/last.pt: same epochs for all; best.pt is picked by box F1, which
  M2's segmentation-only epochs cannot change, so for M2 it would be a checkpoint before its segmentation
  training). `harvest segment TEST --imgsz 640 --conf 0.05` then `harvest evaluate --task segment` (box F1 at
  conf 0.5 / IoU 0.5, best F1 over thresholds, AP50, mask IoU) and `--task semantic` (apple, branch IoU).
  DaSNet-v2's semantic map marks apples with its instance masks, so its semantic figures come from a second
  `harvest segment --conf 0.5` run (v1's semantic map does not depend on --conf). DaSNet-v1's instance masks
  are its semantic map's apple pixels inside each box (core.segment.v1_instance_masks).
- size: parameters and the model-only checkpoint (`export_weights`) in MB, fp32 and fp16; speed: bare forward
  pass of one 640x480 image (fp32, channels_last, batch 1, `--threads` torch threads), all 7 models timed in
  alternating rounds in this run, median.

    python3 benchmarks/dasnet_table.py [--run runs/dasnet-table] [--data /tmp/seg/run/synth] [--epochs 6]
        [--train-frames 160] [--val-frames 8] [--test-frames 100] [--only v1-B-M2,v2] [--rounds 7]

Resumable: a configuration whose run, predictions or metrics exist is not redone. The table is printed and
written to RUN/table.md and RUN/table.json.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
DETECTOR = ROOT / "harvestcli" / "data" / "lednet_lwnet.pt"
CONFIGS = [("v1-A-M1", "dasnet-v1", "A", "M1"), ("v1-A-M2", "dasnet-v1", "A", "M2"),
           ("v1-B-M1", "dasnet-v1", "B", "M1"), ("v1-B-M2", "dasnet-v1", "B", "M2"),
           ("v1-C-M1", "dasnet-v1", "C", "M1"), ("v1-C-M2", "dasnet-v1", "C", "M2"),
           ("v2", "dasnet-v2", "", "")]
RUN_ORDER = ("v2", "v1-B-M2", "v1-B-M1", "v1-A-M1", "v1-A-M2", "v1-C-M1", "v1-C-M2")  # the thesis's pick first
SEEDS = {"train": 1001, "val": 1002, "test": 1003}


def harvest(*args: str, log: Path | None = None) -> str:
    """`python3 -m harvestcli ARGS` (same interpreter, this checkout); stdout (also appended to `log`)."""
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    cmd = [sys.executable, "-m", "harvestcli", *args]
    print("+ harvest " + " ".join(args), flush=True)
    r = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if log is not None:
        with open(log, "a") as f:
            f.write("+ harvest " + " ".join(args) + "\n" + r.stdout + r.stderr)
    if r.returncode:
        sys.stderr.write(r.stdout[-2000:] + r.stderr[-4000:])
        raise SystemExit(f"harvest {args[0]} failed (exit {r.returncode})")
    return r.stdout


def last_json(stdout: str) -> dict:
    return json.loads(stdout.strip().splitlines()[-1])


# -- data ---------------------------------------------------------------------------------------------------------

def subset(src: Path, dst: Path, n: int) -> None:
    """dst/annotations.json: the first n images of src/annotations.json (all their fields), with links to src's
    color/ and semantic/ folders so the relative file names resolve."""
    dst.mkdir(parents=True, exist_ok=True)
    for sub in ("color", "semantic"):
        link = dst / sub
        if not link.exists():
            link.symlink_to((src / sub).resolve(), target_is_directory=True)
    data = json.loads((src / "annotations.json").read_text())
    images = sorted(data["images"], key=lambda im: im["id"])[:n]
    if len(images) < n:
        raise SystemExit(f"{src}: {len(data['images'])} frames, {n} needed")
    ids = {im["id"] for im in images}
    data["images"] = images
    data["annotations"] = [a for a in data["annotations"] if a["image_id"] in ids]
    (dst / "annotations.json").write_text(json.dumps(data))


def prepare_data(args, run: Path) -> dict[str, Path]:
    need = {"train": args.train_frames, "val": args.val_frames, "test": args.test_frames}
    out = {}
    for part, n in need.items():
        src = args.data / part
        if not (src / "annotations.json").is_file():
            src = run / "synth" / part
            if not (src / "annotations.json").is_file():
                harvest("synth", "--out", str(src), "--frames", str(n), "--seed", str(SEEDS[part]), "--occlusion",
                        "medium", "--size", "640x480", "--workers", "1", "--no-progress")
        dst = run / "data" / part
        if not (dst / "annotations.json").is_file():
            subset(src, dst, n)
        out[part] = dst / "annotations.json"
    bb = run / "data" / "backbone_lwnet.pt"
    if not bb.is_file():
        import torch

        from harvestcli.core.nn.checkpoint import load_checkpoint

        ck = load_checkpoint(DETECTOR)
        torch.save({k[len("backbone."):]: v.float() for k, v in ck["model"].items() if k.startswith("backbone.")}, bb)
    out["backbone"] = bb
    return out


# -- one configuration --------------------------------------------------------------------------------------------

def train_one(name: str, model: str, variant: str, schedule: str, *, args, run: Path, data: dict[str, Path]) -> dict:
    out = run / name
    done = out / "metrics.json"
    if done.is_file() and json.loads(done.read_text()).get("epochs_done") == args.epochs:
        return {"train_wall_s": None}
    freeze = int(round(args.epochs * 2 / 3))
    opts = ["--model", model]
    if model == "dasnet-v1":
        opts += ["--variant", variant, "--schedule", schedule]
        if schedule == "M2":
            opts += ["--freeze-epochs", str(freeze)]
    else:
        opts += ["--freeze-epochs", str(freeze)]
    common = ["--backbone", "lwnet", "--pretrained", str(data["backbone"]), "--epochs", str(args.epochs),
              "--batch", "8", "--imgsz", str(args.imgsz), "--val-imgsz", "640", "--lr", str(args.lr), "--seed", "0",
              "--workers", "0", "--threads", str(args.threads), "--device", "cpu", "--amp", "bf16", "--no-progress",
              "--json"]
    t0 = time.monotonic()
    if (out / "weights" / "last.pt").is_file():  # interrupted: continue bit-for-bit
        harvest("train", str(data["train"]), "--out", str(out), "--resume", "--epochs", str(args.epochs), "--workers",
                "0", "--threads", str(args.threads), "--device", "cpu", "--no-progress", "--json", log=out / "log.txt")
    else:
        out.mkdir(parents=True, exist_ok=True)
        harvest("train", str(data["train"]), "--val", str(data["val"]), "--out", str(out), *opts, *common,
                log=out / "log.txt")
    return {"train_wall_s": round(time.monotonic() - t0, 1)}


def evaluate_one(name: str, model: str, *, run: Path, data: dict[str, Path]) -> dict:
    out = run / name
    w = out / "weights" / "last.pt"
    test = str(data["test"])
    res: dict = {}
    for conf, tag in (("0.05", "seg"), ("0.5", "seg-c05")):
        if tag == "seg-c05" and model != "dasnet-v2":
            continue
        pred = out / f"test-{tag}" / "predictions.json"
        if not pred.is_file():
            harvest("segment", test, "--weights", str(w), "--out", str(pred.parent), "--imgsz", "640", "--conf", conf,
                    "--no-progress", "--json", log=out / "log.txt")
    sem_pred = out / ("test-seg-c05" if model == "dasnet-v2" else "test-seg") / "predictions.json"
    for task, pred in (("segment", out / "test-seg" / "predictions.json"), ("semantic", sem_pred)):
        ev = out / f"eval-{task}"
        if not (ev / "metrics.json").is_file():
            harvest("evaluate", str(pred), "--gt", test, "--task", task, "--conf", "0.5", "--iou", "0.5", "--out",
                    str(ev), "--json", log=out / "log.txt")
        res[task] = json.loads((ev / "metrics.json").read_text())
    return res


# -- sizes and speed ----------------------------------------------------------------------------------------------

def sizes_and_speed(names: list[str], *, run: Path, threads: int, rounds: int) -> dict[str, dict]:
    import torch

    from harvestcli.core.nn.checkpoint import export_weights, load_checkpoint, model_from_checkpoint
    from harvestcli.core.nn.modeling.model import count_parameters

    torch.set_num_threads(threads)
    tmp = Path(tempfile.mkdtemp(prefix="dasnet-table-"))
    nets, info = {}, {}
    for name in names:
        src = run / name / "weights" / "last.pt"
        mb = {}
        for half in (False, True):
            dst = tmp / f"{name}-{16 if half else 32}.pt"
            export_weights(src, dst, half=half)
            mb["fp16" if half else "fp32"] = dst.stat().st_size / 1e6
        net = model_from_checkpoint(load_checkpoint(src), path=src).eval().to(memory_format=torch.channels_last)
        nets[name] = net
        info[name] = {"params": count_parameters(net), "mb_fp32": mb["fp32"], "mb_fp16": mb["fp16"], "ms": []}
    x = torch.rand(1, 3, 480, 640).mul(255).contiguous(memory_format=torch.channels_last)
    with torch.inference_mode():
        for net in nets.values():  # warm-up
            net(x)
        for _ in range(rounds):
            for name, net in nets.items():
                t0 = time.perf_counter()
                net(x)
                info[name]["ms"].append((time.perf_counter() - t0) * 1e3)
    for v in info.values():
        v["ms"] = statistics.median(v["ms"])
    return info


# -- table --------------------------------------------------------------------------------------------------------

def fmt(v, digits: int = 3) -> str:
    return "—" if v is None else f"{v:.{digits}f}"


def table(rows: list[dict], *, args) -> str:
    freeze = int(round(args.epochs * 2 / 3))
    head = ("| model | variant | schedule | box F1 @0.5 | best F1 (conf) | AP50 | mask IoU | apple IoU | branch IoU "
            "| params (M) | MB fp32 / fp16 | ms per 640×480 |")
    lines = [head, "|" + "|".join(["---"] * 12) + "|"]
    for r in rows:
        seg, sem = r["segment"], r["semantic"]
        sched = r["schedule"] or f"joint, backbone frozen {freeze}/{args.epochs}"
        if r["schedule"] == "M2":
            sched = f"M2 ({freeze} det + {args.epochs - freeze} seg)"
        lines.append(
            f"| {r['model']} | {r['variant'] or '—'} | {sched} | {fmt(seg.get('f1'))} | "
            f"{fmt(seg.get('best_f1'))} ({fmt(seg.get('best_conf'), 2)}) | {fmt(seg.get('ap50'))} | "
            f"{fmt(seg.get('iou_mask'))}{'¹' if r['model'] == 'dasnet-v1' else ''} | {fmt(sem.get('iou_apple'))} | "
            f"{fmt(sem.get('iou_branch'))} | {r['params'] / 1e6:.2f} | {r['mb_fp32']:.1f} / {r['mb_fp16']:.1f} | "
            f"{r['ms']:.0f} |")
    lines.append("")
    lines.append("¹ DaSNet-v1 has no mask head: its instance masks are the semantic map's apple pixels inside each "
                 "box (first box by score claims a pixel).")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", type=Path, default=ROOT / "runs" / "dasnet-table")
    ap.add_argument("--data", type=Path, default=Path("/tmp/seg/run/synth"))
    ap.add_argument("--epochs", type=int, default=6)
    ap.add_argument("--train-frames", type=int, default=160)
    ap.add_argument("--val-frames", type=int, default=8)
    ap.add_argument("--test-frames", type=int, default=100)
    ap.add_argument("--imgsz", type=int, default=320)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--only", default="", help="comma-separated names: v1-A-M1 ... v1-C-M2, v2")
    args = ap.parse_args()
    os.environ["OMP_NUM_THREADS"] = str(args.threads)
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    run = args.run
    run.mkdir(parents=True, exist_ok=True)
    only = {s for s in args.only.split(",") if s}
    configs = [c for c in CONFIGS if not only or c[0] in only]
    t_start = time.monotonic()
    data = prepare_data(args, run)
    done = {}
    for name, model, variant, schedule in sorted(configs, key=lambda c: RUN_ORDER.index(c[0])):
        row = {"name": name, "model": model, "variant": variant, "schedule": schedule}
        row.update(train_one(name, model, variant, schedule, args=args, run=run, data=data))
        row.update(evaluate_one(name, model, run=run, data=data))
        row["train_metrics"] = json.loads((run / name / "metrics.json").read_text())
        done[name] = row
        print(f"{name}: box F1 {fmt(row['segment'].get('f1'))}, mask IoU {fmt(row['segment'].get('iou_mask'))}, "
              f"branch IoU {fmt(row['semantic'].get('iou_branch'))} ({time.monotonic() - t_start:.0f} s so far)",
              flush=True)
    rows = [done[c[0]] for c in configs]  # table order: v1 A/B/C x M1/M2, then v2
    speed = sizes_and_speed([r["name"] for r in rows], run=run, threads=args.threads, rounds=args.rounds)
    for r in rows:
        r.update(speed[r["name"]])
    md = table(rows, args=args)
    setting = (f"{args.train_frames} training frames (synth seed 1001), {args.val_frames} validation (seed 1002), "
               f"{args.test_frames} test (seed 1003), 640x480, medium occlusion; {args.epochs} epochs, batch 8, "
               f"imgsz {args.imgsz}, lr {args.lr}, seed 0, bf16 autocast, {args.threads} torch thread(s); LW-net "
               f"backbone from the bundled detector; scored: last epoch; speed: fp32 bare forward, batch 1, "
               f"{args.threads} thread(s), median of {args.rounds} alternating rounds")
    (run / "table.md").write_text(setting + "\n\n" + md + "\n")
    (run / "table.json").write_text(json.dumps({"setting": setting, "args": {k: str(v) for k, v in vars(args).items()},
                                                "rows": rows}, indent=1, default=str))
    print(setting)
    print(md)
    print(f"total wall time {time.monotonic() - t_start:.0f} s")


if __name__ == "__main__":
    main()
