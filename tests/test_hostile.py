"""Hostile and faulty input, verb by verb (issue 17): each row is one case. Every case ends
with exit code 2 (130 for Ctrl-C) and exactly one ``error:`` line on stderr, never a
traceback, nothing pickled runs, and the rows a run had stored are still there; or, for a
sweep, the failure is that pair's row and the sweep goes on."""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sqlite3
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from click.testing import CliRunner

from xres.cli import cli
from xres.methods import registry
from xres.methods.base import Matches
from xres.store import RunStore

sys.path.insert(0, str(Path(__file__).parent))
from test_hpatches import make_tree

REPO = Path(__file__).resolve().parents[1]


# -- helpers -----------------------------------------------------------------------------
def invoke(*args):
    return CliRunner().invoke(cli, [str(a) for a in args])


def one_error_line(result, *needles, code=2):
    """Exit ``code``; stderr ends with its one ``error: ...`` line (after progress lines, for
    a sweep), holding every needle; no traceback anywhere; no exception escaped click."""
    assert result.exception is None or isinstance(result.exception, SystemExit), repr(
        result.exception
    )
    assert result.exit_code == code, result.output
    lines = [line for line in result.stderr.strip().splitlines() if line.strip()]
    errors = [line for line in lines if line.startswith("error")]
    assert len(errors) == 1 and lines[-1] == errors[0], result.stderr
    assert errors[0].startswith("error: "), errors[0]
    assert "Traceback" not in result.output and "Traceback" not in result.stderr
    for needle in needles:
        assert needle in errors[0], errors[0]
    return errors[0]


