"""Method plugins: ``--method module:Class`` and entry points of group ``xres.methods``, a
plugin defined here (its module put on sys.path), built, swept, resumed; bad plugins give
one line."""

from __future__ import annotations

import importlib
import sys
import textwrap
from pathlib import Path

import pytest

from xres.methods import registry
from xres.store import RunStore

sys.path.insert(0, str(Path(__file__).parent))
from test_hpatches import make_tree
from test_sweep_cli import key_rows, sweep

PLUGIN = '''
import numpy as np
from xres.methods.base import Matches


class GridMatcher:
    """A grid on A matched to the same pixels in B."""

    name = "grid"

    def __init__(self, device="cpu", spacing=8, **kwargs):
        self.device, self.spacing = device, spacing

    def describe(self):
        return {"method": self.name, "version": 1, "spacing": self.spacing}

    def match(self, image_A, image_B, resolution, top):
        h, w = image_A.shape[:2]
        n = min(top, resolution // self.spacing)
        xy = np.stack([np.linspace(0, w - 1, n), np.linspace(0, h - 1, n)], axis=1)
        return Matches(xy, xy.copy(), np.linspace(1, 0, n))


class Nameless(GridMatcher):
    name = "has space"


class BadDescribe(GridMatcher):
    def describe(self):
        return ["not", "a", "dict"]


class NotJson(GridMatcher):
    def describe(self):
        return {"weights": object()}


class NoMatch:
    name = "nomatch"

    def __init__(self, **kwargs):
        pass

    def describe(self):
        return {}


class Strict:
    name = "strict"

    def __init__(self):
        pass
'''


@pytest.fixture
def plugin(tmp_path, monkeypatch):
    """A module ``xres_plugin_under_test`` on sys.path and a fake distribution declaring it
    as entry point ``grid`` of group xres.methods."""
    site = tmp_path / "site"
    site.mkdir()
    (site / "xres_plugin_under_test.py").write_text(PLUGIN)
    dist = site / "xres_grid_plugin-1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: xres-grid-plugin\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text(
        textwrap.dedent("""\
        [xres.methods]
        grid = xres_plugin_under_test:GridMatcher
        broken = xres_plugin_under_test:Missing
        """)
    )
    monkeypatch.syspath_prepend(str(site))
    importlib.invalidate_caches()
    yield site
    sys.modules.pop("xres_plugin_under_test", None)


@pytest.fixture
def tree(tmp_path):
    return make_tree(tmp_path / "hp", sequences=("i_ajuntament",))


def test_entry_point_is_listed_and_built(plugin):
    assert "grid" in registry.entry_points() and "grid" in registry.method_names()
    method = registry.build_method("grid", device="cpu")
    assert method.name == "grid" and method.describe()["spacing"] == 8
    by_path = registry.build_method("xres_plugin_under_test:GridMatcher", spacing=4)
    assert by_path.describe() == {"method": "grid", "version": 1, "spacing": 4}


@pytest.mark.parametrize("method", ["grid", "xres_plugin_under_test:GridMatcher"])
def test_plugin_sweeps_and_resumes(plugin, tree, tmp_path, method):
    args = [
        "--dataset",
        "hpatches",
        "--root",
        tree,
        "--method",
        method,
        "--resolutions",
        "64,96",
        "--runs-dir",
        tmp_path / "runs",
        "--bootstrap",
        0,
    ]
    first = sweep(*args)
    assert first.exit_code == 0, first.output
    (folder,) = (tmp_path / "runs").iterdir()
    assert folder.name.startswith("hpatches-grid-")
    with RunStore.open(folder) as store:
        m = store.manifest
    assert m["method"] == "grid" and m["options"]["method"] == method
    assert m["method_config"] == {"method": "grid", "version": 1, "spacing": 8}
    rows = key_rows(folder)
    assert len(rows) == 10 and {r[3] for r in rows} == {"ok"}
    # the identity matches at 64 px: 64 // 8 = 8 matches per pair, every one on an i_ pair
    # (identity homography of make_tree's i_ sequences) correct
    assert {r[4] for r in rows if r[0] == 64} == {8}
    again = sweep(*args)
    assert again.exit_code == 0 and "resuming: 10 row(s) stored" in again.stderr
    assert key_rows(folder) == rows


@pytest.mark.parametrize(
    "method, fragment",
    [
        ("no_such_module_xyz:Thing", "cannot import 'no_such_module_xyz'"),
        ("xres_plugin_under_test:Missing", "has no 'Missing'"),
        ("xres_plugin_under_test:Nameless", "'name' must be a short identifier"),
        ("xres_plugin_under_test:BadDescribe", "describe() must return a dict"),
        ("xres_plugin_under_test:NotJson", "describe() must be JSON-serialisable"),
        ("xres_plugin_under_test:NoMatch", "it has no match()"),
        ("xres_plugin_under_test:Strict", "cannot be built with device"),
        ("broken", "does not load"),
        ("nosuchmethod", "expected one of xrcnet, sift"),
    ],
)
def test_bad_plugins_one_line(plugin, tree, tmp_path, method, fragment):
    result = sweep(
        "--dataset",
        "hpatches",
        "--root",
        tree,
        "--method",
        method,
        "--resolutions",
        "64",
        "--runs-dir",
        tmp_path / "runs",
    )
    # the dataset's notes may come first (the method is built after it is read): the error
    # is one line, the last, with exit code 2 and no traceback
    assert result.exit_code == 2 and "Traceback" not in result.output, result.output
    errors = [line for line in result.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and result.stderr.strip().splitlines()[-1] == errors[0]
    assert fragment in errors[0], errors[0]
    assert not (tmp_path / "runs").exists() or not any((tmp_path / "runs").iterdir())


def test_unknown_method_names_the_plugins(plugin):
    with pytest.raises(Exception) as info:
        registry.check_method_name("nosuchmethod")
    assert "grid" in str(info.value) and "module:Class" in str(info.value)
