"""A sweep's cost: each image's features computed once per resolution (the same rows), the
pairs grouped by image 1, the loader thread one pair ahead and its wait stored."""

from __future__ import annotations

import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from xres.data.base import Pair
from xres.eval import sweep as engine
from xres.eval.prefetch import Prefetcher
from xres.methods.registry import default_checkpoint
from xres.methods.xrcnet import XRCNetMethod
from xres.store import RunStore

sys.path.insert(0, str(Path(__file__).parent))
from test_hpatches import make_tree

RESOLUTIONS = [64, 96]


def hpatches_pairs(root: Path, sequences=("v_tiny",)) -> list[Pair]:
    from xres.data.base import open_dataset

    return open_dataset("hpatches", root=root, sequences=list(sequences)).pairs()


@pytest.fixture(scope="module")
def method():
    m = XRCNetMethod(default_checkpoint())
    engine.warm_up(m)  # before the count: its two backbone passes are no pair's
    return m


def counting_backbone(method, monkeypatch) -> list:
    calls = []
    real = method.model.features

    def features(x):
        calls.append(tuple(x.shape[-2:]))
        return real(x)

    monkeypatch.setattr(method.model, "features", features)
    return calls


def stored(store: RunStore) -> list[tuple]:
    """Every stored value that the matches decide (not their time or memory)."""
    out = []
    for row in store.rows():
        saved = np.load(store.folder / row.matches_path)
        arrays = tuple(saved[k].tobytes() for k in ("keypoints_A", "keypoints_B", "scores"))
        out.append(
            (row.resolution, row.pair, row.status, row.n_matches, row.correct, row.h_error, arrays)
        )
    return out


@pytest.mark.parametrize("path", ["fast", "dense"])
def test_reuse_gives_the_same_rows_with_six_backbone_passes_instead_of_ten(
    tmp_path, method, monkeypatch, path
):
    monkeypatch.setattr(method, "path", path)
    pairs = hpatches_pairs(make_tree(tmp_path / "hp"))
    assert len(pairs) == 5
    calls = counting_backbone(method, monkeypatch)
    results = {}
    for reuse in (False, True):
        calls.clear()
        with RunStore.create(tmp_path / f"run-{reuse}", {"method": "xrcnet"}) as store:
            engine.run_sweep(
                store, method, pairs, RESOLUTIONS, 50, save_matches=True, reuse_features=reuse
            )
            results[reuse] = stored(store)
        passes = {r: sum(max(s) == r for s in calls) for r in RESOLUTIONS}
        assert passes == dict.fromkeys(RESOLUTIONS, 6 if reuse else 10)
    assert results[True] == results[False]
    assert all(row[2] == "ok" and row[3] > 0 for row in results[True])


def test_a_query_image_keeps_its_features_only_for_its_own_key(method, monkeypatch):
    rng = np.random.default_rng(1)
    a, b = (rng.integers(0, 256, (48, 64, 3), dtype=np.uint8) for _ in range(2))
    calls = counting_backbone(method, monkeypatch)
    first = method.match(a, b, 64, 20, reuse_A="a")
    method.match(a, b, 64, 20, reuse_A="a")  # A kept: one pass (B)
    method.match(a, b, 48, 20, reuse_A="a")  # another resolution: two
    method.match(b, a, 48, 20, reuse_A="b")  # another image: two
    assert len(calls) == 2 + 1 + 2 + 2
    method.forget_features()
    again = method.match(a, b, 64, 20)
    np.testing.assert_array_equal(first.keypoints_A, again.keypoints_A)
    np.testing.assert_array_equal(first.scores, again.scores)


def test_pairs_are_grouped_by_image_1_in_first_seen_order():
    def pair(name, a):
        return Pair(name, "v", Path(a), Path(name), np.eye(3))

    pairs = [pair("x/1-2", "x1"), pair("y/1-2", "y1"), pair("x/1-3", "x1"), pair("y/1-3", "y1")]
    assert [p.name for p in engine.by_reference(pairs)] == ["x/1-2", "x/1-3", "y/1-2", "y/1-3"]
    assert engine.by_reference([]) == []


def test_a_pair_that_does_not_load_is_its_failed_row_and_the_next_one_runs(tmp_path, method):
    root = make_tree(tmp_path / "hp")
    (root / "v_tiny" / "3.ppm").write_bytes(b"not an image")
    pairs = hpatches_pairs(root)
    with RunStore.create(tmp_path / "run", {"method": "xrcnet"}) as store:
        counts = engine.run_sweep(store, method, pairs, [64], 50)
        rows = {r.pair: r for r in store.rows()}
        assert counts == {"skipped": 0, "ok": 4, "failed": 1, "oom": 0}
        assert rows["v_tiny/1-3"].status == "failed" and "3.ppm" in rows["v_tiny/1-3"].reason
        assert set(store.costs()) == {64} and store.costs()[64]["load_wait_s"] >= 0


# -- the loader thread ---------------------------------------------------------------------
def test_prefetcher_gives_every_item_in_order_with_its_error():
    def load(i):
        if i == 2:
            raise ValueError("bad item")
        return i * 10

    with Prefetcher(range(5), load) as loader:
        got = [(item, out.value, out.error) for item, out, _ in loader]
    assert [(i, v) for i, v, _ in got] == [(0, 0), (1, 10), (2, None), (3, 30), (4, 40)]
    assert isinstance(got[2][2], ValueError) and got[2][2].args == ("bad item",)


def test_prefetcher_loads_the_next_item_while_the_current_one_is_used():
    loading = []
    second_started = threading.Event()

    def load(i):
        loading.append(i)
        if i == 1:
            second_started.set()
        return i

    with Prefetcher([0, 1], load) as loader:
        for item, _, _ in loader:
            if item == 0:  # still "matching" item 0: item 1 is being loaded meanwhile
                assert second_started.wait(timeout=30)
    assert loading == [0, 1]


def test_prefetcher_stops_when_left_early():
    seen = []

    def load(i):
        seen.append(i)
        return i

    with Prefetcher(range(1000), load) as loader:
        for item, _, _ in loader:
            if item == 1:
                break
    time.sleep(0.05)
    assert not loader.thread.is_alive() and len(seen) <= 4


def test_prefetcher_counts_the_wait_for_a_slow_loader():
    with Prefetcher([0], lambda i: time.sleep(0.05) or i) as loader:
        assert [w > 0 for _, _, w in loader] == [True]
    assert loader.waited > 0


def test_costs_add_up_over_calls_and_an_older_store_has_none(tmp_path):
    with RunStore.create(tmp_path / "run", {"method": "m"}) as store:
        assert store.costs() == {}
        store.add_cost(64, 0.25)
        store.add_cost(64, 0.5)
        store.add_cost(96, 1.0)
        assert store.costs() == {64: {"load_wait_s": 0.75}, 96: {"load_wait_s": 1.0}}
