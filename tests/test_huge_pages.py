"""Transparent huge pages: ``import xres`` turns PyTorch's setting on unless the environment
set it, and the benchmark that measures it runs end to end."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
BENCH = REPO / "benchmarks" / "bench_huge_pages.py"
SHOW = "import os, xres; print(os.environ.get('THP_MEM_ALLOC_ENABLE'))"


@pytest.mark.parametrize(
    ("preset", "expected"),
    [(None, "1"), ("0", "0"), ("1", "1")],
    ids=["unset: on", "0 kept: off", "1 kept"],
)
def test_import_sets_huge_pages_unless_set(preset, expected):
    env = {k: v for k, v in os.environ.items() if k != "THP_MEM_ALLOC_ENABLE"}
    if preset is not None:
        env["THP_MEM_ALLOC_ENABLE"] = preset
    p = subprocess.run(
        [sys.executable, "-c", SHOW], env=env, cwd=REPO, capture_output=True, text=True
    )
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip() == expected


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--matches", "1"], "--matches must be at least 2"),
        (["--rounds", "0"], "--rounds at least 1"),
        (["--resolution", "0"], "--resolution must be positive"),
        (["--checkpoint", "missing.pt"], "missing.pt: no such file"),
        (["--checkpoint", str(BENCH)], "failed:"),  # not a checkpoint: the child fails
    ],
    ids=["one match", "no round", "resolution 0", "missing checkpoint", "not a checkpoint"],
)
def test_bench_huge_pages_bad_input_is_one_line(args, message):
    p = subprocess.run(
        [sys.executable, str(BENCH), "--resolution", "160", *args],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert p.returncode != 0
    assert message in p.stderr
    assert "Traceback" not in p.stderr


def test_bench_huge_pages_runs_both_settings():
    p = subprocess.run(
        [sys.executable, str(BENCH), "--resolution", "160", "--matches", "2", "--rounds", "2"],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert p.returncode == 0, p.stderr
    # both settings, each round in the alternated order, every match printed
    assert re.findall(r"round (\d) (on |off) match 1", p.stdout) == [
        ("1", "on "),
        ("1", "off"),
        ("2", "off"),
        ("2", "on "),
    ]
    assert len(re.findall(r"match 2: total", p.stdout)) == 4
    assert re.search(r"off / on: first match \d+\.\d\dx, later matches \d+\.\d\dx", p.stdout)
