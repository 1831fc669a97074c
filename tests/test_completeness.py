"""X only from complete resolutions: a killed or partly failed resolution is marked incomplete
in the table, the JSON and the figures and never becomes X or a best; --common-pairs; the
selected pairs of a run."""

from __future__ import annotations

import json

import pytest
from click.testing import CliRunner

from xres.cli import cli
from xres.eval.completeness import common_pairs, expected_pairs
from xres.plot import hpatches as F
from xres.plot.data import load_run
from xres.report import run_summary
from xres.store import PairRow, RunStore

SEQUENCES = ["i_a", "i_b", "v_c", "v_d"]
PAIRS = [f"{s}/1-{k}" for s in SEQUENCES for k in range(2, 7)]  # 20 pairs, 10 i + 10 v


def manifest(**extra) -> dict:
    return {
        "method": "sift",
        "method_config": {},
        "dataset": "hpatches",
        "dataset_fingerprint": "f",
        "dataset_info": {"sequences": SEQUENCES},
        "resolutions": [480, 640, 800],
        "top": 10,
        "device": "cpu",
        **extra,
    }


def ok(res: int, pair: str, correct: int) -> PairRow:
    """A pair with 10 matches of which ``correct`` are right at every threshold."""
    return PairRow(res, pair, pair[0], n_matches=10, correct=[correct] * 10)


def killed_run(folder):
    """480 and 640 complete (areas 2.5 and 3.0); 800 killed after its 10 i pairs, which are
    better than anything (area 4.5): the issue's case."""
    with RunStore.create(folder, manifest()) as store:
        for pair in PAIRS:
            store.add_row(ok(480, pair, 5))
            store.add_row(ok(640, pair, 6))
        for pair in PAIRS[:10]:
            store.add_row(ok(800, pair, 9))
    return folder


def invoke(*args):
    result = CliRunner().invoke(cli, [str(a) for a in args])
    if result.exception and not isinstance(result.exception, SystemExit):
        raise result.exception
    return result


def test_killed_resolution_never_becomes_x(tmp_path):
    with RunStore.open(killed_run(tmp_path / "k")) as store:
        summary = run_summary(store)
    by_res = {s["resolution"]: s for s in summary["resolutions"]}
    assert by_res[800]["area"]["overall"] == pytest.approx(4.5)  # largest, but incomplete
    assert summary["optimal"] == {"overall": 640, "i": 640, "v": 640}
    assert (
        by_res[800]["complete"],
        by_res[800]["n_ok"],
        by_res[800]["n_expected"],
        by_res[800]["n_missing"],
    ) == (False, 10, 20, 10)
    assert summary["complete"] == [480, 640] and summary["incomplete"] == [800]
    assert summary["pairs"] == {"expected": 20, "i": 10, "v": 10, "source": "dataset_info"}
    # the bootstrap leaves it out too
    assert summary["bootstrap"]["resolutions"] == [480, 640]
    assert by_res[800]["p_best"] is None and by_res[640]["p_best"] == 1.0
    # every pair alike within a resolution: zero width
    assert by_res[640]["area_ci"]["overall"] == [3.0, 3.0]


def test_killed_resolution_in_table_json_and_figures(tmp_path):
    run = killed_run(tmp_path / "k")
    table = invoke("report", run)
    assert table.exit_code == 0, table.output
    assert "optimal X = 640 px (area 3.000, 95% CI [3.000, 3.000])" in table.stdout
    assert "800 !" in table.stdout
    assert "800 px: 10 of 20 ok (0 failed, 0 oom, 10 not computed)" in " ".join(
        table.stdout.split()
    )
    as_json = json.loads(invoke("report", run, "--json", "-").stdout)
    assert as_json["optimal"]["overall"] == 640 and as_json["incomplete"] == [800]
    data = load_run(run)
    area = F.area_figure([data]).figure
    labels = [
        t
        for ax in area.axes
        for t in ax.texts
        if (t.get_gid() or "").startswith("incomplete:k:800:")
    ]
    assert len(labels) == 2 and labels[0].get_text() == "incomplete\n10/20 ok"  # i, overall
    assert {t.get_text() for t in area.axes[2].texts} >= {"X = 640"}
    legend = [t.get_text() for t in F.mma_figure([data]).figure.axes[2].get_legend().get_texts()]
    assert legend == ["480 px", "640 px (X)", "800 px (incomplete)"]


