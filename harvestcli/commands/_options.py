"""Option types shared by commands, so every command spells SOURCE options the same way.

The SOURCE block (--color-topic ... --limit) is declared once, here: `SourceParams` holds the parsed values (one
default per option, the field's), `SOURCE_OPTIONS` the typer option of each, and a command takes the block as one
parameter:

    @app.command("extract")
    @many_sources("extract")
    @source_params()                     # or source_params("color_topic", "every", ...) for part of the block
    def extract(source: SourceArg, out: OutDir, src_params: SourceParams, ...):
        open_source(source, src_params.options(require_depth=require_depth))

Typer reads a command's options from its signature and has no dataclass parameters, so `source_params` does the
least it can: it replaces the one parameter annotated `SourceParams` by the block's options (in `SourceParams`'
field order, at that parameter's place), and builds the `SourceParams` from them before calling the command.
Nothing else of the signature changes, so the command's other options, its `--help` and `many_sources` (which
sees the flat options and hands them, plain values, to each unit) behave as if the options were written out.
`source_params` goes innermost (below `many_sources`) for that reason: a many-source Job, pickled for Ray, then
holds plain option values, not a SourceParams. Other ways were weighed: a typer callback or click context would
hide the options from the signature; one `SourceParams` built from `**kwargs` would lose typer's per-option
parsing. The defaults equal `core.io.sources.SourceOptions`' (tests/commands/test_options.py checks it); they are
restated here, not read from there, because that module imports numpy and `harvest --help` must stay fast.
The per-option aliases (ColorTopic, MaxDt, ...) and `source_options(...)` remain for code that spells the block out.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Annotated, Any, Optional

import typer

SOURCE_PANEL = "Source"


def number_check(*, above: float | None = None, multiple_of: int | None = None):
    """A typer `callback=` for number options, the one check every float option carries: NaN and ±inf are
    refused (typer's own min=/max= let NaN through where no bound is set, and ±inf past one side), and so is a
    value not strictly `above` (typer's bounds are inclusive) or not a `multiple_of` (the network's stride).
    Refusals read as typer's own: "Invalid value for '--x': ...", exit 2, before the command runs."""

    def check(value):
        if value is None:
            return value
        if isinstance(value, float) and not math.isfinite(value):
            raise typer.BadParameter("Input should be a finite number")
        if above is not None and not value > above:
            raise typer.BadParameter(f"Input should be greater than {above:g}")
        if multiple_of is not None and value % multiple_of:
            raise typer.BadParameter(f"Input should be a multiple of {multiple_of}")
        return value

    return check


finite = number_check()  # every float option: callback=finite, or one of these
positive = number_check(above=0)
stride32 = number_check(multiple_of=32)  # network input sizes (with min=32, max=MAX_IMGSZ)
MAX_IMGSZ = 4096
MAX_SEED = 2**32 - 1
MAX_WORKERS = 256

SourceArg = Annotated[
    Path,
    typer.Argument(
        help="Image file or folder, COCO .json, ROS1 .bag, ROS2 bag (folder/.db3/.mcap) or MCAP log.",
        show_default=False,
    ),
]
ColorTopic = Annotated[Optional[str], typer.Option("--color-topic", help="Colour image topic (default: the only one).", rich_help_panel=SOURCE_PANEL)]
DepthTopic = Annotated[Optional[str], typer.Option("--depth-topic", help="Depth image topic (default: the only one).", rich_help_panel=SOURCE_PANEL)]
InfoTopic = Annotated[Optional[str], typer.Option("--info-topic", help="CameraInfo topic (default: the one beside the image topic).", rich_help_panel=SOURCE_PANEL)]
MaxDt = Annotated[float, typer.Option("--max-dt", min=0.0, callback=finite, help="Pair depth with colour within this many seconds.", rich_help_panel=SOURCE_PANEL)]
DepthDir = Annotated[Optional[Path], typer.Option("--depth-dir", help="Folder of depth images named like the colour images (uint16 mm PNG or .npy metres).", rich_help_panel=SOURCE_PANEL)]
IntrinsicsFile = Annotated[Optional[Path], typer.Option("--intrinsics", help="ROS camera_info YAML or JSON {fx, fy, cx, cy, width, height}.", rich_help_panel=SOURCE_PANEL)]
ExtrinsicsFile = Annotated[Optional[Path], typer.Option("--extrinsics", help="YAML/JSON with T_color_depth (4x4, or {xyz, quat_xyzw}): registers a recording's depth camera into its colour camera when the recording holds no extrinsics (RealSense tf topics, /tf_static).", rich_help_panel=SOURCE_PANEL)]
DepthScale = Annotated[float, typer.Option("--depth-scale", callback=positive, help="Metres per unit of a uint16 depth PNG.", rich_help_panel=SOURCE_PANEL)]
Recursive = Annotated[bool, typer.Option("--recursive", help="Search image folders recursively (leaving out --depth-dir, and the depth/ and semantic/ folders beside a color/ folder).", rich_help_panel=SOURCE_PANEL)]
Every = Annotated[int, typer.Option("--every", min=1, help="Take every N-th frame.", rich_help_panel=SOURCE_PANEL)]
Start = Annotated[Optional[float], typer.Option("--start", min=0.0, callback=finite, help="Skip frames before S seconds from the recording's start.", rich_help_panel=SOURCE_PANEL)]
End = Annotated[Optional[float], typer.Option("--end", min=0.0, callback=finite, help="Stop at S seconds from the recording's start.", rich_help_panel=SOURCE_PANEL)]
Limit = Annotated[Optional[int], typer.Option("--limit", min=0, help="Read at most N frames.", rich_help_panel=SOURCE_PANEL)]

JsonFlag = Annotated[bool, typer.Option("--json", help="Print a one-line JSON summary as the last line on stdout.")]
NoProgress = Annotated[bool, typer.Option("--no-progress", help="No progress display.")]
OutDir = Annotated[Path, typer.Option("--out", "-o", help="Output folder.", show_default=False)]
Resume = Annotated[bool, typer.Option("--resume", help="Skip frames already in the output.")]
Overwrite = Annotated[bool, typer.Option("--overwrite", help="Replace the results already in the output (without it, the command refuses to).")]
Device = Annotated[str, typer.Option("--device", help="auto, cpu or cuda.")]

CONF_DEFAULT, MAX_DET_DEFAULT = 0.5, 300  # detect/segment
VAL_CONF, VAL_MAX_DET = 0.001, 300  # --val: what Ultralytics' `val` keeps, so evaluate sees the whole PR curve
ValFlag = Annotated[bool, typer.Option("--val", help=f"Keep low-scoring predictions too, for `harvest evaluate` "
                                       f"(AP, PR curve): --conf {VAL_CONF:g} --max-det {VAL_MAX_DET}, as Ultralytics' "
                                       "val does; an explicit --conf or --max-det still wins.")]


def conf_and_max_det(conf: float | None, max_det: int | None, *, val: bool) -> tuple[float, int]:
    """detect/segment's --conf and --max-det: as given, else the --val values with --val, else the defaults."""
    if conf is None:
        conf = VAL_CONF if val else CONF_DEFAULT
    if max_det is None:
        max_det = VAL_MAX_DET if val else MAX_DET_DEFAULT
    return conf, max_det


@dataclasses.dataclass(frozen=True)
class SourceParams:
    """The SOURCE options as given on the command line (CLI names and units: seconds for --max-dt, --start,
    --end). `options()` turns them into the core's SourceOptions."""

    color_topic: str | None = None
    depth_topic: str | None = None
    info_topic: str | None = None
    max_dt: float = 0.02
    depth_dir: Path | None = None
    intrinsics: Path | None = None
    extrinsics: Path | None = None
    depth_scale: float = 0.001
    recursive: bool = False
    every: int = 1
    start: float | None = None
    end: float | None = None
    limit: int | None = None

    def options(self, *, require_depth: bool = False, **fixed):
        """The core SourceOptions; `fixed` sets options a command does not offer (label: depth_topic="none")."""
        from harvestcli.core.io.sources import SourceOptions

        p = dataclasses.replace(self, **fixed)
        return SourceOptions(
            color_topic=p.color_topic, depth_topic=p.depth_topic, info_topic=p.info_topic, max_dt_s=p.max_dt,
            depth_dir=p.depth_dir, intrinsics_path=p.intrinsics, extrinsics_path=p.extrinsics,
            depth_scale=p.depth_scale, recursive=p.recursive, every=p.every, start_s=p.start, end_s=p.end,
            limit=p.limit, require_depth=require_depth,
        )


SOURCE_OPTIONS = {  # SourceParams field -> its typer option (the aliases above, which not yet converted commands use)
    "color_topic": ColorTopic, "depth_topic": DepthTopic, "info_topic": InfoTopic, "max_dt": MaxDt,
    "depth_dir": DepthDir, "intrinsics": IntrinsicsFile, "extrinsics": ExtrinsicsFile, "depth_scale": DepthScale,
    "recursive": Recursive, "every": Every, "start": Start, "end": End, "limit": Limit,
}


def option_group(group: type, options: dict[str, Any], *names: str):
    """Give a command the options of dataclass `group` (`names`, default: all its fields; each field's typer option
    from `options`) in place of its one parameter annotated `group`; the command gets them as that parameter. The
    options take that parameter's place in the signature, so --help lists them where it stood."""
    import inspect
    import typing

    fields = [f for f in dataclasses.fields(group) if not names or f.name in names]
    unknown = set(names) - {f.name for f in fields}
    if unknown:
        raise TypeError(f"not {group.__name__} fields: {sorted(unknown)}")

    def deco(fn):
        hints = typing.get_type_hints(fn, include_extras=True)
        sig = inspect.signature(fn)
        target = next((p.name for p in sig.parameters.values() if hints.get(p.name) is group), None)
        if target is None:
            raise TypeError(f"{fn.__name__} has no parameter annotated {group.__name__}")
        params = []
        for p in sig.parameters.values():
            if p.name != target:
                params.append(p.replace(annotation=hints.get(p.name, p.annotation)))
                continue
            params += [inspect.Parameter(f.name, inspect.Parameter.POSITIONAL_OR_KEYWORD, default=f.default,
                                         annotation=options[f.name]) for f in fields]

        def wrapper(**kwargs):
            kwargs[target] = group(**{f.name: kwargs.pop(f.name) for f in fields if f.name in kwargs})
            return fn(**kwargs)

        wrapper.__signature__ = sig.replace(parameters=params)
        wrapper.__annotations__ = {p.name: p.annotation for p in params}
        wrapper.__doc__, wrapper.__name__, wrapper.__module__ = fn.__doc__, fn.__name__, fn.__module__
        wrapper.__qualname__ = fn.__qualname__
        return wrapper

    return deco


def source_params(*names: str):
    """Give a command the SOURCE options `names` (default: all of SourceParams' fields) in place of its one
    parameter annotated `SourceParams`; the command gets them as that parameter (see the module docstring)."""
    return option_group(SourceParams, SOURCE_OPTIONS, *names)


def source_options(*, require_depth: bool = False, **given):
    """The core SourceOptions from SOURCE options given by CLI name (`max_dt=`, `start=`, ...): for commands
    that still spell the block out; a converted one takes a SourceParams (`source_params`) and calls its
    `options()`."""
    return SourceParams(**given).options(require_depth=require_depth)


# ---------------------------------------------------------------- several SOURCEs (SPEC §3 "Many recordings")
MANY_PANEL = "Many recordings"
SourcesArg = Annotated[
    list[Path],
    typer.Argument(
        help="Image file or folder, COCO .json, ROS1 .bag, ROS2 bag (folder/.db3/.mcap) or MCAP log; several, a "
             "glob, or @list.txt (one per line): each source's outputs then go to DIR/<source name>/, with "
             "DIR/manifest.json.",
        show_default=False, metavar="SOURCE",
    ),
]
EngineOpt = Annotated[str, typer.Option("--engine", help="Several sources: local (one after another, here) or ray "
                                        "(over a Ray cluster: pip install 'harvestcli\\[cluster]').",
                                        rich_help_panel=MANY_PANEL)]
RayAddress = Annotated[Optional[str], typer.Option("--ray-address", help="--engine ray: a cluster to join (auto, "
                                                   "ray://HOST:10001); default: a local Ray on this machine's cores.",
                                                   rich_help_panel=MANY_PANEL)]
RayWorkers = Annotated[Optional[int], typer.Option("--ray-workers", min=1, max=MAX_WORKERS, help="--engine ray: "
                                                   "worker actors (default: the cluster's CPUs / threads per worker).",
                                                   rich_help_panel=MANY_PANEL)]
ThreadsPerWorker = Annotated[int, typer.Option("--threads-per-worker", min=1, max=MAX_WORKERS, help="--engine ray: "
                                               "CPU threads (and Ray CPUs) per worker.", rich_help_panel=MANY_PANEL)]
WindowOpt = Annotated[Optional[float], typer.Option("--window", callback=positive, metavar="SECONDS", help="--engine "
                                                  "ray: cut each recording into windows this long (half-open, from "
                                                  "its stamps), spread over the workers and merged in frame order "
                                                  "into DIR/<source name>/ (not with --every or --limit).",
                                                  rich_help_panel=MANY_PANEL)]
FailFast = Annotated[bool, typer.Option("--fail-fast", help="Several sources: stop at the first that fails (the rest "
                                        "are marked skipped).", rich_help_panel=MANY_PANEL)]


def many_sources(command: str, *, out_param: str = "out", per_source_files: tuple[str, ...] = (),
                 per_source_inputs: dict[str, str] | None = None, out_file: str | None = None,
                 window_merge: str | None = None):
    """Turn a one-SOURCE command into one taking several (see core/many.py). One source runs the command exactly
    as before; two or more run it once per source into DIR/<name>/ (file options in `per_source_files`, e.g.
    --mcap-out, go into that folder under their own file name), with the manifest, --engine and --fail-fast.
    `per_source_inputs` {option: file name}: an input option naming an earlier many-source run's DIR (it holds
    manifest.json) reads DIR/<name>/<file name> for each source (model-fruits --predictions runs/detect).
    `out_file`: the command's --out is a file; with several sources --out is the folder and each source writes
    DIR/<name>/<out_file>. `window_merge` ("module:function", see core/many_windows.py): the command takes
    --window, cutting recordings into windows of frames as Ray work units, joined by that function."""
    import inspect
    import typing

    def deco(fn):
        from harvestcli.core import many, many_ray

        hints = typing.get_type_hints(fn, include_extras=True)
        sig = inspect.signature(fn)
        params = []
        for p in sig.parameters.values():
            ann = hints.get(p.name, p.annotation)
            if p.name in (per_source_inputs or {}):
                ann = _dir_ok(ann)  # it may name an earlier many-source run's DIR
            params.append(p.replace(name="sources", annotation=SourcesArg) if p.name == "source"
                          else p.replace(annotation=ann))
        for name, ann, default in (("engine", EngineOpt, "local"), ("ray_address", RayAddress, None),
                                   ("ray_workers", RayWorkers, None), ("threads_per_worker", ThreadsPerWorker, 1),
                                   ("fail_fast", FailFast, False), ("window", WindowOpt, None)):
            if name == "window" and window_merge is None:
                continue
            params.append(inspect.Parameter(name, inspect.Parameter.POSITIONAL_OR_KEYWORD, default=default,
                                            annotation=ann))
        resumable = "resume" in sig.parameters

        def unit(*, source: Path, out: Path, resume: bool, overwrite: bool, options: dict):
            from harvestcli.commands._console import capture_json
            from harvestcli.core.many import MANIFEST_NAME

            kw = dict(options, source=source, json_out=True)
            kw[out_param] = out / out_file if out_file else out
            for name, file_name in (per_source_inputs or {}).items():
                given = kw.get(name)
                if given is not None and (Path(given) / MANIFEST_NAME).is_file():
                    kw[name] = many.earlier_output(Path(given), source) / file_name  # by the source, not the name
            for name in per_source_files:
                if kw.get(name) is not None:
                    kw[name] = out / Path(kw[name]).name
            if resumable:
                kw["resume"], kw["overwrite"] = resume, overwrite and not resume
            else:
                kw["overwrite"] = overwrite or resume
            with capture_json() as got:
                fn(**kw)
            return got[-1] if got else {}

        many.register(command, unit)
        if window_merge is not None:
            from harvestcli.core import many_windows

            many_windows.register_merge(command, window_merge)

        def wrapper(**kwargs):
            sources = kwargs.pop("sources")
            engine = kwargs.pop("engine")
            ray_opts = many_ray.RayOptions(address=kwargs.pop("ray_address"), workers=kwargs.pop("ray_workers"),
                                       threads_per_worker=kwargs.pop("threads_per_worker"))
            fail_fast = kwargs.pop("fail_fast")
            window = kwargs.pop("window", None)
            from harvestcli.core.errors import InputError, UsageError
            from harvestcli.core.many_windows import check_window_options

            if engine not in many.ENGINES:
                raise UsageError(f"--engine must be one of {', '.join(many.ENGINES)}, got {engine!r}")
            check_window_options(command, window, engine=engine, options=kwargs)
            if engine == "ray":
                many_ray.import_ray()  # exit 2 with the install hint, before any work
            paths = many.expand_sources(sources)
            # one source runs as before, unless --window spreads it or DIR is a many-source run's: DIR/<name>/
            given_out = kwargs.get(out_param)
            into_many = given_out is not None and (Path(given_out) / many.MANIFEST_NAME).is_file()
            if len(paths) == 1 and window is None and not into_many:
                return fn(source=paths[0], **kwargs)
            return _run_many(command, fn.__module__, paths, kwargs, engine=engine, ray_opts=ray_opts,
                             fail_fast=fail_fast, out_param=out_param, InputError=InputError, window=window)

        wrapper.__signature__ = sig.replace(parameters=params)
        wrapper.__annotations__ = {p.name: p.annotation for p in params}
        wrapper.__doc__, wrapper.__name__, wrapper.__module__ = fn.__doc__, fn.__name__, fn.__module__
        return wrapper

    return deco


def _dir_ok(ann):
    """`ann` (Annotated[T, typer.Option(...)]) with the option accepting a folder too."""
    import copy
    import typing

    base, *extras = typing.get_args(ann)
    extras = [copy.copy(e) for e in extras]
    for e in extras:
        if getattr(e, "dir_okay", None) is False:
            e.dir_okay = True
    return Annotated[(base, *extras)] if extras else ann


def _run_many(command, module, paths, kwargs, *, engine, ray_opts, fail_fast, out_param, InputError, window=None):
    from harvestcli.commands._console import print_json_line, stdout_console
    from harvestcli.core import many
    from harvestcli.core.paths import check_output_dir

    out = check_output_dir(kwargs[out_param])
    resume, overwrite, json_out = kwargs.get("resume", False), kwargs.get("overwrite", False), kwargs["json_out"]
    units = many.plan_units(paths, out, command=command, resume=resume, overwrite=overwrite)
    options = {k: v for k, v in kwargs.items() if k not in (out_param, "resume", "overwrite", "json_out")}
    job = many.Job(command=command, module=module, out=str(out), options=options, overwrite=overwrite,
                   window_s=window)

    def on_unit(u):
        if json_out:
            return
        what = ", ".join(f"{v} {k}" for k, v in list(u.counts.items())[:3])
        line = f"{u.source}: {u.status}" + (f" ({what})" if what else "") + (f": {u.reason}" if u.reason else "")
        stdout_console().print(f"{line} → {out / u.name}", markup=False)

    totals = many.run_many(job, units, engine=engine, fail_fast=fail_fast, ray_options=ray_opts, on_unit=on_unit)
    if json_out:
        print_json_line({"command": command, "engine": engine, **totals})
    else:
        stdout_console().print(f"{totals['done']} of {totals['sources']} sources done"
                               + (f", {totals['failed']} failed" if totals["failed"] else "")
                               + (f", {totals['skipped']} skipped" if totals["skipped"] else "")
                               + f" → {totals['manifest']}", markup=False)
    if totals["failed"]:
        first = next(u for u in units if u.given and u.status == "failed")
        why = first.reason if first.reason and first.reason.startswith(first.source) else f"{first.source}: {first.reason}"
        raise InputError(Path(totals["manifest"]), f"{totals['failed']} of {totals['sources']} sources failed "
                         f"(first: {why})")
    return 0
