"""benchmarks/gpu_check.sh, the one prepared run of a GPU session, rehearsed on the CPU: every
step runs (tiny sizes), the results come back as the few files the device tool returns, and
a missing GPU stops it at its first step."""

from __future__ import annotations

import os
import subprocess
import sys
import tarfile
from pathlib import Path

import pytest
import torch

from tests.conftest import require_shared

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "gpu_check.sh"
STEPS = [
    "env",
    "bench",
    "synth",
    "sweep-two-stage",
    "torchrun-2",
    "same-rows",
    "resume-single",
    "resume-kept",
]


def run_check(tmp_path: Path, **settings: str) -> tuple[subprocess.CompletedProcess, Path]:
    out = tmp_path / "out"
    env = {
        **os.environ,
        "PY": sys.executable,
        "OUT": str(out),
        "TMPDIR": str(tmp_path),
        "XRES_SHARED": str(require_shared()),
        **settings,
    }
    done = subprocess.run(
        ["bash", str(SCRIPT)],
        cwd=SCRIPT.parents[1],
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
    )
    return done, out


def outcomes(out: Path) -> dict[str, str]:
    """Step name -> "ok" or "FAILED", from summary.txt."""
    lines = (out / "summary.txt").read_text().splitlines()
    heads = [line[3:].split(":", 2) for line in lines if line.startswith("== ")]
    return {name: result.split()[0] for name, result, *_ in heads}


@pytest.mark.slow
def test_the_rehearsal_runs_every_step_and_returns_few_files(tmp_path):
    done, out = run_check(
        tmp_path,
        DEVICE="cpu",
        RES="96",
        BENCH_RES="128",
        SYNTH_SIZE="96",
        SYNTH_SEQUENCES="1",
        SKIP_TESTS="1",
    )
    assert done.returncode == 0, done.stdout + done.stderr
    assert "every step passed" in done.stdout
    assert outcomes(out) == dict.fromkeys(STEPS, "ok")
    summary = (out / "summary.txt").read_text()
    assert "devices recorded: cpu, cpu; rows: 5, 5" in summary
    assert "every row kept as stored: 5" in summary
    files = sorted(p.name for p in out.iterdir())
    # the device tool returns at most 8 files: everything else is in one archive
    assert files == [
        "bench.json",
        "logs.tar.gz",
        "summary.txt",
        "torchrun-2.json",
        "two-stage.json",
    ]
    with tarfile.open(out / "logs.tar.gz") as archive:
        names = {Path(n).name for n in archive.getnames()}
    assert {f"{step}.log" for step in STEPS} <= names


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_without_a_gpu_it_stops_at_its_first_step(tmp_path):
    done, out = run_check(tmp_path, DEVICE="cuda")
    assert done.returncode == 1
    assert "some steps FAILED" in done.stdout
    assert outcomes(out) == {"env": "FAILED"}
    assert "CUDA is not available" in (out / "summary.txt").read_text()
