"""`harvest info` on image folders with bad or huge images (issue #23): unreadable files are named in the table,
the --json summary and the exit code (3); sizes come from headers whatever the image's size, with no library
warning on stderr."""

from __future__ import annotations

import json
import struct
import subprocess
import sys
import zlib

import numpy as np


def _png(width: int, height: int) -> bytes:
    """A small file with a valid 8-bit grey PNG header of any size: IHDR, a few rows of pixel data, IEND."""
    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    rows = zlib.compress(b"\0" * (width + 1) * 4, 9)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0))
            + chunk(b"IDAT", rows) + chunk(b"IEND", b""))


def _jpeg(width: int, height: int) -> bytes:
    """A small JPEG whose header (SOF0) says width x height, with an end-of-image marker."""
    import cv2

    ok, buf = cv2.imencode(".jpg", np.zeros((8, 8, 3), np.uint8))
    data = bytearray(buf.tobytes())
    sof = data.index(b"\xff\xc0")
    data[sof + 5:sof + 9] = struct.pack(">HH", height, width)
    return bytes(data)


def _harvest(*args: str) -> subprocess.CompletedProcess:
    """harvest in a subprocess: warnings printed by C libraries or Python's warnings module reach its stderr."""
    return subprocess.run([sys.executable, "-m", "harvestcli", *map(str, args), "--no-progress"],
                          capture_output=True, text=True, timeout=120)


def _good_and_bad_folder(tmp_path):
    import cv2

    folder = tmp_path / "imgs"
    folder.mkdir()
    cv2.imwrite(str(folder / "a_good.png"), np.zeros((4, 6, 3), np.uint8))
    (folder / "b_empty.png").write_bytes(b"")
    (folder / "c_junk.jpg").write_bytes(b"this is not an image" * 10)
    (folder / "d_corrupt.jpg").write_bytes(b"\xff\xd8\xff\xe0" + bytes(range(256)) * 2 + b"\xff\xd9")
    return folder


def test_folder_with_bad_images_names_them_and_exits_3(run_cli, tmp_path):
    folder = _good_and_bad_folder(tmp_path)
    code, out, err = run_cli("info", folder, "--no-progress")
    assert code == 3
    assert "4 images" in out and "6x4" in out  # the good one's size is still shown
    assert "unreadable" in out and "3" in out
    for name in ("b_empty.png", "c_junk.jpg", "d_corrupt.jpg"):
        assert name in out and name in err
    assert "empty file" in out
    assert len(err.strip().splitlines()) == 1 and str(folder) in err and "3 of 4 images unreadable" in err


def test_folder_with_bad_images_json_lists_them(run_cli, tmp_path):
    folder = _good_and_bad_folder(tmp_path)
    code, out, err = run_cli("info", folder, "--json", "--no-progress")
    assert code == 3 and len(err.strip().splitlines()) == 1
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["image_sizes"] == {"6x4": 1} and summary["unreadable_in_sample"] == 3
    by_file = {u["file"]: u["problem"] for u in summary["unreadable"]}
    assert sorted(by_file) == ["b_empty.png", "c_junk.jpg", "d_corrupt.jpg"]
    assert "empty" in by_file["b_empty.png"] and "not an image" in by_file["c_junk.jpg"]


def test_single_corrupt_jpeg_exits_3_naming_it(run_cli, tmp_path):
    bad = tmp_path / "broken.jpg"
    bad.write_bytes(b"\xff\xd8\xff\xe0" + b"\x13" * 300)
    code, out, err = run_cli("info", bad, "--no-progress")
    assert code == 3 and "broken.jpg" in out and "unreadable" in out
    assert len(err.strip().splitlines()) == 1 and str(bad) in err


def test_huge_png_sized_from_its_header(tmp_path):
    """30000 x 30000 is past PIL's decompression-bomb error limit; a header read decodes nothing."""
    (tmp_path / "huge.png").write_bytes(_png(30000, 30000))
    proc = _harvest("info", tmp_path / "huge.png", "--json")
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr == ""
    assert json.loads(proc.stdout.strip().splitlines()[-1])["image_sizes"] == {"30000x30000": 1}


def test_big_jpeg_sized_without_decompression_bomb_warning(tmp_path):
    """10000 x 10000 is past PIL's decompression-bomb warning limit: no warning on stderr."""
    (tmp_path / "big.jpg").write_bytes(_jpeg(10000, 10000))
    proc = _harvest("info", tmp_path / "big.jpg")
    assert proc.returncode == 0 and "10000x10000" in proc.stdout
    assert proc.stderr == ""


def test_float_tiffs_sized(run_cli, tmp_path):
    """Float TIFFs are valid images: one channel (depth in metres) and three (PIL cannot open those)."""
    import cv2

    cv2.imwrite(str(tmp_path / "depth.tif"), np.full((30, 40), 1.5, np.float32))
    cv2.imwrite(str(tmp_path / "rgb.tif"), np.full((30, 40, 3), 0.5, np.float32))
    code, out, err = run_cli("info", tmp_path, "--json", "--no-progress")
    assert code == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["image_sizes"] == {"40x30": 2} and summary["unreadable"] == []
