"""``xres sweep`` / ``report`` / ``synth`` end to end through click's CliRunner (and one real
kill in a subprocess): synthetic and HPatches-layout data, resume, refusal, OOM, bad input."""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from xres.cli import cli
from xres.methods import registry
from xres.methods.base import Matches
from xres.store import RunStore

sys.path.insert(0, str(Path(__file__).parent))
from test_hpatches import make_tree


class Fake:
    """Deterministic matcher: a grid on A, matched to the same pixels in B (right for i_)."""

    name = "fake"

    def __init__(self, interrupt_at=None, oom_resolution=None, delay=0.0, fail_resolution=None):
        self.calls = 0
        self.interrupt_at, self.oom_resolution, self.delay = interrupt_at, oom_resolution, delay
        self.fail_resolution = fail_resolution

    def describe(self):
        return {"method": "fake", "version": 1}

    def match(self, image_A, image_B, resolution, top):
        self.calls += 1
        time.sleep(self.delay)
        if self.calls == self.interrupt_at:
            raise KeyboardInterrupt
        if resolution == self.oom_resolution:
            raise RuntimeError("CUDA out of memory. Tried to allocate 2.00 GiB")
        if resolution == self.fail_resolution:
            raise ValueError("the method rejects this pair")
        h, w = image_A.shape[:2]
        n = min(top, resolution // 8)
        xy = np.stack([np.linspace(0, w - 1, n), np.linspace(0, h - 1, n)], axis=1)
        offset = (resolution % 5) / 2  # depends on the resolution, exactly
        return Matches(xy, xy + offset, np.linspace(1, 0, n))


@pytest.fixture
def fake(monkeypatch):
    holder = {"method": Fake()}
    monkeypatch.setitem(registry.FACTORIES, "fake", lambda **kw: holder["method"])
    return holder


@pytest.fixture
def tree(tmp_path):
    return make_tree(tmp_path / "hp")


def sweep(*args):
    result = CliRunner().invoke(cli, ["sweep", *map(str, args)])
    if result.exception and not isinstance(result.exception, SystemExit):
        raise result.exception
    return result


def key_rows(folder):
    with RunStore.open(folder) as store:
        return [
            (r.resolution, r.pair, r.split, r.status, r.n_matches, tuple(r.correct))
            for r in store.rows()
        ]


def assert_one_line_error(result, *fragments):
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    assert "Traceback" not in result.output
    for fragment in fragments:
        assert fragment in lines[0], lines[0]


def test_synthetic_end_to_end_sift(tmp_path, monkeypatch):
    monkeypatch.setenv("XRES_CACHE", str(tmp_path / "cache"))
    runs = tmp_path / "runs"
    args = [
        "--dataset",
        "synthetic",
        "--synth-sequences",
        2,
        "--synth-size",
        96,
        "--method",
        "sift",
        "--resolutions",
        "100,64,96",
        "--runs-dir",
        runs,
        "--json",
        tmp_path / "s.json",
    ]
    result = sweep(*args)
    assert result.exit_code == 0, result.output
    assert "100->96" in result.stderr and "optimal X =" in result.stdout
    assert "96 px v_coffee/1-6: 20/20" in result.stderr  # plain progress lines
    summary = json.loads((tmp_path / "s.json").read_text())
    assert [s["resolution"] for s in summary["resolutions"]] == [64, 96]
    assert all(s["n_ok"] == 10 for s in summary["resolutions"])
    assert summary["optimal"]["overall"] in (64, 96)
    manifest = summary["manifest"]
    assert manifest["dataset"] == "synthetic" and manifest["top"] == 2000
    assert manifest["resolutions"] == [64, 96] and manifest["method"] == "sift"
    (run,) = runs.iterdir()
    report = CliRunner().invoke(cli, ["report", str(run / "results.sqlite")])
    assert report.exit_code == 0 and report.stdout == result.stdout
    as_json = CliRunner().invoke(cli, ["report", str(run), "--json", "-"])
    assert json.loads(as_json.stdout)["resolutions"] == summary["resolutions"]
    again = sweep(*args)  # same command: all skipped
    assert again.exit_code == 0 and "resuming: 20 row(s) stored" in again.stderr
    assert len(key_rows(run)) == 20


def test_synth_command(tmp_path):
    result = CliRunner().invoke(
        cli, ["synth", str(tmp_path / "s"), "--sequences", 3, "--size", 80, "--seed", 1]
    )
    assert result.exit_code == 0, result.output
    assert sorted(p.name for p in (tmp_path / "s").iterdir()) == [
        "i_astronaut",
        "i_coffee",
        "synth.json",
        "v_coffee",
    ]


def test_synth_inloc_missing_module(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "xres.data.inloc_synth", None)  # as if not installed
    inloc = CliRunner().invoke(cli, ["synth", str(tmp_path / "q"), "--kind", "inloc"])
    assert_one_line_error(inloc, "--kind inloc is not available")


def test_hpatches_end_to_end_sift(tmp_path):
    tree = make_tree(tmp_path / "hp", sequences=("i_ajuntament", "v_vitro"))
    runs = tmp_path / "runs"
    result = sweep(
        "--dataset",
        "hpatches",
        "--root",
        tree,
        "--method",
        "sift",
        "--resolutions",
        "64,96",
        "--runs-dir",
        runs,
        "--run",
        "hp",
        "--top",
        30,
        "--save-matches",
    )
    assert result.exit_code == 0, result.output
    assert "8 oversized" in result.stderr and "106 of the 108" in result.stderr
    assert "optimal X =" in result.stdout
    rows = RunStore.open(runs / "hp").rows()
    assert len(rows) == 20 and all(r.status == "ok" for r in rows)
    with np.load(runs / "hp" / rows[0].matches_path) as npz:
        assert set(npz.files) == {"keypoints_A", "keypoints_B", "scores"}
        assert len(npz["scores"]) == rows[0].n_matches <= 30


def test_interrupt_then_resume_is_identical(tmp_path, tree, fake):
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
        "64,96",
        "--runs-dir",
        runs,
        "--top",
        7,
    ]
    assert sweep(*base, "--run", "full").exit_code == 0
    full = key_rows(runs / "full")
    assert len(full) == 20 and len({(r[0], r[1]) for r in full}) == 20

    fake["method"] = Fake(interrupt_at=3)
    cut = sweep(*base, "--run", "cut")
    assert cut.exit_code == 130
    assert "interrupted; 2 row(s) are stored" in cut.stderr and "Traceback" not in cut.output
    assert len(key_rows(runs / "cut")) == 2

    fake["method"] = Fake(interrupt_at=5)  # resume, interrupted again
    assert sweep(*base, "--run", "cut").exit_code == 130
    assert len(key_rows(runs / "cut")) == 6

    fake["method"] = Fake()  # --resume: stored settings
    done = sweep("--resume", runs / "cut", "--runs-dir", runs)
    assert done.exit_code == 0, done.output
    assert "resuming with its stored settings: 6 row(s)" in done.stderr
    assert fake["method"].calls == 14  # nothing repeated
    assert key_rows(runs / "cut") == full


