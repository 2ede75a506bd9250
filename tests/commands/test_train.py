from __future__ import annotations

import json

import pytest

from tests.conftest import tiny_disc_coco as _tiny  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # tests/conftest.py


def test_train_one_epoch_writes_run(tmp_path, run_cli):
    data = _tiny(tmp_path / "d")
    out = tmp_path / "run"
    code, stdout, stderr = run_cli("train", data, "--val", data, "--out", out, "--epochs", "1", "--batch", "2",
                                   "--imgsz", "64", "--width", "0.25", "--device", "cpu", "--keep-epochs", "--json")
    assert code == 0, stderr
    summary = json.loads(stdout.strip().splitlines()[-1])
    assert summary["epochs"] == 1 and summary["best_epoch"] == 1
    for f in ("weights/best.pt", "weights/last.pt", "weights/epoch001.pt", "metrics.csv", "metrics.json", "args.yaml"):
        assert (out / f).is_file(), f
    assert (out / "metrics.csv").read_text().splitlines()[0].startswith("epoch,lr,loss")
    assert "epoch 1/1" in stderr
    # resume past the end extends the run
    code, stdout, stderr = run_cli("train", data, "--out", out, "--epochs", "2", "--batch", "2", "--imgsz", "64",
                                   "--width", "0.25", "--resume", "--json", "--no-progress")
    assert code == 0, stderr
    assert json.loads(stdout.strip().splitlines()[-1])["epochs"] == 2
    assert len((out / "metrics.csv").read_text().splitlines()) == 3


def test_train_with_mosaic(tmp_path, run_cli):
    data = _tiny(tmp_path / "d")
    out = tmp_path / "run"
    code, stdout, stderr = run_cli("train", data, "--val", data, "--out", out, "--epochs", "2", "--batch", "2",
                                   "--imgsz", "64", "--width", "0.25", "--device", "cpu", "--mosaic", "1",
                                   "--close-mosaic", "1", "--init", "none", "--json", "--no-progress")
    assert code == 0, stderr
    assert json.loads(stdout.strip().splitlines()[-1])["epochs"] == 2
    assert "mosaic: 1.0" in (out / "args.yaml").read_text()


def test_train_rejects_bad_input(tmp_path, run_cli):
    data = _tiny(tmp_path / "d", n=2)
    code, _, err = run_cli("train", data, "--out", tmp_path / "r", "--model", "dasnet-v9")
    assert code == 2 and "--model" in err
    code, _, err = run_cli("train", tmp_path / "missing.json", "--out", tmp_path / "r")
    assert code == 3 and "missing.json" in err
    code, _, err = run_cli("train", data, "--out", tmp_path / "r", "--lr-schedule", "step")
    assert code == 2 and "--lr-schedule" in err and len(err.strip().splitlines()) == 1
    code, _, err = run_cli("train", data, "--out", tmp_path / "r", "--ema", "1.5")
    assert code == 2 and "--ema" in err
    code, _, err = run_cli("train", data, "--out", tmp_path / "r", "--model", "dasnet-v2", "--mosaic", "0.5")
    assert code == 2 and "--mosaic" in err and len(err.strip().splitlines()) == 1
    (tmp_path / "r2" / "weights").mkdir(parents=True)
    (tmp_path / "r2" / "weights" / "last.pt").write_bytes(b"garbage")
    code, _, err = run_cli("train", data, "--out", tmp_path / "r2", "--resume")
    assert code == 3 and "last.pt" in err and "not a harvestcli checkpoint" in err


def test_train_refuses_boxes_it_would_drop_and_sizes_that_are_not_the_files(tmp_path, run_cli):
    data = _tiny(tmp_path / "d", n=2)
    d = json.loads(data.read_text())
    d["categories"] = [{"id": 5, "name": "apple"}]  # apples, but not under SPEC's id 1: all would be left out
    for a in d["annotations"]:
        a["category_id"] = 5
    (tmp_path / "d" / "cat5.json").write_text(json.dumps(d))
    code, _, err = run_cli("train", tmp_path / "d" / "cat5.json", "--out", tmp_path / "r", "--epochs", "1")
    assert code == 3 and "cat5.json" in err and "no box of category 1" in err and "5 (apple)" in err
    d = json.loads(data.read_text())
    d["images"][0]["width"] = 128  # the boxes would be read in pixels the file does not have
    (tmp_path / "d" / "wh.json").write_text(json.dumps(d))
    code, _, err = run_cli("train", tmp_path / "d" / "wh.json", "--out", tmp_path / "r", "--epochs", "1")
    assert code == 3 and "declared 128x64 but the file is 64x64" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "r" / "weights").exists()


def test_train_mask_only_refuses_what_it_cannot_use(tmp_path, run_cli):
    data = _tiny(tmp_path / "d", n=2)
    code, _, err = run_cli("train", data, "--out", tmp_path / "r", "--model", "dasnet-v2", "--mask-only")
    assert code == 2 and "--init" in err
    code, _, err = run_cli("train", data, "--out", tmp_path / "r", "--model", "dasnet-v2", "--mask-only",
                           "--init", tmp_path / "w.pt", "--freeze-epochs", "2")
    assert code == 2 and "--freeze-epochs" in err
    code, _, err = run_cli("train", data, "--out", tmp_path / "r", "--mask-lovasz", "1")
    assert code == 2 and "dasnet-v2" in err
