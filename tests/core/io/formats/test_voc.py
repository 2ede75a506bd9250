
import numpy as np
import pytest

from harvestcli.core.errors import InputError
from harvestcli.core.io.formats import load_dataset, save_dataset
from harvestcli.core.io.formats._common import CategoryMap
from harvestcli.core.io.formats.coco import load_coco, mask_from_rle
from harvestcli.core.io.formats.voc import annotations_to_voc_xml, voc_colormap, voc_xml_to_annotations
from harvestcli.core.records import Annotation, ImageEntry

LABELIMG_XML = """<annotation>
  <folder>JPEGImages</folder>
  <filename>0001.jpg</filename>
  <path>/somewhere/0001.jpg</path>
  <source><database>Unknown</database></source>
  <size><width>640</width><height>480</height><depth>3</depth></size>
  <segmented>0</segmented>
  <object>
    <name>apple</name><pose>Unspecified</pose><truncated>0</truncated><difficult>1</difficult>
    <bndbox><xmin>10</xmin><ymin>20</ymin><xmax>110</xmax><ymax>95</ymax></bndbox>
  </object>
  <object>
    <name>branch</name><score>0.5</score>
    <bndbox><xmin>1.5</xmin><ymin>2.25</ymin><xmax>3.5</xmax><ymax>4.25</ymax></bndbox>
  </object>
  <object>
    <name>leaf</name>
    <bndbox><xmin>0</xmin><ymin>0</ymin><xmax>1</xmax><ymax>1</ymax></bndbox>
  </object>
</annotation>
"""


def test_parse_labelimg_file():
    cats = CategoryMap()
    info, anns = voc_xml_to_annotations(LABELIMG_XML, source="a.xml", categories=cats)
    assert (info["filename"], info["width"], info["height"]) == ("0001.jpg", 640, 480)
    assert [a.bbox_xywh for a in anns] == [(10.0, 20.0, 100.0, 75.0), (1.5, 2.25, 2.0, 2.0), (0.0, 0.0, 1.0, 1.0)]
    assert [a.category_id for a in anns] == [1, 2, 3]
    assert cats.categories[2]["name"] == "leaf"
    assert anns[0].extra == {"difficult": 1} and anns[1].score == 0.5 and anns[0].score is None


@pytest.mark.parametrize(
    "xml, match",
    [
        ("<annotation><filename>a.jpg</filename><object><name>apple</name></object>",
         r"a.xml: malformed XML at line 1 column \d+"),
        ("<annotations/>", "root element is <annotations>"),
        ("<annotation><size/></annotation>", "missing <filename>"),
        ("<annotation><filename>a</filename><object><name>apple</name></object></annotation>",
         r"object 1: missing <bndbox>"),
        ("<annotation><filename>a</filename><object><name>apple</name><bndbox><xmin>5</xmin><ymin>0</ymin>"
         "<xmax>1</xmax><ymax>1</ymax></bndbox></object></annotation>", "object 1: box has xmax < xmin"),
        ("<annotation><filename>a</filename><object><name>apple</name><bndbox><xmin>x</xmin><ymin>0</ymin>"
         "<xmax>1</xmax><ymax>1</ymax></bndbox></object></annotation>", r"object 1: <xmin> 'x' is not a number"),
        ("<annotation><filename>a</filename><object><bndbox/></object></annotation>", "object 1: missing <name>"),
    ],
)
def test_parse_errors(xml, match):
    with pytest.raises(InputError, match=match):
        voc_xml_to_annotations(xml, source="a.xml", categories=CategoryMap())


def test_serialize_is_labelimg_shaped():
    im = ImageEntry(id=1, file_name="a.jpg", width=64, height=48)
    anns = [Annotation(id=1, image_id=1, category_id=1, bbox_xywh=(10, 20, 30, 5.5), score=0.875)]
    xml = annotations_to_voc_xml(im, anns, names={1: "apple", 2: "branch"}, filename="a.jpg")
    for piece in ("<filename>a.jpg</filename>", "<width>64</width>", "<name>apple</name>", "<xmin>10</xmin>",
                  "<ymax>25.5</ymax>", "<difficult>0</difficult>", "<score>0.875</score>"):
        assert piece in xml
    info, back = voc_xml_to_annotations(xml, source="x", categories=CategoryMap())
    assert back[0].bbox_xywh == (10.0, 20.0, 30.0, 5.5) and back[0].score == 0.875


def test_colormap_is_vocs():
    cmap = voc_colormap()
    assert cmap[0].tolist() == [0, 0, 0] and cmap[1].tolist() == [128, 0, 0] and cmap[255].tolist() == [224, 224, 192]


def test_round_trip_masks_bit_exact_when_disjoint(coco_file, tmp_path, same):
    from PIL import Image

    path, _ = coco_file(masks=True, overlap=False)
    src = load_coco(path)
    r = save_dataset(src, tmp_path / "v", fmt="voc")
    assert not any("overlap" in n for n in r.notes)
    png = tmp_path / "v/SegmentationObject/sub/c.png"
    with Image.open(png) as img:
        assert img.mode == "P"
        assert set(np.unique(np.asarray(img)).tolist()) == {0, 1, 2}
    assert (tmp_path / "v/JPEGImages/sub/c.png").is_file() and (tmp_path / "v/Annotations/sub/c.xml").is_file()
    back = load_dataset(tmp_path / "v", check_images=True)
    same(src, back)
    assert {im.file_name for im in back.images} == {"a.png", "b.png", "sub/c.png"}
    save_dataset(back, tmp_path / "c", fmt="coco")
    same(src, load_dataset(tmp_path / "c"))


def test_overlapping_masks_are_reported_and_later_object_wins(coco_file, tmp_path):
    path, _ = coco_file(masks=True, overlap=True)
    src = load_coco(path)
    r = save_dataset(src, tmp_path / "v", fmt="voc")
    assert any("masks overlap in 3 images" in n for n in r.notes)
    back = load_dataset(tmp_path / "v")
    m0_src, m1_src = mask_from_rle(src.annotations[0].rle), mask_from_rle(src.annotations[1].rle)
    m0, m1 = mask_from_rle(back.annotations[0].rle), mask_from_rle(back.annotations[1].rle)
    assert np.array_equal(m1, m1_src)
    assert np.array_equal(m0, m0_src & ~m1_src)


def test_missing_image_names_the_xml(tmp_path):
    (tmp_path / "Annotations").mkdir()
    (tmp_path / "Annotations/0001.xml").write_text(LABELIMG_XML)
    with pytest.raises(InputError, match=r"0001.xml: image file '0001.jpg' not found"):
        load_dataset(tmp_path, check_images=True)
    assert len(load_dataset(tmp_path).images) == 1  # labels alone still read
