"""One direction of imports: a module imports only from its own layer or the layers below.

Every ``import`` of every module under ``xres/`` is read from its source (``ast``, so the
imports inside functions count too) and checked against :data:`LAYERS`, the order written
in ``docs/architecture.md``. The drawing libraries (rich, matplotlib) belong to the upper
layers and the consoles.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "xres"

# lowest first; a module belongs to the layer of the longest prefix that names it
LAYERS: list[tuple[str, tuple[str, ...]]] = [
    (
        "base",
        (
            "xres",
            "xres.errors",
            "xres.console",
            "xres.config",
            "xres.devices",
            "xres.safeload",
            "xres.assets",
            "xres.presets",
            "xres.matches",
        ),
    ),
    ("data", ("xres.data",)),
    ("model", ("xres.model",)),
    ("methods", ("xres.methods",)),
    ("store", ("xres.store",)),
    ("eval", ("xres.eval", "xres.distributed", "xres.train")),
    ("report", ("xres.report", "xres.runs", "xres.plot")),
    ("cli", ("xres.cli", "xres.__main__", "xres.regression")),
]
DRAWING = ("rich", "matplotlib")
DRAWING_LAYERS = ("report", "cli")
DRAWING_MODULES = ("xres.console",)  # the stdout/stderr consoles themselves


def layer_of(module: str) -> int:
    """Index in :data:`LAYERS` of the layer holding ``module`` (a dotted name)."""
    best, found = -1, None
    for index, (_, prefixes) in enumerate(LAYERS):
        for prefix in prefixes:
            if (module == prefix or module.startswith(prefix + ".")) and len(prefix) > best:
                best, found = len(prefix), index
    if found is None:
        raise KeyError(f"{module} is in no layer: add it to LAYERS (and docs/architecture.md)")
    return found


def module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imported(path: Path) -> list[tuple[int, str]]:
    """(line, absolute module name) of every import in a source file, relative ones resolved;
    ``from a import b`` gives ``a.b`` (``b`` may be a module)."""
    name = module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                source = ".".join(base + ([node.module] if node.module else []))
            else:
                source = node.module or ""
            found += [(node.lineno, f"{source}.{alias.name}") for alias in node.names]
    return found


def target(module: str) -> str:
    """The xres module an imported name refers to: ``xres.eval.pose.query_intrinsics`` ->
    ``xres.eval.pose`` (the longest prefix that is a module or package of the source)."""
    parts = module.split(".")
    for end in range(len(parts), 0, -1):
        candidate = PACKAGE.parent.joinpath(*parts[:end])
        if candidate.with_suffix(".py").is_file() or (candidate / "__init__.py").is_file():
            return ".".join(parts[:end])
    return module


def upward_imports(path: Path) -> list[str]:
    """The imports of ``path`` that reach a higher layer, or draw from a lower one."""
    name = module_name(path)
    own = layer_of(name)
    bad = []
    for line, full in imported(path):
        top = full.split(".")[0]
        if top == "xres":
            dep = target(full)
            if layer_of(dep) > own:
                bad.append(
                    f"{path.name}:{line} {name} ({LAYERS[own][0]}) imports {dep} "
                    f"({LAYERS[layer_of(dep)][0]})"
                )
        elif top in DRAWING and name not in DRAWING_MODULES:
            if LAYERS[own][0] not in DRAWING_LAYERS:
                bad.append(f"{path.name}:{line} {name} ({LAYERS[own][0]}) draws with {top}")
    return bad


SOURCES = sorted(PACKAGE.rglob("*.py"))


@pytest.mark.parametrize("path", SOURCES, ids=lambda p: module_name(p))
def test_no_upward_import(path):
    assert upward_imports(path) == []


@pytest.mark.parametrize(
    ("module", "layer"),
    [
        ("xres", "base"),
        ("xres.matches", "base"),
        ("xres.data.inloc", "data"),
        ("xres.model.fast", "model"),
        ("xres.model.fast.bounds", "model"),
        ("xres.methods.base", "methods"),
        ("xres.store", "store"),
        ("xres.eval.sweep", "eval"),
        ("xres.distributed.shards", "eval"),
        ("xres.report", "report"),
        ("xres.plot.heatmap", "report"),
        ("xres.cli.sweep", "cli"),
    ],
)
def test_layer_of(module, layer):
    assert LAYERS[layer_of(module)][0] == layer


def test_a_module_in_no_layer_is_named():
    with pytest.raises(KeyError, match="xresx.other is in no layer"):
        layer_of("xresx.other")


UPWARD_CASES = [  # (module written at, its source, what the check says)
    ("model/m.py", "from xres.methods.base import Matches\n", "imports xres.methods.base"),
    ("data/d.py", "def f():\n    from xres.eval import pose\n", "imports xres.eval.pose"),
    ("eval/e.py", "import xres.report\n", "imports xres.report"),
    ("store.py", "from .cli import main\n", "imports xres.cli"),
    ("model/m.py", "from ..plot import style\n", "imports xres.plot.style"),
    ("eval/e.py", "from rich.table import Table\n", "draws with rich"),
    ("data/d.py", "import matplotlib.pyplot as plt\n", "draws with matplotlib"),
]


@pytest.mark.parametrize(("where", "source", "message"), UPWARD_CASES)
def test_an_upward_import_is_found(tmp_path, monkeypatch, where, source, message):
    """The check itself: written into a copy of the package layout, each of these fails."""
    root = tmp_path / "xres"
    for sub in ("data", "model", "methods", "eval", "plot", "cli"):
        (root / sub).mkdir(parents=True)
        (root / sub / "__init__.py").write_text("")
    (root / "__init__.py").write_text("")
    (root / "plot" / "style.py").write_text("")
    (root / "report.py").write_text("")
    (root / "store.py").write_text("")
    (root / "methods" / "base.py").write_text("")
    (root / "eval" / "pose.py").write_text("")
    path = root / where
    path.write_text(source)
    monkeypatch.setitem(globals(), "PACKAGE", root)
    (found,) = upward_imports(path)
    assert message in found


def test_a_downward_import_passes(tmp_path, monkeypatch):
    root = tmp_path / "xres"
    (root / "eval").mkdir(parents=True)
    (root / "__init__.py").write_text("")
    (root / "eval" / "__init__.py").write_text("")
    (root / "store.py").write_text("")
    path = root / "eval" / "e.py"
    path.write_text("from xres.store import RunStore\nfrom . import pose\nimport numpy\n")
    monkeypatch.setitem(globals(), "PACKAGE", root)
    assert upward_imports(path) == []
