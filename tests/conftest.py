from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SAMPLES = REPO / "samples"
SHARED_DATA = Path(os.environ.get("HARVEST_SHARED_DATA", REPO.parent / "shared" / "data"))

# Tests whose figures hang on the CPU's kernels: they train, render, or run a network and compare with a threshold.
# `.ci/run` runs them again under other kernel choices (ATEN_CPU_CAPABILITY=default; oneDNN at SSE4.1 with OpenCV's
# AVX paths off), so a margin that only one CPU gives fails on every machine. Whole folders and modules are listed
# here; a test elsewhere opts in with @pytest.mark.numerics.
NUMERICS_PATHS = (
    "core/nn/",
    "core/label/",
    "core/synth/",
    "core/test_predict.py",
    "core/test_segment_stream.py",
    "core/test_pipeline.py",
    "core/test_fruits.py",
    "core/test_fruits_polish.py",
    "core/geometry/test_registration.py",
    "commands/test_train.py",
    "commands/test_synth.py",
    "commands/test_label.py",
    "commands/test_label_model.py",
    "commands/test_chain.py",
    "commands/test_train_start_resume.py",
    "commands/test_detect.py",
    "commands/test_segment.py",
    "commands/test_run.py",
    "commands/test_demo.py",
    "commands/test_export.py",
)


def pytest_collection_modifyitems(config, items):
    tests_root = REPO / "tests"
    for item in items:
        try:
            rel = Path(str(item.fspath)).resolve().relative_to(tests_root).as_posix()
        except ValueError:
            continue
        if any(rel == p or (p.endswith("/") and rel.startswith(p)) for p in NUMERICS_PATHS):
            item.add_marker(pytest.mark.numerics)


@pytest.fixture
def shared_data() -> Path:
    """../shared/data, or skip: a user's clone has none."""
    if not SHARED_DATA.is_dir():
        pytest.skip("../shared/data is not present")
    return SHARED_DATA


@pytest.fixture
def run_cli(capsys):
    """Run `harvest ARGS` in-process; returns (exit_code, stdout, stderr)."""
    from harvestcli.cli import main

    def _run(*args: str) -> tuple[int, str, str]:
        code = main([str(a) for a in args])
        out, err = capsys.readouterr()
        return code, out, err

    return _run
