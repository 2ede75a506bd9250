"""Checks on output paths, run before any work: an `--out` of the wrong kind is bad input (exit 3), named at once.

`check_output_dir` for outputs that are folders, `check_output_file` for outputs that are single files. A path
that does not exist yet is fine when the nearest existing ancestor is a folder (outputs create their parents).

`claim_output_dir` / `claim_output_file` add the one rule every writing command follows (SPEC §3): an output that
already holds results is never replaced silently. `--resume` continues it, `--overwrite` replaces it (a folder's
earlier outputs, and only those, are taken out first, so none goes stale), and otherwise the command refuses
(UsageError, exit 2). An empty folder or an empty file holds no results.

Inside `replacing_outputs()` (cli.main runs every command in one, core/many.py every source) the earlier outputs
are not removed at once but moved into DIR/.replaced/: they go when the command succeeds, and come back (the new
run's outputs removed) when it fails, so a replacement that stops on bad input loses nothing. Outside one they
are removed at once.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import stat
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

from harvestcli.core.errors import InputError, UsageError

# What each command writes into its output folder (names or glob patterns relative to it): their presence is
# "results", and --overwrite removes exactly these. args.yaml alone is no result (a folder may hold another
# command's: evaluate beside detect), but --overwrite removes it with the rest, so that an old args.yaml never
# describes outputs it did not make.
ARGS_NAME = "args.yaml"
OUTPUT_NAMES: dict[str, tuple[str, ...]] = {
    "extract": ("images.json", "camera.yaml", "color", "depth"),
    "convert": ("labels.json", "data.yaml", "annotations.xml", "images", "labels", "Annotations", "JPEGImages",
                "ImageSets", "SegmentationObject", "SegmentationClass"),
    "synth": (ARGS_NAME, "annotations.json", "fruits_gt.json", "occupancy_gt.json", "camera.yaml", "robot.yaml",
              "color", "depth", "semantic", ".parts", "recording.bag", "recording", "recording.mcap"),
    "label": (ARGS_NAME, "labels.json", "review.csv", "labeller.npz", "labeller.json", "labeller_filter.pt",
              "labeller.pt", "yolo", "voc", "labelme", "cvat", "overlays"),
    "train": (ARGS_NAME, "weights", "metrics.csv", "metrics.json", "results.csv", "results.png", "pr_curve.png",
              "f1_conf.png", "val_batch.jpg"),
    "detect": (ARGS_NAME, "predictions.json", "predictions.part.jsonl", "overlays"),
    "segment": (ARGS_NAME, "predictions.json", "predictions.part.jsonl", "semantic", "overlays"),
    "evaluate": (ARGS_NAME, "metrics.json", "per_image.csv", "pr_curve.png", "f1_conf.png"),
    "build-octree": (ARGS_NAME, "octree.json", "octree.ply", "cloud.ply", "octree.bt", "frames", "frames.json"),
    "run": (ARGS_NAME, "predictions.json", "predictions.part.jsonl", "semantic", "overlays", "octree", "fruits.json",
            "plan.json", "summary.json", "report.html", "run.part.jsonl", "workspace", "scene.mcap"),
    "ply": ("*.ply",),  # model-fruits --ply DIR
}


def _check_parents(path: Path) -> None:
    """The nearest existing ancestor of `path` must be a folder (the rest are created)."""
    for parent in path.parents:
        if os.path.lexists(parent):
            if not parent.is_dir():
                raise InputError(path, f"parent {parent} is not a folder")
            return


def check_output_dir(path: str | os.PathLike[str]) -> Path:
    """`path` as a Path when it can be an output folder: a folder, or missing under a folder; else InputError."""
    p = Path(path)
    if os.path.lexists(p):
        if p.is_dir():
            return p
        if not p.exists():
            raise InputError(p, "is a broken symbolic link, expected a folder")
        raise InputError(p, "exists and is not a folder")
    _check_parents(p)
    return p


def check_output_file(path: str | os.PathLike[str]) -> Path:
    """`path` as a Path when it can be an output file: a regular file (replaced), or missing under a folder; else
    InputError (a folder, a device or other special file, a parent that is a file)."""
    p = Path(path)
    if os.path.lexists(p):
        if p.is_dir():
            raise InputError(p, "is a folder, expected a file path")
        if not p.exists():  # a dangling link: the atomic rename replaces the link itself
            _check_parents(p)
            return p
        if not stat.S_ISREG(p.stat().st_mode):
            raise InputError(p, "is not a regular file, expected a file path")
        return p
    _check_parents(p)
    return p


def _contradict(resume: bool, overwrite: bool) -> None:
    if resume and overwrite:
        raise UsageError("--resume and --overwrite contradict each other")


def _refusal(what: str, *, resumable: bool, option: str) -> UsageError:
    how = "pass --resume to continue it, --overwrite to replace it" if resumable else "pass --overwrite to replace it"
    return UsageError(f"{what}: {how}, or choose another {option}")


def claim_output_dir(path: str | os.PathLike[str], command: str, *, resume: bool = False, overwrite: bool = False,
                     resumable: bool = False, option: str = "--out",
                     names: Iterable[str] | None = None) -> Path:
    """`path` as an output folder of `command` (see OUTPUT_NAMES, or `names`): refused (UsageError) when it holds
    that command's results and neither `resume` nor `overwrite` is set; with `overwrite` those results are removed
    (nothing else in the folder is touched). Wrong-kind paths are InputErrors as in `check_output_dir`."""
    _contradict(resume, overwrite)
    p = check_output_dir(path)
    if not p.is_dir():
        return p
    patterns = tuple(OUTPUT_NAMES[command] if names is None else names)
    found = sorted({hit for pat in patterns for hit in p.glob(pat)})
    if resume or not any(f.name != ARGS_NAME for f in found):
        return p
    if not overwrite:
        results = [f for f in found if f.name != ARGS_NAME]
        shown = ", ".join(f.name + ("/" if f.is_dir() and not f.is_symlink() else "") for f in results[:3])
        more = f" and {len(results) - 3} more" if len(results) > 3 else ""
        raise _refusal(f"{p} already holds the results of an earlier run ({shown}{more})",
                       resumable=resumable, option=option)
    if _FRAMES:
        _hold(p, found, patterns)
    else:
        for f in found:
            _remove(f)
    return p


def _remove(f: Path) -> None:
    if f.is_dir() and not f.is_symlink():
        shutil.rmtree(f)
    else:
        f.unlink(missing_ok=True)


# ---------------------------------------------------------------- replacing without losing

HELD_NAME = ".replaced"  # DIR/.replaced/: the earlier outputs an --overwrite run replaces, until it succeeds


@dataclass
class _Held:
    folder: Path  # the output folder
    patterns: tuple[str, ...]  # what its command writes (the new run's outputs, removed if it fails)
    names: list[str]  # what was moved into folder/HELD_NAME


_FRAMES: list[list[_Held]] = []


@contextlib.contextmanager
def replacing_outputs() -> Iterator[None]:
    """Run a command in it: the outputs its --overwrite claims are held (DIR/.replaced/) while it runs, removed
    when it ends normally, put back when it raises (a HarvestError, a bug; not Ctrl-C, after which the new,
    resumable run stays, as a resume expects)."""
    frame: list[_Held] = []
    _FRAMES.append(frame)
    try:
        yield
    except KeyboardInterrupt:
        _release(frame)
        raise
    except BaseException as err:
        code = err.code if isinstance(err, SystemExit) else getattr(err, "exit_code", 1)  # click's Exit too
        if code in (0, None):
            _release(frame)
        else:
            _restore(frame)
        raise
    else:
        _release(frame)
    finally:
        del _FRAMES[next(i for i in range(len(_FRAMES) - 1, -1, -1) if _FRAMES[i] is frame)]  # by identity:
        # two frames holding nothing are equal lists


def _held_now(folder: Path) -> _Held | None:
    here = os.path.realpath(folder)  # the same folder however it is spelled
    return next((h for frame in _FRAMES for h in frame if os.path.realpath(h.folder) == here), None)


def _hold(folder: Path, found: list[Path], patterns: tuple[str, ...]) -> None:
    held_dir = folder / HELD_NAME
    entry = _held_now(folder)
    if entry is None:
        if os.path.lexists(held_dir):  # left by a replacement that was killed: this one replaces it too
            _remove(held_dir)
        held_dir.mkdir()
        entry = _Held(folder=folder, patterns=patterns, names=[])
        _FRAMES[-1].append(entry)
    else:
        entry.patterns = tuple(dict.fromkeys(entry.patterns + patterns))
    for f in found:
        if os.path.lexists(held_dir / f.name):
            _remove(f)
        else:
            os.replace(f, held_dir / f.name)  # the same file system: a rename, no copy
            entry.names.append(f.name)


def _release(frame: list[_Held]) -> None:
    for h in frame:
        shutil.rmtree(h.folder / HELD_NAME, ignore_errors=True)


def _restore(frame: list[_Held]) -> None:
    for h in reversed(frame):
        held_dir = h.folder / HELD_NAME
        if not held_dir.is_dir():
            continue
        try:
            for f in sorted({hit for pat in h.patterns for hit in h.folder.glob(pat)}):
                if f != held_dir:
                    _remove(f)  # the failed run's outputs
            for name in h.names:
                os.replace(held_dir / name, h.folder / name)
            held_dir.rmdir()
        except OSError:
            pass  # what could not come back stays in DIR/.replaced/, not lost


def claim_output_file(path: str | os.PathLike[str], *, resume: bool = False, overwrite: bool = False,
                      resumable: bool = False, option: str = "--out") -> Path:
    """`path` as an output file: refused (UsageError) when it already holds something (a non-empty file) and
    neither `resume` nor `overwrite` is set. It is not removed here: the atomic write replaces it when done."""
    _contradict(resume, overwrite)
    p = check_output_file(path)
    if not (resume or overwrite) and p.is_file() and p.stat().st_size > 0:
        raise _refusal(f"{p} already exists", resumable=resumable, option=option)
    return p
