"""``xres compare``: the pairwise criterion N(tau-; tau+, A, B) on hand-made ratios whose
counts are worked out by hand, the table and figure of the command, and bad input."""

from __future__ import annotations

import numpy as np
import pytest
from click.testing import CliRunner

from xres.cli import cli
from xres.errors import XresError
from xres.eval.compare import compare_ratios, correct_ratios, tau_minus_values
from xres.plot.compare import comparison_figure
from xres.store import PairRow, RunStore

A = {
    "v_a/1-2": 1.0,
    "v_a/1-3": 0.9,
    "v_a/1-4": 0.8,
    "v_a/1-5": 0.96,
    "v_a/1-6": 0.5,
    "i_b/1-2": 0.0,
}
B = {
    "v_a/1-2": 0.0,
    "v_a/1-3": 0.55,
    "v_a/1-4": 0.8,
    "v_a/1-5": 0.3,
    "v_a/1-6": 0.99,
    "i_b/1-2": 0.2,
}
# worked out by hand (tau- = 0, 0.1, ...; strict inequalities)
A_OVER_B = {
    0.75: [0, 1, 1, 1, 2, 2, 3, 3],
    0.85: [0, 1, 1, 1, 2, 2, 3, 3, 3],
    0.95: [0, 1, 1, 1, 2, 2, 2, 2, 2, 2],
}
B_OVER_A = {
    0.75: [0, 0, 0, 0, 0, 0, 1, 1],
    0.85: [0, 0, 0, 0, 0, 0, 1, 1, 1],
    0.95: [0, 0, 0, 0, 0, 0, 1, 1, 1, 1],
}
MOST = ["v_a/1-2", "v_a/1-5", "v_a/1-6", "v_a/1-3", "i_b/1-2", "v_a/1-4"]


def make_store(folder, ratios, resolution=480, extra=()):
    """A run whose pairs have ``ratios`` correct at 3 px (100 matches each)."""
    manifest = {"method": "sift", "dataset": "hpatches", "resolutions": [resolution]}
    with RunStore.create(folder, manifest) as store:
        for pair, r in ratios.items():
            correct = [0, 0] + [round(100 * r)] * 8
            store.add_row(PairRow(resolution, pair, pair[0], n_matches=100, correct=correct))
        for row in extra:
            store.add_row(row)
    return folder


def test_tau_minus_values():
    np.testing.assert_allclose(tau_minus_values(0.75), np.arange(8) / 10)
    assert len(tau_minus_values(0.85)) == 9 and tau_minus_values(0.95)[-1] == 0.9


def test_criterion_counts():
    comp = compare_ratios(A, B, "A", "B")
    assert comp.tau_plus == (0.75, 0.85, 0.95)
    for tau in comp.tau_plus:
        assert comp.a_over_b[tau].tolist() == A_OVER_B[tau], tau
        assert comp.b_over_a[tau].tolist() == B_OVER_A[tau], tau
    assert [p for p, _, _ in comp.disagreements(10)] == MOST
    assert comp.disagreements(2) == [("v_a/1-2", 1.0, 0.0), ("v_a/1-5", 0.96, 0.3)]
    with pytest.raises(XresError, match="no finished pair in common"):
        compare_ratios({"v_x/1-2": 1.0}, {"v_y/1-2": 1.0})


def test_ratios_from_rows_skip_unfinished():
    rows = [
        PairRow(480, "v_a/1-2", "v", n_matches=4, correct=[0, 1, 3] + [4] * 7),
        PairRow(480, "v_a/1-3", "v", n_matches=0),
        PairRow(480, "v_a/1-4", "v", status="oom"),
    ]
    assert correct_ratios(rows) == {"v_a/1-2": 0.75, "v_a/1-3": 0.0}


def test_figure_shows_the_counts():
    comp = compare_ratios(A, B, "runA", "runB")
    fig = comparison_figure(comp).figure
    assert [ax.get_title() for ax in fig.axes] == ["tau+ = 0.75", "tau+ = 0.85", "tau+ = 0.95"]
    for ax, tau in zip(fig.axes, comp.tau_plus):
        for key, expected in (("AB", A_OVER_B[tau]), ("BA", B_OVER_A[tau])):
            bars = [p for p in ax.patches if p.get_gid() == f"criterion:{tau:g}:{key}"]
            assert [b.get_height() for b in bars] == expected
        assert "tau-" in ax.get_xlabel()
    assert "of 6" in fig.axes[0].get_ylabel()


def test_cli(tmp_path):
    extra = [PairRow(480, "v_c/1-2", "v", n_matches=10, correct=[10] * 10)]
    run_a = make_store(tmp_path / "runA", A, extra=extra)
    run_b = make_store(
        tmp_path / "runB", B, extra=[PairRow(480, "v_c/1-2", "v", status="failed", reason="bad")]
    )
    out = tmp_path / "figs"
    result = CliRunner().invoke(
        cli,
        [
            "compare",
            str(run_a),
            str(run_b),
            "--resolution",
            "480",
            "--out",
            str(out),
            "--csv",
            "--top-pairs",
            "3",
        ],
    )
    assert result.exit_code == 0, result.output
    text = result.stdout
    assert "(6 pairs)" in text
    row_095 = next(line for line in text.splitlines() if line.strip().startswith("0.95"))
    assert row_095.split()[1:] == [f"{a}/{b}" for a, b in zip(A_OVER_B[0.95], B_OVER_A[0.95])]
    listed = [
        line.split()[0] for line in text.splitlines() if line.strip().startswith(("v_", "i_"))
    ]
    assert listed == MOST[:3]
    assert "v_c/1-2" in result.stderr  # finished in A only: left out, said so
    csv = (out / "compare_runA_480_vs_runB_480.csv").read_text().splitlines()
    assert csv[0] == "tau_plus,tau_minus,N(runA over runB),N(runB over runA)"
    assert "0.95,0.9,2,1" in csv and (out / "compare_runA_480_vs_runB_480.png").is_file()


def test_cli_bad_input(tmp_path):
    run_a = make_store(tmp_path / "runA", A)
    run_b = make_store(tmp_path / "runB", B, resolution=320)
    result = CliRunner().invoke(cli, ["compare", str(run_a), str(run_b), "-r", "480"])
    assert result.exit_code == 2
    (line,) = result.stderr.strip().splitlines()
    assert "480 is not in run runB" in line and "320" in line
    result = CliRunner().invoke(cli, ["compare", str(run_a), str(tmp_path / "nowhere")])
    assert result.exit_code == 2 and "no xres run" in result.stderr
