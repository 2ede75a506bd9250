"""Where frames come from: SOURCE auto-detection and the image-folder and COCO-dataset sources.

Recordings (ROS1 bags, ROS2 bags, MCAP logs) live in `recording/` (`recording.source.open_recording`); every
source yields `Frame`s lazily so memory stays flat however long the input is. The `Source` interface and
`SourceOptions` are in `source_api.py`, SOURCE kind detection in `kinds.py`; both are re-exported here, where
callers have always imported them.
"""

from __future__ import annotations

import abc
import os
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

from harvestcli.core.errors import InputError, UsageError
from harvestcli.core.io.documents import load_document
from harvestcli.core.io.formats.coco import dataset_image_dir, image_search_dirs, resolve_image_file
from harvestcli.core.io.images import IMAGE_SUFFIXES, read_color, read_depth
from harvestcli.core.io.intrinsics import load_intrinsics
from harvestcli.core.io.kinds import RECORDING_KINDS, detect_kind, regular_file_problem
from harvestcli.core.io.source_api import ImagesInfo, Source, SourceOptions, select_by_index, selected_count
from harvestcli.core.progress import ProgressFn, tracked
from harvestcli.core.records import CameraIntrinsics, Dataset, Frame

__all__ = [
    "RECORDING_KINDS", "CocoImagesSource", "ImageFolderSource", "Source", "SourceOptions", "detect_kind",
    "open_source", "regular_file_problem", "select_by_index", "selected_count",
]


def open_source(path: str | os.PathLike[str], options: SourceOptions | None = None) -> Source:
    """Open SOURCE, detecting its kind from what is on disk."""
    options = options or SourceOptions()
    p = Path(path)
    kind = detect_kind(p)
    if kind == "folder" and _is_dataset_folder(p, options):
        # a data-set folder (synth's output, a COCO export: annotations.json beside color/, depth/ or images/)
        # reads as its annotations.json, so the keys are the data set's file names; synth's ros1/ros2/mcap output
        # (annotations.json beside the one recording it describes) reads as that recording
        recording = _only_recording_in(p)
        p = recording if recording is not None else p / "annotations.json"
        kind = detect_kind(p)
    if kind in ("image", "folder"):
        return ImageFolderSource(p, options)
    if kind == "coco":
        return CocoImagesSource(p, _with_dataset_depth(p.parent, options))
    from harvestcli.core.io.recording.source import open_recording  # noqa: PLC0415 - rosbags/mcap only when a recording is read

    return open_recording(p, options, kind=kind)


def _only_recording_in(folder: Path) -> Path | None:
    """The single recording (a .bag or .mcap file, or a ROS2 bag folder) directly inside folder, if exactly one."""
    found = [f for f in folder.iterdir()
             if (f.is_file() and f.suffix.lower() in (".bag", ".mcap"))
             or (f.is_dir() and ((f / "metadata.yaml").is_file() or any(f.glob("*.db3")) or any(f.glob("*.mcap"))))]
    return found[0] if len(found) == 1 else None


def _with_dataset_depth(folder: Path, options: SourceOptions) -> SourceOptions:
    """synth's layout: depth/ and camera.yaml beside the data set's JSON are its depth and intrinsics, each unless
    --depth-dir / --intrinsics says otherwise."""
    if options.depth_dir is None and (folder / "depth").is_dir():
        options = replace(options, depth_dir=folder / "depth")
    if options.intrinsics_path is None and (folder / "camera.yaml").is_file():
        options = replace(options, intrinsics_path=folder / "camera.yaml")
    return options


def _is_dataset_folder(path: Path, options: SourceOptions) -> bool:
    """A folder with annotations.json and no images of its own (they are in sub-folders)."""
    if options.recursive or not (path / "annotations.json").is_file():
        return False
    return not any(f.is_file() and f.suffix.lower() in IMAGE_SUFFIXES for f in path.iterdir())


# ---------------------------------------------------------------------------------------------------------------


def _require_untimed(options: SourceOptions, path: Path) -> None:
    if options.start_s is not None or options.end_s is not None:
        raise UsageError(f"{path}: --start/--end select by time and need a recording (bag or MCAP), not images")


def _depth_file_for(stem: str, depth_dir: Path) -> Path | None:
    for suffix in (".png", ".npy", ".tif", ".tiff"):
        candidate = depth_dir / f"{stem}{suffix}"
        if candidate.is_file():
            return candidate
    return None