class Evil:
    """A pickle whose loading would run ``touch MARKER``."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def huge_png(path: Path, width: int = 100_000, height: int = 100_000) -> Path:
    """A valid 8x8 PNG whose IHDR (with its CRC fixed) claims ``width`` x ``height``."""
    ok, buf = cv2.imencode(".png", np.zeros((8, 8, 3), np.uint8))
    data = bytearray(buf.tobytes())
    assert data[12:16] == b"IHDR"
    data[16:24] = struct.pack(">II", width, height)
    data[29:33] = struct.pack(">I", zlib.crc32(bytes(data[12:29])))
    path.write_bytes(bytes(data))
    return path


def small_png(path: Path, seed: int = 0) -> Path:
    rng = np.random.default_rng(seed)
    image = cv2.GaussianBlur(rng.integers(0, 255, (64, 80, 3)).astype(np.uint8), (0, 0), 1.5)
    cv2.imwrite(str(path), image)
    return path


class Fake:
    """A matcher that returns a fixed grid, or raises ``error`` from its ``calls``-th call."""

    name = "fake"

    def __init__(self, error=None, at=None):
        self.error, self.at, self.calls = error, at, 0

    def describe(self):
        return {"method": "fake"}

    def match(self, image_A, image_B, resolution, top):
        self.calls += 1
        if self.error is not None and (self.at is None or self.calls == self.at):
            raise self.error
        h, w = image_A.shape[:2]
        xy = np.stack([np.linspace(0, w - 1, 8), np.linspace(0, h - 1, 8)], axis=1)
        return Matches(xy, xy, np.linspace(1, 0, 8))


@pytest.fixture
def fake(monkeypatch):
    holder = {"method": Fake()}
    monkeypatch.setitem(registry.FACTORIES, "fake", lambda **kw: holder["method"])
    return holder


def sweep_args(tree, runs, *extra):
    return [
        "sweep",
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
        *extra,
    ]


def stored(folder) -> list[tuple]:
    with RunStore.open(folder, readonly=True) as store:
        return [(r.resolution, r.pair, r.status) for r in store.rows()]


def demo_state() -> dict:
    from xres.assets import demo_checkpoint

    return torch.load(demo_checkpoint(), map_location="cpu", weights_only=True)


# -- security --------------------------------------------------------------------------------
def test_official_npy_caches_read_as_numpy_reads_them(reference_dir):
    """The restricted unpickler gives the same numbers as a plain (unsafe) np.load."""
    from xres.eval.baselines import N_PAIRS, read_baseline

    files = sorted((reference_dir / "cache-top").glob("*.npy"))
    assert len(files) == 13
    for path in files:
        i_err, v_err, stats = np.load(path, allow_pickle=True)  # trusted official file
        splits = [str(s) for s in stats[0]]
        n_i, n_v = splits.count("i") or N_PAIRS["i"], splits.count("v") or N_PAIRS["v"]
        got = read_baseline(path)
        np.testing.assert_array_equal(got["i"], [i_err[t] / n_i for t in range(1, 11)])
        np.testing.assert_array_equal(got["v"], [v_err[t] / n_v for t in range(1, 11)])


def _evil_npy(path: Path, marker: Path) -> Path:
    np.save(path, np.array([Evil(marker), {1: 0.5}, [["i"]]], dtype=object), allow_pickle=True)
    return path


def _writes_file_npy(path: Path, marker: Path) -> Path:
    """A pickle whose reduce is builtins.open(MARKER, 'w'): writes a file if it ran."""

    class Opener:
        def __reduce__(self):
            return (open, (str(marker), "w"))

    np.save(path, np.array([Opener(), 1, 2], dtype=object), allow_pickle=True)
    return path


@pytest.mark.parametrize("make", [_evil_npy, _writes_file_npy], ids=["os.system", "open"])
@pytest.mark.parametrize("how", ["--baseline", "--baseline-dir"])
def test_pickled_npy_baseline_never_runs(tmp_path, sweep_run, make, how):
    marker = tmp_path / "ran"
    folder = tmp_path / "cache"
    folder.mkdir()
    path = make(folder / "evil.npy", marker)
    target = path if how == "--baseline" else folder
    before = stored(sweep_run)
    line = one_error_line(
        invoke("plot", sweep_run, how, target, "--out", tmp_path / "f"), "evil.npy", "never runs it"
    )
    assert not marker.exists() and "weights_only" not in line
    assert stored(sweep_run) == before


def test_restricted_unpickler_refuses_globals_directly(tmp_path):
    from xres.errors import XresError
    from xres.safeload import load_npy

    marker = tmp_path / "ran"
    with pytest.raises(XresError, match="posix.system|os.system"):
        load_npy(_evil_npy(tmp_path / "e.npy", marker))
    assert not marker.exists()
    plain = tmp_path / "p.npy"
    np.save(plain, np.arange(4.0))
    np.testing.assert_array_equal(load_npy(plain), np.arange(4.0))


def test_no_message_advises_weights_only_false(tmp_path):
    """Neither the code nor any message of xres suggests loading untrusted pickles."""
    for path in (REPO / "xres").rglob("*.py"):
        text = path.read_text()
        assert "weights_only=False" not in text.replace(" ", ""), path
        assert "weights_only set to False" not in text, path
    marker = tmp_path / "ran"
    weights = tmp_path / "resnet.pth"
    torch.save({"conv1.weight": Evil(marker)}, weights)
    line = one_error_line(
        invoke(
            "train",
            "--out",
            tmp_path / "t",
            "--backbone-weights",
            weights,
            "--epochs",
            1,
            "--iterations",
            1,
            "--val-count",
            1,
            "--image-size",
            64,
            "--batch-size",
            1,
        ),
        "resnet.pth",
    )
    assert "weights_only" not in line and not marker.exists()


# -- train -------------------------------------------------------------------------------
def _train_run(tmp_path) -> Path:
    out = tmp_path / "train"
    result = invoke(
        "train",
        "--out",
        out,
        "--epochs",
        1,
        "--iterations",
        1,
        "--val-count",
        1,
        "--image-size",
        64,
        "--batch-size",
        1,
        "--num-key",
        8,
    )
    assert result.exit_code == 0, result.output
    return out


def _truncate(path: Path, marker: Path) -> None:
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def _craft(path: Path, marker: Path) -> None:
    torch.save({"model": Evil(marker)}, path)


def _foreign(path: Path, marker: Path) -> None:
    torch.save({"model": [1, 2], "epoch": "x"}, path)


@pytest.mark.slow
@pytest.mark.parametrize(
    "damage", [_truncate, _craft, _foreign], ids=["truncated", "crafted", "foreign"]
)
def test_train_resume_of_bad_state(tmp_path, damage):
    out = _train_run(tmp_path)
    marker = tmp_path / "ran"
    damage(out / "state.pt", marker)
    line = one_error_line(invoke("train", "--resume", out, "--epochs", 2), "state.pt")
    assert not marker.exists() and "weights_only" not in line


@pytest.mark.parametrize(
    "config, needle",
    [
        ({"lr": "fast"}, "lr must be a number"),
        ({"epochs": 2.5}, "epochs must be an integer"),
        ({"train_backbone": "yes"}, "train_backbone must be true or false"),
        ({"milestones": 5}, "milestones must be a list"),
        ({"val_resolutions": 320}, "val_resolutions must be a list"),
        ({"val_resolutions": [100]}, "multiples of 16"),
        ({"coarse_head_lr": "fast"}, "coarse_head_lr must be a number or null"),
        ({"coarse_head_lr": -1}, "coarse-head-lr must be positive"),
        ({"coarse_head_epochs": -1}, "coarse-head-epochs must be 0 or more"),
        ({"illumination_share": 1.5}, "illumination-share must be between 0 and 1"),
        ({"illumination_share": "half"}, "illumination_share must be a number"),
        ({"fine_contrast": -0.5}, "fine-contrast must be 0 or more"),
        ({"fine_contrast": "much"}, "fine_contrast must be a number"),
        ({"fine_only": True, "heads_only": True}, "exclude each other"),
        ({"contrast_temperature": 0}, "contrast-temperature must be positive"),
        ({"coarse_contrast": -1}, "coarse-contrast must be 0 or more"),
        ({"views": "tilted"}, "unknown views 'tilted'"),
        ({"views": 1}, "views must be a text"),
        ({"training": {"num_epochs": "ten"}, "NCNet": {"learned": False}}, "epochs must be"),
        ({"training": [1], "NCNet": {"learned": False}}, "training must be a JSON object"),
        ({"optimizer": {"lr": [1]}, "NCNet": {"learned": False}}, "lr must be a number"),
    ],
    ids=[
        "lr-text",
        "epochs-float",
        "bool-text",
        "milestones-int",
        "val-resolutions-int",
        "val-resolutions-not-16",
        "coarse-head-lr-text",
        "coarse-head-lr-negative",
        "coarse-head-epochs-negative",
        "illumination-share-above-1",
        "illumination-share-text",
        "fine-contrast-negative",
        "fine-contrast-text",
        "fine-only-and-heads-only",
        "contrast-temperature-zero",
        "coarse-contrast-negative",
        "views-unknown",
        "views-number",
        "official-epochs",
        "training-list",
        "official-lr-list",
    ],
)
def test_train_config_file_wrong_types(tmp_path, config, needle):
    path = tmp_path / "c.json"
    path.write_text(json.dumps(config))
    tiny = [
        "--epochs",
        1,
        "--iterations",
        1,
        "--val-count",
        1,
        "--image-size",
        64,
        "--batch-size",
        1,
        "--num-key",
        8,
    ]
    one_error_line(invoke("train", "--out", tmp_path / "t", "--config-file", path, *tiny), needle)
    assert not (tmp_path / "t").exists()


# -- checkpoints and configs (info / match) ----------------------------------------------
def _ckpt(tmp_path, obj) -> Path:
    path = tmp_path / "ck.pth"
    torch.save(obj, path)
    return path


def _nan_weights(tmp_path):
    obj = demo_state()
    name = next(k for k, v in obj["state_dict"].items() if v.is_floating_point())
    obj["state_dict"][name] = torch.full_like(obj["state_dict"][name], float("nan"))
    return _ckpt(tmp_path, obj), "NaN or infinite"


def _state_dict_list(tmp_path):
    return _ckpt(tmp_path, {"state_dict": [torch.zeros(1)]}), "'state_dict' is a list"


def _int_key(tmp_path):
    obj = demo_state()
    obj["state_dict"][7] = torch.zeros(1)
    return _ckpt(tmp_path, obj), "non-text key"


def _xres_config(value):
    def make(tmp_path):
        obj = demo_state()
        if value is None:
            obj.pop("config")
        else:
            obj["config"] = value
        return _ckpt(tmp_path, obj), "config"

    return make


def _ncons_int(tmp_path):
    args = argparse.Namespace(
        backbone="resnet101fpn_3_1024_4", ncons_kernel_sizes=5, ncons_channels=[16, 1]
    )
    return _ckpt(tmp_path, {"state_dict": {}, "args": args}), "must be a list"


@pytest.mark.parametrize(
    "make",
    [
        _nan_weights,
        _state_dict_list,
        _int_key,
        _xres_config(None),
        _xres_config("xrcnet"),
        _xres_config({"backbone": "resnet18fpn_3_256_4"}),
        _xres_config(
            {
                "backbone": "resnet18fpn_3_256_4",
                "nc_learned": False,
                "nc_kernel_sizes": [3, 3],
                "nc_channels": [16, 1],
                "im_fe_ratio": 0,
            }
        ),
        _ncons_int,
    ],
    ids=[
        "nan-weights",
        "state-dict-list",
        "int-key",
        "xres-no-config",
        "xres-config-str",
        "xres-config-incomplete",
        "xres-config-ratio-0",
        "ncons-kernel-sizes-5",
    ],
)
def test_bad_checkpoint(tmp_path, make):
    path, needle = make(tmp_path)
    one_error_line(invoke("info", path), str(path), needle)


@pytest.mark.parametrize(
    "config, needle",
    [
        ([1, 2], "expected a JSON object"),
        (
            {"backbone": "resnet18fpn_3_256_4", "fine_coarse_ratio": 0},
            "fine_coarse_ratio must be 4",
        ),
        ({"backbone": "resnet18fpn_3_256_4", "im_fe_ratio": 0}, "im_fe_ratio must be 16"),
        ({"backbone": "resnet18fpn_3_256_4", "NCNet": {"kernel_sizes": 5}}, "kernel_sizes"),
        (
            {
                "backbone": "resnet18fpn_3_256_4",
                "NCNet": {"kernel_sizes": [3, 3], "channels": [16]},
            },
            "same length",
        ),
        ({"backbone": "resnet18fpn_3_256_4", "NCNet": "learned"}, "NCNet must be an object"),
    ],
    ids=["list", "fine-coarse-0", "im-fe-0", "kernel-int", "lengths", "ncnet-str"],
)
def test_bad_config_file(tmp_path, config, needle):
    from xres.assets import demo_checkpoint

    path = tmp_path / "c.json"
    path.write_text(json.dumps(config))
    one_error_line(invoke("info", demo_checkpoint(), "--config", path), "c.json", needle)


# -- match and heatmap -------------------------------------------------------------------
@pytest.fixture
def images(tmp_path):
    return small_png(tmp_path / "a.png", 0), small_png(tmp_path / "b.png", 1)


def test_match_plot_format_refused_before_work(tmp_path, images):
    out = tmp_path / "m.npz"
    one_error_line(
        invoke("match", *images, "-r", 64, "-o", out, "--plot", tmp_path / "m.xyz"), "m.xyz", ".png"
    )
    assert not out.exists()


def test_match_out_under_a_file(tmp_path, images):
    (tmp_path / "file").write_text("x")
    one_error_line(
        invoke("match", *images, "-r", 64, "-o", tmp_path / "file" / "m.npz"), "is a file"
    )


def test_match_writes_exactly_the_named_file(tmp_path, images):
    out = tmp_path / "m.dat"
    result = invoke("match", *images, "-r", 64, "-o", out)
    assert result.exit_code == 0, result.output
    assert out.is_file() and not (tmp_path / "m.dat.npz").exists()
    with np.load(out) as data:
        assert data["keypoints_A"].shape[1] == 2


def test_match_out_of_memory(tmp_path, images, monkeypatch):
    from xres.methods.xrcnet import XRCNetMethod

    def oom(*args, **kwargs):
        raise RuntimeError("CUDA out of memory. Tried to allocate 9.00 GiB")

    monkeypatch.setattr(XRCNetMethod, "match", oom)
    one_error_line(
        invoke("match", *images, "-r", 64, "-o", tmp_path / "m.npz"),
        "out of memory",
        "--resolution",
    )


@pytest.mark.parametrize("verb", ["match", "heatmap"])
def test_huge_header_image(tmp_path, images, verb):
    big = huge_png(tmp_path / "big.png")
    extra = ["--point", "1,1", "--resolutions", 64] if verb == "heatmap" else ["-r", 64]
    one_error_line(
        invoke(verb, images[0], big, *extra, "-o" if verb == "match" else "--out", tmp_path / "o"),
        "big.png",
        "CV_IO_MAX_IMAGE_PIXELS",
    )


# -- sweep: one pair's failure is its row --------------------------------------------------
@pytest.fixture
def sweep_run(tmp_path, fake):
    """A finished run (fake matcher, 10 pairs at 64 px)."""
    tree = make_tree(tmp_path / "hp")
    runs = tmp_path / "runs"
    result = invoke(*sweep_args(tree, runs, "--save-matches"))
    assert result.exit_code == 0, result.output
    return runs / "r"


def test_huge_header_is_a_failed_row_and_resume_finishes(tmp_path, fake):
    tree = make_tree(tmp_path / "hp")
    (tree / "v_tiny" / "3.ppm").unlink()
    huge_png(tree / "v_tiny" / "3.png")
    runs = tmp_path / "runs"
    result = invoke(*sweep_args(tree, runs))
    assert result.exit_code == 0, result.output
    with RunStore.open(runs / "r") as store:
        rows = {r.pair: r for r in store.rows()}
    assert len(rows) == 10 and rows["v_tiny/1-3"].status == "failed"
    assert "CV_IO_MAX_IMAGE_PIXELS" in rows["v_tiny/1-3"].reason
    assert sum(r.status == "ok" for r in rows.values()) == 9
    again = invoke(*sweep_args(tree, runs))
    assert again.exit_code == 0 and len(stored(runs / "r")) == 10


@pytest.mark.parametrize(
    "error, status",
    [
        (
            cv2.error(
                "OpenCV(5.1.0) sift.dispatch.cpp:512: error: (-4:Insufficient memory) "
                "Failed to allocate 123456789 bytes"
            ),
            "oom",
        ),
        (IndexError("index 0 is out of bounds for axis 0 with size 0"), "failed"),
        (
            cv2.error(
                "OpenCV(5.1.0) resize.cpp:4208: error: (-215:Assertion failed) !ssize.empty()"
            ),
            "failed",
        ),
    ],
    ids=["sift-insufficient-memory", "index-error", "opencv-assertion"],
)
def test_method_errors_are_rows(tmp_path, fake, error, status):
    fake["method"] = Fake(error, at=2)
    tree = make_tree(tmp_path / "hp")
    runs = tmp_path / "runs"
    result = invoke(*sweep_args(tree, runs))
    assert result.exit_code == 0, result.output
    rows = stored(runs / "r")
    assert len(rows) == 10 and rows[1][2] == status
    assert sum(s == "ok" for *_, s in rows) == (1 if status == "oom" else 9)


def test_nan_features_at_run_time_fail_the_pair(tmp_path, monkeypatch):
    """Finite weights that still give NaN features (here a patched backbone): a failed row."""
    from xres.model.xrcnet import XRCNet

    real = XRCNet.features

    def nan_features(self, x):
        fine, coarse = real(self, x)
        return fine, coarse * float("nan")

    monkeypatch.setattr(XRCNet, "features", nan_features)
    tree = make_tree(tmp_path / "hp", sequences=("i_tiny",))
    runs = tmp_path / "runs"
    result = invoke(
        "sweep",
        "--dataset",
        "hpatches",
        "--root",
        tree,
        "--sequences",
        "*",
        "--resolutions",
        64,
        "--runs-dir",
        runs,
        "--run",
        "r",
        "--device",
        "cpu",
    )
    assert result.exit_code == 0, result.output
    with RunStore.open(runs / "r") as store:
        rows = store.rows()
    assert len(rows) == 5 and all(r.status == "failed" and "non-finite" in r.reason for r in rows)


def test_nan_weights_refused_by_sweep(tmp_path, fake):
    path, _ = _nan_weights(tmp_path)
    tree = make_tree(tmp_path / "hp")
    one_error_line(
        invoke(
            "sweep",
            "--dataset",
            "hpatches",
            "--root",
            tree,
            "--sequences",
            "*",
            "--checkpoint",
            path,
            "--resolutions",
            64,
            "--runs-dir",
            tmp_path / "runs",
        ),
        "NaN or infinite",
    )


# -- sweep: SQLite errors, locks, interrupted creation, changed content ---------------------
def _interrupted_run(tmp_path, fake) -> tuple[Path, Path]:
    """A run with 1 stored row (the sweep was interrupted at its second pair)."""
    fake["method"] = Fake(KeyboardInterrupt(), at=2)
    tree = make_tree(tmp_path / "hp")
    runs = tmp_path / "runs"
    result = invoke(*sweep_args(tree, runs))
    assert result.exit_code == 130, result.output
    fake["method"] = Fake()
    assert len(stored(runs / "r")) == 1
    return tree, runs


def _short_timeout(monkeypatch):
    from xres import store as store_module

    real = store_module._connect

    def connect(db, journal="wal"):
        conn = real(db, journal)
        conn.execute("PRAGMA busy_timeout = 50")
        return conn

    monkeypatch.setattr(store_module, "_connect", connect)


def _locked(monkeypatch, db):
    _short_timeout(monkeypatch)
    blocker = sqlite3.connect(str(db), isolation_level=None)
    blocker.execute("BEGIN IMMEDIATE")
    return blocker


def _disk_full(monkeypatch, db):
    from xres import store as store_module

    real = store_module._connect

    def connect(path, journal="wal"):
        conn = real(path, journal)
        pages = conn.execute("PRAGMA page_count").fetchone()[0]
        conn.execute(f"PRAGMA max_page_count = {pages}")
        return conn

    monkeypatch.setattr(store_module, "_connect", connect)
    return None


def _read_only(monkeypatch, db):
    from xres import store as store_module

    monkeypatch.setattr(
        store_module, "_connect", lambda db, journal="wal": store_module._connect_readonly(db)
    )
    return None


@pytest.mark.parametrize(
    "break_it, needles",
    [
        (_locked, ("locked", "rerun")),
        (_disk_full, ("full", "free some space", "rerun")),
        (_read_only, ("cannot be written", "writable")),
    ],
    ids=["locked", "disk-full", "read-only"],
)
def test_sqlite_errors_are_one_line_and_keep_rows(tmp_path, fake, monkeypatch, break_it, needles):
    tree, runs = _interrupted_run(tmp_path, fake)
    before = stored(runs / "r")
    extra = [f"{i}" for i in range(200)]  # a long reason: pages must grow
    fake["method"] = Fake(ValueError(" ".join(extra)))
    blocker = break_it(monkeypatch, runs / "r" / "results.sqlite")
    try:
        one_error_line(invoke(*sweep_args(tree, runs)), *needles)
    finally:
        if blocker is not None:
            blocker.close()
    monkeypatch.undo()
    after = stored(runs / "r")
    assert set(before) <= set(after) and len(after) < 10  # what was stored is kept


def test_second_sweep_on_a_run_is_refused(tmp_path, fake):
    tree, runs = _interrupted_run(tmp_path, fake)
    holder = RunStore.open(runs / "r")
    holder.lock()
    try:
        one_error_line(
            invoke(*sweep_args(tree, runs)), "being written by another", str(os.getpid())
        )
    finally:
        holder.close()
    assert len(stored(runs / "r")) == 1
    result = invoke(*sweep_args(tree, runs))  # the lock went with its holder
    assert result.exit_code == 0 and len(stored(runs / "r")) == 10


def test_lock_of_a_killed_process_is_not_left_behind(tmp_path, fake):
    tree, runs = _interrupted_run(tmp_path, fake)
    code = (
        "import sys, time; from xres.store import RunStore; s = RunStore.open(sys.argv[1]);"
        " s.lock(); print('locked', flush=True); time.sleep(60)"
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", code, str(runs / "r")], stdout=subprocess.PIPE, text=True
    )
    try:
        assert proc.stdout.readline().strip() == "locked"
        one_error_line(invoke(*sweep_args(tree, runs)), "another xres process")
    finally:
        proc.kill()
        proc.wait()
    result = invoke(*sweep_args(tree, runs))
    assert result.exit_code == 0, result.output
    assert len(stored(runs / "r")) == 10


def _zero_bytes(db: Path) -> None:
    db.write_bytes(b"")


def _no_tables(db: Path) -> None:
    conn = sqlite3.connect(str(db))
    conn.execute("PRAGMA user_version = 1")
    conn.close()


def _tables_no_rows(db: Path) -> None:
    from xres.store import _SCHEMA

    conn = sqlite3.connect(str(db))
    conn.executescript(_SCHEMA)
    conn.close()


@pytest.mark.parametrize(
    "leave", [_zero_bytes, _no_tables, _tables_no_rows], ids=["zero-bytes", "no-tables", "no-rows"]
)
def test_interrupted_creation_is_made_again(tmp_path, fake, leave):
    tree = make_tree(tmp_path / "hp")
    runs = tmp_path / "runs"
    (runs / "r").mkdir(parents=True)
    leave(runs / "r" / "results.sqlite")
    (runs / "r" / ".results.sqlite.creating-1").write_bytes(b"torn")  # an old temporary
    result = invoke(*sweep_args(tree, runs))
    assert result.exit_code == 0, result.output
    assert len(stored(runs / "r")) == 10


@pytest.mark.parametrize(
    "leave", [_zero_bytes, _no_tables, _tables_no_rows], ids=["zero-bytes", "no-tables", "no-rows"]
)
def test_resume_of_a_blank_run_says_what_to_do(tmp_path, leave):
    (tmp_path / "r").mkdir()
    leave(tmp_path / "r" / "results.sqlite")
    one_error_line(
        invoke("sweep", "--resume", tmp_path / "r"),
        "creation was interrupted",
        "rerun the sweep command",
    )


def test_creation_interrupted_leaves_no_store(tmp_path, fake, monkeypatch):
    """A full disk (or a kill) while the store is written: no results.sqlite appears, and
    the same command then works."""
    from xres import store as store_module

    tree = make_tree(tmp_path / "hp")
    runs = tmp_path / "runs"

    def full(*args, **kwargs):
        raise OSError(28, "No space left on device")

    with monkeypatch.context() as patched:
        patched.setattr(store_module.os, "replace", full)
        one_error_line(invoke(*sweep_args(tree, runs)), "No space left", "results.sqlite")
    assert not (runs / "r" / "results.sqlite").exists()
    assert not list((runs / "r").glob(".results.sqlite.creating-*"))
    result = invoke(*sweep_args(tree, runs))
    assert result.exit_code == 0, result.output
    assert len(stored(runs / "r")) == 10


def test_changed_content_refuses_resume(tmp_path, fake):
    tree, runs = _interrupted_run(tmp_path, fake)
    image = tree / "v_tiny" / "4.ppm"
    original = image.read_bytes()
    other = bytearray(original)
    other[-100:] = bytes(255 - b for b in other[-100:])  # same size, other pixels
    image.write_bytes(bytes(other))
    one_error_line(invoke(*sweep_args(tree, runs)), "changed", "v_tiny/4.ppm")
    assert len(stored(runs / "r")) == 1
    image.write_bytes(original)  # restored (a new mtime, the same content): resumes
    result = invoke(*sweep_args(tree, runs))
    assert result.exit_code == 0, result.output
    assert len(stored(runs / "r")) == 10


def test_synthetic_root_partial_generation_resumes(tmp_path, monkeypatch):
    from xres.data import synthetic

    root = tmp_path / "synth"
    calls = {"n": 0}
    real = synthetic.make_sequence

    def killed_at_second(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(synthetic, "make_sequence", killed_at_second)
    args = [
        "sweep",
        "--dataset",
        "synthetic",
        "--root",
        root,
        "--synth-sequences",
        2,
        "--synth-size",
        96,
        "--method",
        "sift",
        "--resolutions",
        64,
        "--runs-dir",
        tmp_path / "runs",
    ]
    one_error_line(invoke(*args), "interrupted", code=130)
    assert not root.exists()  # only the partial folder beside it
    monkeypatch.undo()
    result = invoke(*args)
    assert result.exit_code == 0, result.output
    assert (root / "synth.json").is_file()


def test_synthetic_root_of_an_older_partial_generation(tmp_path):
    root = tmp_path / "synth"
    (root / "i_coffee").mkdir(parents=True)
    one_error_line(
        invoke(
            "sweep",
            "--dataset",
            "synthetic",
            "--root",
            root,
            "--method",
            "sift",
            "--runs-dir",
            tmp_path / "runs",
        ),
        "no readable synth.json",
        "new or empty folder",
    )


def test_bad_shortlist_leaves_no_run(tmp_path):
    root = tmp_path / "inloc"
    (root / "query").mkdir(parents=True)
    (root / "database").mkdir()
    shortlist = tmp_path / "list.mat"
    shortlist.write_text("not a mat file")
    runs = tmp_path / "runs"
    one_error_line(
        invoke(
            "sweep",
            "--dataset",
            "inloc",
            "--root",
            root,
            "--shortlist",
            shortlist,
            "--method",
            "sift",
            "--resolutions",
            64,
            "--runs-dir",
            runs,
        ),
        "list.mat",
    )
    assert not runs.exists() or not any(runs.iterdir())


# -- report and plot: reading a run ----------------------------------------------------------
def test_report_reads_the_named_sqlite(sweep_run):
    other = sweep_run / "copy.sqlite"
    shutil.copy(sweep_run / "results.sqlite", other)
    conn = sqlite3.connect(str(other))
    with conn:
        conn.execute("DELETE FROM pair_rows WHERE pair LIKE 'v_%'")
    conn.close()
    as_json = json.loads(invoke("report", other, "--json", "-").stdout)
    assert sum(r["n_pairs"] for r in as_json["resolutions"]) == 5
    whole = json.loads(invoke("report", sweep_run, "--json", "-").stdout)
    assert sum(r["n_pairs"] for r in whole["resolutions"]) == 10


def test_report_and_plot_open_read_only(tmp_path, sweep_run):
    """Nothing is written (no -wal/-shm, same bytes), and the connection cannot write."""
    db = sweep_run / "results.sqlite"
    before = db.read_bytes()
    assert invoke("report", sweep_run).exit_code == 0
    assert invoke("plot", sweep_run, "--out", tmp_path / "fig").exit_code == 0
    assert db.read_bytes() == before
    wal = sweep_run / "results.sqlite-wal"
    assert not wal.exists() or wal.stat().st_size == 0
    with RunStore.open(sweep_run, readonly=True) as store:
        with pytest.raises(sqlite3.OperationalError, match="readonly"):
            store.conn.execute("DELETE FROM pair_rows")


def _bad_manifest(conn):
    conn.execute("UPDATE manifest SET value = '{not json' WHERE key = 'top'")


def _bad_correct_json(conn):
    conn.execute("UPDATE pair_rows SET correct = '[1, 2' WHERE pair = 'i_tiny/1-2'")


def _bad_correct_length(conn):
    conn.execute("UPDATE pair_rows SET correct = '[0, 0]' WHERE pair = 'i_tiny/1-2'")


def _bad_status(conn):
    conn.execute("PRAGMA ignore_check_constraints = 1")
    conn.execute("UPDATE pair_rows SET status = 'weird' WHERE pair = 'i_tiny/1-2'")


def _bad_counts(conn):
    conn.execute("UPDATE pair_rows SET n_matches = -3 WHERE pair = 'i_tiny/1-2'")


def _bad_resolution(conn):
    conn.execute("UPDATE pair_rows SET resolution = 'big' WHERE pair = 'i_tiny/1-2'")


@pytest.mark.parametrize(
    "damage",
    [
        _bad_manifest,
        _bad_correct_json,
        _bad_correct_length,
        _bad_status,
        _bad_counts,
        _bad_resolution,
    ],
    ids=["manifest-json", "row-json", "row-length", "status", "counts", "resolution"],
)
@pytest.mark.parametrize("verb", ["report", "plot"])
def test_damaged_content_is_named(tmp_path, sweep_run, damage, verb):
    db = sweep_run / "results.sqlite"
    conn = sqlite3.connect(str(db))
    with conn:
        damage(conn)
    conn.close()
    extra = ["--out", tmp_path / "fig"] if verb == "plot" else []
    one_error_line(invoke(verb, sweep_run, *extra), str(db), "damaged")


@pytest.mark.parametrize(
    "content", [b"garbage, not sqlite" * 100, b""], ids=["not-sqlite", "zero-bytes"]
)
def test_report_of_a_broken_store(sweep_run, content):
    (sweep_run / "results.sqlite").write_bytes(content)
    for suffix in ("-wal", "-shm"):
        (sweep_run / f"results.sqlite{suffix}").unlink(missing_ok=True)
    one_error_line(invoke("report", sweep_run), "results.sqlite")


def test_corrupt_saved_matches(tmp_path, sweep_run):
    path = sweep_run / "matches" / "64" / "i_tiny" / "1-2.npz"
    path.write_bytes(b"PK\x03\x04 torn")
    one_error_line(
        invoke(
            "plot",
            sweep_run,
            "--pairs",
            "i_tiny/1-2",
            "--resolutions",
            64,
            "--out",
            tmp_path / "fig",
        ),
        "1-2.npz",
        "damaged",
    )


def test_corrupt_shard_is_named(tmp_path, fake):
    tree, runs = _interrupted_run(tmp_path, fake)
    shard = runs / "r" / "shards" / "rank-00001"
    shard.mkdir(parents=True)
    (shard / "results.sqlite").write_bytes(b"garbage, not sqlite" * 100)
    one_error_line(invoke(*sweep_args(tree, runs)), "rank-00001")
    assert len(stored(runs / "r")) == 1


def _baseline_txt(values):
    def make(folder: Path) -> Path:
        path = folder / "b.txt"
        line = " ".join(str(v) for v in values)
        path.write_text(f"MMA_i {line}\nMMA_v {line}\nMMA {line}\n")
        return path

    return make


@pytest.mark.parametrize(
    "make, needle",
    [
        (_baseline_txt(["nan"] + [0.5] * 9), "nan"),
        (_baseline_txt(["inf"] + [0.5] * 9), "inf"),
        (_baseline_txt([1.5] + [0.5] * 9), "1.5"),
        (_baseline_txt([-0.1] + [0.5] * 9), "-0.1"),
    ],
    ids=["nan", "inf", "above-1", "negative"],
)
def test_baseline_values_outside_0_1(tmp_path, sweep_run, make, needle):
    path = make(tmp_path)
    one_error_line(
        invoke("plot", sweep_run, "--baseline", path, "--out", tmp_path / "f"),
        "b.txt",
        needle,
        "outside [0, 1]",
    )


def test_empty_baseline_dir(tmp_path, sweep_run):
    (tmp_path / "empty").mkdir()
    one_error_line(
        invoke("plot", sweep_run, "--baseline-dir", tmp_path / "empty", "--out", tmp_path / "f"),
        "empty",
        "no .txt or .npy",
    )


# -- inloc-score -------------------------------------------------------------------------
def test_inloc_score_with_no_common_query(tmp_path):
    from test_inloc_score import handmade

    from xres.data.inloc import ImgListEntry, write_ground_truth, write_imglist

    gt, res = handmade()
    gt_path = write_ground_truth(tmp_path / "gt.mat", list(gt.values()))
    others = [
        ImgListEntry(f"OTHER_{i}.JPG", e.topNname, e.topNscore, e.P) for i, e in enumerate(res)
    ]
    r_path = write_imglist(tmp_path / "r.mat", others)
    one_error_line(invoke("inloc-score", r_path, "--gt", gt_path), "r.mat", "ground truth")


# -- click usage errors and Ctrl-C ---------------------------------------------------------
@pytest.mark.parametrize(
    "args, needle",
    [
        (["match"], "Missing argument"),
        (["sweep", "--no-such-option"], "No such option"),
        (["nosuchverb"], "No such command"),
        (["sweep", "--top", "0"], "--top"),
        (["compare"], "Missing argument"),
    ],
    ids=["missing-argument", "unknown-option", "unknown-verb", "bad-value", "compare-no-run"],
)
def test_usage_errors_are_one_line(args, needle):
    one_error_line(invoke(*args), needle, "--help")


def test_ctrl_c_during_start_up(tmp_path, fake, monkeypatch):
    def interrupted(**kwargs):
        raise KeyboardInterrupt

    monkeypatch.setitem(registry.FACTORIES, "fake", interrupted)
    tree = make_tree(tmp_path / "hp")
    one_error_line(invoke(*sweep_args(tree, tmp_path / "runs")), "interrupted", code=130)


def test_ctrl_c_during_final_summary(tmp_path, fake, monkeypatch):
    import xres.report

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(xres.report, "print_table", interrupted)
    tree = make_tree(tmp_path / "hp")
    runs = tmp_path / "runs"
    one_error_line(invoke(*sweep_args(tree, runs)), "interrupted", code=130)
    assert len(stored(runs / "r")) == 10


@pytest.mark.parametrize(
    "where, value, finite",
    [
        ("nowhere", None, True),
        ("first", float("nan"), False),
        ("last", float("inf"), False),
        ("middle", float("-inf"), False),
        ("first", 1.0, True),  # every value at the bound of unit features
    ],
)
def test_the_features_check_finds_every_non_finite_value(where, value, finite):
    """`_all_finite` (one float32 sum of L2-normalised features) against isfinite().all()."""
    from xres.model.features import _all_finite

    features = torch.full((1, 256, 40, 60), -1.0)
    if value is not None:
        index = {"first": 0, "middle": features.numel() // 2, "last": -1}[where]
        features.view(-1)[index] = value
        if value == 1.0:
            features.fill_(1.0)
    assert _all_finite(features) is finite
    assert _all_finite(features) == bool(torch.isfinite(features).all())
