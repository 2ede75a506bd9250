"""Reading a small JSON or YAML document (calibration, extrinsics, robot.yaml, a COCO file): the one preamble.

Every reader says the same things the same way: a missing or unreadable file, malformed JSON at line/column, YAML
that does not parse (its message carries the line and column), each an `InputError` naming the file. The words
that differ between the readers ("no such extrinsics file", "not valid YAML") are parameters, so each keeps its
messages word for word. PyYAML is imported only when YAML is parsed.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from harvestcli.core.errors import InputError


def read_text(path: Path, *, missing: str | None = "no such file", cannot_read: str = "cannot read",
              folder: str | None = None) -> str:
    """The file's UTF-8 text. InputError `missing` when it does not exist (None: reported as unreadable),
    `folder` when it is a folder (None: reported as unreadable), else f"{cannot_read}: {err}"."""
    try:
        return path.read_text(encoding="utf-8")
    except FileNotFoundError as err:
        if missing is None:
            raise InputError(path, f"{cannot_read}: {err}") from None
        raise InputError(path, missing) from None
    except IsADirectoryError as err:
        if folder is None:
            raise InputError(path, f"{cannot_read}: {err}") from None
        raise InputError(path, folder) from None
    except (OSError, UnicodeDecodeError) as err:
        raise InputError(path, f"{cannot_read}: {err}") from None


def _yaml_problem(err: BaseException, *, label: str, whole: bool) -> str:
    detail = " ".join(str(err).split()) if whole else str(err).splitlines()[0]
    return f"{label}: {detail}"


def parse_document(path: Path, text: str, *, syntax: str, first_document: bool = False,
                   yaml_label: str = "malformed YAML", yaml_whole: bool = False,
                   also_catch: type[BaseException] | tuple[type[BaseException], ...] = ()) -> Any:
    """`text` parsed as `syntax` 'json' or 'yaml'; InputError on malformed input.

    JSON: "malformed JSON at line L column C: why". YAML (`yaml.safe_load`, or with `first_document` the first
    non-empty document, as a topic echo ending in `---` has): f"{yaml_label}: " and the parser's message, its
    first line or (`yaml_whole`) all of it on one line. `also_catch`: other exceptions worded as a YAML problem.
    """
    if syntax == "json":
        try:
            return json.loads(text)
        except json.JSONDecodeError as err:
            raise InputError(path, f"malformed JSON at line {err.lineno} column {err.colno}: {err.msg}") from None
        except also_catch as err:
            raise InputError(path, _yaml_problem(err, label=yaml_label, whole=yaml_whole)) from None
    if syntax != "yaml":
        raise ValueError(f"unknown document syntax {syntax!r}")
    try:
        import yaml

        if first_document:
            return next((d for d in yaml.safe_load_all(text) if d is not None), None)
        return yaml.safe_load(text)
    except Exception as err:  # noqa: BLE001 - yaml.YAMLError, or what the caller's `also_catch` names
        if isinstance(err, also_catch) or _is_yaml_error(err):
            raise InputError(path, _yaml_problem(err, label=yaml_label, whole=yaml_whole)) from None
        raise


def _is_yaml_error(err: BaseException) -> bool:
    import yaml

    return isinstance(err, yaml.YAMLError)


def syntax_of(path: Path) -> str:
    """'json' for a .json file, else 'yaml' (YAML also reads JSON, but reports it less precisely)."""
    return "json" if path.suffix.lower() == ".json" else "yaml"


def load_document(path: str | os.PathLike[str], *, syntax: str | None = None, missing: str | None = "no such file",
                  cannot_read: str = "cannot read", folder: str | None = None, **parse: Any) -> Any:
    """`read_text` then `parse_document` (`syntax` None: by the suffix, see `syntax_of`)."""
    p = Path(path)
    text = read_text(p, missing=missing, cannot_read=cannot_read, folder=folder)
    return parse_document(p, text, syntax=syntax or syntax_of(p), **parse)
