"""The shared SOURCE block (commands/_options.py): one SourceParams, its defaults equal to the core's."""

from __future__ import annotations

import dataclasses

import pytest

from harvestcli.commands._options import SourceParams, source_params


def test_source_params_defaults_are_the_core_source_options_defaults():
    from harvestcli.core.io.sources import SourceOptions

    assert SourceParams().options() == SourceOptions()
    assert SourceParams().options(require_depth=True) == SourceOptions(require_depth=True)


def test_every_source_param_has_its_option():
    from harvestcli.commands._options import SOURCE_OPTIONS

    assert list(SOURCE_OPTIONS) == [f.name for f in dataclasses.fields(SourceParams)]


def test_source_params_puts_the_block_in_place_of_its_parameter():
    import inspect

    seen = {}

    @source_params("color_topic", "every")
    def cmd(a: int, src: SourceParams, b: int = 2):
        seen.update(a=a, src=src, b=b)

    assert list(inspect.signature(cmd).parameters) == ["a", "color_topic", "every", "b"]
    cmd(a=1, color_topic="/c", every=3, b=4)
    assert seen == {"a": 1, "src": SourceParams(color_topic="/c", every=3), "b": 4}
    with pytest.raises(TypeError):
        source_params("no_such_option")


@pytest.mark.parametrize("command", ["extract", "label", "detect", "segment", "model-fruits", "build-octree", "run",
                                     "export"])
def test_install_hints_keep_their_extra_in_help(run_cli, monkeypatch, command):
    # rich reads "[cluster]" as markup and drops it unless escaped: the hint must still name the extra
    monkeypatch.setenv("COLUMNS", "400")
    code, out, _ = run_cli(command, "--help")
    assert code == 0
    text = " ".join(out.split())
    assert "pip install 'harvestcli'" not in text
    assert "'.'" not in text
