"""ONNX export of a harvestcli detector with an output-parity check against PyTorch.

The graph is the model alone: input `images` (B, 3, H, W) float RGB in 0..255 (normalisation is inside), outputs
the raw head maps `p3`, `p4`, `p5` (B, A*(5+C), H/s, W/s) for strides 8, 16, 32, with batch, height and width
dynamic. Decoding and NMS stay outside (`nn.postprocess` documents the box parameterisation); the model config
(anchors, strides, category ids, ...) is stored in the file's metadata as `harvestcli_model_config` when the
`onnx` package is installed. The parity check runs onnxruntime (`pip install 'harvestcli[export]'`) on random
inputs and reports the largest absolute difference of the raw outputs.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from harvestcli.core.errors import HarvestError, ModelError, UsageError

FORMATS = ("onnx",)
OPSET = 17
OUTPUT_NAMES = ("p3", "p4", "p5")
INSTALL_HINT = "pip install 'harvestcli[export]' (from a clone: pip install -e '.[export]')"


def _have(module: str) -> bool:
    import importlib.util

    return importlib.util.find_spec(module) is not None


def export_onnx(weights: str | Path, out: str | Path, *, imgsz: int | None = None, opset: int = OPSET,
                check: bool = True, seed: int = 0) -> dict[str, Any]:
    """Write `out` (atomically) from the checkpoint `weights`; returns a JSON-able report with the parity
    figures (`max_abs_diff` per output and overall, None with `parity_skipped` when onnxruntime is absent)."""
    import torch

    from harvestcli.core.atomic import atomic_path
    from harvestcli.core.detect.predictor import DEFAULT_IMGSZ, checkpoint_imgsz
    from harvestcli.core.nn.checkpoint import load_checkpoint, model_from_checkpoint

    if imgsz is not None and (imgsz < 32 or imgsz % 32):
        raise UsageError(f"--imgsz must be a positive multiple of 32, got {imgsz}")
    ckpt = load_checkpoint(weights)
    if ckpt["model_config"].model != "lednet":
        raise UsageError(f"{weights}: ONNX export covers LedNet detectors; {ckpt['model_config'].model} "
                         "(masks, semantic head) is not exportable yet")
    if not _have("onnx"):  # torch's exporter needs it, and says only "Module onnx is not installed!"
        raise HarvestError(f"ONNX export needs the onnx package: {INSTALL_HINT}")
    model = model_from_checkpoint(ckpt, path=weights).eval()
    size = int(imgsz or checkpoint_imgsz(ckpt) or DEFAULT_IMGSZ)
    gen = torch.Generator().manual_seed(seed)
    example = torch.rand(1, 3, size, size, generator=gen) * 255
    out = Path(out)
    with atomic_path(out) as tmp:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                torch.onnx.export(
                    model, (example,), str(tmp), dynamo=False, opset_version=opset, input_names=["images"],
                    output_names=list(OUTPUT_NAMES), do_constant_folding=True,
                    dynamic_axes={"images": {0: "batch", 2: "height", 3: "width"},
                                  **{n: {0: "batch", 2: f"{n}_h", 3: f"{n}_w"} for n in OUTPUT_NAMES}})
        except Exception as err:  # noqa: BLE001 - exporter failures of any kind become one message
            raise ModelError(f"ONNX export of {weights} failed: {type(err).__name__}: {err}") from err
        metadata = _add_metadata(tmp, ckpt["model_config"].to_json())
    report: dict[str, Any] = {"onnx": str(out), "bytes": out.stat().st_size, "opset": opset, "imgsz": size,
                              "inputs": {"images": ["batch", 3, "height", "width"]}, "outputs": list(OUTPUT_NAMES),
                              "metadata": metadata}
    if check:
        report.update(parity(model, out, sizes_hw=[(size, size), (size * 3 // 4 // 32 * 32, size)], seed=seed))
    return report


def _add_metadata(path: Path, model_config_json: str) -> bool:
    if not _have("onnx"):
        return False
    import onnx

    m = onnx.load(str(path))
    entry = m.metadata_props.add()
    entry.key, entry.value = "harvestcli_model_config", model_config_json
    m.producer_name = "harvestcli"
    onnx.save(m, str(path))
    return True


def parity(model, onnx_path: str | Path, *, sizes_hw: list[tuple[int, int]], batch: int = 2,
           seed: int = 0) -> dict[str, Any]:
    """Max abs difference between PyTorch and onnxruntime raw outputs on random 0..255 inputs of each size."""
    if not _have("onnxruntime"):
        return {"max_abs_diff": None, "parity_skipped": f"onnxruntime is not installed ({INSTALL_HINT})"}
    import onnxruntime as ort
    import torch

    sess = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(seed)
    per_size = []
    worst = 0.0
    for h, w in sizes_hw:
        x = (rng.random((batch, 3, h, w), dtype=np.float32) * 255).astype(np.float32)
        with torch.inference_mode():
            ref = [r.numpy() for r in model(torch.from_numpy(x))]
        got = sess.run(list(OUTPUT_NAMES), {"images": x})
        diffs = {n: float(np.abs(a - b).max()) for n, a, b in zip(OUTPUT_NAMES, got, ref)}
        scale = max(float(np.abs(r).max()) for r in ref)
        per_size.append({"input": [batch, 3, h, w], "max_abs_diff": diffs, "max_abs_output": scale})
        worst = max(worst, *diffs.values())
    return {"max_abs_diff": worst, "parity": per_size, "onnxruntime": ort.__version__}


def model_config_from_onnx(path: str | Path) -> dict[str, Any] | None:
    """The model config stored in an exported file's metadata (None when absent)."""
    import onnx

    m = onnx.load(str(path), load_external_data=False)
    for p in m.metadata_props:
        if p.key == "harvestcli_model_config":
            return json.loads(p.value)
    return None
