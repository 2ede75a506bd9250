"""The `harvest` root app and `main()`, the one place that turns errors into a message and an exit code."""

from __future__ import annotations

import errno
import importlib
import os
import signal
import sys

import typer

try:  # Typer >= 0.20 vendors its own Click; older ones use the click package.
    from typer._click import exceptions as _click_exceptions
except ImportError:  # pragma: no cover
    from click import exceptions as _click_exceptions

from harvestcli import __version__
from harvestcli.core.errors import HarvestError, InputError
from harvestcli.core.paths import replacing_outputs

# A write the system refused for want of room (full disk, `ulimit -f`, quota): a known failure (exit 4), not bad
# input.
NO_ROOM = frozenset({errno.ENOSPC, errno.EFBIG, errno.EDQUOT})

# Each module owns a Typer app with one working command. Heavy libraries (torch, open3d) are imported
# inside the command bodies so `harvest --help` stays fast.
COMMAND_MODULES: tuple[str, ...] = (
    "info",
    "extract",
    "convert",
    "synth",
    "label",
    "train",
    "evaluate",
    "detect",
    "segment",
    "export",
    "build_octree",
    "model_fruits",
    "plan",
    "run",
    "demo",
)

app = typer.Typer(
    name="harvest",
    help="Offline vision toolkit for apple-harvesting robots: recordings → labels, models, detections, "
    "fruit poses, obstacle maps and pick plans.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    context_settings={"help_option_names": ["-h", "--help"]},
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"harvest {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True, help="Print the version."),
) -> None:
    """Offline vision toolkit for apple-harvesting robots."""


for _name in COMMAND_MODULES:
    app.add_typer(importlib.import_module(f"harvestcli.commands.{_name}").app)


def _error_line(message: str) -> str:
    # One line, always: multi-line library messages are folded.
    return "harvest: error: " + " ".join(str(message).split())


def _os_error_line(err: BaseException) -> str | None:
    """`PATH: reason` for an OSError that names a path (a late write into a folder, no permission, a full disk);
    the reason alone for a write refused for want of room that names none; None for anything else, which stays an
    internal error."""
    if not isinstance(err, OSError):
        return None
    reason = err.strerror or str(err)
    if err.filename is None:
        return f"a write failed: {reason}" if err.errno in NO_ROOM else None
    if err.filename2 is not None:
        return f"{err.filename} → {err.filename2}: {reason}"  # rename, link: both paths
    return f"{err.filename}: {reason}"


class _Signals:
    """For one run of main: Ctrl-C is noted (typer turns KeyboardInterrupt into a silent exit 130) and still raises
    KeyboardInterrupt, so every `finally` and atomic write cleans up; SIGXFSZ is ignored, so a write past
    `ulimit -f` fails with EFBIG (named, exit 4) instead of the signal killing the process."""

    def __init__(self) -> None:
        self.interrupted = False
        self._saved: dict[int, object] = {}

    def _on_sigint(self, signum: int, frame: object) -> None:
        self.interrupted = True
        signal.default_int_handler(signum, frame)

    def __enter__(self) -> _Signals:
        try:
            if signal.getsignal(signal.SIGINT) is signal.default_int_handler:
                self._saved[signal.SIGINT] = signal.signal(signal.SIGINT, self._on_sigint)
            if hasattr(signal, "SIGXFSZ"):
                self._saved[signal.SIGXFSZ] = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        except ValueError:  # not the main thread: leave the signals alone
            pass
        return self

    def __exit__(self, *exc: object) -> None:
        for sig, handler in self._saved.items():
            signal.signal(sig, handler)


def _interrupted_line(argv: list[str] | None) -> str:
    """What an interrupted command says: how to go on where it has --resume."""
    args = list(sys.argv[1:] if argv is None else argv)
    name = next((a for a in args if not a.startswith("-")), None)
    try:
        command = typer.main.get_command(app).commands.get(name)  # type: ignore[attr-defined]
        resumable = command is not None and any("--resume" in p.opts for p in command.params)
    except Exception:  # noqa: BLE001 - the message only loses its hint
        resumable = False
    return "harvest: interrupted; rerun with --resume to continue" if resumable else "harvest: interrupted"


def main(argv: list[str] | None = None) -> int:
    """Run the CLI; returns the exit code (0 ok, 2 usage, 3 bad input, 4 known failure, 1 bug, 130 interrupted)."""
    with _Signals() as signals:
        try:
            code = _main(argv)
        except KeyboardInterrupt:  # one that got past typer
            signals.interrupted = True
            code = 130
        if signals.interrupted:
            print(_interrupted_line(argv), file=sys.stderr)
            return 130
        return code


def _main(argv: list[str] | None) -> int:
    debug = os.environ.get("HARVEST_DEBUG", "") not in ("", "0")
    try:
        with replacing_outputs():  # an --overwrite that fails puts the earlier outputs back
            result = app(args=argv, prog_name="harvest", standalone_mode=False)
            code = int(result) if isinstance(result, int) else 0
            if code:
                raise typer.Exit(code)
        return code
    except typer.Exit as err:
        return err.exit_code
    except typer.Abort:
        print("harvest: aborted", file=sys.stderr)
        return 130
    except _click_exceptions.ClickException as err:
        err.show()
        return err.exit_code
    except HarvestError as err:
        if debug:
            raise
        print(_error_line(str(err)), file=sys.stderr)
        return err.exit_code
    except BrokenPipeError:
        return 0
    except Exception as err:  # noqa: BLE001 - the one place that catches everything
        if debug:
            raise
        line = _os_error_line(err)
        if line is not None:  # the system refused a named path (permissions, a folder for a file, ...): bad input
            print(_error_line(line), file=sys.stderr)  # ... or it had no room for a write: a known failure
            return HarvestError.exit_code if err.errno in NO_ROOM else InputError.exit_code
        print(
            _error_line(f"internal error: {type(err).__name__}: {err} (set HARVEST_DEBUG=1 for the traceback; "
                        "please report it)"),
            file=sys.stderr,
        )
        return 1


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
