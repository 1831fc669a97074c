"""What a GPU run does, checked on the CPU with ``torch.cuda`` mocked: the device a run
records, the precision rule and settings, free and peak memory over several devices, the
untimed warm-up, and stable query selection."""

from __future__ import annotations

import contextlib

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from xres import devices, distributed
from xres.cli import cli
from xres.eval import sweep as engine
from xres.model import extract
from xres.store import PairRow, RunStore


def mock_gpus(monkeypatch, count=2, free=(10 << 30), reserved=(3 << 30), allocated=(1 << 30)):
    """``count`` CUDA devices, each with these driver-free, reserved and allocated bytes."""
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: count)
    monkeypatch.setattr(torch.cuda, "mem_get_info", lambda device=None: (free, 80 << 30))
    monkeypatch.setattr(torch.cuda, "memory_reserved", lambda device=None: reserved)
    monkeypatch.setattr(torch.cuda, "memory_allocated", lambda device=None: allocated)


# -- the device a run records (an identity key) ----------------------------------------------
@pytest.mark.parametrize(
    "spec,kind",
    [
        ("cpu", "cpu"),
        ("cuda", "cuda"),
        ("cuda:0", "cuda"),
        ("cuda:3", "cuda"),
        ("cuda:0,cuda:1", "cuda"),
        ("cuda:1,cpu", "cpu+cuda"),
        ("cpu#0,cpu#1", "cpu"),
        (["cuda:0", "cuda:1"], "cuda"),
    ],
)
def test_recorded_device_is_the_kind(spec, kind):
    assert engine.recorded_device(spec) == kind


class Reached(Exception):
    """Raised where the sweep would open the dataset: the set-up is what the test checks."""


@pytest.mark.parametrize(
    "args,env,recorded",
    [
        (["--device", "auto"], {}, "cuda"),
        (["--device", "cuda"], {}, "cuda"),
        (["--device", "cuda:0"], {}, "cuda"),
        (["--devices", "cuda:0"], {}, "cuda"),
        (["--devices", "cuda:0,cuda:1"], {}, "cuda"),
        (["--devices", "cpu,cuda:0"], {}, "cpu+cuda"),
        (["--device", "cpu"], {}, "cpu"),
        (["--device", "cuda"], {"WORLD_SIZE": "2", "RANK": "0", "LOCAL_RANK": "0"}, "cuda"),
        (["--device", "auto"], {"WORLD_SIZE": "2", "RANK": "0", "LOCAL_RANK": "0"}, "cuda"),
    ],
    ids=lambda v: str(v),
)
def test_every_spelling_of_one_gpu_records_the_same_device(monkeypatch, args, env, recorded):
    """``auto``, ``cuda``, ``cuda:0``, ``--devices`` and torchrun are one run (resumable)."""
    from xres.cli import sweep as sweep_cli

    mock_gpus(monkeypatch)
    seen = {}

    def stop(*a, **k):
        setup = a[-1] if isinstance(a[-1], dict) else a[0]
        seen["device"] = setup["manifest_dev"]
        raise Reached

    class Rank0:
        info = distributed.DistInfo(0, 2, 0, 2)
        is_main, rank = True, 0

        def agree(self, step):
            return step()

    @contextlib.contextmanager
    def session(*a, **k):
        yield Rank0()

    monkeypatch.setattr(sweep_cli, "_dataset_and_method", stop)
    monkeypatch.setattr(sweep_cli, "_run_distributed", stop)
    monkeypatch.setattr(distributed, "session", session)
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    result = CliRunner().invoke(cli, ["sweep", "--resolutions", "64", *args])
    assert isinstance(result.exception, Reached), result.output
    assert seen["device"] == recorded


# -- one precision rule, recorded; no TF32 -----------------------------------------------------
@pytest.mark.parametrize(
    "spec,half",
    [
        ("cpu", False),
        ("cuda:0", True),
        ("cuda:0,cuda:1", True),
        ("cpu,cuda:0", False),
        ("cuda:0,cpu", False),
        ("cpu,cpu", False),
    ],
)
def test_fp16_correlation_only_when_every_device_is_cuda(monkeypatch, spec, half):
    mock_gpus(monkeypatch)
    assert devices.half_correlation(spec.split(",")) is half