def test_no_complete_resolution_no_x(tmp_path):
    folder = tmp_path / "f"
    with RunStore.create(folder, manifest()) as store:
        for res in (480, 640, 800):
            for pair in PAIRS:
                failed = pair == "v_d/1-6"
                store.add_row(
                    PairRow(res, pair, pair[0], status="failed", reason="corrupt")
                    if failed
                    else ok(res, pair, res // 100)
                )
        summary = run_summary(store)
        assert summary["optimal"] == {"overall": None, "i": None, "v": None}
        assert summary["bootstrap"] is None
        common = run_summary(store, common_pairs=True)
    assert common["common_pairs"] == {
        "n": 19,
        "i": 10,
        "v": 9,
        "of": 20,
        "resolutions": [480, 640, 800],
        "left_out": [],
    }
    assert common["optimal"]["overall"] == 800
    assert [s["n_used"] for s in common["resolutions"]] == [19, 19, 19]
    table = invoke("report", folder, "--common-pairs")
    text = " ".join(table.stdout.split())
    assert (
        "areas over the 19 of the 20 selected pairs that are ok at every resolution "
        "(i 10, v 9)" in text
    )
    plain = " ".join(invoke("report", folder).stdout.split())
    assert "optimal X: none (no resolution has every selected pair ok" in plain
    assert "--retry oom,failed" in plain and "--common-pairs" in plain


def test_common_pairs_counts():
    expected = {p: p[0] for p in PAIRS}
    rows = (
        [ok(480, p, 5) for p in PAIRS]
        + [ok(640, p, 5) for p in PAIRS if p not in ("i_a/1-2", "v_c/1-3")]
        + [PairRow(640, "v_c/1-3", "v", status="oom")]
        + [ok(800, p, 5) for p in PAIRS[:12]]  # killed: i pairs + 2 v
        + [PairRow(960, p, p[0], status="oom") for p in PAIRS]
    )  # nothing ok: left out
    pairs, constraining, left_out = common_pairs(rows, expected, [480, 640, 800, 960, 1200])
    assert sorted(pairs) == sorted(set(PAIRS[:12]) - {"i_a/1-2", "v_c/1-3"})
    assert sum(s == "i" for s in pairs.values()) == 9 and sum(s == "v" for s in pairs.values()) == 1
    assert constraining == [480, 640, 800] and left_out == [960, 1200]


def test_common_pairs_areas_are_over_those_pairs(tmp_path):
    folder = tmp_path / "c"
    with RunStore.create(folder, manifest()) as store:
        for pair in PAIRS:
            store.add_row(ok(480, pair, 4 if pair[0] == "i" else 2))
            store.add_row(ok(640, pair, 5 if pair[0] == "i" else 1))
        for pair in PAIRS[:10]:
            store.add_row(ok(800, pair, 3))
        full = run_summary(store, bootstrap=0)
        common = run_summary(store, common_pairs=True, bootstrap=0)
    # complete only: X from 480 (overall 1.5) vs 640 (1.5): tie -> 480
    assert full["optimal"]["overall"] == 480 and full["bootstrap"] is None
    # common pairs: the 10 i pairs; areas 2.0 / 2.5 / 1.5
    assert common["common_pairs"]["n"] == 10 and common["common_pairs"]["v"] == 0
    assert [s["area"]["overall"] for s in common["resolutions"]] == pytest.approx([2.0, 2.5, 1.5])
    assert common["optimal"] == {"overall": 640, "i": 640, "v": None}
    assert [s["comparable"] for s in common["resolutions"]] == [True, True, True]
    assert [s["complete"] for s in common["resolutions"]] == [True, True, False]


@pytest.mark.parametrize(
    "manifest_extra, rows, source, n",
    [
        ({"pairs": [["v_z/1-2", "v"], ["i_y/1-3", "i"]]}, [], "manifest", 2),
        ({}, [], "dataset_info", 20),
        ({"dataset_info": {}}, [ok(480, "i_q/1-2", 1), ok(640, "v_r/1-4", 1)], "stored rows", 2),
    ],
)
def test_expected_pairs_sources(manifest_extra, rows, source, n):
    pairs, got = expected_pairs(manifest(**manifest_extra), rows)
    assert got == source and len(pairs) == n
    assert all(split == name[0] for name, split in pairs.items())


def test_bootstrap_option(tmp_path):
    run = killed_run(tmp_path / "k")
    off = json.loads(invoke("report", run, "--json", "-", "--bootstrap", "0").stdout)
    assert off["bootstrap"] is None and "area_ci" not in off["resolutions"][0]
    a = invoke("report", run, "--json", "-", "--bootstrap", "50", "--bootstrap-seed", "3")
    assert json.loads(a.stdout)["bootstrap"]["resamples"] == 50
    bad = invoke("report", run, "--bootstrap", "-1")
    assert bad.exit_code == 2 and bad.stderr.strip().splitlines() == [
        "error: --bootstrap is the number of bootstrap resamples, 0 (none) or more, e.g. "
        "--bootstrap 1000; got -1"
    ]


@pytest.mark.parametrize(
    "args", [["compare", "RUN", "RUN"], ["plot", "RUN", "--pairs", "v_d/1-2", "--out", "OUT"]]
)
def test_no_x_where_x_is_the_default_is_one_line(tmp_path, args):
    folder = tmp_path / "n"
    with RunStore.create(folder, manifest()) as store:
        for res in (480, 640):
            for pair in PAIRS[:-1]:
                store.add_row(ok(res, pair, 5))
    args = [str(folder) if a == "RUN" else str(tmp_path / "o") if a == "OUT" else a for a in args]
    result = invoke(*args)
    assert result.exit_code == 2, result.output
    (line,) = result.stderr.strip().splitlines()
    assert line.startswith("error: run n has no optimal X") and "480, 640" in line
