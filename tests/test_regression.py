"""The CI regression check fails for a damaged checkpoint and passes for the shipped one."""

from __future__ import annotations

import pytest
import torch

from xres.assets import demo_checkpoint
from xres.errors import XresError
from xres.model.checkpoint import load_checkpoint, save_xres_checkpoint
from xres.regression import compare, measure

TINY = {"sequences": 2, "seed": 3, "size": 256, "resolutions": [256], "top": 500}


RECORD = {"320": {"i": 4.0, "v": 3.0, "overall": 3.5}}


@pytest.mark.parametrize(
    "measured, expected",
    [
        ({320: {"i": 3.95, "v": 2.95, "overall": 3.45}}, []),
        ({320: {"i": 4.5, "v": 3.5, "overall": 4.0}}, []),
        (
            {320: {"i": 4.5, "v": 2.85, "overall": 3.6}},
            ["320 px: viewpoint area 2.850 < recorded 3.000 - 0.1"],
        ),
        (
            {320: {"i": 3.8, "v": 3.0, "overall": 3.3}},
            [
                "320 px: illumination area 3.800 < recorded 4.000 - 0.1",
                "320 px: overall area 3.300 < recorded 3.500 - 0.1",
            ],
        ),
        ({320: {"i": 4.0, "overall": 3.5}}, ["320 px: viewpoint area not measured"]),
        ({}, ["320 px: not measured"]),
    ],
    ids=["within", "above", "viewpoint-fell", "two-fell", "split-missing", "res-missing"],
)
def test_compare_flags_each_split_that_fell_beyond_the_tolerance(measured, expected):
    assert compare(measured, RECORD, 0.1) == expected


def test_compare_reads_an_overall_only_record():
    assert compare({320: {"i": 1.0, "v": 1.0, "overall": 2.95}}, {"320": 3.0}, 0.1) == []
    assert compare({320: 2.85}, {"320": 3.0}, 0.1) == [
        "320 px: overall area 2.850 < recorded 3.000 - 0.1"
    ]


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
