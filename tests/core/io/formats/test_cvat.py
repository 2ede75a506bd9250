import numpy as np
import pytest

from harvestcli.core.errors import InputError
from harvestcli.core.io.formats import load_dataset, save_dataset
from harvestcli.core.io.formats.coco import load_coco, mask_from_rle
from harvestcli.core.io.formats.cvat import (
    cvat_rle_from_mask,
    cvat_xml_to_dataset,
    dataset_to_cvat_xml,
    mask_from_cvat_rle,
)


@pytest.mark.parametrize(
    "crop, counts",
    [
        ([[0, 1], [1, 0]], [1, 2, 1]),
        ([[1, 1], [0, 1]], [0, 2, 1, 1]),
        ([[0, 0, 0]], [3]),
        ([[1, 1, 1]], [0, 3]),
    ],
)
def test_cvat_rle_table(crop, counts):
    m = np.array(crop, dtype=bool)
    assert cvat_rle_from_mask(m) == counts
    assert np.array_equal(mask_from_cvat_rle(counts, width=m.shape[1], height=m.shape[0]), m)


def test_cvat_rle_random_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(20):
        m = rng.random(tuple(rng.integers(1, 15, 2))) > 0.5
        assert np.array_equal(mask_from_cvat_rle(cvat_rle_from_mask(m), width=m.shape[1], height=m.shape[0]), m)


XML = """<?xml version="1.0" encoding="utf-8"?>
<annotations>
  <version>1.1</version>
  <meta><task><labels><label><name>apple</name></label><label><name>branch</name></label></labels></task></meta>
  <image id="0" name="frames/a.jpg" width="10" height="8">
    <box label="apple" occluded="1" xtl="1.50" ytl="2.00" xbr="4.25" ybr="6.00" z_order="0">
      <attribute name="score">0.9</attribute>
    </box>
    <box label="branch" occluded="0" xtl="0" ytl="0" xbr="3" ybr="3" z_order="0" group_id="4"/>
    <mask label="branch" occluded="0" rle="1, 2, 1" left="5" top="6" width="2" height="2" z_order="0" group_id="4"/>
    <polygon label="apple" occluded="0" points="0,0;4,0;4,2;0,2" z_order="0"/>
    <points label="apple" occluded="0" points="1,1" z_order="0"/>
    <box label="apple" xtl="2" ytl="2" xbr="6" ybr="4" rotation="90"/>
  </image>
</annotations>
"""


def test_parse_cvat_xml():
    notes = []
    ds = cvat_xml_to_dataset(XML, source="annotations.xml", notes=notes)
    assert [im.file_name for im in ds.images] == ["frames/a.jpg"]
    a, b, c, d = ds.annotations
    assert a.bbox_xywh == (1.5, 2.0, 2.75, 4.0) and a.score == 0.9 and a.extra == {"occluded": 1}
    mb = mask_from_rle(b.rle)
    assert b.category_id == 2 and b.bbox_xywh == (0.0, 0.0, 3.0, 3.0)
    assert mb[6:8, 5:7].tolist() == [[False, True], [True, False]] and mb.sum() == 2
    assert c.bbox_xywh == (0.0, 0.0, 4.0, 2.0) and mask_from_rle(c.rle).sum() == 8
    assert d.bbox_xywh == pytest.approx((3.0, 1.0, 2.0, 4.0))
    assert any("1 points" in n for n in notes) and any("rotated" in n for n in notes)


@pytest.mark.parametrize(
    "body, match",
    [
        ('<image id="0" name="a" width="4" height="4"><box label="apple" xtl="0" ytl="0" xbr="1"/></image>',
         r"image 'a', shape 1 <box>: missing attribute 'ybr'"),
        ('<image id="0" name="a" width="4" height="4"><mask label="apple" rle="1, 2" left="0" top="0" width="2" '
         'height="2"/></image>', r"mask rle covers 3 pixels but its box is 2x2"),
        ('<image id="0" name="a" width="x" height="4"/>', r"'width' and 'height' must be integers"),
        ('<track id="0" label="apple"/>', r"CVAT for video"),
        ('<image id="0" name="a" width="4" height="4"><box xtl="0" ytl="0" xbr="1" ybr="1"/></image>',
         r"missing attribute 'label'"),
        ('<image id="0" name="a" width="4" height="4">', r"annotations.xml: malformed XML at line \d+"),
    ],
)
def test_parse_errors(body, match):
    with pytest.raises(InputError, match=match):
        cvat_xml_to_dataset(f"<annotations><version>1.1</version>{body}</annotations>", source="annotations.xml")


def test_serialize_declares_score_attribute(coco_file):
    path, _ = coco_file(masks=True)
    xml = dataset_to_cvat_xml(load_coco(path))
    assert "<version>1.1</version>" in xml and "<name>score</name>" in xml
    assert '<mask label="branch"' in xml and 'rle="' in xml and 'group_id="' in xml


def test_round_trip(coco_file, tmp_path, same):
    path, _ = coco_file(masks=True, overlap=True)
    src = load_coco(path)
    r = save_dataset(src, tmp_path / "x", fmt="cvat")
    assert r.notes == [] and (tmp_path / "x/images/sub/c.png").is_file()
    back = load_dataset(tmp_path / "x/annotations.xml", check_images=True)
    same(src, back)
    save_dataset(back, tmp_path / "c", fmt="coco")
    same(src, load_dataset(tmp_path / "c"))


def test_missing_image(tmp_path):
    (tmp_path / "annotations.xml").write_text(XML)
    with pytest.raises(InputError, match=r"annotations.xml: image 'frames/a.jpg': image file not found"):
        load_dataset(tmp_path, check_images=True)
