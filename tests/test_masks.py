"""``any_along`` / ``all_along`` answer as ``Tensor.any`` / ``Tensor.all``, every shape."""

from __future__ import annotations

import pytest
import torch

from xres.model.masks import all_along, any_along

torch.manual_seed(0)
CASES = {
    "mixed": torch.rand(7, 300) > 0.9,
    "all false": torch.zeros(4, 5, dtype=torch.bool),
    "all true": torch.ones(4, 5, dtype=torch.bool),
    "one true": torch.zeros(3, 1000, dtype=torch.bool).index_put_(
        (torch.tensor([2]), torch.tensor([999])), torch.tensor(True)
    ),
    "transposed view": (torch.rand(50, 9) > 0.5).t(),
    "strided view": (torch.rand(6, 40) > 0.7)[::2, ::3],
    "empty rows": torch.zeros(0, 5, dtype=torch.bool),
    "empty columns": torch.zeros(5, 0, dtype=torch.bool),
    "1-d": torch.rand(33) > 0.5,
}


@pytest.mark.parametrize("name", list(CASES))
@pytest.mark.parametrize("dim", [None, 0, -1])
def test_same_answers_as_torch(name, dim):
    mask = CASES[name]
    for ours, theirs in ((any_along, torch.Tensor.any), (all_along, torch.Tensor.all)):
        expected = theirs(mask) if dim is None else theirs(mask, dim=dim)
        got = ours(mask, dim)
        assert got.dtype == torch.bool
        assert got.shape == expected.shape
        assert torch.equal(got, expected), (ours.__name__, name, dim)