def test_kill_subprocess_then_resume(tmp_path, tree, fake):
    runs = tmp_path / "runs"
    args = [
        "sweep",
        "--dataset",
        "hpatches",
        "--root",
        str(tree),
        "--sequences",
        "*",
        "--method",
        "fake",
        "--resolutions",
        "64,96",
        "--runs-dir",
        str(runs),
        "--run",
        "k",
        "--top",
        "7",
    ]
    script = (
        "import sys; sys.path.insert(0, sys.argv[1]); from test_sweep_cli import Fake;"
        "from xres.methods import registry; "
        "registry.FACTORIES['fake'] = lambda **kw: Fake(delay=0.15);"
        "from xres.cli import cli; cli.main(sys.argv[2:])"
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", script, str(Path(__file__).parent), *args],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    db = runs / "k" / "results.sqlite"
    try:
        deadline = time.time() + 60
        n = 0
        while time.time() < deadline and n < 3:
            time.sleep(0.05)
            if db.exists():
                try:
                    with sqlite3.connect(db) as conn:
                        n = conn.execute("SELECT COUNT(*) FROM pair_rows").fetchone()[0]
                except sqlite3.Error:
                    n = 0
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
    assert 3 <= len(key_rows(runs / "k")) < 20
    assert CliRunner().invoke(cli, args).exit_code == 0
    assert sweep(*args[1:-4], "--run", "ref", "--top", 7).exit_code == 0
    assert key_rows(runs / "k") == key_rows(runs / "ref")


def test_reuse_with_other_settings_is_refused(tmp_path, tree, fake):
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
        "--run",
        "r",
    ]
    assert sweep(*base, "--top", 5).exit_code == 0
    before = key_rows(runs / "r")
    refused = sweep(*base, "--top", 6)
    assert_one_line_error(refused, "top: stored 5, now 6", "--run NEWNAME")
    other = make_tree(tmp_path / "hp2", sequences=("i_other",))
    refused = sweep(*base[:3], other, *base[4:], "--top", 5)
    assert_one_line_error(refused, "dataset_fingerprint", "--run NEWNAME")
    assert key_rows(runs / "r") == before
    # without --run, other settings get their own run instead
    assert sweep(*base[:-2], "--top", 6).exit_code == 0
    assert len(list(runs.iterdir())) == 2


