"""Ctrl-C and a full disk: one line on stderr, the right exit code, no traceback, no temporary files left."""

from __future__ import annotations

import os
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.conftest import stderr_lines

REPO = Path(__file__).resolve().parents[1]


def _harvest(*args, **kw) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    env.pop("HARVEST_DEBUG", None)
    return subprocess.Popen([sys.executable, "-m", "harvestcli", *map(str, args)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env, **kw)


def _temporaries(folder: Path) -> list[Path]:
    return [p for p in folder.rglob("*") if ".tmp" in p.name]


@pytest.mark.skipif(sys.platform == "win32", reason="POSIX signals")
def test_ctrl_c_mid_run_says_so_and_exits_130(tmp_path):
    out = tmp_path / "synth"
    # its own process group, signalled as a terminal's Ctrl-C signals the whole group (workers included)
    proc = _harvest("synth", "--out", out, "--frames", "200", "--size", "160x120", "--workers", "2",
                    start_new_session=True)
    deadline = time.monotonic() + 120
    while not list((out / "color").glob("*.png")) and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.1)
    assert proc.poll() is None, proc.communicate()
    os.killpg(proc.pid, signal.SIGINT)
    try:
        _, err = proc.communicate(timeout=120)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        pytest.fail(f"still running 120 s after Ctrl-C: {proc.communicate()}")
    assert proc.returncode == 130, err
    assert err.strip().splitlines()[-1] == "harvest: interrupted; rerun with --resume to continue"
    assert "Traceback" not in err
    assert _temporaries(out) == []


def test_interrupted_command_without_resume_says_interrupted(run_cli, tmp_path, monkeypatch):
    import harvestcli.core.io.formats as formats

    def interrupted(*args, **kwargs):  # Ctrl-C while the input is read
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(5)

    monkeypatch.setattr(formats, "load_dataset", interrupted)
    gt = tmp_path / "gt.json"
    gt.write_text('{"images": [], "annotations": [], "categories": [{"id": 1, "name": "apple"}]}')
    code, _, err = run_cli("convert", gt, "--to", "yolo", "--out", tmp_path / "yolo")
    assert code == 130 and err == "harvest: interrupted\n"


@pytest.mark.skipif(not hasattr(signal, "SIGXFSZ"), reason="no file-size limit signal")
@pytest.mark.parametrize("command", ["synth", "extract"])
def test_a_write_past_the_file_size_limit_is_exit_4_naming_the_file(tmp_path, command):
    src = tmp_path / "src"
    if command == "extract":
        proc = _harvest("synth", "--out", src, "--frames", "1", "--size", "320x240", "--no-progress")
        assert proc.wait(timeout=120) == 0, proc.communicate()
        args = ("extract", src / "annotations.json", "--out", tmp_path / "out", "--no-progress")
    else:
        args = ("synth", "--out", tmp_path / "out", "--frames", "2", "--size", "320x240", "--no-progress")

    def limit() -> None:  # `ulimit -f 40`: files of at most 40 KiB
        resource.setrlimit(resource.RLIMIT_FSIZE, (40 * 1024, 40 * 1024))

    proc = _harvest(*args, preexec_fn=limit)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 4, err
    (line,) = stderr_lines(err)
    assert line.startswith(f"harvest: error: {tmp_path / 'out'}/") and line.endswith(": File too large")
    assert ".tmp" not in line
    assert _temporaries(tmp_path / "out") == []
