"""Issue #28 item 6: the small things a user hits between commands (CVAT source, label --overlays, export's
install hint, report frame titles, a depth topic read as colour, info's option topics)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tests.conftest import SAMPLES

REALSENSE = "bags/ros1/librealsense_single_depth_color_640x480.bag"


# -- a. CVAT keeps `source="auto"` ----------------------------------------------------------------------------------

def test_cvat_writes_and_reads_auto_source():
    from harvestcli.core.io.formats.cvat import cvat_xml_to_dataset, dataset_to_cvat_xml
    from harvestcli.core.records import Annotation, Dataset, ImageEntry

    m = np.zeros((8, 10), bool)
    m[2:5, 3:7] = True
    from harvestcli.core.io.formats.coco import rle_from_mask

    ds = Dataset(images=[ImageEntry(id=1, file_name="a.png", width=10, height=8)],
                 annotations=[Annotation(id=1, image_id=1, category_id=1, bbox_xywh=(1, 1, 3, 3), score=0.8,
                                         extra={"source": "auto"}),
                              Annotation(id=2, image_id=1, category_id=1, bbox_xywh=(3, 2, 4, 3), rle=rle_from_mask(m),
                                         extra={"source": "auto"}),
                              Annotation(id=3, image_id=1, category_id=1, bbox_xywh=(0, 0, 2, 2))],
                 categories=[{"id": 1, "name": "apple"}])
    xml = dataset_to_cvat_xml(ds)
    assert xml.count('source="auto"') == 3 and xml.count('source="manual"') == 1  # box, box + mask, manual box
    back = cvat_xml_to_dataset(xml, source="annotations.xml")
    assert [a.extra.get("source") for a in back.annotations] == ["auto", "auto", None]


# -- c. export's install hint names the extra -----------------------------------------------------------------------

@pytest.mark.parametrize("missing", [("onnx", "onnxruntime"), ("onnxruntime",)])
def test_export_hint_names_the_extra(run_cli, tmp_path, monkeypatch, missing):
    pytest.importorskip("torch")
    import sys

    from tests.commands.test_detect import tiny_checkpoint

    weights = tiny_checkpoint(tmp_path / "tiny.pt")
    for name in missing:
        monkeypatch.setitem(sys.modules, name, None)  # importlib.util.find_spec then reports it absent
    code, out, err = run_cli("export", "--weights", weights, "--out", tmp_path / "tiny.onnx", "--imgsz", "64")
    hint = "pip install 'harvestcli[export]'"
    if "onnx" in missing:
        assert code == 4 and out == "" and len(err.strip().splitlines()) == 1
        assert "needs the onnx package" in err and hint in err and "pip install -e '.[export]'" in err
        assert not (tmp_path / "tiny.onnx").exists()
    else:
        assert code == 0, err
        assert "parity check skipped: onnxruntime is not installed" in out and hint in out


def test_export_help_keeps_the_extra(run_cli):
    code, out, _ = run_cli("export", "--help")
    text = " ".join(out.replace("│", " ").split())
    assert code == 0 and "pip install 'harvestcli[export]'" in text
