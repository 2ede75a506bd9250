import os

import pytest

from harvestcli.core.atomic import write_json, write_text
from harvestcli.core.errors import InputError
from harvestcli.core.paths import check_output_dir, check_output_file


@pytest.fixture
def tree(tmp_path):
    (tmp_path / "F").write_text("x")
    (tmp_path / "D").mkdir()
    return tmp_path


def test_output_dir_ok_when_missing_or_a_folder(tree):
    assert check_output_dir(tree / "D") == tree / "D"
    assert check_output_dir(tree / "new") == tree / "new"
    assert check_output_dir(tree / "D" / "a" / "b") == tree / "D" / "a" / "b"
    assert check_output_dir(str(tree / "D")) == tree / "D"
    os.symlink(tree / "D", tree / "link")
    assert check_output_dir(tree / "link") == tree / "link"


def test_output_dir_refuses_a_file(tree):
    with pytest.raises(InputError, match=r"F: exists and is not a folder$") as info:
        check_output_dir(tree / "F")
    assert info.value.path == str(tree / "F") and info.value.exit_code == 3


def test_output_dir_refuses_a_path_under_a_file(tree):
    with pytest.raises(InputError, match=r"F/a/b: parent .*F is not a folder$") as info:
        check_output_dir(tree / "F" / "a" / "b")
    assert info.value.path == str(tree / "F" / "a" / "b")


def test_output_dir_refuses_a_dangling_link(tree):
    os.symlink(tree / "gone", tree / "dangling")
    with pytest.raises(InputError, match="dangling: is a broken symbolic link"):
        check_output_dir(tree / "dangling")


def test_output_file_ok_when_missing_or_a_file(tree):
    assert check_output_file(tree / "F") == tree / "F"
    assert check_output_file(tree / "new.json") == tree / "new.json"
    assert check_output_file(tree / "D" / "sub" / "plan.json") == tree / "D" / "sub" / "plan.json"
    os.symlink(tree / "gone", tree / "dangling")  # the atomic rename replaces the link itself
    assert check_output_file(tree / "dangling") == tree / "dangling"


def test_output_file_refuses_a_folder(tree):
    with pytest.raises(InputError, match=r"D: is a folder, expected a file path$"):
        check_output_file(tree / "D")


def test_output_file_refuses_a_parent_that_is_a_file(tree):
    with pytest.raises(InputError, match=r"plan\.json: parent .*F is not a folder$"):
        check_output_file(tree / "F" / "plan.json")
    with pytest.raises(InputError, match=r"parent .*F is not a folder$"):
        check_output_file(tree / "F" / "deeper" / "plan.json")


def test_output_file_refuses_a_special_file():
    with pytest.raises(InputError, match="/dev/null: is not a regular file"):
        check_output_file("/dev/null")


def test_atomic_writes_check_their_target(tree):
    with pytest.raises(InputError, match="D: is a folder, expected a file path"):
        write_json(tree / "D", {"a": 1})
    with pytest.raises(InputError, match="parent .*F is not a folder"):
        write_text(tree / "F" / "x.txt", "x")
    assert sorted(p.name for p in tree.iterdir()) == ["D", "F"] and not list((tree / "D").iterdir())
    write_text(tree / "D" / "new" / "x.txt", "x")  # missing parents are still created
    assert (tree / "D" / "new" / "x.txt").read_text() == "x"