def test_a_split_with_a_cpu_runs_and_records_fp32(monkeypatch):
    from xres.assets import demo_checkpoint
    from xres.methods import xrcnet

    mock_gpus(monkeypatch)
    calls = []
    monkeypatch.setattr(xrcnet, "match_pair", lambda *a, **k: calls.append(k) or _NoMatches())
    method = xrcnet.XRCNetMethod(demo_checkpoint(), devices="cpu,cuda:0")
    assert method.describe()["precision"] == "fp32" and method.half is False
    method.match(np.zeros((64, 64, 3), np.uint8), np.zeros((64, 64, 3), np.uint8), 64, 10)
    assert calls[0]["half"] is False  # whatever stage lands on the GPU
    manifest = engine.build_manifest(method, "d", "f", {}, [64], 10, "cpu+cuda", {})
    assert manifest["precision"] == {
        "coarse_correlation": "fp32",
        "other_stages": "fp32",
        "tf32_matmul": False,
        "tf32_cudnn": False,
    }


class _NoMatches:
    def to_native(self):
        return None


def test_matching_runs_without_tf32_and_restores_the_settings(monkeypatch):
    from xres.assets import demo_checkpoint
    from xres.model.checkpoint import load_checkpoint
    from xres.model.matcher import match_pair

    model = load_checkpoint(demo_checkpoint()).model
    inside = []
    features = model.features

    def spy(x):
        inside.append((torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32))
        return features(x)

    monkeypatch.setattr(model, "features", spy)
    matmul, cudnn = torch.backends.cuda.matmul, torch.backends.cudnn
    saved = (matmul.allow_tf32, cudnn.allow_tf32)
    matmul.allow_tf32 = cudnn.allow_tf32 = True  # what Ampere's defaults may give
    try:
        image = np.random.default_rng(0).integers(0, 256, (64, 80, 3), dtype=np.uint8)
        match_pair(model, image, image, 64, top=5)
        after = (matmul.allow_tf32, cudnn.allow_tf32)
    finally:
        matmul.allow_tf32, cudnn.allow_tf32 = saved
    assert inside == [(False, False), (False, False)]  # both images' backbone passes
    assert after == (True, True)


# -- memory: every device, and PyTorch's own cache counted as free ------------------------------
def test_free_memory_counts_the_unused_cache_as_free(monkeypatch):
    from xres.model.matcher import default_budget

    mock_gpus(monkeypatch, free=10 << 30, reserved=3 << 30, allocated=1 << 30)
    assert devices.free_memory(torch.device("cuda:1")) == 12 << 30
    assert default_budget(torch.device("cuda:0")) == int((12 << 30) * 0.4)
    # cuda:0 holds 8 GB of cache after a large pair: it is still the freer device, so the
    # plan does not flip to cuda:1
    driver = {0: 4 << 30, 1: 10 << 30}
    cache = {0: 8 << 30, 1: 0}
    monkeypatch.setattr(torch.cuda, "mem_get_info", lambda d: (driver[d.index], 80 << 30))
    monkeypatch.setattr(torch.cuda, "memory_reserved", lambda d: cache[d.index] + (1 << 30))
    need = devices.stage_memory(2400, 3200)
    biggest = max(need, key=need.get)
    plan = devices.plan_placement(devices.parse_slots("cuda:0,cuda:1"), need)
    assert plan.describe()[biggest] == "cuda:0"


def test_peak_memory_is_measured_on_every_device(monkeypatch):
    peaks = {"cuda:0": 5 << 20, "cuda:1": 7 << 20}
    reset = []
    monkeypatch.setattr(torch.cuda, "reset_peak_memory_stats", reset.append)
    monkeypatch.setattr(torch.cuda, "max_memory_allocated", lambda d: peaks[str(d)])
    with engine.measure_peak("cuda:0,cuda:1") as peak:
        pass
    assert reset == ["cuda:0", "cuda:1"] and peak[0] == 12 << 20
    with engine.measure_peak(["cuda:1"]) as peak:
        pass
    assert peak[0] == 7 << 20


# -- the untimed warm-up -----------------------------------------------------------------------
class _Pair:
    def __init__(self, name):
        self.name, self.split = name, "i"

    def load(self):
        image = np.zeros((32, 32, 3), np.uint8)
        return image, image, np.eye(3)


