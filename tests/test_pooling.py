"""The stem's max pooling (``xres.model.pooling``): its numba pass gives torch's
``max_pool2d`` bit for bit (signed zeros, infinities and NaNs included), and only where it
applies; elsewhere torch's runs."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from xres.model import pooling
from xres.model.backbone import FeatureExtraction


def _bits(t: torch.Tensor) -> torch.Tensor:
    return t.contiguous().view(torch.int32)


def _values(shape, seed, special):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(shape, generator=g)
    if special:  # ties of +0 and -0, infinities, and NaNs of two payloads
        pick = torch.randint(0, 8, shape, generator=g)
        x[pick == 0] = 0.0
        x[pick == 1] = -0.0
        x[pick == 2] = float("-inf")
        x[(pick == 3) & (x.abs() < 0.2)] = float("inf")
        x[(pick == 4) & (x.abs() < 0.1)] = float("nan")
        x.view(torch.int32)[(pick == 5) & (x.abs() < 0.1)] = 0x7FC00123  # another NaN
    return x


@pytest.mark.parametrize(
    "shape",
    [
        (1, 1, 1, 1),
        (1, 1, 1, 6),
        (1, 1, 5, 1),
        (1, 1, 2, 2),
        (1, 2, 3, 3),
        (2, 3, 7, 9),
        (1, 4, 8, 8),
        (3, 2, 13, 17),
        (1, 64, 40, 30),
    ],
)
@pytest.mark.parametrize("special", [False, True])
def test_the_kernel_gives_torchs_bits(shape, special):
    x = _values(shape, sum(shape), special)
    got = pooling.max_pool_3x3_s2(x)
    want = F.max_pool2d(x, 3, 2, 1)
    assert got.shape == want.shape
    assert torch.equal(_bits(got), _bits(want))


def test_the_kernel_keeps_the_first_of_equal_zeros_as_torch():
    # every window holds -0 before +0 (row-major): torch keeps -0; the other order +0
    x = torch.zeros(1, 1, 5, 5)
    x[0, 0, ::2] = -0.0
    for y in (x, -x):
        assert torch.equal(_bits(pooling.max_pool_3x3_s2(y)), _bits(F.max_pool2d(y, 3, 2, 1)))
    assert (
        pooling.max_pool_3x3_s2(x).signbit().any()
        and not pooling.max_pool_3x3_s2(-x).signbit().all()
    )


def _count_kernel_calls(monkeypatch):
    calls = []
    real = pooling.max_pool_3x3_s2
    monkeypatch.setattr(pooling, "max_pool_3x3_s2", lambda x: calls.append(1) or real(x))
    return calls


@pytest.mark.parametrize(
    "case, make, kernel",
    [
        ("float32 NCHW, no grad", lambda: torch.randn(1, 2, 9, 9), True),
        ("float64", lambda: torch.randn(1, 2, 9, 9, dtype=torch.float64), False),
        (
            "channels last",
            lambda: torch.randn(1, 3, 9, 9).to(memory_format=torch.channels_last),
            False,
        ),
        ("not contiguous", lambda: torch.randn(1, 2, 9, 18)[..., ::2], False),
        ("3D input", lambda: torch.randn(2, 9, 9), False),
        ("needs grad", lambda: torch.randn(1, 2, 9, 9).requires_grad_(), False),
    ],
)
def test_the_kernel_runs_only_where_it_applies(monkeypatch, case, make, kernel):
    calls = _count_kernel_calls(monkeypatch)
    x = make()
    got = pooling.MaxPool(3, 2, 1)(x)
    assert bool(calls) is kernel, case
    assert torch.equal(got, F.max_pool2d(x, 3, 2, 1))
    if x.requires_grad:  # torch's pooling, so its gradient flows
        got.sum().backward()
        assert x.grad is not None


def test_an_empty_map_fails_as_torchs():
    x = torch.randn(1, 2, 0, 9)
    with pytest.raises(RuntimeError) as torchs:
        F.max_pool2d(x, 3, 2, 1)
    with pytest.raises(RuntimeError) as ours:
        pooling.MaxPool(3, 2, 1)(x)
    assert str(ours.value) == str(torchs.value)


@pytest.mark.parametrize(
    "settings",
    [
        dict(kernel_size=2, stride=2, padding=0),
        dict(kernel_size=3, stride=1, padding=1),
        dict(kernel_size=3, stride=2, padding=0),
        dict(kernel_size=3, stride=2, padding=1, ceil_mode=True),
        dict(kernel_size=3, stride=2, padding=1, dilation=2),
    ],
)
def test_other_pooling_settings_run_torchs(monkeypatch, settings):
    calls = _count_kernel_calls(monkeypatch)
    x = torch.randn(1, 2, 12, 11)
    assert torch.equal(pooling.MaxPool(**settings)(x), F.max_pool2d(x, **settings))
    assert not calls


def test_the_switch_turns_the_kernel_off(monkeypatch):
    calls = _count_kernel_calls(monkeypatch)
    monkeypatch.setattr(pooling, "KERNEL", False)
    pooling.MaxPool(3, 2, 1)(torch.randn(1, 2, 9, 9))
    assert not calls


@pytest.mark.parametrize("backbone", ["resnet18fpn_3_256_4"])
def test_the_features_are_the_same_with_and_without_the_kernel(monkeypatch, backbone):
    torch.manual_seed(0)
    net = FeatureExtraction(backbone).eval()
    image = torch.randn(1, 3, 96, 80)
    calls = _count_kernel_calls(monkeypatch)
    with torch.no_grad():
        fast = net(image)
        assert calls, "the stem did not use the kernel"
        monkeypatch.setattr(pooling, "KERNEL", False)
        plain = net(image)
    for a, b in zip(fast, plain):
        assert torch.equal(_bits(a), _bits(b))


def test_the_stem_keeps_the_official_weight_names():
    net = FeatureExtraction("resnet18fpn_3_256_4")
    assert isinstance(net.extractor_list[0][3], torch.nn.MaxPool2d)
    assert not [k for k in net.state_dict() if k.startswith("extractor_list.0.3.")]


def test_the_kernel_serves_inference_mode(monkeypatch):
    calls = _count_kernel_calls(monkeypatch)
    x = torch.randn(1, 3, 11, 10)
    with torch.inference_mode():
        got = pooling.MaxPool(3, 2, 1)(x * 1)
    assert calls
    assert torch.equal(_bits(got), _bits(F.max_pool2d(x, 3, 2, 1)))
