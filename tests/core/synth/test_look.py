"""The experimental "bright" look: same fruit geometry, sparser and brighter; the default look is untouched."""

from __future__ import annotations

import numpy as np
import pytest

from harvestcli.core.errors import UsageError
from harvestcli.core.synth import SynthConfig
from harvestcli.core.synth.scene import sample_scene


def test_bright_keeps_the_fruit_and_thins_the_leaves():
    for i in range(3):
        base = sample_scene(SynthConfig(seed=2, width=160, height=120), i)
        bright = sample_scene(SynthConfig(seed=2, width=160, height=120, look="bright"), i)
        na = base.n_apples
        assert bright.n_apples == na
        assert np.array_equal(bright.spheres.center, base.spheres.center)
        assert np.array_equal(bright.spheres.radius, base.spheres.radius)
        assert len(bright.discs.a) < len(base.discs.a)
        assert bright.exposure > base.exposure and bright.ambient > base.ambient


def test_the_default_look_leaves_args_unchanged_and_bad_looks_fail():
    assert "look" not in SynthConfig().to_args()
    assert SynthConfig(look="bright").to_args()["look"] == "bright"
    with pytest.raises(UsageError):
        SynthConfig(look="neon")