def test_oom_and_corrupt_pairs_are_recorded(tmp_path, tree, fake):
    (tree / "v_tiny" / "H_1_3").write_text("garbage\n")
    (tree / "v_tiny" / "5.ppm").write_bytes(b"not an image")
    fake["method"] = Fake(oom_resolution=96)
    runs = tmp_path / "runs"
    result = sweep(
        "--dataset",
        "hpatches",
        "--root",
        tree,
        "--sequences",
        "*",
        "--method",
        "fake",
        "--resolutions",
        "64,96,128",
        "--runs-dir",
        runs,
        "--run",
        "o",
        "--json",
        tmp_path / "o.json",
    )
    assert result.exit_code == 0, result.output
    assert "96 px: out of memory" in result.stderr
    summary = json.loads((tmp_path / "o.json").read_text())
    by_res = {s["resolution"]: s for s in summary["resolutions"]}
    assert (by_res[64]["n_ok"], by_res[64]["n_failed"], by_res[64]["n_oom"]) == (8, 2, 0)
    assert (by_res[96]["n_ok"], by_res[96]["n_oom"]) == (0, 10)
    assert by_res[128]["n_ok"] == 8
    # the two corrupt pairs fail everywhere: no resolution is complete, so no X ...
    assert summary["optimal"]["overall"] is None and summary["complete"] == []
    assert [by_res[r]["n_expected"] for r in (64, 96, 128)] == [10, 10, 10]
    # ... but the 8 pairs ok at 64 and 128 px (96 has none) compare on equal terms
    common = json.loads(
        CliRunner().invoke(cli, ["report", str(runs / "o"), "--json", "-", "--common-pairs"]).stdout
    )
    assert common["common_pairs"] == {
        "n": 8,
        "i": 5,
        "v": 3,
        "of": 10,
        "resolutions": [64, 128],
        "left_out": [96],
    }
    assert common["optimal"]["overall"] in (64, 128)
    assert common["bootstrap"]["resolutions"] == [64, 128]
    reasons = {f["pair"]: f["reason"] for f in summary["failures"] if f["resolution"] == 64}
    assert "corrupt homography" in reasons["v_tiny/1-3"]
    assert "not a readable image" in reasons["v_tiny/1-5"]
    assert "8/2/0" in result.stdout and "0/0/10" in result.stdout


