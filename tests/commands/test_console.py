"""The plain-line progress display (stderr not a terminal): throttled, with a final line."""

from __future__ import annotations

from harvestcli.commands import _console


def test_a_fast_loop_prints_its_final_line_alone(capsys):
    assert list(_console.progress(range(100), total=100, description="work", unit="items")) == list(range(100))
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("work: 100 items done in")


def test_a_slow_loop_reports_its_steps(capsys, monkeypatch):
    clock = iter(float(t) for t in range(1000))  # each call one second later
    monkeypatch.setattr(_console.time, "monotonic", lambda: next(clock))
    list(_console.progress(range(20), total=20, description="work", unit="items"))
    lines = capsys.readouterr().err.strip().splitlines()
    assert lines[0] == "work: 2/20 items (1.0/s)" and lines[-1].startswith("work: 20 items done in")
    assert 10 <= len(lines) <= 21


def test_disabled_progress_prints_nothing(capsys):
    assert list(_console.progress(range(3), total=3, description="quiet", enabled=False)) == [0, 1, 2]
    assert capsys.readouterr().err == ""


def test_progress_fn_is_the_core_progress_contract(capsys):
    """core.progress.ProgressFn: (items, total, stage) → the same items; `stages` names the loop on the line."""
    staged = _console.progress_fn("convert", unit="images", stages=True)
    assert list(staged(range(3), 3, "placing images")) == [0, 1, 2]
    plain = _console.progress_fn("label")
    assert list(plain(iter(range(2)), None, "label")) == [0, 1]
    lines = capsys.readouterr().err.strip().splitlines()
    assert lines[0].startswith("convert (placing images): 3 images done in")
    assert lines[1].startswith("label: 2 frames done in")
    quiet = _console.progress_fn("x", enabled=False)
    assert list(quiet(range(2), 2, "x")) == [0, 1] and capsys.readouterr().err == ""
