"""``xres export --format hloc-h5``: the saved matches in one matches.h5, written and read
back with h5py (same coordinates and scores as the run's npz files)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

h5py = pytest.importorskip("h5py")  # in the test extra: present wherever the suite runs

from xres.eval.hloc_export import image_names, pair_key
from xres.store import RunStore

sys.path.insert(0, str(Path(__file__).parent))
from cli_helpers import run
from test_hpatches import make_tree
from test_sweep_cli import assert_one_line_error, fake, sweep  # noqa: F401 (fixture)


@pytest.fixture
def tree(tmp_path):
    return make_tree(tmp_path / "hp", sequences=("i_ajuntament", "v_vitro"))


def _sweep(tree, tmp_path, name, *extra):
    result = sweep(
        "--dataset",
        "hpatches",
        "--root",
        tree,
        "--method",
        "fake",
        "--resolutions",
        "64,96",
        "--runs-dir",
        tmp_path / "runs",
        "--run",
        name,
        "--bootstrap",
        0,
        *extra,
    )
    assert result.exit_code == 0, result.output
    return tmp_path / "runs" / name


def test_written_and_read_back(tree, tmp_path, fake):
    folder = _sweep(tree, tmp_path, "m", "--save-matches")
    result = run("export", folder, "--format", "hloc-h5", "--out", tmp_path / "out")
    assert result.exit_code == 0, result.output
    path = tmp_path / "out" / "m_matches.h5"
    assert result.stdout.strip() == str(path)
    with RunStore.open(folder) as store:
        rows = store.rows()
    with h5py.File(path, "r") as f:
        assert sorted(f.keys()) == ["64", "96"]
        assert f["96"].attrs["method"] == "fake" and f["96"].attrs["top"] == 2000
        assert sum(len(f[r][a]) for r in f for a in f[r]) == len(rows) == 20
        for row in rows:
            pair = f[str(row.resolution)][pair_key(row.pair)]
            assert pair.attrs["pair"] == row.pair
            with np.load(folder / row.matches_path) as npz:
                for h5_name, npz_name in (
                    ("keypoints0", "keypoints_A"),
                    ("keypoints1", "keypoints_B"),
                    ("scores", "scores"),
                ):
                    assert pair[h5_name].dtype == np.float32
                    np.testing.assert_array_equal(
                        pair[h5_name][()], npz[npz_name].astype(np.float32)
                    )
            assert pair["keypoints0"].shape == (row.n_matches, 2)


def test_one_resolution(tree, tmp_path, fake):
    folder = _sweep(tree, tmp_path, "m", "--save-matches")
    result = run(
        "export",
        folder,
        "--format",
        "hloc-h5",
        "--out",
        tmp_path / "o",
        "--resolutions",
        "96",
        "--prefix",
        "fake",
    )
    assert result.exit_code == 0, result.output
    with h5py.File(tmp_path / "o" / "fake_matches.h5", "r") as f:
        assert list(f.keys()) == ["96"]


def test_run_without_saved_matches_is_one_line(tree, tmp_path, fake):
    folder = _sweep(tree, tmp_path, "plain")
    assert_one_line_error(
        run("export", folder, "--format", "hloc-h5", "--out", tmp_path / "o"),
        "has no saved matches",
        "--save-matches",
    )
    assert not (tmp_path / "o" / "plain_matches.h5").exists()


def test_without_h5py_is_one_line(tree, tmp_path, fake, monkeypatch):
    folder = _sweep(tree, tmp_path, "m", "--save-matches")
    monkeypatch.setitem(sys.modules, "h5py", None)  # as if not installed
    assert_one_line_error(
        run("export", folder, "--format", "hloc-h5", "--out", tmp_path / "o"),
        "pip install 'xres[h5]'",
    )


@pytest.mark.parametrize(
    "pair, names, key",
    [
        ("v_wall/1-2", ("v_wall/1", "v_wall/2"), "v_wall-1/v_wall-2"),
        ("i_dome/1-6", ("i_dome/1", "i_dome/6"), "i_dome-1/i_dome-6"),
    ],
)
def test_pair_names(pair, names, key):
    assert image_names(pair) == names and pair_key(pair) == key