def test_retry_recomputes_exactly_the_chosen_statuses(tmp_path, tree, fake):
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
        "64,96,128",
        "--runs-dir",
        runs,
        "--top",
        7,
    ]
    fake["method"] = Fake(oom_resolution=96, fail_resolution=128)
    first = sweep(*base, "--run", "r")
    assert first.exit_code == 0, first.output
    assert "--retry oom,failed' computes them again" in " ".join(first.stderr.split())
    before = key_rows(runs / "r")
    assert [r[3] for r in before] == ["ok"] * 10 + ["oom"] * 10 + ["failed"] * 10

    fake["method"] = Fake()  # plain resume: keeps them all
    plain = sweep("--resume", runs / "r", "--runs-dir", runs)
    assert plain.exit_code == 0 and fake["method"].calls == 0
    assert key_rows(runs / "r") == before

    fake["method"] = Fake(fail_resolution=128)  # memory freed: retry the oom
    retry = sweep("--resume", runs / "r", "--runs-dir", runs, "--retry", "oom")
    assert retry.exit_code == 0, retry.output
    assert "--retry oom: 10 row(s) deleted to be computed again (10 oom)" in " ".join(
        retry.stderr.split()
    )
    assert fake["method"].calls == 10
    after = key_rows(runs / "r")
    assert [r[3] for r in after] == ["ok"] * 20 + ["failed"] * 10
    assert [r for r in after if r[0] != 96] == [r for r in before if r[0] != 96]

    fake["method"] = Fake()
    again = sweep(
        "--resume",
        runs / "r",
        "--runs-dir",
        runs,
        "--retry",
        "failed,oom",
        "--json",
        tmp_path / "s.json",
    )
    assert again.exit_code == 0, again.output
    assert "10 row(s) deleted to be computed again (10 failed, 0 oom)" in " ".join(
        again.stderr.split()
    )
    assert fake["method"].calls == 10
    assert json.loads((tmp_path / "s.json").read_text())["complete"] == [64, 96, 128]
    assert sweep(*base, "--run", "ref").exit_code == 0  # the same as a clean run
    assert key_rows(runs / "r") == key_rows(runs / "ref")
    with RunStore.open(runs / "ref") as store:
        assert [p for p, _ in store.manifest["pairs"]] == [
            f"{s}/1-{k}" for s in ("i_tiny", "v_tiny") for k in range(2, 7)
        ]


@pytest.mark.parametrize(
    "args, fragment",
    [
        (["--min", 900, "--max", 800], "--min (900) is larger than --max (800)"),
        (["--min", 100, "--step", 0], "--step must be positive"),
        (["--resolutions", "a,b"], "--resolutions must be integers"),
        (["--resolutions", "8"], "at least 16"),
        (["--resolutions", "64", "--min", "32"], "either --resolutions or --min"),
        (["--method", "nope", "--resolutions", "64"], "unknown method 'nope'"),
        (["--dataset", "hpatches", "--method", "sift"], "needs --root"),
        (
            ["--dataset", "hpatches", "--root", "MISSING", "--method", "sift"],
            "dataset folder not found",
        ),
        (["--dataset", "hpatches", "--root", "EMPTY", "--method", "sift"], "no HPatches sequences"),
        (["--checkpoint", "MISSING/x.pt"], "checkpoint not found"),
        (["--resume", "MISSING"], "no xres run"),
        (["--retry", "ok", "--resolutions", "64"], "ok rows are results"),
        (["--retry", "oom,nope", "--resolutions", "64"], "--retry takes oom and/or failed"),
        (["--retry", ",", "--resolutions", "64"], "--retry takes oom and/or failed"),
        (["--bootstrap", "-5", "--resolutions", "64"], "--bootstrap"),
    ],
)
def test_bad_inputs_one_line_exit_2(tmp_path, args, fragment):
    (tmp_path / "EMPTY").mkdir()
    args = [str(tmp_path / a) if a in ("MISSING", "EMPTY", "MISSING/x.pt") else a for a in args]
    assert_one_line_error(sweep(*args, "--runs-dir", tmp_path / "runs"), fragment)


