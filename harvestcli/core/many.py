"""Many recordings at once (SPEC §3 "Many recordings"): several SOURCEs for one command, each source's outputs in
DIR/<source name>/, DIR/manifest.json listing every source with its status, counts and seconds.

The work unit is one source. `run_many` runs the units with an engine:

- `local` (the default): one after another in this process. Models are loaded once for all of them: a command
  loads its network through `shared(key, factory)`, which keeps it for the rest of the run.
- `ray`: the units are spread over Ray actors (a local Ray, or a cluster with `address`), each actor loading the
  model once and running the same unit function, so each source's folder holds the same bytes as with `local`.
  An actor that dies is restarted and its unit retried by Ray; the retry resumes the unit's folder (the
  commands' own frame-level --resume), so no frame is lost or written twice. That engine is core/many_ray.py,
  imported (with Ray) only for it.

A long recording can be cut into windows of frames (`Job.window_s`, --window): each window is a unit of its own
for the engine, and the driver merges a source's windows into its folder (core/many_windows.py).

The manifest is written by the driver alone, atomically, each time a unit finishes. Statuses: `done`, `failed`
(with the one-line reason), `skipped` (not run: --fail-fast stopped the run first), `pending` (not yet run; an
interrupted run's manifest shows which to resume).
"""

from __future__ import annotations

import glob
import importlib
import json
import os
import time
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from harvestcli.core.errors import HarvestError, InputError, UsageError
from harvestcli.core.many_ray import RayOptions, one_line, run_ray
from harvestcli.core.many_windows import WINDOWS_DIR, Collector, Task, plan_tasks, window_out
from harvestcli.core.paths import ARGS_NAME, replacing_outputs

MANIFEST_NAME = "manifest.json"
MARKS_DIR = ".many"  # DIR/.many/<name>.started: a unit that began in this run (a Ray retry resumes it)
ENGINES = ("local", "ray")
# test hook: a path; the first Ray unit to start while it does not exist creates it and kills its worker
DIE_ONCE_ENV = "HARVEST_TEST_RAY_DIE_ONCE"
_GLOB_CHARS = set("*?[")
RESERVED_NAMES = (MANIFEST_NAME, MARKS_DIR, WINDOWS_DIR)  # DIR's own entries: never a source's folder
NAME_MAX = 120
STATUSES = ("done", "failed", "skipped", "pending")
_SETTINGS = frozenset({"parameters", "imgsz", "batch", "workers", "seed", "every", "limit", "max_det", "tile"})

# ---------------------------------------------------------------- sources and names


def expand_sources(args: Sequence[str | os.PathLike[str]]) -> list[Path]:
    """The sources the arguments name: paths as given, globs expanded (sorted), `@list.txt` read (one source per
    line, `#` comments and blank lines left out, relative paths from the list's folder). A source named twice
    runs once. InputError for a list that cannot be read or a glob that matches nothing."""
    out: list[Path] = []
    seen: set[str] = set()

    def add(p: Path) -> None:
        key = os.path.normcase(os.path.abspath(p))
        if key not in seen:
            seen.add(key)
            out.append(p)

    def one(text: str, base: Path | None) -> None:
        p = Path(text)
        if base is not None and not p.is_absolute():
            p = base / p
        if not os.path.lexists(p) and _GLOB_CHARS & set(str(p)):
            hits = sorted(glob.glob(str(p)))
            if not hits:
                raise InputError(p, "matches no file")
            for h in hits:
                add(Path(h))
        else:
            add(p)

    for arg in args:
        text = os.fspath(arg)
        if text.startswith("@") and len(text) > 1:
            listing = Path(text[1:])
            try:
                lines = listing.read_text(encoding="utf-8-sig").splitlines()  # -sig: Notepad's BOM
            except (OSError, UnicodeDecodeError) as err:
                raise InputError(listing, f"cannot read the source list ({getattr(err, 'strerror', None) or err})") from err
            entries = [ln.strip() for ln in lines if ln.strip() and not ln.strip().startswith("#")]
            if not entries:
                raise InputError(listing, "lists no source")
            for entry in entries:
                one(entry, listing.parent)
        else:
            one(text, None)
    return out


