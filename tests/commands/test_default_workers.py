"""Every `--workers` defaults to all the cores this process may use (issue #27), one helper for all."""

from __future__ import annotations

import json
import os
import re

import numpy as np
import pytest

from harvestcli.core.cores import usable_cores

SYNTH = ("--frames", "2", "--size", "96x72", "--seed", "3", "--distance", "0.4-0.9", "--no-progress")


@pytest.fixture(params=[1, 2, 16])
def cores(request, monkeypatch):
    """This thread's CPU affinity set to N cores (1, 2: for real where the machine has them; 16: mocked)."""
    n = request.param
    if n == 16:
        monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(range(16)))
        yield n
        return
    have = sorted(os.sched_getaffinity(0))
    if len(have) < n:
        pytest.skip(f"needs {n} usable cores, this process has {len(have)}")
    os.sched_setaffinity(0, have[:n])
    try:
        yield n
    finally:
        os.sched_setaffinity(0, have)


def test_usable_cores_is_the_affinity_and_falls_back_to_cpu_count(cores, monkeypatch):
    assert usable_cores() == cores

    def no_affinity(pid):
        raise AttributeError("sched_getaffinity")

    monkeypatch.setattr(os, "sched_getaffinity", no_affinity)
    monkeypatch.setattr(os, "cpu_count", lambda: 5)
    assert usable_cores() == 5


def test_synth_label_and_train_default_to_the_usable_cores(cores, run_cli, tmp_path, monkeypatch):
    import cv2

    import harvestcli.core.label.parallel as parallel
    import harvestcli.core.train.detector as nn_train

    code, stdout, err = run_cli("synth", "--out", tmp_path / "s", "--frames", "1", "--size", "64x48", "--json",
                                "--no-progress")
    assert code == 0, err
    assert json.loads(stdout.splitlines()[-1])["workers"] == cores

    seen = {}
    label_frames = parallel.label_frames

    def one_process(frames, *, workers, **kw):  # the default reaches the labeller; label here on one
        seen["label"] = workers
        return label_frames(frames, workers=1, **kw)

    monkeypatch.setattr(parallel, "label_frames", one_process)
    (tmp_path / "img").mkdir()
    cv2.imwrite(str(tmp_path / "img" / "a.png"), np.full((48, 64, 3), 90, np.uint8))
    code, stdout, err = run_cli("label", tmp_path / "img", "--out", tmp_path / "l", "--no-filter", "--json",
                                "--no-progress")
    assert code == 0, err
    assert seen["label"] == cores and json.loads(stdout.splitlines()[-1])["workers"] == cores

    def fake_train(config, **kw):
        seen["train"] = config.workers
        return {"out": config.out, "epochs": 1, "best_epoch": 1, "best_f1": None}

    monkeypatch.setattr(nn_train, "train", fake_train)
    code, _, err = run_cli("train", tmp_path / "s" / "annotations.json", "--out", tmp_path / "t", "--no-progress")
    assert code == 0, err
    assert seen["train"] == cores
    code, _, err = run_cli("train", tmp_path / "s" / "annotations.json", "--out", tmp_path / "t0", "--workers", "0")
    assert code == 0 and seen["train"] == 0  # 0 (load in the training process) stays possible


def test_help_says_the_default_is_all_usable_cores(run_cli):
    for command in ("synth", "label", "train"):
        code, out, _ = run_cli(command, "--help")
        assert code == 0
        text = " ".join(re.sub("[│╭╮╰╯─]", " ", out).split())  # rich's panels drawn around the wrapped help
        assert re.search(r"--workers .*\[default: \(all usable cores\)\]", text), command


def test_synth_files_do_not_depend_on_the_default_worker_count(run_cli, tmp_path, monkeypatch):
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1, 2})
    files = {}
    for name, extra in (("one", ("--workers", "1")), ("default", ())):
        code, stdout, err = run_cli("synth", "--out", tmp_path / name, *SYNTH, *extra, "--json")
        assert code == 0, err
        assert json.loads(stdout.splitlines()[-1])["workers"] == (1 if extra else 3)
        root = tmp_path / name
        files[name] = {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}
    assert files["one"] == files["default"]
