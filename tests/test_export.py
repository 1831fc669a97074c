"""``xres export``: the official ``.txt`` and the D2-Net ``.npy`` of each resolution, in the
formats of ``shared/reference/cache-top``; read back through the baseline reader (the
``xres plot --baseline FILE`` path) they give the run's MMA curves."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from xres.eval.export import d2net_cache, export_rows, official_txt
from xres.eval.metrics import summarise
from xres.methods import registry
from xres.plot.data import load_baselines
from xres.store import PairRow, RunStore

sys.path.insert(0, str(Path(__file__).parent))
from cli_helpers import one_line_error, run
from test_hpatches import make_tree
from test_sweep_cli import Fake, sweep


def made_rows():
    """Two resolutions; a pair without matches, a failed one and an oom one at 320."""
    rows = []
    for res, bonus in ((320, 0), (640, 1)):
        for seq in ("i_a", "i_b", "v_a", "v_b", "v_c"):
            for k in range(2, 7):
                n = 10 + k + bonus
                correct = [min(n, t + k + bonus) for t in range(1, 11)]
                rows.append(PairRow(res, f"{seq}/1-{k}", seq[0], n_matches=n, correct=correct))
    rows[0] = PairRow(320, "i_a/1-2", "i", n_matches=0)
    rows[1] = PairRow(320, "i_a/1-3", "i", status="failed", reason="corrupt")
    rows[2] = PairRow(320, "i_a/1-4", "i", status="oom", reason="oom")
    return rows


@pytest.mark.parametrize("fmt", ["official-txt", "d2net-npy"])
def test_round_trip_gives_the_same_curves(tmp_path, fmt):
    rows = made_rows()
    paths, notes = export_rows(rows, fmt, tmp_path, "made", 2000)
    assert [p.name for p in paths] == [f"made_320_2000.{fmt[-3:]}", f"made_640_2000.{fmt[-3:]}"]
    assert notes == ["320 px: 2 failed or out-of-memory pair(s) left out (23 pairs written)"]
    baselines, _ = load_baselines([str(p) for p in paths])
    for baseline, s in zip(baselines, summarise(rows)):
        for split in ("i", "v", "overall"):
            assert np.allclose(baseline.data[split], s["mma"][split], rtol=1e-12, atol=0)


def test_txt_is_the_official_layout(reference_dir):
    text = official_txt(made_rows()[3:25])
    official = (reference_dir / "cache-top" / "xrcnet_1600_2000.txt").read_text()
    assert [line.split()[0] for line in text.split("\n")] == ["MMA_i", "MMA_v", "MMA"]
    assert [len(line.split()) for line in text.split("\n")] == [11, 11, 11]
    assert text.count("\n") == official.count("\n") == 2 and not text.endswith("\n")
    value = text.split()[1]
    assert float(value) == pytest.approx(
        np.mean([p.correct[0] / p.n_matches for p in made_rows()[3:10]])
    )
    assert value == str(float(value))  # as Python prints floats


def test_npy_has_the_d2net_structure(tmp_path, reference_dir):
    rows = [r for r in made_rows() if r.resolution == 640]
    (path,), _ = export_rows(rows, "d2net-npy", tmp_path, "m", 2000)
    ours = np.load(path, allow_pickle=True)
    ref = np.load(reference_dir / "cache-top" / "d2-net.npy", allow_pickle=True)
    assert ours.dtype == ref.dtype == object and ours.shape == ref.shape == (3,)
    for k in (0, 1):
        assert type(ours[k]) is type(ref[k]) is dict
        assert sorted(ours[k]) == list(range(1, 11))  # the store counts up to 10 px
        assert {type(key) for key in ours[k]} == {type(key) for key in ref[k]}
        assert {type(v) for v in ours[k].values()} == {type(v) for v in ref[k].values()}
    assert type(ours[2]) is type(ref[2]) is list
    assert [a.dtype for a in ours[2]] == [a.dtype for a in ref[2]]
    seq_type, n_feats, n_matches = ours[2]
    assert list(seq_type) == ["i"] * 10 + ["v"] * 15 and len(n_matches) == 25
    assert len(n_feats) == 5 * 6  # 6 images per sequence
    assert list(n_feats[:6]) == [17, 13, 14, 15, 16, 17]
    assert ours[0][1] == pytest.approx(sum(r.correct[0] / r.n_matches for r in rows[:10]))


def test_cache_of_a_pair_without_matches_counts_zero():
    cache = d2net_cache([PairRow(64, "v_a/1-2", "v", n_matches=0)])
    assert cache[1][1] == 0.0 and list(cache[2][2]) == [0]


def test_export_command_then_plot_baseline(tmp_path, monkeypatch):
    monkeypatch.setitem(registry.FACTORIES, "fake", lambda **kw: Fake())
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
            "64,96",
            "--runs-dir",
            runs,
            "--run",
            "r",
            "--top",
            7,
        ).exit_code
        == 0
    )
    for fmt in ("official-txt", "d2net-npy"):
        result = run(
            "export", runs / "r", "--format", fmt, "--out", tmp_path / "ex", "--resolutions", "96"
        )
        assert result.exit_code == 0, result.output
    files = sorted((tmp_path / "ex").iterdir())
    assert [f.name for f in files] == ["r_96_7.npy", "r_96_7.txt"]
    with RunStore.open(runs / "r") as store:
        curves = summarise(store.rows(resolution=96))[0]["mma"]
    baselines, _ = load_baselines([f"{f}:{f.suffix}" for f in files])
    for baseline in baselines:
        assert np.allclose(baseline.data["overall"], curves["overall"], rtol=1e-12)
    result = run(
        "plot", runs / "r", "--baseline", files[1], "--out", tmp_path / "fig", "--format", "png"
    )
    assert result.exit_code == 0, result.output


@pytest.mark.parametrize(
    "args, fragment",
    [
        (["MISSING", "--format", "official-txt", "--out", "OUT"], "no xres run"),
        (
            ["RUN", "--format", "official-txt", "--out", "OUT", "--resolutions", "999"],
            "resolution(s) 999 not in the run",
        ),
        (
            ["RUN", "--format", "official-txt", "--out", "OUT", "--resolutions", "a"],
            "--resolutions",
        ),
        (["EMPTY", "--format", "d2net-npy", "--out", "OUT"], "no rows to export"),
        (["RUN", "--format", "d2net-npy", "--out", "FILE"], "cannot write"),
    ],
)
def test_bad_inputs_one_line(tmp_path, args, fragment):
    store = RunStore.create(tmp_path / "run", {"method": "m", "dataset": "hpatches", "top": 5})
    store.add_row(PairRow(64, "i_a/1-2", "i", n_matches=2, correct=[1] * 10))
    store.close()
    RunStore.create(tmp_path / "empty", {"method": "m", "dataset": "hpatches"}).close()
    (tmp_path / "file").write_text("x")
    names = {
        "MISSING": tmp_path / "missing",
        "RUN": tmp_path / "run",
        "EMPTY": tmp_path / "empty",
        "OUT": tmp_path / "out",
        "FILE": tmp_path / "file",
    }
    one_line_error(run("export", *[names.get(a, a) for a in args]), fragment)


def test_inloc_run_is_refused(tmp_path):
    RunStore.create(tmp_path / "run", {"method": "m", "dataset": "inloc"}).close()
    one_line_error(
        run("export", tmp_path / "run", "--format", "official-txt", "--out", tmp_path / "o"),
        "InLoc run",
    )
