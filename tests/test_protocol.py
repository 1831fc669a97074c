"""``--protocol official``: x scaled by the height ratio as the official HPatches script, a
pair without matches NaN; the protocol and the evaluation settings in the run's identity,
runs of an older xres (no such keys, no h_error column) still resumed."""

from __future__ import annotations

import json
import sqlite3
import sys
from pathlib import Path

import numpy as np
import pytest

from xres.errors import XresError
from xres.eval.metrics import summarise
from xres.eval.protocol import apply_protocol, max_x_shift, x_factor
from xres.eval.sweep import (
    build_manifest,
    default_run_name,
    evaluate_pair,
    evaluation_settings,
    legacy_identity,
)
from xres.methods import registry
from xres.methods.base import Matches
from xres.model.resize import resized_shape
from xres.store import PairRow, RunStore

sys.path.insert(0, str(Path(__file__).parent))
from test_hpatches import make_tree
from test_sweep_cli import Fake, assert_one_line_error, sweep

RES = 720
SQUARE = (1280, 1280)  # (H, W): both ratios 1280/720, so either protocol gives the same x
FOUR_THREE = (900, 1200)  # resized 528 x 720: H/h = 1.7045..., W/w = 1.6667


class _Pair:
    """A pair held in memory: A square, B 4:3 (x of B differs between the protocols)."""

    name, split = "v_made/1-2", "v"

    def __init__(self, H):
        self.H = H

    def load(self):
        return (np.zeros((*SQUARE, 3), np.uint8), np.zeros((*FOUR_THREE, 3), np.uint8), self.H)


class _Exact:
    """Matches exact under xres's scaling: B's resized grid scaled per axis, A = H^-1 B."""

    name = "exact"

    def __init__(self, H, x_resized, y_resized):
        self.H, self.x, self.y = H, x_resized, y_resized

    def describe(self):
        return {"method": self.name}

    def match(self, image_A, image_B, resolution, top):
        Hb, Wb = image_B.shape[:2]
        h, w = resized_shape(Hb, Wb, resolution)
        kB = np.stack([self.x * Wb / w, self.y * Hb / h], axis=1)
        p = np.c_[kB, np.ones(len(kB))] @ np.linalg.inv(self.H).T
        return Matches(p[:, :2] / p[:, 2:], kB, np.linspace(1, 0, len(kB)))


def test_x_factor_is_the_ratio_of_the_ratios():
    h, w = resized_shape(*FOUR_THREE, RES)
    assert (h, w) == (528, 720)
    assert x_factor(FOUR_THREE, RES) == pytest.approx((900 / 528) / (1200 / 720))
    assert x_factor(SQUARE, RES) == 1.0
    assert x_factor(FOUR_THREE, 1600) == 1.0  # 1200 x 1600: both ratios 0.75
    kp = np.array([[10.0, 20.0], [600.0, 5.0]])
    assert np.array_equal(apply_protocol("xres", kp, FOUR_THREE, RES), kp)
    official = apply_protocol("official", kp, FOUR_THREE, RES)
    assert np.array_equal(official[:, 1], kp[:, 1])  # y: the height ratio in both
    assert np.allclose(official[:, 0], kp[:, 0] * x_factor(FOUR_THREE, RES))


def test_official_error_is_x_resized_times_the_ratio_difference(tmp_path):
    H = np.array([[0.8, 0.05, 30.0], [0.02, 0.7, 12.0], [1e-5, 2e-5, 1.0]])
    x_r = np.array([0.5, 100.5, 300.5, 500.5, 719.5])
    y_r = np.array([0.5, 50.5, 200.5, 400.5, 527.5])
    pair, method = _Pair(H), _Exact(H, x_r, y_r)
    xres_row = evaluate_pair(method, pair, RES, 100, "cpu")
    assert xres_row.correct == [5] * 10  # exact under per-axis scaling
    assert xres_row.h_error < 1e-3  # ~0: OpenCV's estimate from 5 exact matches
    row = evaluate_pair(method, pair, RES, 100, "cpu", tmp_path, protocol="official")
    Hn, Wn = FOUR_THREE
    h, w = resized_shape(Hn, Wn, RES)
    expected = np.abs(x_r * (Hn / h - Wn / w))  # 0.019 ... 27.0 px
    assert row.correct == [int(np.sum(expected <= t + 1e-9)) for t in range(1, 11)]
    saved = np.load(tmp_path / row.matches_path)  # what was scored is what is saved
    native = method.match(*pair.load()[:2], RES, 100)
    assert np.allclose(
        saved["keypoints_B"][:, 0] - native.keypoints_B[:, 0], x_r * (Hn / h - Wn / w), atol=1e-9
    )
    assert np.allclose(saved["keypoints_A"], native.keypoints_A)  # A square: unchanged


def _rows(n_matches_v):
    return [
        PairRow(640, "i_a/1-2", "i", n_matches=4, correct=[2] * 10),
        PairRow(640, "v_a/1-2", "v", n_matches=n_matches_v, correct=[min(1, n_matches_v)] * 10),
    ]


