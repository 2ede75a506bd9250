import json

import numpy as np
import pytest

from harvestcli.core.errors import InputError, UsageError
from harvestcli.core.io.images import write_image
from harvestcli.core.io.sources import SourceOptions, open_source


def _folder(tmp_path, n=3, size=(48, 64)):
    color_dir = tmp_path / "color"
    depth_dir = tmp_path / "depth"
    color_dir.mkdir()
    depth_dir.mkdir()
    rng = np.random.default_rng(0)
    for i in range(n):
        write_image(color_dir / f"f{i:02d}.png", rng.integers(0, 255, (*size, 3), dtype=np.uint8))
        write_image(depth_dir / f"f{i:02d}.png", np.full(size, 500 + i, np.uint16))
    return color_dir, depth_dir


def test_folder_with_depth_and_intrinsics(tmp_path):
    color_dir, depth_dir = _folder(tmp_path)
    intr = tmp_path / "cam.json"
    intr.write_text(json.dumps({"fx": 50, "fy": 50, "cx": 32, "cy": 24, "width": 64, "height": 48}))
    src = open_source(color_dir, SourceOptions(depth_dir=depth_dir, intrinsics_path=intr))
    frames = list(src.frames())
    assert [f.key for f in frames] == ["f00.png", "f01.png", "f02.png"]
    assert frames[1].depth is not None and frames[1].depth[0, 0] == pytest.approx(0.501)
    assert frames[0].intrinsics.fx == 50
    assert src.count_hint() == 3
    assert src.info()["images"] == 3


def test_every_and_limit(tmp_path):
    color_dir, _ = _folder(tmp_path, n=5)
    keys = [f.key for f in open_source(color_dir, SourceOptions(every=2, limit=2)).frames()]
    assert keys == ["f00.png", "f02.png"]
    assert open_source(color_dir, SourceOptions(every=2, limit=2)).count_hint() == 2


def test_recursive_keys_are_relative(tmp_path):
    (tmp_path / "a" / "b").mkdir(parents=True)
    write_image(tmp_path / "a" / "b" / "x.jpg", np.zeros((8, 8, 3), np.uint8))
    with pytest.raises(InputError, match="--recursive"):
        open_source(tmp_path / "a")
    keys = [f.key for f in open_source(tmp_path / "a", SourceOptions(recursive=True)).frames()]
    assert keys == ["b/x.jpg"]


def test_recursive_leaves_depth_and_semantic_folders_out(tmp_path):
    """A data set's depth/ and semantic/ PNGs (beside its color/) and the --depth-dir are not colour frames."""
    (tmp_path / "run1").mkdir()
    _folder(tmp_path / "run1", n=2)
    (tmp_path / "run1" / "semantic").mkdir()
    write_image(tmp_path / "run1" / "semantic" / "f00.png", np.zeros((48, 64), np.uint8))
    (tmp_path / "other" / "depth").mkdir(parents=True)  # no color/ beside it: an ordinary folder of images
    write_image(tmp_path / "other" / "depth" / "x.jpg", np.zeros((8, 8, 3), np.uint8))
    keys = [f.key for f in open_source(tmp_path, SourceOptions(recursive=True)).frames()]
    assert keys == ["other/depth/x.jpg", "run1/color/f00.png", "run1/color/f01.png"]
    (tmp_path / "mydepth").mkdir()
    write_image(tmp_path / "mydepth" / "f00.png", np.full((48, 64), 700, np.uint16))
    src = open_source(tmp_path, SourceOptions(recursive=True, depth_dir=tmp_path / "mydepth"))
    assert [k for k in (f.key for f in src.frames()) if k.startswith("mydepth")] == []


def test_recursive_judges_folders_not_link_targets_and_nested_layouts(tmp_path):
    """Linked files are judged by the folder they sit in; depth/rowA/ is left out as depth/ is; a source that is
    itself a depth folder still lists its images."""
    store = tmp_path / "store"
    store.mkdir()
    write_image(store / "blob.png", np.zeros((8, 8, 3), np.uint8))
    root = tmp_path / "run"
    for sub in ("color/rowA", "depth/rowA"):
        (root / sub).mkdir(parents=True)
    write_image(root / "color" / "rowA" / "f00.png", np.zeros((8, 8, 3), np.uint8))
    (root / "depth" / "rowA" / "f00.png").symlink_to(store / "blob.png")
    keys = [f.key for f in open_source(root, SourceOptions(recursive=True)).frames()]
    assert keys == ["color/rowA/f00.png"]
    keys = [f.key for f in open_source(root / "depth", SourceOptions(recursive=True)).frames()]
    assert keys == ["rowA/f00.png"]


@pytest.mark.parametrize(
    "setup, match",
    [
        (lambda p: p / "missing", "no such file"),
        (lambda p: (p / "empty").mkdir() or p / "empty", "holds no images"),
        (lambda p: (p / "x.xyz").write_text("?") and p / "x.xyz", "unknown file type"),
    ],
)
def test_bad_paths(tmp_path, setup, match):
    with pytest.raises(InputError, match=match):
        open_source(setup(tmp_path))