def source_name(path: Path) -> str:
    """A source's folder name before it is made unique: its file or folder name without the suffix."""
    p = Path(os.path.abspath(path))
    name = p.name
    try:
        folder = p.is_dir()
    except OSError:  # a name too long for the file system: it fails as a source, named by its stem
        folder = False
    if p.suffix and not folder:
        name = p.stem
    return name or "source"


def source_key(source: str | os.PathLike[str]) -> str:
    """What identifies a source across runs (a manifest's `path`): its absolute, normalised path."""
    return os.path.normcase(os.path.abspath(source))


def unique_names(sources: Sequence[Path], *, taken: Sequence[str] = ()) -> list[str]:
    """File-safe folder names, unique (case-insensitively) in the order given and against `taken` (an earlier
    manifest's names), by the frame-stem rule of core/names.py: the first keeps the plain name, later ones get
    `_2`, `_3`, ... Leading dots go (no `.`/`..`, no hidden folders), names stop at NAME_MAX characters (room
    for the suffixes of the run's marker files), and DIR's own entries are never a name."""
    from harvestcli.core.names import file_safe

    used = {t.lower() for t in taken} | {r.lower() for r in RESERVED_NAMES}
    names = []
    for source in sources:
        base = file_safe(source_name(source)).lstrip(".")[:NAME_MAX].rstrip("._-") or "source"
        stem, n = base, 1
        while stem.lower() in used:
            n += 1
            stem = f"{base}_{n}"
        used.add(stem.lower())
        names.append(stem)
    return names


# ---------------------------------------------------------------- models shared across units

_SHARED: dict[Any, Any] | None = None


def shared(key: Any, factory: Callable[[], Any]) -> Any:
    """`factory()`, kept for the rest of a many-source run (or of a Ray worker's life) under `key`, so every
    source uses the network loaded for the first. Outside such a run: `factory()` each time."""
    if _SHARED is None:
        return factory()
    if key not in _SHARED:
        _SHARED[key] = factory()
    return _SHARED[key]


# ---------------------------------------------------------------- units and the manifest


@dataclass
class Unit:
    name: str  # the folder under DIR
    source: str
    resume: bool = False  # continue a partial folder (manifest --resume)
    status: str = "pending"
    reason: str | None = None
    counts: dict[str, Any] = field(default_factory=dict)
    seconds: float | None = None
    given: bool = True  # False: listed by the earlier manifest of a --resume but not named this time (kept as is)


@dataclass
class Job:
    """What a worker needs to run units: the command's module (imported, it registers its unit function) and the
    options every unit shares."""

    command: str
    module: str
    out: str
    options: dict[str, Any]
    overwrite: bool = False
    run_id: str = field(default_factory=lambda: uuid.uuid4().hex)
    die_once: str | None = None
    window_s: float | None = None  # cut recordings into windows this long (--window, --engine ray)


_UNIT_FUNCTIONS: dict[str, Callable[..., dict[str, Any]]] = {}


def register(command: str, fn: Callable[..., dict[str, Any]]) -> None:
    """`fn(source=Path, out=Path, resume=bool, overwrite=bool, options=dict) -> summary dict`: one source of
    `command` into its own folder (registered by the command's module when it is imported)."""
    _UNIT_FUNCTIONS[command] = fn


