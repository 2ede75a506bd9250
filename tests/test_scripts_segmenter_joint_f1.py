"""scripts/segmenter_joint_f1.py, the default segmenter recipe's epoch choice: the epoch whose best threshold
gives the highest mean of the synthetic and the real validation F1 wins, not the one best at 0.5."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
from segmenter_joint_f1 import GRID, REAL_SETS, joint_curves, pick  # noqa: E402

BOXES = [[10, 10, 20, 20], [50, 50, 20, 20]]


def _gt(path: Path) -> Path:
    images = [{"id": i + 1, "file_name": f"{i}.png", "width": 100, "height": 100} for i in range(2)]
    anns = [{"id": 2 * i + j + 1, "image_id": i + 1, "category_id": 1, "bbox": b, "area": 400, "iscrowd": 0}
            for i in range(2) for j, b in enumerate(BOXES)]
    path.write_text(json.dumps({"images": images, "annotations": anns, "categories": [{"id": 1, "name": "apple"}]}))
    return path


FALSE = [80, 5, 10, 10]


def _preds(path: Path, scored: list[tuple[list[int], float]]) -> None:
    """The same (box, score) predictions in each image."""
    rows = [{"image_id": i + 1, "category_id": 1, "bbox": b, "score": s} for i in range(2) for b, s in scored]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(rows))


def _stage(tmp_path: Path, scored: dict[int, list[tuple[list[int], float]]]) -> tuple[Path, Path, Path]:
    """A second fine-tune's folder with epochs `scored` (epoch -> its predictions on every validation set), the
    synthetic calib ground truth and the splits folder."""
    splits = tmp_path / "splits"
    splits.mkdir()
    synth_gt = _gt(tmp_path / "synth.json")
    for name in REAL_SETS:
        _gt(splits / f"{name}-val.json")
    stage = tmp_path / "finetune2"
    (stage / "weights").mkdir(parents=True)
    for epoch, preds in scored.items():
        (stage / "weights" / f"epoch{epoch:03d}.pt").write_bytes(f"weights of epoch {epoch}".encode())
        for sub in ("synth", *(f"{n}-val" for n in REAL_SETS)):
            _preds(stage / "pick" / f"epoch{epoch:03d}" / sub / "predictions.json", preds)
    return stage, synth_gt, splits


def test_the_epoch_best_at_its_own_threshold_is_chosen(tmp_path):
    # epoch 1: F1 0.8 at 0.5 (a false positive at 0.7 above one apple's 0.55), its best; epoch 2: both apples at
    # 0.4 and the false positive at 0.3, so F1 0 at 0.5 but 1 at a threshold in (0.3, 0.4]
    stage, synth_gt, splits = _stage(tmp_path, {1: [(BOXES[0], 0.9), (BOXES[1], 0.55), (FALSE, 0.7)],
                                                2: [(BOXES[0], 0.4), (BOXES[1], 0.4), (FALSE, 0.3)]})
    curves = joint_curves(stage / "pick" / "epoch002", synth_gt, splits)
    assert curves["joint"][int(np.argmin(abs(GRID - 0.5)))] == 0.0
    assert float(np.nanmax(curves["joint"])) == 1.0
    choice = pick(stage, synth_gt, splits)
    assert choice["epoch"] == 2
    assert (stage / "weights" / "joint.pt").read_bytes() == b"weights of epoch 2"
    rows = {r["epoch"]: r for r in choice["epochs"]}
    assert rows[2]["joint_best"] == 1.0 and 0.3 < rows[2]["conf"] <= 0.4
    assert rows[1]["joint_best"] == 0.8 and rows[1]["conf"] == 0.2  # ties to the lower threshold
    assert json.loads((stage / "epoch_choice.json").read_text())["epoch"] == 2


def test_ties_go_to_the_earlier_epoch(tmp_path):
    same = [(b, 0.9) for b in BOXES]
    stage, synth_gt, splits = _stage(tmp_path, {1: same, 2: same})
    assert pick(stage, synth_gt, splits)["epoch"] == 1