def test_a_pair_without_matches_zero_in_xres_nan_in_official():
    xres_s = summarise(_rows(0), protocol="xres")[0]
    official_s = summarise(_rows(0), protocol="official")[0]
    assert xres_s["mma"]["v"] == [0.0] * 10 and xres_s["mma"]["overall"] == [0.25] * 10
    assert np.isnan(official_s["mma"]["v"]).all() and np.isnan(official_s["area"]["overall"])
    assert official_s["mma"]["i"] == [0.5] * 10  # the other split is not touched
    # with matches the protocols count alike
    assert (
        summarise(_rows(2), protocol="official")[0]["mma"]
        == summarise(_rows(2), protocol="xres")[0]["mma"]
    )


def test_max_shift_table_values():
    # the README's table: 4:3 HPatches-sized 1200 x 900
    # 720 px: 528 x 720, x factor (900/528) / (1200/720) = 1.0227..., 27.3 px at x = 1200
    assert max_x_shift(FOUR_THREE, 720) == pytest.approx((300 / 11, 25 / 11), rel=1e-9)
    assert max_x_shift(FOUR_THREE, 1600) == (0.0, 0.0)
    assert max_x_shift(FOUR_THREE, 3840) == (0.0, 0.0)
    assert max_x_shift(FOUR_THREE, 2000)[1] == pytest.approx(0.80645, rel=1e-4)


# -- the run's identity --------------------------------------------------------------------
@pytest.fixture
def fake(monkeypatch):
    monkeypatch.setitem(registry.FACTORIES, "fake", lambda **kw: Fake())


def test_protocol_is_part_of_the_identity(tmp_path, fake):
    tree = make_tree(tmp_path / "hp")
    runs = tmp_path / "runs"
    base = [
        "--dataset",
        "hpatches",
        "--root",
        tree,
        "--sequences",
        "*",
        "--method",
        "fake",
        "--resolutions",
        "64",
        "--runs-dir",
        runs,
    ]
    assert sweep(*base, "--run", "r").exit_code == 0
    refused = sweep(*base, "--run", "r", "--protocol", "official")
    assert_one_line_error(refused, 'protocol: stored "xres", now "official"', "--run NEWNAME")
    result = sweep(*base, "--run", "o", "--protocol", "official", "--json", tmp_path / "o.json")
    assert result.exit_code == 0, result.output
    assert "protocol official" in result.stdout
    assert json.loads((tmp_path / "o.json").read_text())["protocol"] == "official"
    with RunStore.open(runs / "o") as store:
        assert store.manifest["protocol"] == "official"
        assert store.manifest["evaluation"] == evaluation_settings("hpatches")
    # --resume keeps the stored protocol
    resumed = sweep("--resume", runs / "o")
    assert resumed.exit_code == 0 and "protocol official" in resumed.stdout
    # without --run, another protocol is another run
    assert sweep(*base).exit_code == 0 and sweep(*base, "--protocol", "official").exit_code == 0
    assert len(list(runs.iterdir())) == 4


def test_inloc_refuses_official(tmp_path):
    result = sweep(
        "--dataset",
        "inloc",
        "--root",
        tmp_path,
        "--shortlist",
        tmp_path / "s.mat",
        "--protocol",
        "official",
        "--runs-dir",
        tmp_path / "runs",
    )
    assert_one_line_error(result, "--protocol official", "InLoc")


def _make_old(folder: Path) -> None:
    """Turn a run into one of an older xres: no protocol/evaluation, no h_error column."""
    conn = sqlite3.connect(folder / "results.sqlite")
    with conn:
        conn.execute("DELETE FROM manifest WHERE key IN ('protocol', 'evaluation')")
        conn.execute("ALTER TABLE pair_rows DROP COLUMN h_error")
        conn.execute("DELETE FROM pair_rows WHERE pair = 'v_tiny/1-6'")
    conn.execute("PRAGMA user_version = 1")
    conn.close()


def test_a_run_of_an_older_xres_resumes_by_the_same_command(tmp_path, fake):
    tree = make_tree(tmp_path / "hp")
    runs = tmp_path / "runs"
    args = [
        "--dataset",
        "hpatches",
        "--root",
        tree,
        "--sequences",
        "*",
        "--method",
        "fake",
        "--resolutions",
        "64,96",
        "--runs-dir",
        runs,
    ]
    assert sweep(*args).exit_code == 0
    (folder,) = list(runs.iterdir())
    _make_old(folder)
    with RunStore.open(folder) as store:  # opening migrates: the column is back, NULL
        assert {r.h_error for r in store.rows()} == {None}
        old = dict(store.manifest)
    assert default_run_name(old) == folder.name  # same name, hence the same run
    result = sweep(*args, "--json", tmp_path / "s.json")
    assert result.exit_code == 0, result.output
    assert list(runs.iterdir()) == [folder]
    with RunStore.open(folder) as store:
        assert store.manifest["protocol"] == "xres"
        assert store.manifest["evaluation"] == legacy_identity("hpatches")["evaluation"]
        fresh = [r for r in store.rows() if r.pair == "v_tiny/1-6"]
        assert len(fresh) == 2 and all(r.h_error is not None for r in fresh)
    summary = json.loads((tmp_path / "s.json").read_text())
    # old rows have no homography error: no homography metric for their resolutions
    assert [s["homography"] for s in summary["resolutions"]] == [None, None]
    assert summary["optimal_homography"]["overall"] is None
    assert "homography X: none" in result.stdout


