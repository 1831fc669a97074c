"""``--method loftr`` and ``--method disk-lightglue`` (kornia, random weights on tiny images):
output shapes, the coordinate convention (exact on a 2x resize), the resolution rules, the
weights file and its hash in the identity, and the sweep / resume / metrics / plot as for any
method."""

from __future__ import annotations

import hashlib
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("kornia")  # in the test extra: present wherever the suite runs
import torch

from xres.errors import XresError
from xres.methods import registry
from xres.methods.disk_lightglue import DiskLightGlueMethod, lightglue_names
from xres.methods.kornia_common import to_native
from xres.methods.loftr import LoFTRMethod
from xres.model.resize import resized_shape
from xres.store import RunStore

sys.path.insert(0, str(Path(__file__).parent))
from cli_helpers import run
from test_hpatches import make_tree
from test_sweep_cli import key_rows, sweep


def _image(h=256, w=320, seed=0):
    rng = np.random.default_rng(seed)
    return (rng.random((h, w, 3)) * 255).astype(np.uint8)


def _check_matches(m, top, shape):
    n = len(m)
    assert 0 < n <= top
    assert m.keypoints_A.shape == m.keypoints_B.shape == (n, 2) and m.scores.shape == (n,)
    assert m.keypoints_A.dtype == m.keypoints_B.dtype == m.scores.dtype == np.float64
    assert np.all(np.diff(m.scores) <= 0)  # best first
    for kp in (m.keypoints_A, m.keypoints_B):
        assert np.all(kp >= -0.5) and np.all(kp[:, 0] <= shape[1] - 0.5)
        assert np.all(kp[:, 1] <= shape[0] - 0.5)


def test_loftr_shapes_and_convention():
    # 256x320 at 160 px: resized 128x160, exactly 2x. LoFTR's keypoints0 lie on the coarse
    # grid, 8 * (column, row) in its frame (centre at +0.5), so in native pixels (centres at
    # integers) x = (8c - 0.5 + 0.5) * 2 - 0.5 = 16c - 0.5
    method = LoFTRMethod(threshold=0.0)
    m = method.match(_image(), _image(seed=1), 160, 40)
    _check_matches(m, 40, (256, 320))
    assert np.array_equal((m.keypoints_A + 0.5) % 16, np.zeros_like(m.keypoints_A))


def test_disk_lightglue_shapes_and_convention():
    # DISK's keypoints are integer pixels k of the 128x160 image: native 2k + 0.5
    method = DiskLightGlueMethod(filter_threshold=0.0, max_keypoints=300)
    m = method.match(_image(), _image(seed=1), 160, 40)
    _check_matches(m, 40, (256, 320))
    for kp in (m.keypoints_A, m.keypoints_B):
        assert np.array_equal((kp - 0.5) % 2, np.zeros_like(kp))


def test_random_weights_are_reproducible_and_leave_torch_rng_alone():
    torch.manual_seed(123)
    before = torch.rand(1)
    torch.manual_seed(123)
    a = LoFTRMethod(threshold=0.0).match(_image(), _image(seed=1), 160, 30)
    b = LoFTRMethod(threshold=0.0).match(_image(), _image(seed=1), 160, 30)
    assert torch.rand(1) == before
    np.testing.assert_array_equal(a.keypoints_B, b.keypoints_B)


@pytest.mark.parametrize(
    "native, resolution, multiple, shape",
    [
        ((256, 320), 160, 8, (128, 160)),
        ((72, 96), 64, 8, (48, 64)),
        ((100, 130), 100, 8, (72, 96)),
        ((72, 96), 64, 16, (48, 64)),
        ((240, 320), 160, 16, (112, 160)),
        ((100, 130), 100, 16, (64, 96)),
    ],
)
def test_resolution_rules(native, resolution, multiple, shape):
    assert resized_shape(*native, resolution, multiple) == shape


def test_to_native_is_exact():
    xy = np.array([[0.0, 0.0], [1.0, 2.0]])
    np.testing.assert_array_equal(to_native(xy, (256, 320), (128, 160)), [[0.5, 0.5], [2.5, 4.5]])


