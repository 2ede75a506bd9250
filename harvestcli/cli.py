"""The `harvest` root app and `main()`, the one place that turns errors into a message and an exit code."""

from __future__ import annotations

import importlib
import os
import sys

import typer

try:  # Typer >= 0.20 vendors its own Click; older ones use the click package.
    from typer._click import exceptions as _click_exceptions
except ImportError:  # pragma: no cover
    from click import exceptions as _click_exceptions

from harvestcli import __version__
from harvestcli.core.errors import HarvestError, InputError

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
    None for anything else, which stays an internal error."""
    if not isinstance(err, OSError) or err.filename is None:
        return None
    reason = err.strerror or str(err)
    if err.filename2 is not None:
        return f"{err.filename} → {err.filename2}: {reason}"  # rename, link: both paths
    return f"{err.filename}: {reason}"


def main(argv: list[str] | None = None) -> int:
    """Run the CLI; returns the exit code (0 ok, 2 usage, 3 bad input, 4 known failure, 1 bug)."""
    debug = os.environ.get("HARVEST_DEBUG", "") not in ("", "0")
    try:
        result = app(args=argv, prog_name="harvest", standalone_mode=False)
        return int(result) if isinstance(result, int) else 0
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
    except KeyboardInterrupt:
        print("harvest: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0
    except Exception as err:  # noqa: BLE001 - the one place that catches everything
        if debug:
            raise
        line = _os_error_line(err)
        if line is not None:  # the system refused a named path (permissions, a folder for a file, ...): bad input
            print(_error_line(line), file=sys.stderr)
            return InputError.exit_code
        print(
            _error_line(f"internal error: {type(err).__name__}: {err} (set HARVEST_DEBUG=1 for the traceback; "
                        "please report it)"),
            file=sys.stderr,
        )
        return 1


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
