"""``xres runs`` and RUN-less ``xres report`` / ``xres plot``: the most recent run under
--runs-dir, named on stderr; one-line errors when there is none."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import pytest

from xres.runs import find_runs, format_resolutions, latest_run
from xres.store import RunStore

sys.path.insert(0, str(Path(__file__).parent))
from cli_helpers import run
from test_hpatches import make_tree
from test_sweep_cli import assert_one_line_error, fake, sweep  # noqa: F401 (fixture)


def _touch(folder: Path, when: float) -> None:
    for name in ("results.sqlite", "results.sqlite-wal"):
        if (folder / name).exists():
            os.utime(folder / name, (when, when))


@pytest.fixture
def two_runs(tmp_path, fake):
    tree = make_tree(tmp_path / "hp", sequences=("i_ajuntament", "v_vitro"))
    runs = tmp_path / "runs"
    for name, res in (("old", "64,96"), ("new", "64,80,96,112,128")):
        result = sweep(
            "--dataset",
            "hpatches",
            "--root",
            tree,
            "--method",
            "fake",
            "--resolutions",
            res,
            "--runs-dir",
            runs,
            "--run",
            name,
            "--bootstrap",
            0,
        )
        assert result.exit_code == 0, result.output
    _touch(runs / "old", 1_000_000_000)
    _touch(runs / "new", 1_500_000_000)
    return runs


def test_latest_is_the_last_changed(two_runs):
    assert [p.name for p in find_runs(two_runs)] == ["new", "old"]
    _touch(two_runs / "old", 1_600_000_000)  # resumed later: now the most recent
    assert latest_run(two_runs).name == "old"


def test_bare_report_and_plot_act_on_the_latest(two_runs, tmp_path):
    bare = run("report", "--runs-dir", two_runs, "--bootstrap", 0)
    named = run("report", two_runs / "new", "--bootstrap", 0)
    assert bare.exit_code == 0, bare.output
    assert bare.stdout == named.stdout
    assert f"run: {two_runs / 'new'} (the most recent under {two_runs}" in bare.stderr
    plot = run(
        "plot",
        "--runs-dir",
        two_runs,
        "--figures",
        "area",
        "--bootstrap",
        0,
        "--out",
        tmp_path / "fig",
    )
    assert plot.exit_code == 0, plot.output
    assert f"run: {two_runs / 'new'}" in plot.stderr
    assert (tmp_path / "fig" / "area.png").is_file()


def test_runs_lists_every_run(two_runs):
    result = run("runs", "--runs-dir", two_runs, "--json")
    assert result.exit_code == 0, result.output
    infos = json.loads(result.stdout)
    assert [i["name"] for i in infos] == ["new", "old"]
    new, old = infos
    assert new["method"] == "fake" and new["dataset"] == "hpatches"
    assert new["resolutions"] == [64, 80, 96, 112, 128] and old["resolutions"] == [64, 96]
    assert (new["done"], new["total"]) == (50, 50) and (old["done"], old["total"]) == (20, 20)
    with RunStore.open(two_runs / "new") as store:
        from xres.eval.results import run_results

        x = run_results(store.rows(), store.manifest, bootstrap=0)["optimal"]["overall"]
    assert new["x"] == x is not None
    table = run("runs", "--runs-dir", two_runs)
    lines = [line.strip() for line in table.stdout.splitlines()]
    assert any(
        line.startswith("new") and "64..128 by 16 (5)" in line and "50/50" in line for line in lines
    ), table.stdout
    assert any(line.startswith("old") and "64,96" in line and "20/20" in line for line in lines), (
        table.stdout
    )


@pytest.mark.parametrize("verb", [("report",), ("plot",)])
def test_no_run_is_one_line(tmp_path, verb):
    assert_one_line_error(run(*verb, "--runs-dir", tmp_path / "none"), "no run under", "xres sweep")
    (tmp_path / "empty" / "not-a-run").mkdir(parents=True)
    assert_one_line_error(run(*verb, "--runs-dir", tmp_path / "empty"), "no run under")


def test_runs_without_runs(tmp_path):
    result = run("runs", "--runs-dir", tmp_path)
    assert result.exit_code == 0 and result.stdout == ""
    assert "no run under" in result.stderr


@pytest.mark.parametrize(
    "values, text",
    [
        ([], "-"),
        ([640], "640"),
        ([64, 96], "64,96"),
        ([320, 480, 640], "320,480,640"),
        ([720, 920, 1120, 1320], "720..1320 by 200 (4)"),
        ([1, 2, 4, 8], "1,2,4,8"),
    ],
)
def test_format_resolutions(values, text):
    assert format_resolutions(values) == text