def run_unit(job: Job, name: str, source: str, resume: bool,
             window: tuple[int, float | None, float | None] | None = None) -> dict[str, Any]:
    """Run one unit (`window` (k, start, end): window k of it, into its private folder with --start/--end);
    returns {"status", "reason", "counts", "seconds"}. A bad source is a `failed` result, not an exception
    (Ctrl-C and exits still propagate)."""
    importlib.import_module(job.module)
    fn = _UNIT_FUNCTIONS[job.command]
    options = dict(job.options)
    if window is None:
        out = Path(job.out) / name
        mark = Path(job.out) / MARKS_DIR / f"{name}.started"
    else:
        out = window_out(Path(job.out), name, window[0])
        mark = Path(job.out) / MARKS_DIR / f"{name}.{window[0]}.started"
        options.update(start=window[1], end=window[2])
    t0 = time.perf_counter()
    try:  # the marker too: a folder it cannot be written in fails this unit alone
        # a retry (Ray restarted a dead worker) resumes what the lost attempt wrote; one that wrote nothing starts
        # fresh
        retry = (mark.is_file() and mark.read_text(encoding="utf-8").strip() == job.run_id
                 and out.is_dir() and any(out.iterdir()))
        if not mark.is_file():
            mark.parent.mkdir(parents=True, exist_ok=True)
            mark.write_text(job.run_id + "\n", encoding="utf-8")
        if job.die_once and not os.path.exists(job.die_once):
            Path(job.die_once).write_text(name + "\n", encoding="utf-8")
            os._exit(1)  # the test hook: a worker dies on its first unit, once
        with replacing_outputs():  # an --overwrite of this source that fails puts its earlier outputs back
            summary = fn(source=Path(source), out=out, resume=resume or retry,
                         overwrite=job.overwrite and not retry, options=options)
    except HarvestError as err:
        return {"status": "failed", "reason": one_line(err), "counts": {}, "seconds": _secs(t0)}
    except OSError as err:
        where = f"{err.filename}: " if getattr(err, "filename", None) else ""
        return {"status": "failed", "reason": one_line(f"{where}{err.strerror or err}"), "counts": {},
                "seconds": _secs(t0)}
    except Exception as err:  # noqa: BLE001 - one bad source must not stop the others; named in the manifest
        if os.environ.get("HARVEST_DEBUG", "") not in ("", "0"):
            raise  # the traceback, as for one source
        return {"status": "failed", "reason": one_line(f"{type(err).__name__}: {err}"), "counts": {},
                "seconds": _secs(t0)}
    if retry and not resume:
        _args_as_given(out)
    mark.unlink(missing_ok=True)
    counts = {k: v for k, v in (summary or {}).items()
              if isinstance(v, int) and not isinstance(v, bool) and k not in _SETTINGS
              and not k.endswith("_ns")}
    return {"status": "done", "reason": None, "counts": counts, "seconds": _secs(t0)}


def run_unit_in_worker(job: Job, name: str, source: str, resume: bool,
                       window: tuple[int, float | None, float | None] | None = None) -> dict[str, Any]:
    """`run_unit` in a Ray worker process, whose models are kept for its whole life (`shared`)."""
    global _SHARED
    if _SHARED is None:
        _SHARED = {}
    return run_unit(job, name, source, resume, window)


def _args_as_given(out: Path) -> None:
    """A retry resumed its lost attempt's folder, so the command wrote `resume: true` into args.yaml; the run was
    not a --resume, and an unbroken run's args.yaml says so: the same bytes, as the merge of --window's parts
    gives them too (detect/merge.merge_args)."""
    import yaml

    from harvestcli.core.atomic import write_yaml

    path = out / ARGS_NAME
    try:
        args = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (OSError, yaml.YAMLError):
        return  # no settings file (extract writes none), or not ours to mend
    if isinstance(args, dict) and args.get("resume") is True:
        args["resume"] = False
        write_yaml(path, args)


def _secs(t0: float) -> float:
    return round(time.perf_counter() - t0, 3)


def read_manifest(out: Path) -> dict[str, Any] | None:
    """DIR's manifest, or None where there is none; InputError naming it when it is not one harvest writes
    (unreadable, not JSON, or fields of the wrong kind: its folder names are what --overwrite removes)."""
    path = out / MANIFEST_NAME
    if not os.path.lexists(path):
        return None
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as err:
        raise InputError(path, f"is not a readable manifest ({getattr(err, 'strerror', None) or err})") from None
    problem = _manifest_problem(data)
    if problem:
        raise InputError(path, f"is not a harvest manifest ({problem})")
    return data


def _manifest_problem(data: Any) -> str | None:
    if not isinstance(data, dict):
        return "not a JSON object"
    if not isinstance(data.get("command"), str):
        return "no command"
    units = data.get("units")
    if not isinstance(units, list):
        return "no list of units"
    for i, e in enumerate(units):
        if not isinstance(e, dict):
            return f"unit {i + 1} is not an object"
        name = e.get("name")
        if not isinstance(name, str) or not _plain_name(name):
            return f"unit {i + 1} has no plain folder name"
        if e.get("out", name) != name:
            return f"unit {i + 1}'s folder differs from its name"
        if not isinstance(e.get("source"), str) or not isinstance(e.get("path", ""), str):
            return f"unit {i + 1} has no source"
        if e.get("status") not in STATUSES:
            return f"unit {i + 1} has an unknown status"
        if not isinstance(e.get("counts") or {}, dict):
            return f"unit {i + 1}'s counts are not an object"
    return None


