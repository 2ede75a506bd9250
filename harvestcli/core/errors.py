"""The one error hierarchy. `cli.main` turns these into a one-line message and the exit code."""

from __future__ import annotations


class HarvestError(Exception):
    """A known failure. Exit code 4 unless a subclass says otherwise."""

    exit_code = 4


class UsageError(HarvestError):
    """Options that contradict each other or do not apply to this input."""

    exit_code = 2


class InputError(HarvestError):
    """Bad input: missing or corrupt file, unknown format, bad label. The message names the file."""

    exit_code = 3

    def __init__(self, path: object | None, problem: str) -> None:
        self.path = None if path is None else str(path)
        self.problem = problem
        super().__init__(problem if path is None else f"{path}: {problem}")


class BagError(InputError):
    """A recording (ROS1 bag, ROS2 bag, MCAP) that cannot be read as asked."""


class GeometryError(HarvestError):
    """Unknown frame, empty cloud, degenerate transform."""


class ModelError(HarvestError):
    """Weights that cannot be loaded, a model that cannot run."""
