"""Placing the stages on devices: the plan, where each stage ran, what moved."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from xres.devices import STAGES, Slot, parse_slots, plan_placement, stage_memory
from xres.errors import XresError
from xres.model.matcher import match_pair
from xres.model.xrcnet import XRCNet

GiB = 1 << 30


def slots(*names):
    return [Slot(n, torch.device("cpu")) for n in names]


def test_one_device_takes_every_stage():
    p = plan_placement(slots("cpu"))
    assert p.describe() == {"backbone": "cpu", "coarse": "cpu", "fine": "cpu"}


def test_biggest_stage_goes_to_the_freest_device():
    need = {"backbone": 2 * GiB, "coarse": 30 * GiB, "fine": 3 * GiB}
    free = {"cuda:0": 20 * GiB, "cuda:1": 70 * GiB}
    p = plan_placement(slots("cuda:0", "cuda:1"), need, free)
    # coarse to the freest; fine to the other device; backbone where most is left after that
    assert p.describe() == {"backbone": "cuda:1", "coarse": "cuda:1", "fine": "cuda:0"}


def test_three_devices_one_stage_each():
    need = {"backbone": 1, "coarse": 3, "fine": 2}
    free = {"a": 10, "b": 30, "c": 20}
    p = plan_placement(slots("a", "b", "c"), need, free)
    assert p.describe() == {"coarse": "b", "fine": "c", "backbone": "a"}


def test_stage_memory_grows_with_the_fourth_power_for_coarse():
    small, big = stage_memory(480, 640), stage_memory(960, 1280)
    assert big["coarse"] == 16 * small["coarse"]
    assert set(small) == set(STAGES)


def test_parse_slots_names_repeats():
    assert [s.name for s in parse_slots("cpu,cpu")] == ["cpu#0", "cpu#1"]
    assert [s.name for s in parse_slots("cpu")] == ["cpu"]
    with pytest.raises(XresError):
        parse_slots("cuda:7" if not torch.cuda.is_available() else "tpu")


def test_split_stages_give_the_same_matches_and_record_the_moves():
    torch.manual_seed(0)
    model = XRCNet().eval()
    rng = np.random.default_rng(0)
    a = rng.integers(0, 255, (96, 128, 3), dtype=np.uint8)
    b = np.ascontiguousarray(a[:, ::-1])
    single = match_pair(model, a, b, 128)
    placement = plan_placement(
        slots("s0", "s1", "s2"),
        {"backbone": 1, "coarse": 3, "fine": 2},
        {"s0": 30, "s1": 20, "s2": 10},
    )
    split = match_pair(model, a, b, 128, placement=placement)
    assert np.array_equal(split.matches_resized, single.matches_resized)
    assert np.allclose(split.scores, single.scores)
    moved = [(name, src, dst) for name, _, src, dst in placement.moves]
    assert moved == [
        ("coarse features A", "s2", "s0"),
        ("coarse features B", "s2", "s0"),
        ("fine features A", "s2", "s1"),
        ("fine features B", "s2", "s1"),
        ("coarse statistics", "s0", "s1"),
    ]
    assert all(nbytes > 0 for _, nbytes, _, _ in placement.moves)