def _plain_name(name: str) -> bool:
    """One path component that names a folder inside DIR (not DIR itself, its parent or DIR's own entries)."""
    return (bool(name) and name not in (".", "..") and "/" not in name and "\\" not in name and "\0" not in name
            and name.lower() not in {r.lower() for r in RESERVED_NAMES})


def _unit_key(entry: dict[str, Any]) -> str:
    return entry.get("path") or source_key(entry["source"])


def earlier_output(run_dir: Path, source: str | os.PathLike[str]) -> Path:
    """The folder an earlier many-source run in `run_dir` gave `source` (by its path, not by name: the same
    name can mean another source in another run); InputError when its manifest lists no run of it."""
    manifest = read_manifest(run_dir)
    key = source_key(source)
    for e in (manifest or {}).get("units", []):
        if _unit_key(e) == key:
            return run_dir / e["name"]
    raise InputError(run_dir / MANIFEST_NAME, f"lists no run of {source}")


def _write_manifest(out: Path, job: Job, units: list[Unit], engine: str) -> None:
    from harvestcli.core.atomic import write_json

    by = {s: sum(u.status == s for u in units) for s in STATUSES}
    write_json(out / MANIFEST_NAME, {
        "command": job.command, "engine": engine, "sources": len(units), **by,
        "units": [{"name": u.name, "source": u.source, "path": source_key(u.source), "out": u.name,
                   "status": u.status, "reason": u.reason, "counts": u.counts, "seconds": u.seconds}
                  for u in units],
    }, indent=2)


def plan_units(sources: Sequence[Path], out: Path, *, command: str, resume: bool, overwrite: bool) -> list[Unit]:
    """The units of a run into `out`, named. Without an earlier manifest: one per source. With one, --resume
    keeps its units and names (matched by the source's path, in any order): those done stay done (unless their
    folder is gone), the others resume their folders, and sources it does not list join under names of their
    own; units it lists that are not named this time stay in it untouched (`given` False). An earlier manifest
    without --resume or --overwrite is refused, and one of another command with --resume (UsageError); with
    --overwrite its units' folders are removed first. No source's folder may be a source or hold one: a run
    into the sources' own folder is refused before anything is written or removed."""
    import shutil

    if resume and overwrite:
        raise UsageError("--resume and --overwrite contradict each other")
    old = read_manifest(out)
    if old is not None and not (resume or overwrite) and _never_started(old, out):
        old = None  # a run that stopped before its first source (Ray not reached, a bad option): nothing to keep
    if old is not None and not (resume or overwrite):
        raise UsageError(f"{out} already holds the results of an earlier run ({MANIFEST_NAME}): pass --resume to "
                         "continue it, --overwrite to replace it, or choose another --out")
    if old is not None and resume and old["command"] != command:
        raise UsageError(f"{out / MANIFEST_NAME} is the manifest of `harvest {old['command']}`, not of "
                         f"`harvest {command}`: choose another --out")
    earlier = old["units"] if old is not None and resume else []
    units = [Unit(name=e["name"], source=e["source"], status=e["status"], reason=e.get("reason"),
                  counts=dict(e.get("counts") or {}), seconds=e.get("seconds"), given=False) for e in earlier]
    by_key = {_unit_key(e): u for e, u in zip(earlier, units)}
    new_sources = [s for s in sources if source_key(s) not in by_key]
    for s, name in zip(new_sources, unique_names(new_sources, taken=[u.name for u in units])):
        by_key[source_key(s)] = Unit(name=name, source=str(s))
        units.append(by_key[source_key(s)])
    for s in sources:
        u = by_key[source_key(s)]
        u.given, u.source = True, str(s)
    _refuse_sources_inside(out, [u.name for u in units if u.given]
                           + ([e["name"] for e in old["units"]] if old is not None and overwrite else []), sources)
    if old is not None and overwrite:
        mine = {u.name for u in units}
        for e in old["units"]:
            if e["name"] in mine:
                continue  # that unit replaces its own outputs (and keeps them if it fails)
            d = out / e["name"]
            if d.is_symlink():
                d.unlink()  # the link, not what it points to
            elif d.is_dir():
                shutil.rmtree(d)
        (out / MANIFEST_NAME).unlink(missing_ok=True)
        shutil.rmtree(out / WINDOWS_DIR, ignore_errors=True)
    if resume:
        for u in units:
            if not u.given:
                continue
            begun = (out / u.name).is_dir() or (out / WINDOWS_DIR / u.name).is_dir()  # or its windows
            if u.status == "done" and not (out / u.name).is_dir():
                u.status = "pending"  # its folder was removed since: run it again
            u.resume = u.status != "done" and begun
    shutil.rmtree(out / MARKS_DIR, ignore_errors=True)
    return units


