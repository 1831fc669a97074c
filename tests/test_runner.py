"""``xres.eval.runner`` and ``SweepSettings``: the manifest (the store's identity) is
computed from the settings alone, and a run made through the CLI is the one the engine
would make from the same settings."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

from xres.cli import cli
from xres.config import SweepSettings
from xres.eval import runner
from xres.store import IDENTITY_KEYS, RunStore

sys.path.insert(0, str(Path(__file__).parent))
from test_hpatches import make_tree


def settings_of(root: Path, **changes) -> SweepSettings:
    base = dict(
        dataset="hpatches",
        root=root,
        sequences=("i_tiny", "v_tiny"),
        method="sift",
        top=50,
        resolutions=(64, 96),
    )
    return SweepSettings(**{**base, **changes})


@pytest.fixture
def tree(tmp_path) -> Path:
    return make_tree(tmp_path / "hp")


def identity(manifest: dict) -> dict:
    return {k: manifest.get(k) for k in IDENTITY_KEYS}


def test_identical_settings_give_identical_identity(tree):
    a = runner.prepare(settings_of(tree)).manifest
    b = runner.prepare(settings_of(tree)).manifest
    assert identity(a) == identity(b)
    assert a["options"] == b["options"]


@pytest.mark.parametrize(
    "change, key",
    [
        ({"top": 40}, "top"),
        ({"resolutions": (64,)}, "resolutions"),
        ({"protocol": "official"}, "protocol"),
        ({"device_kind": "cuda"}, "device"),
    ],
    ids=lambda v: str(v),
)
def test_a_changed_setting_changes_its_identity_key(tree, change, key):
    a = runner.prepare(settings_of(tree)).manifest
    b = runner.prepare(settings_of(tree, **change)).manifest
    assert [k for k in IDENTITY_KEYS if a.get(k) != b.get(k)] == [key]


def test_options_as_the_run_stores_them(tree):
    options = settings_of(tree, sequences=("i_tiny",)).options()
    assert options["root"] == str(tree) and options["sequences"] == ["i_tiny"]
    assert "inloc_pnp" not in options and "devices" not in options  # not an InLoc run
    assert "devices" in settings_of(tree, devices="cpu").options()
    assert "inloc_pnp" in SweepSettings(dataset="inloc").options()
    assert tuple(options) == SweepSettings.OPTION_KEYS[:14] + ("protocol",)


def test_settings_are_frozen():
    with pytest.raises(AttributeError):
        SweepSettings().top = 5  # type: ignore[misc]


def test_the_cli_run_has_the_engine_manifest(tree, tmp_path):
    """The run the CLI made resumes with the engine's manifest of the same settings."""
    runs = tmp_path / "runs"
    result = CliRunner().invoke(
        cli,
        ["sweep", "--dataset", "hpatches", "--root", str(tree), "--sequences", "i_tiny,v_tiny"]
        + ["--method", "sift"]
        + ["--top", "50", "--resolutions", "64,96", "--device", "cpu", "--runs-dir", str(runs)],
    )
    assert result.exit_code == 0, result.output
    (folder,) = runs.iterdir()
    s = settings_of(tree, checkpoint=None, device="cpu")
    manifest = runner.prepare(s).manifest
    with RunStore.open(folder) as store:
        store.check_compatible(manifest)  # raises on any identity difference
        assert store.manifest["options"] == manifest["options"]
    target = runner.RunTarget(runs)
    store = runner.open_run(s, target, runner.prepare(s))  # the same run, resumed
    try:
        assert store.folder == folder and len(store.done_keys()) == 20
    finally:
        store.close()