def test_unwritable_runs_dir_and_missing_checkpoint(tmp_path, tree, monkeypatch):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    result = sweep(
        "--dataset",
        "hpatches",
        "--root",
        tree,
        "--sequences",
        "*",
        "--method",
        "sift",
        "--resolutions",
        "64",
        "--runs-dir",
        blocker / "runs",
    )
    assert_one_line_error(result, "cannot write the run folder")
    import xres.assets

    monkeypatch.setattr(xres.assets, "asset_path", lambda name: tmp_path / "no" / name)
    assert_one_line_error(sweep("--runs-dir", tmp_path / "runs"), "--checkpoint")
    report = CliRunner().invoke(cli, ["report", str(tmp_path / "nothing")])
    assert_one_line_error(report, "no xres run")


@pytest.mark.slow
def test_synthetic_xrcnet_checkpoint_end_to_end(tmp_path, monkeypatch, official_dir):
    pytest.importorskip("xres.methods.xrcnet")
    monkeypatch.setenv("XRES_CACHE", str(tmp_path / "cache"))
    result = sweep(
        "--dataset",
        "synthetic",
        "--synth-sequences",
        1,
        "--synth-size",
        128,
        "--checkpoint",
        official_dir / "xrcnet_random.pth.tar",
        "--resolutions",
        "96,128",
        "--top",
        50,
        "--runs-dir",
        tmp_path / "runs",
    )
    assert result.exit_code == 0, result.output
    assert "optimal X =" in result.stdout
    (run,) = (tmp_path / "runs").iterdir()
    manifest = RunStore.open(run).manifest
    assert manifest["method"] == "xrcnet"
    assert len(manifest["method_config"]["checkpoint_sha256"]) == 64
    assert len(key_rows(run)) == 10


def _small_xrcnet_sweep(tmp_path, runs, *extra):
    return sweep(
        "--dataset",
        "synthetic",
        "--synth-sequences",
        1,
        "--synth-size",
        128,
        "--resolutions",
        "96,128",
        "--runs-dir",
        runs,
        *extra,
    )


def test_memory_budget_changes_no_row_and_no_identity(tmp_path, monkeypatch):
    # budget 0: the coarse stage never holds the whole tensor (the tiled mode of 16 GB laptops)
    monkeypatch.setenv("XRES_CACHE", str(tmp_path / "cache"))
    whole = _small_xrcnet_sweep(tmp_path, tmp_path / "a")
    tiled = _small_xrcnet_sweep(tmp_path, tmp_path / "b", "--memory-budget", 0)
    assert whole.exit_code == 0 and tiled.exit_code == 0, tiled.output
    (run_a,), (run_b,) = (tmp_path / "a").iterdir(), (tmp_path / "b").iterdir()
    assert key_rows(run_a) == key_rows(run_b) and len(key_rows(run_a)) == 10
    assert run_a.name == run_b.name  # same identity: a budget is not a setting of the result
    again = _small_xrcnet_sweep(tmp_path, tmp_path / "a", "--memory-budget", 1)
    assert again.exit_code == 0 and "resuming: 10 row(s) stored" in again.stderr


@pytest.mark.parametrize(
    "extra, fragment",
    [
        (("--method", "sift", "--memory-budget", 1), "--memory-budget is xrcnet's"),
        (("--memory-budget", -1), "--memory-budget"),
    ],
)
def test_memory_budget_refused_where_it_means_nothing(tmp_path, extra, fragment):
    result = _small_xrcnet_sweep(tmp_path, tmp_path / "runs", *extra)
    assert_one_line_error(result, fragment)
    assert not (tmp_path / "runs").exists() or not any((tmp_path / "runs").iterdir())