def test_legacy_evaluation_is_todays_settings():
    """Whoever changes a setting of the evaluation leaves ``_LEGACY_EVALUATION`` as it is
    (old runs were made with it) and changes this test."""
    for dataset in ("hpatches", "synthetic"):
        assert evaluation_settings(dataset) == legacy_identity(dataset)["evaluation"]
    # InLoc's PnP and lifting moved to method_config["inloc_pipeline"] (the user's choice of
    # pipeline); the legacy keeps what old runs were made with, the rest is unchanged
    today = evaluation_settings("inloc")["inloc"]
    legacy = legacy_identity("inloc")["evaluation"]["inloc"]
    assert {k: legacy[k] for k in today} == today and set(legacy) - set(today) == {"pnp", "lift"}


def test_manifest_and_run_name():
    class M:
        name = "m"

        def describe(self):
            return {"k": 1}

    m = build_manifest(M(), "hpatches", "fp", {}, [64], 10, "cpu", {})
    assert m["protocol"] == "xres" and "homography" in m["evaluation"]
    old = {k: v for k, v in m.items() if k not in ("protocol", "evaluation")}
    assert default_run_name(m) == default_run_name(old)
    official = build_manifest(M(), "hpatches", "fp", {}, [64], 10, "cpu", {}, protocol="official")
    assert default_run_name(official) != default_run_name(m)


def test_read_only_old_store_reads_h_error_as_none(tmp_path, fake):
    from xres.store import _migrate

    tree = make_tree(tmp_path / "hp")
    runs = tmp_path / "runs"
    assert (
        sweep(
            "--dataset",
            "hpatches",
            "--root",
            tree,
            "--sequences",
            "*",
            "--method",
            "fake",
            "--resolutions",
            "64",
            "--runs-dir",
            runs,
            "--run",
            "r",
        ).exit_code
        == 0
    )
    _make_old(runs / "r")
    db = runs / "r" / "results.sqlite"
    conn = sqlite3.connect(f"file:{db}?mode=ro", uri=True)  # read-only, even for root
    _migrate(conn)  # cannot add the column: no error
    store = RunStore(runs / "r", conn)
    rows = store.rows()
    assert len(rows) == 9 and {r.h_error for r in rows} == {None}
    conn.close()


def test_shard_of_an_older_xres_is_merged(tmp_path):
    from xres.distributed import merge_shards, shard_folder

    manifest = build_manifest(Fake(), "hpatches", "fp", {}, [64], 5, "cpu", {})
    store = RunStore.create(tmp_path / "run", manifest)
    store.add_row(PairRow(64, "i_a/1-2", "i", n_matches=1, h_error=0.5))
    shard = RunStore.create(shard_folder(tmp_path / "run", 0), manifest)
    shard.add_row(PairRow(64, "v_a/1-2", "v", n_matches=2))
    shard.close()
    _make_old(shard_folder(tmp_path / "run", 0))
    assert merge_shards(store) == 1
    assert [(r.pair, r.h_error) for r in store.rows()] == [("i_a/1-2", 0.5), ("v_a/1-2", None)]
    # a shard made with another protocol is refused
    other = RunStore.create(shard_folder(tmp_path / "run", 1), dict(manifest, protocol="official"))
    other.close()
    with pytest.raises(XresError, match="protocol"):
        merge_shards(store)


def test_figure_titles_name_the_protocol(tmp_path, fake):
    from xres.plot import hpatches as F
    from xres.plot.data import load_run

    tree = make_tree(tmp_path / "hp")
    runs = tmp_path / "runs"
    base = [
        "--dataset",
        "hpatches",
        "--root",
        tree,
        "--sequences",
        "*",
        "--method",
        "fake",
        "--resolutions",
        "64",
        "--runs-dir",
        runs,
    ]
    assert sweep(*base, "--run", "x").exit_code == 0
    assert sweep(*base, "--run", "o", "--protocol", "official").exit_code == 0
    x, o = load_run(runs / "x"), load_run(runs / "o")
    assert "| protocol official" in F.area_figure([o]).figure._suptitle.get_text()
    assert "| protocol xres vs official" in F.mma_figure([x, o]).figure._suptitle.get_text()


def test_report_says_why_official_mma_is_nan(tmp_path):
    from rich.console import Console

    from xres.report import print_table, run_summary

    store = RunStore.create(
        tmp_path / "run", {"method": "m", "dataset": "hpatches", "protocol": "official"}
    )
    for row in _rows(0):
        store.add_row(row)
    summary = run_summary(store)
    assert summary["resolutions"][0]["n_no_match"] == 1
    assert summary["resolutions"][0]["area"]["overall"] is None  # NaN in the JSON: null
    console = Console(record=True, width=300)
    print_table(summary, console)
    text = console.export_text()
    assert "protocol official: pair(s) without matches (640 px: 1)" in text
    assert "optimal X = 640" not in text
