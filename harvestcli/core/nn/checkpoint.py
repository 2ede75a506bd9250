"""Checkpoints: plain dicts of tensors, numbers and strings (no pickled classes), loadable with
`torch.load(weights_only=True)`.

Layout: `{"format": "harvestcli-detector", "version": 1, "model_config": JSON str (ModelConfig),
"model": state dict, ...}`; training checkpoints add "optimizer", "epoch", "step", "rng", "train_config"
(JSON str), "metrics" (JSON str); exported weights may store the state dict in float16 (`dtype: "float16"`),
cast back to float32 on loading.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path
from typing import Any

import torch

from harvestcli.core.atomic import atomic_path
from harvestcli.core.errors import InputError
from harvestcli.core.nn.modeling.model import LedNet, ModelConfig, build_model
from harvestcli.core.nn.weights_file import would_run_code  # also imported from here (label.roi_filter)

FORMAT = "harvestcli-detector"
VERSION = 1


def save_checkpoint(path: str | Path, *, model_config: ModelConfig, model_state: dict[str, torch.Tensor],
                    extra: dict[str, Any] | None = None) -> None:
    ckpt: dict[str, Any] = {"format": FORMAT, "version": VERSION, "model_config": model_config.to_json(),
                            "model": model_state, "dtype": "float32"}
    ckpt.update(extra or {})
    with atomic_path(path) as tmp:
        torch.save(ckpt, tmp)


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """The checkpoint dict; InputError naming the file when it is missing or not one of ours."""
    p = Path(path)
    if not p.is_file():
        raise InputError(p, "no such weights file")
    try:
        with warnings.catch_warnings():  # torch warns of pickle protocols it was not written with: a bad file's
            warnings.simplefilter("ignore")  # message says what matters
            ckpt = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 - any unpickling failure means "not our checkpoint"
        if would_run_code(p, err):  # torch's own message advises weights_only=False: never
            raise InputError(p, "not a harvest checkpoint (refused: it would run code)") from None
        raise InputError(p, f"not a harvestcli checkpoint (cannot be read as PyTorch weights: "
                         f"{type(err).__name__})") from err
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise InputError(p, f"not a harvestcli checkpoint (no format: {FORMAT!r}; a bare state dict or another "
                         "tool's weights? `harvest train --pretrained` takes backbone weights)")
    if int(ckpt.get("version", 0)) > VERSION:
        raise InputError(p, f"checkpoint version {ckpt.get('version')} is newer than this harvestcli reads ({VERSION})")
    try:
        ckpt["model_config"] = ModelConfig.from_dict(json.loads(ckpt["model_config"]))
    except (KeyError, TypeError, ValueError) as err:
        raise InputError(p, f"checkpoint holds no valid model_config ({err})") from err
    if not isinstance(ckpt.get("model"), dict):
        raise InputError(p, "checkpoint holds no model state dict")
    return ckpt


def float_state(ckpt: dict[str, Any]) -> dict[str, torch.Tensor]:
    """The checkpoint's state dict with floating tensors in float32 (exported weights may be float16)."""
    return {k: v.float() if v.is_floating_point() else v for k, v in ckpt["model"].items()}


def model_from_checkpoint(ckpt: dict[str, Any], *, path: str | Path = "checkpoint") -> LedNet:
    cfg: ModelConfig = ckpt["model_config"]
    model = build_model(cfg)
    try:
        model.load_state_dict(float_state(ckpt), strict=True)
    except RuntimeError as err:
        raise InputError(path, f"weights do not fit the model its config describes ({str(err).splitlines()[0]})") from err
    return model


def warm_start(model: torch.nn.Module, ckpt: dict[str, Any], *, path: str | Path = "checkpoint") -> int:
    """Copy into `model` every tensor of checkpoint `ckpt` whose name and shape it shares (a LedNet detector into
    a DaSNet's backbone, neck and detection head); the rest keeps its initialisation. Returns how many tensors
    were copied; InputError naming the file when none fit (another architecture or backbone)."""
    own = model.state_dict()
    fit = {k: v for k, v in float_state(ckpt).items() if k in own and tuple(own[k].shape) == tuple(v.shape)}
    if not fit:
        raise InputError(path, "shares no weights with the model being trained (another backbone or width?)")
    model.load_state_dict(fit, strict=False)
    return len(fit)


# the bundled weights `harvest train` starts from by default (`--init bundled`), by --model: the default detector
# (also into a DaSNet-v1's backbone, neck and detection head) and the default segmenter
BUNDLED_INIT = {"lednet": "lednet_lwnet.pt", "dasnet-v1": "lednet_lwnet.pt", "dasnet-v2": "dasnet_v2_lwnet.pt"}


def bundled_weights(name: str) -> Path:
    """The path of a weights file shipped in harvestcli/data (it may be absent from a stripped install)."""
    return Path(__file__).resolve().parents[2] / "data" / name


def load_model(path: str | Path, *, device: str | torch.device = "cpu") -> tuple[LedNet, ModelConfig]:
    """(model in eval mode, float32, channels_last, on `device`; its ModelConfig) from a checkpoint file."""
    ckpt = load_checkpoint(path)
    model = model_from_checkpoint(ckpt, path=path).to(device).eval()
    model = model.to(memory_format=torch.channels_last)
    return model, ckpt["model_config"]


def export_weights(src: str | Path, dst: str | Path, *, half: bool = True,
                   meta: dict[str, Any] | None = None) -> dict[str, Any]:
    """A model-only checkpoint (no optimiser), optionally float16; returns what it wrote besides the tensors."""
    ckpt = load_checkpoint(src)
    sd = {k: (v.half() if half and v.is_floating_point() else v).clone() for k, v in ckpt["model"].items()}
    extra: dict[str, Any] = {"dtype": "float16" if half else "float32"}
    for key in ("epoch", "metrics", "train_config"):
        if key in ckpt:
            extra[key] = ckpt[key]
    if meta:
        extra["meta"] = json.dumps(meta, sort_keys=True)
    save_checkpoint(dst, model_config=ckpt["model_config"], model_state=sd, extra=extra)
    return {k: v for k, v in extra.items() if k != "meta"}
