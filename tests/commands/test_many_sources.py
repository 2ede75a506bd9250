"""Several SOURCEs per command (issue #26, SPEC §3 "Many recordings"): DIR/<source name>/ per source,
DIR/manifest.json, a bad source not stopping the others (exit 3), --resume, --fail-fast, name collisions, and
--engine ray giving the same bytes as --engine local (tests/commands/test_many_ray.py)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from tests.commands.conftest import tree

SAMPLES = Path(__file__).resolve().parents[2] / "samples"
FOLDER = SAMPLES / "synth"
ROS1 = SAMPLES / "synth_ros1" / "recording.bag"
ROS2 = SAMPLES / "synth_ros2" / "recording"


def manifest(out: Path) -> dict:
    return json.loads((out / "manifest.json").read_text())


def test_extract_several_sources_of_every_kind_each_get_a_folder_and_the_manifest(run_cli, tmp_path):
    out = tmp_path / "many"
    code, stdout, err = run_cli("extract", FOLDER, ROS1, ROS2, "--out", out, "--no-progress", "--limit", "2")
    assert code == 0, err
    m = manifest(out)
    assert [u["name"] for u in m["units"]] == ["synth", "recording", "recording_2"]  # the collision: distinct
    assert [u["status"] for u in m["units"]] == ["done"] * 3
    assert all(u["counts"]["frames"] == 2 and u["seconds"] >= 0 for u in m["units"])
    assert (m["done"], m["failed"], m["skipped"]) == (3, 0, 0)
    # each folder holds what a one-source run writes (the layout of today's single run, in DIR itself)
    for src, name in ((FOLDER, "synth"), (ROS1, "recording"), (ROS2, "recording_2")):
        single = tmp_path / f"single_{name}"
        assert run_cli("extract", src, "--out", single, "--no-progress", "--limit", "2")[0] == 0
        assert tree(out / name) == tree(single)
    assert not (out / ".many").exists()


def test_globs_and_a_source_list_with_comments(run_cli, tmp_path):
    listing = tmp_path / "list.txt"
    listing.write_text(f"# this week's bags\n{ROS1}\n\n  {SAMPLES}/synth_ros2/recordin?  \n# end\n")
    code, _, err = run_cli("extract", f"@{listing}", str(FOLDER), "--out", tmp_path / "o", "--no-progress",
                           "--limit", "1", "--json")
    assert code == 0, err
    assert [u["source"] for u in manifest(tmp_path / "o")["units"]] == [str(ROS1), str(ROS2), str(FOLDER)]
    code, _, err = run_cli("extract", f"{tmp_path}/nothing*.bag", str(FOLDER), "--out", tmp_path / "p")
    assert code == 3 and "matches no file" in err


def test_a_corrupt_source_fails_alone_and_is_named(run_cli, tmp_path):
    bad = tmp_path / "broken.bag"
    bad.write_bytes(b"#ROSBAG V2.0\n" + b"\x00garbage" * 20)
    out = tmp_path / "o"
    code, stdout, err = run_cli("extract", FOLDER, bad, ROS1, "--out", out, "--no-progress", "--limit", "1")
    assert code == 3
    assert len(err.strip().splitlines()) == 1 and "1 of 3 sources failed" in err and "broken.bag" in err
    m = manifest(out)
    assert [u["status"] for u in m["units"]] == ["done", "failed", "done"]
    assert m["units"][1]["reason"] and "\n" not in m["units"][1]["reason"]
    assert (out / "recording" / "images.json").is_file()


def test_fail_fast_skips_the_rest(run_cli, tmp_path):
    bad = tmp_path / "broken.bag"
    bad.write_bytes(b"not a bag")
    code, _, _ = run_cli("extract", bad, FOLDER, ROS1, "--out", tmp_path / "o", "--no-progress", "--fail-fast")
    assert code == 3
    assert [u["status"] for u in manifest(tmp_path / "o")["units"]] == ["failed", "skipped", "skipped"]


def test_resume_runs_only_what_is_missing_and_a_rerun_without_it_is_refused(run_cli, tmp_path):
    bag = tmp_path / "late.bag"
    bag.write_bytes(b"not yet copied")
    out = tmp_path / "o"
    assert run_cli("extract", FOLDER, bag, "--out", out, "--no-progress", "--limit", "2")[0] == 3
    first = (out / "synth" / "images.json").stat().st_mtime_ns
    code, _, err = run_cli("extract", FOLDER, bag, "--out", out, "--no-progress", "--limit", "2")
    assert code == 2 and "--resume" in err  # an existing output is never replaced silently
    bag.write_bytes(ROS1.read_bytes())  # the copy finished
    code, _, err = run_cli("extract", FOLDER, bag, "--out", out, "--no-progress", "--limit", "2", "--resume")
    assert code == 0, err
    assert (out / "synth" / "images.json").stat().st_mtime_ns == first  # done before: not run again
    assert [u["status"] for u in manifest(out)["units"]] == ["done", "done"]
    same = tree(_single(run_cli, ROS1, tmp_path / "single"))
    got = tree(out / "late")
    assert got.pop("images.json") and same.pop("images.json")  # these name the source's own path
    assert got == same
    code, _, err = run_cli("extract", FOLDER, bag, "--out", out, "--no-progress", "--limit", "1", "--overwrite")
    assert code == 0, err
    assert [u["counts"]["frames"] for u in manifest(out)["units"]] == [1, 1]


def test_resume_continues_the_partial_source(run_cli, tmp_path):
    out = tmp_path / "o"
    assert run_cli("extract", FOLDER, ROS1, "--out", out, "--no-progress")[0] == 0
    m = manifest(out)  # as an interrupted run leaves it: the second source pending, half its frames written
    m["units"][1]["status"] = "pending"
    (out / "manifest.json").write_text(json.dumps(m))
    pngs = sorted((out / "recording" / "color").glob("*.png"))
    for p in pngs[2:]:
        p.unlink()
    (out / "recording" / "images.json").unlink()
    code, stdout, err = run_cli("extract", FOLDER, ROS1, "--out", out, "--no-progress", "--resume", "--json")
    assert code == 0, err
    unit = manifest(out)["units"][1]
    assert unit["status"] == "done" and unit["counts"]["written"] == len(pngs) - 2
    assert unit["counts"]["skipped"] == 2
    assert json.loads(stdout.strip().splitlines()[-1])["done"] == 2


def test_detect_several_sources_load_the_model_once(run_cli, tmp_path, monkeypatch):
    from harvestcli.core.detect.predictor import Detector

    loads = []
    real = Detector.load.__func__

    def counting(cls, *a, **k):
        loads.append(1)
        return real(cls, *a, **k)

    monkeypatch.setattr(Detector, "load", classmethod(counting))
    out = tmp_path / "d"
    code, _, err = run_cli("detect", FOLDER, ROS1, ROS2, "--out", out, "--no-progress", "--limit", "1",
                           "--mcap-out", "det.mcap")
    assert code == 0, err
    assert len(loads) == 1
    assert all((out / n / "predictions.json").is_file() and (out / n / "det.mcap").is_file()
               for n in ("synth", "recording", "recording_2"))


def test_engine_ray_without_ray_says_how_to_install_it(run_cli, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray → ImportError
    code, _, err = run_cli("extract", FOLDER, ROS1, "--out", tmp_path / "o", "--engine", "ray")
    assert code == 2 and "pip install" in err and "cluster" in err
    code, _, err = run_cli("extract", FOLDER, ROS1, "--out", tmp_path / "o", "--engine", "spark")
    assert code == 2 and "--engine" in err


def _single(run_cli, src, out):
    assert run_cli("extract", src, "--out", out, "--no-progress", "--limit", "2")[0] == 0
    return out


def test_ray_is_imported_only_for_engine_ray(tmp_path):
    import subprocess

    code = ("import sys; from harvestcli.cli import main; "
            f"rc = main(['extract', {str(FOLDER)!r}, {str(ROS1)!r}, '--out', {str(tmp_path / 'o')!r}, "
            "'--no-progress', '--limit', '1']); assert rc == 0, rc; assert 'ray' not in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, timeout=120)


def test_model_fruits_reads_each_sources_predictions_from_an_earlier_many_source_run(run_cli, tmp_path):
    seg, fruits = tmp_path / "seg", tmp_path / "fruits"
    srcs = (ROS1, ROS2)
    code, _, err = run_cli("segment", *srcs, "--out", seg, "--no-progress", "--limit", "1")
    assert code == 0, err
    code, _, err = run_cli("model-fruits", *srcs, "--predictions", seg, "--out", fruits, "--no-progress",
                           "--limit", "1")
    assert code == 0, err
    for name in ("recording", "recording_2"):
        assert (fruits / name / "fruits.json").is_file()
    # the same as one source's model-fruits on its own predictions
    single = tmp_path / "single.json"
    assert run_cli("model-fruits", ROS1, "--predictions", seg / "recording" / "predictions.json", "--out", single,
                   "--no-progress", "--limit", "1")[0] == 0
    a, b = (json.loads(p.read_text()) for p in (single, fruits / "recording" / "fruits.json"))
    assert a.get("fruits", a) == b.get("fruits", b)


def test_a_retried_unit_resumes_what_its_lost_attempt_wrote(run_cli, tmp_path, monkeypatch):
    """What Ray's retry of a unit whose worker died half-way meets (core/many.run_unit): this run's start mark and
    a partial folder. The retry resumes it (the frames on disk kept, the rest written: the bytes of an unbroken
    run); a mark left by another run is no retry, and the folder is not replaced silently."""
    import shutil

    from harvestcli.core import many

    ref = tmp_path / "ref"
    assert run_cli("extract", FOLDER, ROS1, "--out", ref, "--no-progress")[0] == 0
    jobs = []
    monkeypatch.setattr(many, "run_many", lambda job, units, **kw: jobs.append(job) or {
        "done": 0, "failed": 0, "skipped": 0, "pending": len(units), "sources": len(units), "manifest": ""})
    out = tmp_path / "o"
    run_cli("extract", FOLDER, ROS1, "--out", out, "--no-progress")
    (job,) = jobs
    assert Path(job.out) == out

    def lost_attempt(run_id: str) -> list[Path]:
        """The folder and start mark a worker killed after its first frames leaves."""
        shutil.rmtree(out / "recording", ignore_errors=True)
        shutil.copytree(ref / "recording", out / "recording")
        pngs = sorted((out / "recording" / "color").glob("*.png"))
        for p in pngs[2:]:
            p.unlink()
        (out / "recording" / "images.json").unlink()
        (out / many.MARKS_DIR).mkdir(parents=True, exist_ok=True)
        (out / many.MARKS_DIR / "recording.started").write_text(run_id + "\n")
        return pngs

    pngs = lost_attempt(job.run_id)
    result = many.run_unit(job, "recording", str(ROS1), False)
    assert result["status"] == "done", result
    assert result["counts"]["skipped"] == 2 and result["counts"]["written"] == len(pngs) - 2
    assert tree(out / "recording") == tree(ref / "recording")
    assert not (out / many.MARKS_DIR / "recording.started").exists()

    lost_attempt("an-earlier-run")
    kept = tree(out / "recording")
    result = many.run_unit(job, "recording", str(ROS1), False)
    assert result["status"] == "failed" and "--resume" in result["reason"]
    assert tree(out / "recording") == kept


def test_a_retry_records_the_resume_the_user_gave(tmp_path, monkeypatch):
    """A retried unit resumes its folder, but args.yaml says what the user asked: an unbroken run's bytes."""
    from harvestcli.core import many
    from harvestcli.core.atomic import write_yaml

    def fake(*, source, out, resume, overwrite, options):
        out.mkdir(parents=True, exist_ok=True)
        write_yaml(out / "args.yaml", {"source": str(source), "resume": resume, "conf": 0.5})
        (out / "predictions.json").write_text("{}")
        return {"images": 1}

    monkeypatch.setitem(many._UNIT_FUNCTIONS, "fake", fake)
    monkeypatch.setattr("importlib.import_module", lambda name: None)
    job = many.Job(command="fake", module="fake", out=str(tmp_path), options={})
    assert many.run_unit(job, "rec", "rec.bag", False)["status"] == "done"
    unbroken = (tmp_path / "rec" / "args.yaml").read_bytes()
    (tmp_path / many.MARKS_DIR).mkdir(exist_ok=True)
    (tmp_path / many.MARKS_DIR / "rec.started").write_text(job.run_id + "\n")  # a lost attempt of this run
    assert many.run_unit(job, "rec", "rec.bag", False)["status"] == "done"
    assert (tmp_path / "rec" / "args.yaml").read_bytes() == unbroken
    (tmp_path / many.MARKS_DIR / "rec.started").write_text(job.run_id + "\n")
    assert many.run_unit(job, "rec", "rec.bag", True)["status"] == "done"  # a --resume says so
    assert b"resume: true" in (tmp_path / "rec" / "args.yaml").read_bytes()