class _ImageListSource(Source):
    """Shared by image folders and COCO datasets: a list of (key, path) plus optional depth and intrinsics."""

    def __init__(self, path: Path, options: SourceOptions) -> None:
        self.path = path
        self.options = options
        _require_untimed(options, path)
        if options.extrinsics_path is not None:
            raise UsageError(f"{path}: --extrinsics registers a recording's depth camera into its colour camera; "
                             "depth from --depth-dir must already be aligned to the colour images")
        self.intrinsics: CameraIntrinsics | None = (
            load_intrinsics(options.intrinsics_path) if options.intrinsics_path else None
        )
        if options.depth_dir is not None and not Path(options.depth_dir).is_dir():
            raise InputError(options.depth_dir, "depth folder does not exist")
        self._items = self._list()

    @abc.abstractmethod
    def _list(self) -> list[tuple[str, Path]]: ...

    def count_hint(self) -> int:
        return selected_count(len(self._items), self.options)

    def _frame(self, key: str, image_path: Path) -> Frame:
        color = read_color(image_path)
        depth = None
        if self.options.depth_dir is not None:
            depth_path = _depth_file_for(Path(key).with_suffix("").as_posix(), Path(self.options.depth_dir))
            if depth_path is None:
                depth_path = _depth_file_for(image_path.stem, Path(self.options.depth_dir))
            if depth_path is None:
                if self.options.require_depth:
                    raise InputError(image_path, f"no depth image with stem {image_path.stem!r} in {self.options.depth_dir}")
            else:
                depth = read_depth(depth_path, depth_scale=self.options.depth_scale)
                if depth.shape != color.shape[:2]:
                    raise InputError(
                        depth_path,
                        f"depth is {depth.shape[1]}x{depth.shape[0]} but colour {image_path.name} is "
                        f"{color.shape[1]}x{color.shape[0]}",
                    )
        elif self.options.require_depth:
            raise InputError(self.path, "depth was asked for: give --depth-dir with depth images for this folder")
        intr = self.intrinsics
        if intr is not None and (intr.width, intr.height) != (color.shape[1], color.shape[0]):
            if intr.width * color.shape[0] == intr.height * color.shape[1]:
                intr = intr.scaled(width=color.shape[1], height=color.shape[0])
            else:
                raise InputError(
                    self.options.intrinsics_path,
                    f"intrinsics are for {intr.width}x{intr.height} but {image_path.name} is "
                    f"{color.shape[1]}x{color.shape[0]}",
                )
        return Frame(key=key, stamp_ns=0, color=color, depth=depth, intrinsics=intr, source=str(self.path))

    def frames(self) -> Iterator[Frame]:
        for index, (key, image_path) in enumerate(self._items):
            if index % self.options.every:
                continue
            if self.options.limit is not None and index // self.options.every >= self.options.limit:
                return
            yield self._frame(key, image_path)

    def info(self, *, progress: ProgressFn | None = None) -> ImagesInfo:
        from harvestcli.core.io.images import probe_image

        sizes: dict[str, int] = {}
        unreadable: list[dict[str, str]] = []
        # a sample: info must stay fast on big folders. Sizes from the headers, as the frames are decoded (EXIF
        # orientation applied), without decoding the pixels: faster, any size, and no decoder warnings; files
        # that are empty, not images or cut short are listed by key with the problem
        for key, p in tracked(self._items[:50], progress=progress, stage="image sizes"):
            try:
                w, h = probe_image(p)
            except InputError as err:
                unreadable.append({"file": key, "problem": err.problem})
            else:
                sizes[f"{w}x{h}"] = sizes.get(f"{w}x{h}", 0) + 1
        return {
            "format": self.kind,
            "path": str(self.path),
            "images": len(self._items),
            "image_sizes": sizes,
            "sample_size": min(50, len(self._items)),
            "unreadable_in_sample": len(unreadable),
            "unreadable": unreadable,
            "depth_dir": str(self.options.depth_dir) if self.options.depth_dir else None,
            "intrinsics": self.intrinsics.to_dict() if self.intrinsics else None,
            "rgbd": self.options.depth_dir is not None,
        }


NON_COLOUR_FOLDERS = ("depth", "semantic")  # beside a color/ folder: what harvest extract and harvest synth write