class _Warming:
    name = "warming"

    def __init__(self):
        self.events = []

    def describe(self):
        return {"method": self.name}

    def warm_up(self):
        self.events.append("warm up")

    def match(self, image_A, image_B, resolution, top):
        from xres.methods.base import Matches

        self.events.append(f"match {resolution}")
        xy = np.zeros((1, 2))
        return Matches(xy, xy, np.ones(1))


def test_warm_up_once_per_process_before_the_first_timed_pair(tmp_path, monkeypatch):
    timed = []
    real = engine.measure_peak

    @contextlib.contextmanager
    def spy(device, held=0):
        timed.append(len(method.events))
        with real(device, held) as peak:
            yield peak

    monkeypatch.setattr(engine, "measure_peak", spy)
    method = _Warming()
    pairs = [_Pair("a/1-2"), _Pair("a/1-3")]
    with RunStore.create(tmp_path / "one", {"method": "warming"}) as store:
        engine.run_sweep(store, method, pairs, [32, 48], 10)
        assert method.events == ["warm up", "match 32", "match 32", "match 48", "match 48"]
        assert timed == [1, 2, 3, 4]  # the warm-up is outside every timing
        engine.run_sweep(store, method, pairs, [32, 48], 10)  # nothing to do
    with RunStore.create(tmp_path / "two", {"method": "warming"}) as store:
        store.add_row(PairRow(resolution=32, pair="a/1-2", split="i"))
        engine.run_sweep(store, method, pairs, [32], 10)  # the same process: warm
    assert method.events.count("warm up") == 1


def test_xrcnet_warm_up_runs_a_small_match():
    from xres.assets import demo_checkpoint
    from xres.methods.xrcnet import XRCNetMethod

    method = XRCNetMethod(demo_checkpoint())
    method.warm_up()
    assert method.last_placement is None and method.last_timings == {}


# -- query selection: ties in cell order -----------------------------------------------------
def test_partial_selection_breaks_ties_by_cell_order():
    # fp16 coarse maxima tie a lot (221 distinct values over 1040 cells at 640 px)
    g = torch.Generator().manual_seed(0)
    coarse_max = (torch.randint(0, 221, (1040,), generator=g).float() / 221).half()
    queries = extract.select_queries(None, (4 * 26, 4 * 40), 4, "partial", coarse_max=coarse_max)
    values = coarse_max.float().tolist()
    expected = sorted(range(1040), key=lambda i: -values[i])[:520]  # Python sorts stably
    cells = (queries[:520, 1] // 4) * 40 + queries[:520, 0] // 4
    assert cells.tolist() == expected


# -- the first backbone call of a process ---------------------------------------------------
FIRST_CALL = """
import hashlib, sys, torch
from xres.data.images import read_image
from xres.eval.sweep import warm_up
from xres.methods.xrcnet import XRCNetMethod
from xres.model.resize import to_network_input

method = XRCNetMethod(sys.argv[1] + "/xrcnet_random.pth.tar")
warm_up(method)                                  # what run_sweep does before its first pair
x = to_network_input(read_image(sys.argv[1] + "/coffee_1.png"), 640, torch.device("cpu"))
with torch.no_grad():
    first, later = (method.model.features(x)[0] for _ in range(2))
print(hashlib.md5(first.numpy().tobytes()).hexdigest(), torch.equal(first, later))
"""


@pytest.mark.slow
def test_first_backbone_call_after_the_warm_up_equals_later_calls(official_dir):
    """Without a warm-up, the first 640 px forward of a fresh process gave other bits than
    later calls in about 1 process of 3 on this 2-core CPU (half the rows: one thread's
    share); the bits depend on how the work is split between threads, as 1 and 2 threads
    give different features. After the warm-up, every fresh process gives the same."""
    import subprocess
    import sys

    outs = [
        subprocess.run(
            [sys.executable, "-c", FIRST_CALL, str(official_dir)],
            capture_output=True,
            text=True,
            timeout=300,
            check=True,
        ).stdout
        for _ in range(3)
    ]
    assert [o.split()[1] for o in outs] == ["True"] * 3
    assert len({o.split()[0] for o in outs}) == 1
