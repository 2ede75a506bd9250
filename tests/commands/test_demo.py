"""harvest demo: the bundled samples through harvest run; clear failures when samples or weights are missing."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

pytest.importorskip("torch")

from tests.commands.test_segment import tiny_segmenter  # noqa: E402


def _bundled_weights() -> Path:
    from harvestcli.commands.segment import default_weights

    return default_weights()


@pytest.mark.skipif(not _bundled_weights().is_file(),
                    reason="the bundled segmenter (harvestcli/data/dasnet_v2_lwnet.pt) is not in this checkout yet")
def test_demo_end_to_end_with_the_bundled_weights(run_cli, tmp_path):
    out = tmp_path / "demo"
    code, stdout, stderr = run_cli("demo", "--out", out, "--no-progress")
    assert code == 0, stderr
    report = out / "report.html"
    assert report.is_file() and report.resolve().as_uri() in stdout
    assert "data:image/jpeg;base64," in report.read_text(encoding="utf-8")


@pytest.fixture
def small_samples(tmp_path, monkeypatch) -> Path:
    """A samples/ folder laid out like the repository's, with 2 small frames, and tiny weights as the bundled ones."""
    from harvestcli.core.synth import SynthConfig, run_synth

    root = tmp_path / "samples"
    run_synth(SynthConfig(frames=2, seed=4, width=160, height=120, distance_m=(0.4, 0.6)), root / "synth")
    shutil.copy(root / "synth" / "robot.yaml", root / "robot.yaml")
    weights = tiny_segmenter(tmp_path / "tiny.pt")
    monkeypatch.setattr("harvestcli.commands.demo.samples_dir", lambda: root)
    monkeypatch.setattr("harvestcli.commands.segment.default_weights", lambda: weights)
    return root


def test_demo_runs_on_the_samples_and_prints_the_report(run_cli, small_samples, tmp_path):
    out = tmp_path / "demo"
    code, stdout, stderr = run_cli("demo", "--out", out, "--no-progress", "--device", "cpu")
    assert code == 0, stderr
    assert "harvest run" in stdout.splitlines()[0]
    last = stdout.strip().splitlines()[-1]
    assert last.startswith("open the report: file://") and last.endswith("report.html")
    assert (out / "report.html").is_file() and (out / "plan.json").is_file()


def test_demo_without_samples_is_a_clear_error(run_cli, tmp_path, monkeypatch):
    monkeypatch.setattr("harvestcli.commands.demo.samples_dir", lambda: tmp_path / "site-packages" / "samples")
    code, _, stderr = run_cli("demo", "--out", tmp_path / "demo")
    assert code == 3
    assert "bundled samples" in stderr and "Traceback" not in stderr


def test_demo_without_bundled_weights_is_a_clear_error(run_cli, small_samples, tmp_path, monkeypatch):
    monkeypatch.setattr("harvestcli.commands.segment.default_weights", lambda: tmp_path / "data" / "dasnet_v2_lwnet.pt")
    code, _, stderr = run_cli("demo", "--out", tmp_path / "demo", "--no-progress")
    assert code == 3 and "dasnet_v2_lwnet.pt" in stderr and "not installed" in stderr


def test_demo_takes_other_weights(run_cli, small_samples, tmp_path, monkeypatch):
    weights = tiny_segmenter(tmp_path / "other.pt", seed=1)
    monkeypatch.setattr("harvestcli.commands.segment.default_weights", lambda: tmp_path / "missing.pt")
    code, stdout, stderr = run_cli("demo", "--out", tmp_path / "demo", "--weights", weights, "--no-progress", "--json")
    assert code == 0, stderr
    import json

    s = json.loads(stdout.strip().splitlines()[-1])
    assert s["weights"] == str(weights) and Path(s["report"]).is_file()