def _colour_files(root: Path, files: list[Path], *, depth_dir: Path | None) -> list[Path]:
    """`files` (found under `root`) less those in a folder below `root` that holds no colour frames: the
    --depth-dir, and a depth/ or semantic/ folder beside a color/ folder (a recorded or synthetic data set's
    layout: their PNGs are depth in mm and class ids). Folders, not files, are resolved (a linked file is judged
    by where it sits), once each; `root` itself is never left out."""
    depth = Path(depth_dir).resolve() if depth_dir is not None else None
    verdict: dict[Path, bool] = {root: False}

    def skipped(folder: Path) -> bool:
        if folder not in verdict:
            verdict[folder] = skipped(folder.parent) or (
                folder.name in NON_COLOUR_FOLDERS and (folder.parent / "color").is_dir()) or (
                depth is not None and folder.resolve() == depth)
        return verdict[folder]

    return [f for f in files if not skipped(f.parent)]


class ImageFolderSource(_ImageListSource):
    """One image file, or a folder of images sorted by name (`recursive` descends into sub-folders)."""

    kind = "images"

    @property
    def image_dir(self) -> Path:
        return self.path.parent if self.path.is_file() else self.path

    def _list(self) -> list[tuple[str, Path]]:
        if self.path.is_file():
            return [(self.path.name, self.path)]
        pattern = "**/*" if self.options.recursive else "*"
        files, odd = [], []  # odd: image-named FIFOs, sockets, devices: never opened (a FIFO blocks), but named
        for p in self.path.glob(pattern):
            if p.suffix.lower() in IMAGE_SUFFIXES and not p.is_dir():
                problem = regular_file_problem(p)
                if problem is not None:
                    odd.append((p.relative_to(self.path).as_posix(), problem))
                elif p.is_file():
                    files.append(p)
        if self.options.recursive:
            files = _colour_files(self.path, files, depth_dir=self.options.depth_dir)
        files.sort(key=lambda p: p.relative_to(self.path).as_posix())
        odd.sort()
        self.skipped = odd  # (key, problem): left out of the frames, listed by info()
        if not files:
            hint = "" if self.options.recursive else " (use --recursive to search sub-folders)"
            also = f"; skipped {odd[0][0]}: {odd[0][1]}" + (f" and {len(odd) - 1} more" if len(odd) > 1 else "") \
                if odd else ""
            raise InputError(self.path, f"folder holds no images ({', '.join(IMAGE_SUFFIXES)}){hint}{also}")
        return [(p.relative_to(self.path).as_posix(), p) for p in files]

    def info(self, *, progress: ProgressFn | None = None) -> ImagesInfo:
        out = super().info(progress=progress)
        if getattr(self, "skipped", None):
            out["skipped"] = [{"file": key, "problem": problem} for key, problem in self.skipped]
        return out


class CocoImagesSource(_ImageListSource):
    """The images of a COCO dataset JSON, `file_name` resolved relative to the JSON's folder."""

    kind = "coco"

    def _list(self) -> list[tuple[str, Path]]:
        data = load_document(self.path, syntax="json", missing=None)  # a missing file: "cannot read: [Errno 2] ..."
        if not isinstance(data, dict) or not isinstance(data.get("images"), list):
            raise InputError(self.path, "not a COCO dataset: expected an object with an 'images' list")
        items = []
        self._image_dir = dataset_image_dir(Dataset(images=[], annotations=[], info=data, root=self.path.parent))
        for i, im in enumerate(data["images"]):
            if not isinstance(im, dict) or not isinstance(im.get("file_name"), str):
                raise InputError(self.path, f"images[{i}]: missing 'file_name'")
            items.append((im["file_name"], resolve_image_file(self.path.parent, im["file_name"], data)))
        if not items:
            raise InputError(self.path, "COCO dataset lists no images")
        missing = [key for key, p in items if not p.is_file()]
        if missing:
            if all("@" in key for key in missing) and all(isinstance(im, dict) and "topic" in im
                                                          for im in data["images"] if im.get("file_name") in missing):
                raise InputError(self.path, f"{len(missing)} of {len(items)} images are frames of a recording (e.g. "
                                 f"{missing[0]!r}), not image files: read the recording itself, or write its frames "
                                 "as images with `harvest extract`")
            dirs = image_search_dirs(self.path.parent, data)
            first = next(i for i, (key, _) in enumerate(items) if key == missing[0])
            raise InputError(self.path, f"images[{first}]: image file {missing[0]!r} not found ({len(missing)} of "
                             f"{len(items)} image files missing; looked in {', '.join(str(d) for d in dirs[:3])})")
        return items

    @property
    def image_dir(self) -> Path | None:
        return self._image_dir