def test_loftr_weights_file_and_hash(tmp_path):
    path = tmp_path / "loftr.ckpt"
    torch.save({"state_dict": LoFTRMethod().model.state_dict()}, path)  # kornia's layout
    method = registry.build_method("loftr", checkpoint=path)
    described = method.describe()
    assert described["weights_sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()
    assert described["weights"] == "file" and "multiple of 8" in described["resize"]
    assert LoFTRMethod().describe()["weights"] == "random (seed 0)"


def test_disk_lightglue_weights_with_released_names(tmp_path):
    ref = DiskLightGlueMethod()
    glue = ref.glue.state_dict()
    released = {}
    for key, value in glue.items():  # LightGlue's release names: self_attn.N.*, cross_attn.N.*
        for kind in ("self_attn", "cross_attn"):
            for i in range(ref.glue.conf.n_layers):
                key = key.replace(f"transformers.{i}.{kind}.", f"{kind}.{i}.")
        released[key] = value
    del released["confidence_thresholds"]  # a derived buffer the released file lacks
    assert lightglue_names(released, ref.glue.conf.n_layers).keys() == (
        glue.keys() - {"confidence_thresholds"}
    )
    path = tmp_path / "w.pt"
    torch.save({"disk": {"extractor": ref.disk.state_dict()}, "lightglue": released}, path)
    method = DiskLightGlueMethod(path, filter_threshold=0.0)
    assert method.describe()["weights_sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()
    a = method.match(_image(), _image(seed=1), 160, 20)
    b = DiskLightGlueMethod(filter_threshold=0.0).match(_image(), _image(seed=1), 160, 20)
    np.testing.assert_array_equal(a.keypoints_B, b.keypoints_B)  # the same weights


@pytest.mark.parametrize(
    "method, content, fragment",
    [
        ("loftr", {"state_dict": {"nope": torch.zeros(1)}}, "does not fit kornia's LoFTR"),
        ("loftr", b"not a torch file", "is not a torch weights file"),
        ("loftr", [1, 2], "not a dict of weights"),
        ("disk-lightglue", {"disk": {}}, "must hold {'disk': ..., 'lightglue': ...}"),
        (
            "disk-lightglue",
            {"disk": {"x": torch.zeros(1)}, "lightglue": {}},
            "does not fit kornia's DISK",
        ),
    ],
)
def test_bad_weights(tmp_path, method, content, fragment):
    path = tmp_path / "w.pt"
    if isinstance(content, bytes):
        path.write_bytes(content)
    else:
        torch.save(content, path)
    with pytest.raises(XresError, match=None) as info:
        registry.build_method(method, checkpoint=path)
    assert fragment in str(info.value)


def _bump(state: dict) -> dict:
    """``state`` with every float tensor + 1 (nested dicts followed)."""
    return {
        k: _bump(v) if isinstance(v, dict) else (v + 1 if v.is_floating_point() else v)
        for k, v in state.items()
    }


@pytest.fixture
def tree(tmp_path):
    return make_tree(tmp_path / "hp", sequences=("i_ajuntament", "v_vitro"))


@pytest.mark.slow
@pytest.mark.parametrize(
    "name, kw", [("loftr", {"threshold": 0.0}), ("disk-lightglue", {"filter_threshold": 0.0})]
)
def test_sweep_resume_plot_like_any_method(tmp_path, tree, monkeypatch, name, kw):
    # the released thresholds with random weights find no match; 0 lets matches through, so
    # that the metrics see them (the class is the real one)
    factory = registry.FACTORIES[name]
    monkeypatch.setitem(registry.FACTORIES, name, lambda **a: factory(**a, **kw))
    weights = tmp_path / "w.pt"
    built = factory(**kw)
    state = (
        {"state_dict": built.model.state_dict()}
        if name == "loftr"
        else {"disk": built.disk.state_dict(), "lightglue": built.glue.state_dict()}
    )
    torch.save(state, weights)
    args = [
        "--dataset",
        "hpatches",
        "--root",
        tree,
        "--method",
        name,
        "--weights",
        weights,
        "--resolutions",
        "64,96",
        "--runs-dir",
        tmp_path / "runs",
        "--run",
        "k",
        "--top",
        50,
        "--bootstrap",
        20,
        "--device",
        "cpu",
    ]
    first = sweep(*args)
    assert first.exit_code == 0, first.output
    assert "optimal X =" in first.stdout
    folder = tmp_path / "runs" / "k"
    rows = key_rows(folder)
    assert len(rows) == 20 and {r[3] for r in rows} == {"ok"}
    assert all(r[4] <= 50 for r in rows) and sum(r[4] for r in rows) > 0
    with RunStore.open(folder) as store:
        config = store.manifest["method_config"]
    assert config["weights_sha256"] == hashlib.sha256(weights.read_bytes()).hexdigest()
    again = sweep(*args)
    assert again.exit_code == 0 and "resuming: 20 row(s) stored" in again.stderr
    assert key_rows(folder) == rows
    other = tmp_path / "other.pt"  # other weights, same keys: another run
    torch.save(_bump(state), other)
    refused = sweep(*args[:7], other, *args[8:])
    # the dataset's notes come first; the refusal is the one error line, the last
    assert refused.exit_code == 2 and "Traceback" not in refused.output
    errors = [line for line in refused.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and refused.stderr.strip().splitlines()[-1] == errors[0]
    assert "was made with other settings" in errors[0] and "method_config" in errors[0]
    plot = run(
        "plot", folder, "--figures", "mma,area", "--out", tmp_path / "fig", "--bootstrap", 20
    )
    assert plot.exit_code == 0, plot.output
    assert (tmp_path / "fig" / "area.png").is_file()


def test_default_thresholds_sweep_end_to_end(tmp_path, tree):
    # the released thresholds: random weights may find nothing; the rows are still ok
    result = sweep(
        "--dataset",
        "hpatches",
        "--root",
        tree,
        "--method",
        "loftr",
        "--resolutions",
        "64",
        "--runs-dir",
        tmp_path / "runs",
        "--run",
        "d",
        "--bootstrap",
        0,
        "--device",
        "cpu",
    )
    assert result.exit_code == 0, result.output
    assert {r[3] for r in key_rows(tmp_path / "runs" / "d")} == {"ok"}
    with RunStore.open(tmp_path / "runs" / "d") as store:
        assert store.manifest["method_config"]["weights"] == "random (seed 0)"
