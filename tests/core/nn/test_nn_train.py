"""Training: a tiny model overfits; resume equals an uninterrupted run; checkpoints; torchrun/gloo."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from harvestcli.core.errors import InputError, UsageError
from harvestcli.core.nn.checkpoint import export_weights, load_checkpoint, load_model
from harvestcli.core.train.config import TrainConfig
from harvestcli.core.train.detector import train

TINY = dict(epochs=2, batch=2, imgsz=64, width=0.25, warmup_iters=2, threads=1, val_fraction=0.34, seed=1)


def test_tiny_model_overfits(tmp_path, make_dataset):
    """Loss, targets and decoding agree: a handful of synthetic images are learnt to F1 >= 0.9."""
    from harvestcli.core.io.formats import load_dataset
    from harvestcli.core.metrics import evaluate_detection
    from harvestcli.core.nn.data.detection import TrainDataset, collate, samples_from_dataset
    from harvestcli.core.nn.inference import predict_samples, predictions_dataset
    from harvestcli.core.nn.losses.detection import LossConfig, yolo_loss
    from harvestcli.core.nn.modeling.model import ModelConfig, build_model

    ds = load_dataset(make_dataset(tmp_path / "d", n=4, size=64, seed=2))
    samples = samples_from_dataset(ds, category_ids=[1])
    imgs, targets = collate([TrainDataset(samples, imgsz=64, seed=0, augment_images=False)[i] for i in range(4)])
    cfg = ModelConfig(width=0.5, anchors=[[[6, 6], [9, 9]], [[12, 12], [16, 16]], [[24, 24], [32, 32]]])
    torch.manual_seed(0)
    model = build_model(cfg)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    x = imgs.float()
    for _ in range(100):
        loss, _ = yolo_loss(model(x), targets, anchors=cfg.anchors, strides=cfg.strides, config=LossConfig())
        opt.zero_grad()
        loss.backward()
        opt.step()
    dets = predict_samples(model, samples, config=cfg, imgsz=64, conf_thr=0.01)
    ev = evaluate_detection(ds, predictions_dataset(ds, samples, dets, category_ids=[1]), conf_thr=0.5)
    assert ev.metrics["f1"] >= 0.9, ev.metrics


def _state(path: Path) -> dict:
    return torch.load(path, map_location="cpu", weights_only=True)


def test_resume_is_bit_exact(tmp_path, tiny_dataset):
    straight = tmp_path / "straight"
    train(TrainConfig(data=[str(tiny_dataset)], out=str(straight), **TINY))
    part = tmp_path / "part"
    train(TrainConfig(data=[str(tiny_dataset)], out=str(part), **{**TINY, "epochs": 1}))
    assert _state(part / "weights" / "last.pt")["epoch"] == 1
    train(TrainConfig(data=[str(tiny_dataset)], out=str(part), **TINY), resume=True)
    a, b = _state(straight / "weights" / "last.pt"), _state(part / "weights" / "last.pt")
    assert a["epoch"] == b["epoch"] == 2 and a["step"] == b["step"]
    for k, v in a["model"].items():
        assert torch.equal(v, b["model"][k]), k
    for pid, st in a["optimizer"]["state"].items():
        for k, v in st.items():
            assert torch.equal(v, b["optimizer"]["state"][pid][k]), (pid, k)
    rows_a = (straight / "metrics.csv").read_text().splitlines()
    rows_b = (part / "metrics.csv").read_text().splitlines()
    strip = lambda rows: [",".join(r.split(",")[:-2]) for r in rows]  # noqa: E731 - drop the timing columns
    assert len(rows_a) == 3 and strip(rows_a) == strip(rows_b)
    for f in ("args.yaml", "metrics.json", "weights/best.pt"):
        assert (straight / f).is_file()
    m = json.loads((straight / "metrics.json").read_text())
    assert {"f1", "precision", "recall", "ap50", "best_epoch", "iou_thr", "conf_thr"} <= set(m)


def test_keep_epochs_keeps_every_epochs_weights(tmp_path, tiny_dataset):
    """--keep-epochs: weights/epochNNN.pt of every epoch, each the state that epoch ended with (the last one equals
    last.pt); without it only best.pt and last.pt."""
    from harvestcli.core.train.run_folder import epoch_weights_path

    kept, plain = tmp_path / "kept", tmp_path / "plain"
    train(TrainConfig(data=[str(tiny_dataset)], out=str(kept), keep_epochs=True, **TINY))
    train(TrainConfig(data=[str(tiny_dataset)], out=str(plain), **TINY))
    assert sorted(p.name for p in (kept / "weights").glob("epoch*.pt")) == ["epoch001.pt", "epoch002.pt"]
    assert epoch_weights_path(kept, 2) == kept / "weights" / "epoch002.pt"
    assert not list((plain / "weights").glob("epoch*.pt"))
    first, second, last = (_state(kept / "weights" / f) for f in ("epoch001.pt", "epoch002.pt", "last.pt"))
    assert first["epoch"] == 1 and second["epoch"] == 2
    assert all(torch.equal(v, last["model"][k]) for k, v in second["model"].items())
    assert not all(torch.equal(v, second["model"][k]) for k, v in first["model"].items())
    model, _ = load_model(kept / "weights" / "epoch001.pt")  # a checkpoint like the others
    assert not model.training


def test_checkpoints_load_and_reject_foreign_files(tmp_path, tiny_dataset):
    run = tmp_path / "run"
    train(TrainConfig(data=[str(tiny_dataset)], out=str(run), **{**TINY, "epochs": 1}))
    model, cfg = load_model(run / "weights" / "best.pt")
    assert not model.training and cfg.width == 0.25 and len(cfg.anchors) == 3
    small = tmp_path / "w16.pt"
    export_weights(run / "weights" / "best.pt", small, half=True, meta={"note": "test"})
    ck = load_checkpoint(small)
    assert ck["dtype"] == "float16" and all(v.dtype != torch.float32 for v in ck["model"].values())
    m16, _ = load_model(small)
    assert next(m16.parameters()).dtype == torch.float32
    x = torch.rand(1, 3, 64, 64) * 255
    with torch.no_grad():
        a, b = model(x), m16(x)
    assert all(torch.allclose(u, v, atol=0.05) for u, v in zip(a, b))
    (tmp_path / "junk.pt").write_bytes(b"\x00not torch")
    with pytest.raises(InputError, match="junk.pt.*not a harvestcli checkpoint"):
        load_checkpoint(tmp_path / "junk.pt")
    torch.save({"conv.weight": torch.zeros(1)}, tmp_path / "bare.pt")
    with pytest.raises(InputError, match="bare.pt.*not a harvestcli checkpoint") as err:
        load_checkpoint(tmp_path / "bare.pt")
    assert err.value.exit_code == 3
    with pytest.raises(InputError, match="nothing to resume"):
        train(TrainConfig(data=[str(tiny_dataset)], out=str(tmp_path / "empty"), **TINY), resume=True)


def test_config_rejects_unknown_choices(tiny_dataset):
    with pytest.raises(UsageError, match="--model"):
        TrainConfig(data=[str(tiny_dataset)], out="x", model="dasnet-v3")
    with pytest.raises(UsageError, match="backbone"):
        TrainConfig(data=[str(tiny_dataset)], out="x", backbone="vgg16")


@pytest.mark.slow
def test_torchrun_two_cpu_processes(tmp_path, tiny_dataset):
    out = tmp_path / "ddp"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(Path(__file__).resolve().parents[3])}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2", "-m",
           "harvestcli", "train", str(tiny_dataset), "--out", str(out), "--epochs", "1", "--batch", "2",
           "--imgsz", "64", "--width", "0.25", "--device", "cpu", "--threads", "1", "--json"]
    r = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    assert summary["world_size"] == 2 and (out / "weights" / "last.pt").is_file()
    assert (out / "metrics.csv").read_text().count("\n") == 2


def test_shift_objectness_moves_scores_only(tmp_path, tiny_dataset):
    from harvestcli.core.nn.release import shift_objectness

    run = tmp_path / "run"
    train(TrainConfig(data=[str(tiny_dataset)], out=str(run), **{**TINY, "epochs": 1}))
    shift_objectness(run / "weights" / "last.pt", tmp_path / "shifted.pt", offset=0.5)
    a, _ = load_model(run / "weights" / "last.pt")
    b, _ = load_model(tmp_path / "shifted.pt")
    x = torch.rand(1, 3, 64, 64) * 255
    with torch.no_grad():
        for ra, rb in zip(a(x), b(x)):
            d = (rb - ra).view(1, 2, 6, *ra.shape[-2:])
            assert torch.allclose(d[:, :, 4], torch.full_like(d[:, :, 4], 0.5), atol=1e-5)
            assert torch.equal(d[:, :, :4], torch.zeros_like(d[:, :, :4]))


def test_init_warm_starts_a_dasnet_from_a_detector_checkpoint(tmp_path, tiny_dataset):
    """--init copies every tensor the two models share (backbone, neck, detection head) and takes the detector's
    anchors: after one epoch at lr 0 (Adam then leaves the weights as they started) the shared tensors equal the
    detector's, and the DaSNet's own heads exist besides."""
    det = tmp_path / "det"
    train(TrainConfig(data=[str(tiny_dataset)], out=str(det), **{**TINY, "epochs": 1}))
    src = _state(det / "weights" / "last.pt")
    seg = tmp_path / "seg"
    train(TrainConfig(data=[str(tiny_dataset)], out=str(seg), model="dasnet-v2", init=str(det / "weights" / "last.pt"),
                      **{**TINY, "epochs": 1, "lr": 0.0}))
    got = _state(seg / "weights" / "last.pt")
    assert got["model_config"] and json.loads(got["model_config"])["anchors"] == json.loads(src["model_config"])["anchors"]
    shared = [k for k in src["model"] if k in got["model"] and not k.endswith("num_batches_tracked")
              and "running_" not in k]  # batch-norm statistics still move in train mode at lr 0
    assert len(shared) > 100 and any(k.startswith("head.") for k in shared)
    for k in shared:
        assert torch.equal(src["model"][k].float(), got["model"][k].float()), k
    assert {k.split(".")[0] for k in got["model"]} - {k.split(".")[0] for k in src["model"]} >= {"mask_decoder", "branch_head"}


def test_init_rejects_another_backbone_and_pretrained_together(tmp_path, tiny_dataset):
    det = tmp_path / "det"
    train(TrainConfig(data=[str(tiny_dataset)], out=str(det), **{**TINY, "epochs": 1}))
    w = str(det / "weights" / "last.pt")
    with pytest.raises(InputError, match="cannot start from it"):
        train(TrainConfig(data=[str(tiny_dataset)], out=str(tmp_path / "x"), init=w, **{**TINY, "width": 0.5}))
    with pytest.raises(UsageError, match="not both"):
        TrainConfig(data=[str(tiny_dataset)], out=str(tmp_path / "y"), init=w, pretrained=w)


def test_resume_of_an_init_run_needs_no_init_file(tmp_path, tiny_dataset):
    det = tmp_path / "det"
    train(TrainConfig(data=[str(tiny_dataset)], out=str(det), **{**TINY, "epochs": 1}))
    init = tmp_path / "init.pt"
    (det / "weights" / "last.pt").rename(init)
    seg = tmp_path / "seg"
    cfg = dict(data=[str(tiny_dataset)], out=str(seg), model="dasnet-v2", init=str(init), **{**TINY, "epochs": 1})
    train(TrainConfig(**cfg))
    anchors = json.loads(_state(seg / "weights" / "last.pt")["model_config"])["anchors"]
    init.unlink()
    events = []
    train(TrainConfig(**{**cfg, "epochs": 2}), resume=True, callback=events.append)
    got = _state(seg / "weights" / "last.pt")
    assert got["epoch"] == 2 and json.loads(got["model_config"])["anchors"] == anchors
    assert not [e for e in events if e["event"] == "init"]
