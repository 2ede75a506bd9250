"""Several SOURCEs (core/many.py) against hostile layouts and manifests: an --out that is the sources' own folder,
names that would leave DIR, a --resume with the sources in another order or another set, manifests of another
command or of the wrong shape, a folder that is a symbolic link. Nothing a user gave is ever removed or mixed."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pytest

from tests.commands.conftest import tree
from tests.commands.test_many_sources import FOLDER, ROS1, ROS2, manifest


def test_names_stay_inside_dir_and_off_its_own_entries():
    from harvestcli.core.many import NAME_MAX, unique_names

    names = unique_names([Path("...bag"), Path("....bag"), Path("manifest.json.bag"), Path(".hidden.bag"),
                          Path("a" * 300 + ".bag"), Path(".many"), Path("x/Rec.bag"), Path("y/rec.bag")],
                         taken=["Hidden"])
    assert names[:4] == ["source", "source_2", "manifest.json_2", "hidden_2"]
    assert names[4] == "a" * NAME_MAX
    assert names[5:] == ["many", "Rec", "rec_2"]


def test_out_that_is_the_sources_own_folder_is_refused_and_overwrite_removes_no_source(run_cli, tmp_path):
    home = tmp_path / "bags"
    shutil.copytree(ROS2, home / "bagA")
    shutil.copytree(FOLDER, home / "imgs")
    before = tree(home)
    code, _, err = run_cli("extract", home / "bagA", home / "imgs", "--out", home, "--no-progress", "--limit", "1")
    assert code == 2 and "is the source" in err, err
    assert len(err.strip().splitlines()) == 1
    assert tree(home) == before  # nothing written into the recordings
    # a manifest of an earlier run that names the sources' folders: --overwrite must not remove them
    (home / "manifest.json").write_text(json.dumps({"command": "extract", "units": [
        {"name": "bagA", "source": str(home / "bagA"), "status": "done"}]}))
    code, _, err = run_cli("extract", home / "bagA", home / "imgs", "--out", home, "--no-progress", "--limit", "1",
                           "--overwrite")
    assert code == 2, err
    assert (home / "bagA" / "metadata.yaml").is_file() and (home / "imgs").is_dir()


def test_a_source_named_dots_writes_inside_dir(run_cli, tmp_path):
    parent = tmp_path / "parent"
    parent.mkdir()
    shutil.copyfile(ROS1, parent / "...bag")
    shutil.copyfile(ROS1, parent / "other.bag")
    (parent / "precious.txt").write_text("keep me")
    out = parent / "out"
    args = ("extract", parent / "...bag", parent / "other.bag", "--out", out, "--no-progress", "--limit", "1")
    assert run_cli(*args)[0] == 0
    assert [u["name"] for u in manifest(out)["units"]] == ["source", "other"]
    assert sorted(p.name for p in parent.iterdir()) == ["...bag", "other.bag", "out", "precious.txt"]
    assert run_cli(*args, "--overwrite")[0] == 0
    assert (parent / "precious.txt").read_text() == "keep me" and (parent / "...bag").is_file()


def test_resume_matches_sources_by_path_in_any_order_and_keeps_the_others(run_cli, tmp_path):
    out = tmp_path / "o"
    assert run_cli("extract", ROS1, ROS2, "--out", out, "--no-progress", "--limit", "1")[0] == 0
    first = {u["source"]: u["name"] for u in manifest(out)["units"]}
    ref = {name: tree(out / name) for name in first.values()}
    code, _, err = run_cli("extract", ROS2, ROS1, "--out", out, "--no-progress", "--limit", "1", "--resume")
    assert code == 0, err
    assert {u["source"]: u["name"] for u in manifest(out)["units"]} == first
    assert {name: tree(out / name) for name in first.values()} == ref  # nothing mixed between sources
    # another set: the new source gets a folder of its own, the one not named stays listed as it was
    code, _, err = run_cli("extract", ROS1, FOLDER, "--out", out, "--no-progress", "--limit", "1", "--resume",
                           "--json")
    assert code == 0, err
    m = manifest(out)
    assert [(u["source"], u["status"]) for u in m["units"]] == [(str(ROS1), "done"), (str(ROS2), "done"),
                                                                (str(FOLDER), "done")]
    assert m["units"][2]["name"] == "synth" and tree(out / first[str(ROS2)]) == ref[first[str(ROS2)]]


def test_resume_reruns_a_done_source_whose_folder_was_removed(run_cli, tmp_path):
    out = tmp_path / "o"
    assert run_cli("extract", ROS1, FOLDER, "--out", out, "--no-progress", "--limit", "1")[0] == 0
    shutil.rmtree(out / "synth")
    code, _, err = run_cli("extract", ROS1, FOLDER, "--out", out, "--no-progress", "--limit", "1", "--resume")
    assert code == 0, err
    assert (out / "synth" / "images.json").is_file()


def test_resume_without_a_manifest_resumes_the_folders(run_cli, tmp_path):
    out = tmp_path / "o"
    assert run_cli("extract", ROS1, FOLDER, "--out", out, "--no-progress", "--limit", "1")[0] == 0
    (out / "manifest.json").unlink()
    code, _, err = run_cli("extract", ROS1, FOLDER, "--out", out, "--no-progress", "--limit", "1", "--resume")
    assert code == 0, err
    assert [u["status"] for u in manifest(out)["units"]] == ["done", "done"]


def test_resume_with_another_commands_manifest_is_refused(run_cli, tmp_path):
    out = tmp_path / "o"
    assert run_cli("extract", ROS1, FOLDER, "--out", out, "--no-progress", "--limit", "1")[0] == 0
    code, _, err = run_cli("detect", ROS1, FOLDER, "--out", out, "--no-progress", "--limit", "1", "--resume")
    assert code == 2 and "harvest extract" in err and len(err.strip().splitlines()) == 1
    assert manifest(out)["command"] == "extract"


@pytest.mark.parametrize("content", ["[1, 2]", '{"units": "abc"}', '{"command": "extract", "units": ["abc"]}',
                                     '{"command": "extract", "units": [{"name": "..", "source": "x", '
                                     '"status": "done"}]}',
                                     '{"command": "extract", "units": [{"name": "a", "source": "x", '
                                     '"status": "done", "counts": [1, 2]}]}', '{"units": [', ""])
def test_a_manifest_of_the_wrong_shape_is_named_and_nothing_is_removed(run_cli, tmp_path, content):
    out = tmp_path / "o"
    (out / "a").mkdir(parents=True)
    (out / "manifest.json").write_text(content)
    for flag in ("--resume", "--overwrite"):
        code, _, err = run_cli("extract", ROS1, FOLDER, "--out", out, "--no-progress", "--limit", "1", flag)
        assert code == 3, err
        assert "manifest.json" in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert (out / "a").is_dir() and sorted(p.name for p in tmp_path.iterdir()) == ["o"]


def test_overwrite_of_a_linked_folder_writes_through_the_link(run_cli, tmp_path):
    """A source's folder that is a link to another disk stays one: its outputs are replaced there (an internal
    error before), and a folder of a unit no longer named is unlinked, its target left alone."""
    out, elsewhere, other = tmp_path / "o", tmp_path / "elsewhere", tmp_path / "other"
    assert run_cli("extract", ROS1, FOLDER, "--out", out, "--no-progress", "--limit", "1")[0] == 0
    shutil.move(out / "synth", elsewhere)
    os.symlink(elsewhere, out / "synth")
    shutil.move(out / "recording", other)
    os.symlink(other, out / "recording")
    code, _, err = run_cli("extract", FOLDER, "--out", out, "--no-progress", "--limit", "2", "--overwrite")
    assert code == 0, err
    assert (out / "synth").is_symlink() and json.loads((elsewhere / "images.json").read_text())
    assert len(list((elsewhere / "color").rglob("*.png"))) == 2  # the new run's, through the link
    assert not os.path.lexists(out / "recording") and (other / "images.json").is_file()


def test_one_source_into_a_many_source_dir_keeps_its_layout(run_cli, tmp_path):
    out = tmp_path / "o"
    assert run_cli("extract", ROS1, ROS2, "--out", out, "--no-progress", "--limit", "1")[0] == 0
    code, _, err = run_cli("extract", FOLDER, "--out", out, "--no-progress", "--limit", "1", "--resume")
    assert code == 0, err
    assert sorted(p.name for p in out.iterdir()) == ["manifest.json", "recording", "recording_2", "synth"]
    assert [u["name"] for u in manifest(out)["units"]] == ["recording", "recording_2", "synth"]


def test_model_fruits_pairs_predictions_by_source_not_by_position(run_cli, tmp_path):
    seg = tmp_path / "seg"
    assert run_cli("segment", FOLDER, ROS1, "--out", seg, "--no-progress", "--limit", "1")[0] == 0
    runs = {}
    for order in ((FOLDER, ROS1), (ROS1, FOLDER)):
        out = tmp_path / f"fruits{len(runs)}"
        code, _, err = run_cli("model-fruits", *order, "--predictions", seg, "--out", out, "--no-progress",
                               "--limit", "1")
        assert code == 0, err
        runs[order[0]] = {u["source"]: json.loads((out / u["name"] / "fruits.json").read_text())
                          for u in manifest(out)["units"]}
    assert runs[FOLDER] == runs[ROS1]
    # a source the earlier run never saw: that source fails, named
    code, _, err = run_cli("model-fruits", ROS2, FOLDER, "--predictions", seg, "--out", tmp_path / "f3",
                           "--no-progress", "--limit", "1")
    assert code == 3 and "lists no run of" in err


def test_a_bom_in_the_source_list_is_not_part_of_the_first_path(run_cli, tmp_path):
    listing = tmp_path / "list.txt"
    listing.write_bytes(("\ufeff" + f"{ROS1}\r\n{FOLDER}\r\n").encode("utf-8"))
    code, _, err = run_cli("extract", f"@{listing}", "--out", tmp_path / "o", "--no-progress", "--limit", "1")
    assert code == 0, err
    assert [u["source"] for u in manifest(tmp_path / "o")["units"]] == [str(ROS1), str(FOLDER)]


def test_a_run_that_stopped_before_its_first_source_does_not_block_the_rerun(run_cli, tmp_path):
    out = tmp_path / "o"
    out.mkdir()
    (out / "manifest.json").write_text(json.dumps({"command": "extract", "units": [
        {"name": "recording", "source": str(ROS1), "status": "pending"},
        {"name": "synth", "source": str(FOLDER), "status": "pending"}]}))
    code, _, err = run_cli("extract", ROS1, FOLDER, "--out", out, "--no-progress", "--limit", "1")
    assert code == 0, err
    (out / "manifest.json").write_text(json.dumps({"command": "extract", "units": [
        {"name": "recording", "source": str(ROS1), "status": "pending"}]}))  # a unit folder exists: results
    code, _, err = run_cli("extract", ROS1, FOLDER, "--out", out, "--no-progress", "--limit", "1")
    assert code == 2 and "--resume" in err