def test_corrupt_and_truncated_images(tmp_path):
    good = tmp_path / "good.jpg"
    write_image(good, np.random.default_rng(1).integers(0, 255, (64, 64, 3), dtype=np.uint8))
    data = good.read_bytes()
    (tmp_path / "cut.jpg").write_bytes(data[: len(data) // 2])
    (tmp_path / "junk.png").write_bytes(b"not an image at all")
    for name, match in (("cut.jpg", "truncated JPEG"), ("junk.png", "cannot decode")):
        with pytest.raises(InputError, match=match) as info:
            list(open_source(tmp_path / name).frames())
        assert name in str(info.value)


def test_depth_size_mismatch(tmp_path):
    color_dir, depth_dir = _folder(tmp_path, n=1)
    write_image(depth_dir / "f00.png", np.zeros((10, 10), np.uint16))
    with pytest.raises(InputError, match="depth is 10x10"):
        list(open_source(color_dir, SourceOptions(depth_dir=depth_dir)).frames())


def test_start_end_rejected_for_images(tmp_path):
    color_dir, _ = _folder(tmp_path, n=1)
    with pytest.raises(UsageError):
        open_source(color_dir, SourceOptions(start_s=1.0))


def test_coco_dataset_source(tmp_path):
    color_dir, _ = _folder(tmp_path, n=2)
    ds = {"images": [{"id": 1, "file_name": "color/f01.png", "width": 64, "height": 48}], "annotations": []}
    (tmp_path / "ds.json").write_text(json.dumps(ds))
    frames = list(open_source(tmp_path / "ds.json").frames())
    assert [f.key for f in frames] == ["color/f01.png"]


def test_coco_dataset_images_subfolder_and_missing(tmp_path):
    (tmp_path / "images").mkdir()
    write_image(tmp_path / "images" / "a.png", np.zeros((8, 8, 3), np.uint8))
    ds = {"images": [{"id": 1, "file_name": "a.png", "width": 8, "height": 8}], "annotations": []}
    (tmp_path / "ds.json").write_text(json.dumps(ds))
    assert [f.key for f in open_source(tmp_path / "ds.json").frames()] == ["a.png"]
    ds["images"].append({"id": 2, "file_name": "gone.png", "width": 8, "height": 8})
    (tmp_path / "ds.json").write_text(json.dumps(ds))
    with pytest.raises(InputError, match="gone.png.* not found .1 of 2 image files missing; looked in"):
        open_source(tmp_path / "ds.json")


def test_dataset_folder_reads_as_its_annotations(tmp_path):
    """A folder with annotations.json and its images in sub-folders (synth's output) reads as the data set; a
    folder that holds images itself stays a folder of images."""
    _folder(tmp_path, n=2)
    ds = {"images": [{"id": 1, "file_name": "color/f01.png", "width": 64, "height": 48}], "annotations": []}
    (tmp_path / "annotations.json").write_text(json.dumps(ds))
    src = open_source(tmp_path)
    assert [f.key for f in src.frames()] == ["color/f01.png"]
    write_image(tmp_path / "top.png", np.zeros((8, 8, 3), np.uint8))
    assert [f.key for f in open_source(tmp_path).frames()] == ["top.png"]


def test_synth_sample_folder_is_rgbd():
    from tests.conftest import SAMPLES

    frames = list(open_source(SAMPLES / "synth").frames())
    assert len(frames) == 4 and all(f.depth is not None and f.intrinsics is not None for f in frames)
    assert frames[0].key == "color/000000.png"


def test_synth_recording_folders_read_as_their_recording():
    from tests.conftest import SAMPLES

    for name in ("synth_ros1", "synth_ros2"):
        src = open_source(SAMPLES / name)
        assert src.kind in ("ros1", "ros2"), (name, src.kind)
        assert len(list(src.frames())) == 4


def test_dataset_depth_and_intrinsics_fill_in_separately(tmp_path):
    from tests.conftest import SAMPLES

    depth_only = SourceOptions(depth_dir=SAMPLES / "synth" / "depth")
    frame = next(iter(open_source(SAMPLES / "synth", depth_only).frames()))
    assert frame.depth is not None and frame.intrinsics is not None  # camera.yaml beside the data set


def test_info_reports_sizes_as_the_frames_come(tmp_path):
    """An EXIF-rotated JPEG (orientation 6, stored 320x240) is read as 240x320; info says the same."""
    Image = pytest.importorskip("PIL.Image")
    im = Image.fromarray(np.zeros((240, 320, 3), np.uint8))
    exif = im.getexif()
    exif[0x0112] = 6
    im.save(tmp_path / "rot.jpg", exif=exif)
    src = open_source(tmp_path)
    frame = next(src.frames())
    assert frame.color.shape[:2] == (320, 240)
    assert src.info()["image_sizes"] == {"240x320": 1}
