"""``xres sweep --preset``: the settings it stands for, shown in --help and stated by the run;
options given beside it override it; a resolution option replaces its whole range."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from xres.eval.sweep import GPU_RANGE
from xres.presets import PRESETS, expand, preset
from xres.store import RunStore

sys.path.insert(0, str(Path(__file__).parent))
from cli_helpers import run
from test_hpatches import make_tree
from test_sweep_cli import fake, sweep  # noqa: F401 (fixture)


def test_help_lists_every_preset():
    text = "".join(run("sweep", "--help").stdout.split())  # help wraps at hyphens too
    for name, settings in PRESETS.items():
        assert "".join(f"{name}: {expand(settings)}".split()) in text


def test_paper_hpatches_is_the_paper_sweep():
    s = preset("paper-hpatches")
    assert (s["minimum"], s["maximum"], s["step"]) == GPU_RANGE == (720, 3840, 200)
    assert (s["dataset"], s["top"], s["method"]) == ("hpatches", 2000, "xrcnet")
    assert "sequences" not in s  # the default: the official list of 108


def _manifest(folder):
    with RunStore.open(folder) as store:
        return store.manifest


def test_preset_applies_and_is_stated(tmp_path, fake):
    tree = make_tree(tmp_path / "hp", sequences=("i_ajuntament",))
    result = sweep(
        "--preset",
        "paper-hpatches",
        "--method",
        "fake",
        "--root",
        tree,
        "--runs-dir",
        tmp_path / "runs",
        "--run",
        "p",
        "--bootstrap",
        0,
    )
    assert result.exit_code == 0, result.output
    assert (
        "preset paper-hpatches: --dataset hpatches --min 720 --max 3840 --step 200 "
        "--top 2000 --protocol xres; given beside it: --method"
    ) in result.stderr
    m = _manifest(tmp_path / "runs" / "p")
    # 720..3840 by 200, each floored to a multiple of 16 as the resize does: 720, 912, ...
    assert m["resolutions"] == [r // 16 * 16 for r in range(720, 3841, 200)]
    assert m["top"] == 2000
    assert m["dataset"] == "hpatches" and m["method"] == "fake"
    assert m["options"]["preset"]["name"] == "paper-hpatches"
    assert m["options"]["preset"]["overridden"] == ["--method"]


@pytest.mark.parametrize(
    "extra, resolutions, top, said",
    [
        (["--resolutions", "64,96"], [64, 96], 2000, "given beside it: --method, --resolutions"),
        (["--max", "1000"], [720, 912], 2000, "--min 720 --step 200 --top 2000"),
        (["--step", "1000"], [720, 1712, 2720, 3712], 2000, "given beside it: --method, --step"),
        (["--top", "30", "--resolutions", "64"], [64], 30, "given beside it: --method, --top"),
    ],
)
def test_options_beside_a_preset_override_it(tmp_path, fake, extra, resolutions, top, said):
    tree = make_tree(tmp_path / "hp", sequences=("i_ajuntament",))
    result = sweep(
        "--preset",
        "paper-hpatches",
        "--method",
        "fake",
        "--root",
        tree,
        "--runs-dir",
        tmp_path / "runs",
        "--run",
        "p",
        "--bootstrap",
        0,
        *extra,
    )
    assert result.exit_code == 0, result.output
    assert said in result.stderr
    m = _manifest(tmp_path / "runs" / "p")
    assert m["resolutions"] == resolutions and m["top"] == top


def test_quick_preset_resumes_like_any_run(tmp_path, monkeypatch, fake):
    monkeypatch.setenv("XRES_CACHE", str(tmp_path / "cache"))
    args = [
        "--preset",
        "quick",
        "--method",
        "fake",
        "--synth-sequences",
        1,
        "--runs-dir",
        tmp_path / "runs",
    ]
    first = sweep(*args)
    assert first.exit_code == 0, first.output
    (folder,) = (tmp_path / "runs").iterdir()
    m = _manifest(folder)
    assert m["dataset"] == "synthetic" and m["resolutions"] == [160, 240, 320]
    assert m["top"] == 500 and m["options"]["synth_size"] == 320
    assert "bootstrap: 200 paired resamples" in first.stdout
    again = sweep(*args)
    assert again.exit_code == 0 and "resuming: 15 row(s) stored" in again.stderr
