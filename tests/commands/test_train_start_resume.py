"""`harvest train` for a user's few photos (issue #28 items 2-4): the default start is the bundled weights with a
warm-up scaled to the run, every training size works, and --resume keeps the run's settings."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

import harvestcli
from tests.conftest import tiny_disc_coco as _tiny  # noqa: E402

SMALL = ["--batch", "2", "--imgsz", "64", "--device", "cpu", "--threads", "1", "--workers", "0", "--no-progress"]


pytestmark = pytest.mark.usefixtures("one_torch_thread")  # tests/conftest.py


def bundled_weights(name: str) -> Path:
    return Path(harvestcli.__file__).resolve().parent / "data" / name


def _args(run) -> dict:
    return yaml.safe_load((run / "args.yaml").read_text())


def test_default_init_is_the_bundled_detector(tmp_path, run_cli):
    if not bundled_weights("lednet_lwnet.pt").is_file():
        pytest.skip("no bundled detector in this install")
    data = _tiny(tmp_path / "d", n=2)
    code, _, err = run_cli("train", data, "--val", data, "--out", tmp_path / "r", "--epochs", "1", *SMALL[:-1])
    assert code == 0, err
    assert _args(tmp_path / "r")["init"] == str(bundled_weights("lednet_lwnet.pt"))
    assert "warm start:" in err and "lednet_lwnet.pt" in err
    code, _, err = run_cli("train", data, "--val", data, "--out", tmp_path / "s", "--epochs", "1", "--width", "0.25",
                           "--init", "none", *SMALL[:-1])
    assert code == 0, err
    assert _args(tmp_path / "s")["init"] == "none" and "warm start" not in err


def test_init_resolution():
    from harvestcli.core.errors import UsageError
    from harvestcli.core.train.config import TrainConfig, resolve_init

    def init(**kw) -> str:
        return resolve_init(TrainConfig(data=["x.json"], out="o", **kw))

    if bundled_weights("dasnet_v2_lwnet.pt").is_file():
        assert init(model="dasnet-v2") == init(model="dasnet-v2", init="bundled") == str(
            bundled_weights("dasnet_v2_lwnet.pt"))
        assert init(model="dasnet-v1", init="bundled") == str(bundled_weights("lednet_lwnet.pt"))
    # from scratch: other designs than the bundle's, --pretrained, or asked for
    for kw in ({"width": 0.5}, {"backbone": "resnet18"}, {"model": "dasnet-v1"}, {"pretrained": "bb.pt"},
               {"init": "none"}):
        assert init(**kw) == "none", kw
    assert init(init="runs/a/weights/best.pt") == "runs/a/weights/best.pt"
    with pytest.raises(UsageError, match="--pretrained"):
        init(init="bundled", pretrained="bb.pt")


def test_warmup_scales_to_a_small_run(tmp_path):
    """A fixed 100-step warm-up is 50 epochs of 2 batches: the learning rate must reach --lr within a few epochs
    (and at once in a run too short to warm up)."""
    from harvestcli.core.train.config import TrainConfig
    from harvestcli.core.train.detector import train

    data = _tiny(tmp_path / "d", n=4)
    run = tmp_path / "r"
    # (width 0.25: from scratch, as no bundle has that width)
    train(TrainConfig(data=[str(data)], val=[str(data)], out=str(run), epochs=2, batch=2, imgsz=64, width=0.25,
                      threads=1, device="cpu"))
    lrs = [float(line.split(",")[1]) for line in (run / "metrics.csv").read_text().splitlines()[1:]]
    assert lrs == pytest.approx([1e-3, 0.9e-3])


def test_warmup_length():
    from harvestcli.core.train.config import TrainConfig
    from harvestcli.core.train.schedule import lr_at, warmup_steps

    cfg = TrainConfig(data=["x.json"], out="o", epochs=30)
    n = warmup_steps(cfg, batches=2)  # 3 epochs at most
    assert 0 < n <= 6 and lr_at(cfg, epoch=2, step=5, warmup=n) == pytest.approx(cfg.lr * cfg.lr_decay ** 2)
    assert warmup_steps(cfg, batches=1000) == cfg.warmup_iters  # a large run keeps warmup_iters
    assert warmup_steps(TrainConfig(data=["x.json"], out="o", epochs=2), batches=2) == 0


def test_train_at_the_crop_minimum_size(tmp_path, run_cli):
    """--imgsz 160 is the crop minimum: seed 155 draws, for the first 240 px image, a repeated crop whose side
    rounded past the first crop's (ValueError: high - low < 0 before the clamp)."""
    data = _tiny(tmp_path / "d", n=2, size=240)
    code, _, err = run_cli("train", data, "--val", data, "--out", tmp_path / "r", "--epochs", "1", "--width", "0.25",
                           "--init", "none", "--seed", "155", "--batch", "2", "--imgsz", "160", "--device", "cpu",
                           "--no-progress")
    assert code == 0, err


def test_resume_keeps_the_run_settings(tmp_path, run_cli):
    data = _tiny(tmp_path / "d", n=2)
    run = tmp_path / "r"
    code, _, err = run_cli("train", data, "--val", data, "--out", run, "--epochs", "1", "--width", "0.25",
                           "--init", "none", "--lr", "5e-4", "--seed", "3", *SMALL)
    assert code == 0, err
    # nothing but --epochs given again: the rest is the run's (no dataset needed either)
    code, out, err = run_cli("train", "--out", run, "--resume", "--epochs", "2", "--json", *SMALL)
    assert code == 0, err
    assert "resume: epochs 1 -> 2" in err and "lr" not in err.replace("resume: epochs", "")
    assert json.loads(out.strip().splitlines()[-1])["epochs"] == 2
    a = _args(run)
    assert (a["epochs"], a["lr"], a["width"], a["seed"], a["init"]) == (2, 5e-4, 0.25, 3, "none")
    # no --epochs: the saved 2, not the default 30 (nothing left to train); a change is printed, one line each
    code, out, err = run_cli("train", data, "--out", run, "--resume", "--lr", "1e-4", "--json", "--no-progress")
    assert code == 0, err
    assert json.loads(out.strip().splitlines()[-1])["epochs"] == 2
    assert [ln for ln in err.splitlines() if ln.startswith("resume:")] == ["resume: lr 0.0005 -> 0.0001"]
    assert len((run / "metrics.csv").read_text().splitlines()) == 3 and _args(run)["lr"] == 1e-4
    # the network's design cannot change; --epochs cannot go below the epochs done
    code, _, err = run_cli("train", "--out", run, "--resume", "--width", "0.5")
    assert code == 2 and "--width" in err
    code, _, err = run_cli("train", "--out", run, "--resume", "--epochs", "1")
    assert code == 2 and "2 epochs" in err
