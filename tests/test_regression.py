"""The CI regression check fails for a damaged checkpoint and passes for the shipped one."""

from __future__ import annotations

import pytest
import torch

from xres.assets import demo_checkpoint
from xres.errors import XresError
from xres.model.checkpoint import load_checkpoint, save_xres_checkpoint
from xres.regression import compare, measure

TINY = {"sequences": 2, "seed": 3, "size": 256, "resolutions": [256], "top": 500}


def test_compare_flags_only_a_fall_beyond_the_tolerance():
    assert compare({320: 2.95}, {"320": 3.0}, 0.1) == []
    assert compare({320: 3.5}, {"320": 3.0}, 0.1) == []
    assert "320 px" in compare({320: 2.85}, {"320": 3.0}, 0.1)[0]
    assert "not measured" in compare({}, {"320": 3.0}, 0.1)[0]


@pytest.mark.slow
def test_damaged_checkpoint_fails_the_check(tmp_path):
    try:
        shipped = demo_checkpoint()
    except XresError:
        pytest.fail("the demo checkpoint must ship in xres/assets")
    recorded = measure(shipped, TINY, tmp_path)
    assert compare(measure(shipped, TINY, tmp_path), recorded) == []  # deterministic
    loaded = load_checkpoint(shipped)
    with torch.no_grad():  # one layer zeroed: the fine features lose all information
        loaded.model.FeatureExtraction.fine_layer_block.weight.zero_()
    damaged = tmp_path / "damaged.pt"
    save_xres_checkpoint(damaged, loaded.model)
    problems = compare(measure(damaged, TINY, tmp_path), recorded)
    assert problems and "256 px" in problems[0]
