"""A pickle given as weights is refused without running it, in one line that gives no advice to unpickle it."""

from __future__ import annotations

import pickle
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")


class _Payload:
    """Unpickling this calls open(marker, "w"): the marker file appears if the pickle's code ever runs."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (open, (str(self.marker), "w"))


@pytest.fixture(params=["torch.save", "pickle.dump"])
def evil(request, tmp_path) -> tuple[Path, Path]:
    marker = tmp_path / "code_ran"
    path = tmp_path / "weights.pt"
    obj = {"format": "harvestcli-detector", "version": 1, "model": _Payload(marker)}
    if request.param == "torch.save":
        torch.save(obj, path)
    else:
        path.write_bytes(pickle.dumps(obj, protocol=4))
    return path, marker


@pytest.mark.parametrize("command", ["detect", "segment", "export"])
def test_a_pickle_checkpoint_is_refused_and_never_run(run_cli, evil, tmp_path, command, recwarn):
    path, marker = evil
    args = {"detect": ("detect", tmp_path / "frames", "--out", tmp_path / "o", "--weights", path),
            "segment": ("segment", tmp_path / "frames", "--out", tmp_path / "o", "--weights", path),
            "export": ("export", "--weights", path, "--out", tmp_path / "o.onnx")}[command]
    (tmp_path / "frames").mkdir()
    import cv2
    import numpy as np

    cv2.imwrite(str(tmp_path / "frames" / "a.png"), np.zeros((64, 64, 3), np.uint8))
    code, _, err = run_cli(*args)
    assert code == 3
    assert err == f"harvest: error: {path}: not a harvest checkpoint (refused: it would run code)\n"
    assert not marker.exists()
    assert [str(w.message) for w in recwarn if "pickle" in str(w.message)] == []  # no torch warning beside it


def test_pickled_backbone_and_roi_filter_weights_are_refused_too(evil):
    from harvestcli.core.errors import InputError
    from harvestcli.core.label.roi_filter import RoiFilter
    from harvestcli.core.nn.modeling.backbone import build_backbone, load_pretrained

    path, marker = evil
    with pytest.raises(InputError) as err:
        load_pretrained(build_backbone("resnet18"), path)
    assert str(err.value) == f"{path}: not a PyTorch state dict (refused: it would run code)"
    with pytest.raises(InputError) as err:
        RoiFilter.load(path)
    assert str(err.value) == f"{path}: not a labeller ROI-filter state dict (refused: it would run code)"
    assert not marker.exists()


def test_a_file_that_is_no_pickle_keeps_its_message(run_cli, tmp_path):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    code, _, err = run_cli("export", "--weights", bad, "--out", tmp_path / "o.onnx")
    assert code == 3 and "not a harvestcli checkpoint (cannot be read as PyTorch weights" in err
