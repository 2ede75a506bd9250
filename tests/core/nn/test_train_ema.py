"""--ema (a moving average of the weights, validated and saved) and --lr-schedule cos."""

from __future__ import annotations

import pytest
import torch

from harvestcli.core.errors import UsageError
from harvestcli.core.train.config import TrainConfig
from harvestcli.core.train.detector import train
from harvestcli.core.train.ema import WeightAverage, swapped_in
from harvestcli.core.train.schedule import COSINE_FLOOR, lr_at

TINY = dict(epochs=2, batch=2, imgsz=64, width=0.25, warmup_iters=2, threads=1, val_fraction=0.34, seed=1)


def test_average_follows_its_formula_and_ramps_up():
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(3, 2), torch.nn.BatchNorm1d(2))
    avg = WeightAverage(net, decay=0.9)
    start = {k: v.clone() for k, v in net.state_dict().items()}
    with torch.no_grad():
        net[0].weight.add_(1.0)
    net[1].num_batches_tracked += 5
    avg.update(net)
    d = min(0.9, 2 / 11)  # the ramp: (1 + n) / (10 + n) after the first update
    assert avg.current_decay() == pytest.approx(d)
    assert torch.allclose(avg.shadow["0.weight"], d * start["0.weight"] + (1 - d) * net[0].weight)
    assert int(avg.shadow["1.num_batches_tracked"]) == int(net[1].num_batches_tracked)  # integers copied
    for _ in range(200):
        avg.update(net)
    assert avg.current_decay() == 0.9  # the cap
    raw = {k: v.clone() for k, v in net.state_dict().items()}
    with swapped_in(net, avg) as judged:
        assert torch.equal(judged[0].weight, avg.shadow["0.weight"])
    assert all(torch.equal(v, raw[k]) for k, v in net.state_dict().items())  # the raw weights are back


def test_bad_decay_is_a_usage_error(tmp_path):
    with pytest.raises(UsageError, match="--ema"):
        TrainConfig(data=["x"], out=str(tmp_path), ema=1.0)
    with pytest.raises(UsageError, match="--lr-schedule"):
        TrainConfig(data=["x"], out=str(tmp_path), lr_schedule="step")


def test_cosine_schedule_runs_from_lr_to_its_floor():
    cfg = TrainConfig(data=["x"], out="o", epochs=10, lr=1e-3, lr_schedule="cos")
    lrs = [lr_at(cfg, epoch=e, step=10_000, warmup=0) for e in range(10)]
    assert lrs[0] == pytest.approx(1e-3) and lrs[-1] == pytest.approx(COSINE_FLOOR * 1e-3)
    assert all(a > b for a, b in zip(lrs, lrs[1:]))
    exp = TrainConfig(data=["x"], out="o", epochs=10, lr=1e-3)
    assert lr_at(exp, epoch=3, step=10_000, warmup=0) == pytest.approx(1e-3 * 0.9 ** 3)  # the default unchanged


def _state(path):
    return torch.load(path, map_location="cpu", weights_only=True)


def test_ema_run_saves_the_average_and_resumes_bit_exact(tmp_path, tiny_dataset):
    cfg = dict(TINY, ema=0.9, lr_schedule="cos")
    straight, part = tmp_path / "straight", tmp_path / "part"
    train(TrainConfig(data=[str(tiny_dataset)], out=str(straight), **cfg))
    train(TrainConfig(data=[str(tiny_dataset)], out=str(part), **{**cfg, "epochs": 1}))
    train(TrainConfig(data=[str(tiny_dataset)], out=str(part), **cfg), resume=True)
    a, b = _state(straight / "weights" / "last.pt"), _state(part / "weights" / "last.pt")
    assert a["ema_updates"] == b["ema_updates"] == a["step"] > 0
    for key in ("model", "train_weights"):
        for k, v in a[key].items():
            assert torch.equal(v, b[key][k]), (key, k)
    # last.pt's model is the average, not the weights the optimiser stepped
    assert any(not torch.equal(v, a["train_weights"][k]) for k, v in a["model"].items() if v.is_floating_point())
    # best.pt holds the average of its epoch, the weights a detector loads
    best = _state(straight / "weights" / "best.pt")
    assert any(not torch.equal(v, best["train_weights"][k]) for k, v in best["model"].items()
               if v.is_floating_point())


def test_a_run_without_validation_keeps_its_last_epoch_as_best(tmp_path, tiny_dataset):
    """--val-fraction 0 (train on every image, as a final run on train + validation photos does): nothing to
    choose an epoch by, so best.pt is the last epoch, not the first."""
    out = tmp_path / "all"
    summary = train(TrainConfig(data=[str(tiny_dataset)], out=str(out), **{**TINY, "val_fraction": 0.0}))
    assert summary["val_images"] == 0 and summary["best_epoch"] == 2
    assert _state(out / "weights" / "best.pt")["epoch"] == 2
