"""``xres report --format csv|json|markdown|latex``: the same numbers as the summary, and a
LaTeX table whose structure holds (compiled too where pdflatex exists)."""

from __future__ import annotations

import csv
import io
import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from xres.cli import report as report_cli
from xres.report import FORMATS, latex_escape
from xres.store import RunStore

sys.path.insert(0, str(Path(__file__).parent))
from cli_helpers import run
from test_hpatches import make_tree
from test_sweep_cli import assert_one_line_error, fake, sweep  # noqa: F401 (fixture)


@pytest.fixture
def swept(tmp_path, fake):
    tree = make_tree(tmp_path / "hp", sequences=("i_ajuntament", "v_vitro"))
    result = sweep(
        "--dataset",
        "hpatches",
        "--root",
        tree,
        "--method",
        "fake",
        "--resolutions",
        "64,80,96",
        "--runs-dir",
        tmp_path / "runs",
        "--run",
        "r",
        "--bootstrap",
        50,
    )
    assert result.exit_code == 0, result.output
    folder = tmp_path / "runs" / "r"
    summary = json.loads(run("report", folder, "--bootstrap", 50, "--json", "-").stdout)
    return folder, summary


def report(folder, fmt):
    result = run("report", folder, "--bootstrap", 50, "--format", fmt)
    assert result.exit_code == 0, result.output
    return result.stdout


def test_cli_offers_every_format():
    assert report_cli.FORMATS == FORMATS


def test_csv_has_the_summary_numbers(swept):
    folder, summary = swept
    rows = list(csv.DictReader(io.StringIO(report(folder, "csv"))))
    assert [(int(r["resolution"]), r["split"]) for r in rows] == [
        (res, split) for res in (64, 80, 96) for split in ("i", "v", "overall")
    ]
    by_res = {s["resolution"]: s for s in summary["resolutions"]}
    for r in rows:
        s = by_res[int(r["resolution"])]
        assert float(r["area"]) == s["area"][r["split"]]  # repr round-trips
        assert [float(r["area_lo"]), float(r["area_hi"])] == s["area_ci"][r["split"]]
        assert [float(r[f"mma_{t}"]) for t in range(1, 11)] == s["mma"][r["split"]]
        assert int(r["n_ok"]) == s["n_ok"] == 10
        is_x = r["split"] == "overall" and int(r["resolution"]) == summary["optimal"]["overall"]
        assert (r["optimal"] == "True") == is_x


def test_json_is_the_summary(swept):
    folder, summary = swept
    assert json.loads(report(folder, "json")) == summary


def test_markdown_table(swept):
    folder, summary = swept
    lines = report(folder, "markdown").splitlines()
    table = [line for line in lines if line.startswith("|")]
    assert len(table) == 2 + 3 and {line.count("|") for line in table} == {9}
    x = summary["optimal"]["overall"]
    (x_line,) = [line for line in table if line.startswith(f"| {x} (X)")]
    area = summary["resolutions"][[64, 80, 96].index(x)]["area"]["overall"]
    assert f"**{area:.3f} [" in x_line
    assert "95% paired bootstrap interval" in lines[-1]


def _tabular(text: str) -> tuple[str, list[str]]:
    """(column spec, rows) of the one tabular in ``text``; checks begin/end balance."""
    for env in ("table", "tabular"):
        assert text.count(rf"\begin{{{env}}}") == text.count(rf"\end{{{env}}}") == 1
    spec = re.search(r"\\begin\{tabular\}\{([^}]*)\}", text).group(1)
    inner = text.split(r"\begin{tabular}")[1].split(r"\end{tabular}")[0]
    rows = [r.strip() for r in inner.split("\n") if r.strip().endswith(r"\\")]
    return spec, rows


def _braces_balance(text: str) -> bool:
    depth = 0
    for i, c in enumerate(text):
        if c in "{}" and (i == 0 or text[i - 1] != "\\"):
            depth += 1 if c == "{" else -1
            if depth < 0:
                return False
    return depth == 0


def test_latex_table_structure(swept, tmp_path):
    folder, summary = swept
    text = report(folder, "latex")
    spec, rows = _tabular(text)
    assert spec == "r" * 8 and len(rows) == 1 + 3
    for row in rows:  # every row has the spec's columns: 7 unescaped &
        assert len(re.findall(r"(?<!\\)&", row)) == len(spec) - 1, row
    assert _braces_balance(text)
    assert r"\textbf{" in rows[1 + [64, 80, 96].index(summary["optimal"]["overall"])]
    if shutil.which("pdflatex") is None:
        return  # no TeX here (it is not installed for the tests); the structure is checked
    doc = tmp_path / "t.tex"
    doc.write_text("\\documentclass{article}\n\\begin{document}\n" + text + "\\end{document}\n")
    done = subprocess.run(
        ["pdflatex", "-interaction=nonstopmode", "-halt-on-error", doc.name],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stdout[-2000:]


@pytest.mark.parametrize(
    "raw, escaped",
    [
        ("a_b", r"a\_b"),
        ("50%", r"50\%"),
        ("x & y", r"x \& y"),
        ("{a}", r"\{a\}"),
        ("$5", r"\$5"),
        ("#1", r"\#1"),
        ("~", r"\textasciitilde{}"),
        ("a\\b", r"a\textbackslash{}b"),
        ("plain 1.0 [2, 3]", "plain 1.0 [2, 3]"),
    ],
)
def test_latex_escape(raw, escaped):
    assert latex_escape(raw) == escaped


def test_paper_formats_refuse_inloc_runs(tmp_path):
    RunStore.create(tmp_path / "inl", {"dataset": "inloc", "resolutions": [320]}).close()
    for fmt in ("csv", "markdown", "latex"):
        assert_one_line_error(
            run("report", tmp_path / "inl", "--format", fmt), f"--format {fmt} is for HPatches runs"
        )
