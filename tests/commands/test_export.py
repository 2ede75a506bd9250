"""harvest export: ONNX file with dynamic shapes and PyTorch/onnxruntime parity (skipped without onnxruntime)."""

from __future__ import annotations

import json

import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("onnxruntime")

from tests.commands.test_detect import tiny_checkpoint  # noqa: E402


def test_export_onnx_parity(run_cli, tmp_path):
    weights = tiny_checkpoint(tmp_path / "tiny.pt")
    out = tmp_path / "m" / "tiny.onnx"
    code, stdout, err = run_cli("export", "--weights", weights, "--format", "onnx", "--out", out, "--imgsz", "128",
                                "--json")
    assert code == 0, err
    s = json.loads(stdout.strip().splitlines()[-1])
    assert out.is_file() and s["onnx"] == str(out) and s["outputs"] == ["p3", "p4", "p5"]
    assert s["max_abs_diff"] is not None and s["max_abs_diff"] < 1e-3
    assert [p["input"] for p in s["parity"]] == [[2, 3, 128, 128], [2, 3, 96, 128]]  # dynamic height/width
    if s["metadata"]:
        from harvestcli.core.detect.onnx_export import model_config_from_onnx

        assert model_config_from_onnx(out)["backbone"] == "lwnet"


def test_export_rejects_bad_input(run_cli, tmp_path):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"nope")
    code, _, err = run_cli("export", "--weights", bad, "--out", tmp_path / "x.onnx")
    assert code == 3 and "bad.pt" in err
    code, _, err = run_cli("export", "--weights", bad, "--format", "tflite", "--out", tmp_path / "x.onnx")
    assert code == 2 and "onnx" in err
    assert not (tmp_path / "x.onnx").exists()
