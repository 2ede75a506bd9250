"""Image reading (issue #23): headers of any size, a decode limit that names the file and its size, float TIFFs
read (depth in metres; colour in 0..1 scaled), and no OpenCV warning on stderr."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from harvestcli.core.errors import InputError
from harvestcli.core.io.formats._common import image_size_wh
from harvestcli.core.io.images import read_color, read_depth
from tests.commands.test_info_images import _jpeg, _png
from tests.conftest import stderr_lines


def _harvest(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "harvestcli", *map(str, args), "--no-progress"],
                          capture_output=True, text=True, timeout=120)


def test_header_of_an_image_past_pils_bomb_limits(tmp_path, recwarn):
    (tmp_path / "huge.png").write_bytes(_png(30000, 30000))
    (tmp_path / "big.jpg").write_bytes(_jpeg(10000, 10000))
    assert image_size_wh(tmp_path / "huge.png") == (30000, 30000)
    assert image_size_wh(tmp_path / "big.jpg") == (10000, 10000)
    assert not [w for w in recwarn if "DecompressionBomb" in type(w.message).__name__]
    from PIL import Image

    assert Image.MAX_IMAGE_PIXELS is not None  # lifted around the header read only


def test_decoding_past_the_limit_names_the_file_and_size(tmp_path):
    (tmp_path / "huge.png").write_bytes(_png(30000, 30000))
    with pytest.raises(InputError) as err:
        read_color(tmp_path / "huge.png")
    assert "huge.png: 30000x30000 image" in str(err.value) and "too large to decode" in str(err.value)


def test_extract_of_a_huge_png_exits_3_with_one_line(tmp_path):
    (tmp_path / "huge.png").write_bytes(_png(30000, 30000))
    proc = _harvest("extract", tmp_path / "huge.png", "--out", tmp_path / "out")
    assert proc.returncode == 3
    lines = stderr_lines(proc.stderr)
    assert len(lines) == 1 and str(tmp_path / "huge.png") in lines[0] and "30000x30000" in lines[0]


def test_float_tiff_depth_read_as_metres(tmp_path):
    import cv2

    depth = np.linspace(0.4, 3.0, 30 * 40, dtype=np.float32).reshape(30, 40)
    cv2.imwrite(str(tmp_path / "d.tif"), depth)
    got = read_depth(tmp_path / "d.tif")
    assert got.dtype == np.float32 and np.array_equal(got, depth)


def test_float_tiff_colour_in_0_1_is_scaled(tmp_path):
    import cv2

    bgr = np.zeros((30, 40, 3), np.float32)
    bgr[..., 2] = 1.0  # red, in OpenCV's BGR order
    bgr[..., 1] = 0.5
    cv2.imwrite(str(tmp_path / "c.tif"), bgr)
    rgb = read_color(tmp_path / "c.tif")
    assert rgb.dtype == np.uint8 and rgb.shape == (30, 40, 3)
    assert tuple(rgb[0, 0]) == (255, 128, 0)


def test_float_tiff_depth_as_colour_refused_in_one_line_without_opencv_warning(tmp_path):
    import cv2

    cv2.imwrite(str(tmp_path / "d.tif"), np.full((30, 40), 2.5, np.float32))
    proc = _harvest("extract", tmp_path / "d.tif", "--out", tmp_path / "out")
    assert proc.returncode == 3
    lines = stderr_lines(proc.stderr)
    assert len(lines) == 1 and "WARN" not in proc.stderr
    assert str(tmp_path / "d.tif") in lines[0] and "float32" in lines[0]


def test_rgbd_folder_with_float_tiff_depth(tmp_path):
    import cv2

    (tmp_path / "color").mkdir()
    (tmp_path / "depth").mkdir()
    cv2.imwrite(str(tmp_path / "color" / "f.png"), np.zeros((30, 40, 3), np.uint8))
    cv2.imwrite(str(tmp_path / "depth" / "f.tif"), np.full((30, 40), 1.25, np.float32))
    proc = _harvest("extract", tmp_path / "color", "--depth-dir", tmp_path / "depth", "--out", tmp_path / "out")
    assert proc.returncode == 0, proc.stderr
    assert "WARN" not in proc.stderr
    mm = cv2.imread(str(tmp_path / "out" / "depth" / "f.png"), cv2.IMREAD_UNCHANGED)
    assert mm.dtype == np.uint16 and int(mm[0, 0]) == 1250
