from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
SAMPLES = REPO / "samples"
SHARED_DATA = Path(os.environ.get("HARVEST_SHARED_DATA", REPO.parent / "shared" / "data"))

# Tests whose figures hang on the CPU's kernels: they train, render, or run a network and compare with a threshold.
# `.ci/run` runs them again under an SSE4-only CPU's kernels (ATEN_CPU_CAPABILITY=default, oneDNN at SSE4.1 and
# OpenCV's AVX paths off, all at once), so a margin that only one CPU gives fails on every machine. Whole folders and modules are listed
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

# Inside those, tests that only compare two runs on the same machine (worker counts, resume, processes) or check
# shapes: any kernel choice gives them equally, so the repeats skip them (they run once, with the suite).
NUMERICS_EXCLUDE = (
    "commands/test_label.py::test_workers_give_the_same_labels",
    "commands/test_synth.py::test_worker_count_does_not_change_the_files",
    "core/nn/test_nn_train.py::test_torchrun_two_cpu_processes",
    "core/nn/test_nn_train.py::test_resume_is_bit_exact",
    "core/nn/test_nn_modules.py::",
    # resume, read-back and same-run comparisons (measured 27 s of each repeat, CI was at 10 min)
    "commands/test_chain.py::test_not_found_names_the_folders_searched_and_images_dir_fixes_it",
    "commands/test_chain.py::test_label_output_converts_to_cvat_as_it_is",
    "commands/test_train_start_resume.py::test_resume_keeps_the_run_settings",
    "commands/test_train_start_resume.py::test_train_at_the_crop_minimum_size",
    "core/nn/test_nn_train.py::test_keep_epochs_keeps_every_epochs_weights",
    "core/nn/test_nn_train.py::test_resume_of_an_init_run_needs_no_init_file",
    "commands/test_synth.py::test_recordings_read_back",
    "commands/test_synth.py::test_same_seed_same_bytes_and_resume",
    "commands/test_synth.py::test_finished_recording_resumes_without_rendering",
    "core/test_pipeline.py::test_resume_skips_done_frames_and_gives_the_same_files",
    "core/test_segment_stream.py::test_pipelined_stream_passes_resumed_frames_through_and_reraises",
    "commands/test_detect.py::test_resume_skips_done_frames_and_equals_a_full_run",
    "commands/test_detect.py::test_recording_source_keys_and_stamps",
    "commands/test_segment.py::test_resume_skips_done_frames_and_redoes_missing_pngs",
    "commands/test_run.py::test_resume_skips_frames_already_done",
)


def pytest_collection_modifyitems(config, items):
    tests_root = REPO / "tests"
    for item in items:
        try:
            rel = Path(str(item.fspath)).resolve().relative_to(tests_root).as_posix()
        except ValueError:
            continue
        test_id = rel + "::" + item.name.split("[")[0]
        if any(test_id.startswith(x) for x in NUMERICS_EXCLUDE):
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
def one_torch_thread():
    """torch on one thread for the test, restored after: figures that hang on the thread count stay put. Used by
    tests/core/nn (autouse there) and the train command tests (`pytestmark`)."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture
def run_cli(capsys):
    """Run `harvest ARGS` in-process; returns (exit_code, stdout, stderr)."""
    from harvestcli.cli import main

    def _run(*args: str) -> tuple[int, str, str]:
        code = main([str(a) for a in args])
        out, err = capsys.readouterr()
        return code, out, err

    return _run


# OpenCV prints this line at import when OPENCV_CPU_DISABLE names a feature it does not know (it spells SSE4.2 with
# a dot; `SSE4_2` draws the complaint). It comes from the environment the tests run in, not from harvest.
_OPENCV_ENV_COMPLAINT = "OPENCV: Trying to disable unknown CPU feature"


def stderr_lines(text: str) -> list[str]:
    """A subprocess's stderr lines that harvest printed (blank lines and OpenCV's complaint about the
    environment's OPENCV_CPU_DISABLE left out)."""
    return [line for line in text.splitlines() if line.strip() and not line.startswith(_OPENCV_ENV_COMPLAINT)]


def tiny_disc_coco(root: Path, n: int = 4, size: int = 64) -> Path:
    """n size x size images of one red disc on green, as a COCO file in `root` (tiny training runs)."""
    import json

    import cv2

    rng = np.random.default_rng(0)
    root.mkdir(parents=True)
    images, anns = [], []
    for i in range(n):
        img = np.full((size, size, 3), (50, 120, 60), np.uint8)
        cx, cy = rng.uniform(16, size - 16, 2)
        cv2.circle(img, (int(cx), int(cy)), 8, (30, 30, 200), -1)
        cv2.imwrite(str(root / f"{i}.png"), img)
        images.append({"id": i + 1, "file_name": f"{i}.png", "width": size, "height": size})
        anns.append({"id": i + 1, "image_id": i + 1, "category_id": 1, "bbox": [cx - 8, cy - 8, 16, 16]})
    (root / "labels.json").write_text(json.dumps({"images": images, "annotations": anns,
                                                 "categories": [{"id": 1, "name": "apple"}]}))
    return root / "labels.json"


def as_a_ray_worker(argv: list[str]) -> int:
    """`harvest ARGV` in this process on one torch thread with OMP_WAIT_POLICY=PASSIVE, as a fresh `harvest`
    process (and each Ray worker) runs: float sums depend on the thread count, so the bytes are then a worker's."""
    import os

    import torch

    from harvestcli.cli import main

    threads, policy = torch.get_num_threads(), os.environ.get("OMP_WAIT_POLICY")
    torch.set_num_threads(1)
    os.environ["OMP_WAIT_POLICY"] = "PASSIVE"
    try:
        return main(argv)
    finally:
        torch.set_num_threads(threads)
        if policy is None:
            os.environ.pop("OMP_WAIT_POLICY")
        else:
            os.environ["OMP_WAIT_POLICY"] = policy