def _never_started(manifest: dict[str, Any], out: Path) -> bool:
    return all(e["status"] == "pending" and not os.path.lexists(out / e["name"]) for e in manifest["units"]) and \
        not os.path.lexists(out / WINDOWS_DIR)


def _refuse_sources_inside(out: Path, names: Sequence[str], sources: Sequence[Path]) -> None:
    """UsageError when a source's folder DIR/NAME is a source or holds one (--out the sources' own folder):
    writing there would mix outputs into a recording, and --overwrite would remove it."""
    held: dict[str, Path] = {}  # each source and every folder above it -> the source
    for s in sources:
        p = Path(os.path.realpath(s))
        for q in (p, *p.parents):
            held.setdefault(os.path.normcase(str(q)), Path(s))
    for name in names:
        d = out / name
        inside = held.get(os.path.normcase(os.path.realpath(d)))
        if inside is not None:
            what = "is" if os.path.realpath(inside) == os.path.realpath(d) else "holds"
            raise UsageError(f"--out {out}: {d}, the folder for a source's outputs, {what} the source {inside}; "
                             "choose another --out")


# ---------------------------------------------------------------- engines


def run_many(job: Job, units: list[Unit], *, engine: str = "local", fail_fast: bool = False,
             ray_options: RayOptions | None = None,
             on_unit: Callable[[Unit], None] | None = None) -> dict[str, Any]:
    """Run every unit of this run (`given`) not yet done with `engine`, writing DIR/manifest.json as each
    finishes; returns the totals of this run's units. `on_unit(unit)` is told each finished unit (the command
    prints a line)."""
    if engine not in ENGINES:
        raise UsageError(f"--engine must be one of {', '.join(ENGINES)}, got {engine!r}")
    if job.window_s is not None and engine != "ray":
        raise UsageError("--window needs --engine ray")
    out = Path(job.out)
    out.mkdir(parents=True, exist_ok=True)
    job.die_once = os.environ.get(DIE_ONCE_ENV) or None
    todo = [u for u in units if u.given and u.status != "done"]
    for u in todo:
        u.status, u.reason = "pending", None
    _write_manifest(out, job, units, engine)

    def finished(u: Unit, result: dict[str, Any]) -> bool:
        u.status, u.reason, u.counts, u.seconds = (result["status"], result["reason"], result["counts"],
                                                   result["seconds"])
        _write_manifest(out, job, units, engine)
        if on_unit is not None:
            on_unit(u)
        return fail_fast and u.status == "failed"

    tasks = plan_tasks(todo, out, window_s=job.window_s, options=job.options)
    collect = Collector(out=out, command=job.command, tasks=tasks, finished=finished)
    try:
        if engine == "local":
            _run_local(job, tasks, collect)
        else:
            run_ray(job, tasks, collect, ray_options or RayOptions(), runner=run_unit_in_worker)
    finally:
        if fail_fast and any(u.status == "failed" for u in todo):
            for u in todo:
                if u.status == "pending":
                    u.status = "skipped"
        _write_manifest(out, job, units, engine)
    if not any(u.status == "pending" for u in todo):
        import shutil

        shutil.rmtree(out / MARKS_DIR, ignore_errors=True)
        if not any(u.status == "pending" for u in units):
            shutil.rmtree(out / WINDOWS_DIR, ignore_errors=True)
    given = [u for u in units if u.given]  # this run's sources (a --resume's manifest may list more)
    return {s: sum(u.status == s for u in given) for s in STATUSES} | {
        "sources": len(given), "manifest": str(out / MANIFEST_NAME)}


def _run_local(job: Job, tasks: list[Task], collect: Collector) -> None:
    global _SHARED
    saved, _SHARED = _SHARED, ({} if _SHARED is None else _SHARED)
    try:
        for t in tasks:
            if collect.wanted(t) and collect.done(t, run_unit(job, t.unit.name, t.unit.source, t.resume, t.window)):
                return
    finally:
        _SHARED = saved
