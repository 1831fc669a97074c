"""Helpers for tests that drive the ``xres`` command through click's CliRunner."""

from __future__ import annotations

from click.testing import CliRunner

from xres.cli import cli


def run(*args):
    """``xres ARGS...`` in-process; returns click's Result."""
    return CliRunner().invoke(cli, list(map(str, args)))


def one_line_error(result, *needles):
    """Exit code 2 and exactly one line ``error: ...`` containing every needle, no traceback."""
    assert result.exit_code == 2, result.output
    lines = [line for line in result.output.strip().splitlines() if line]
    assert len(lines) == 1 and lines[0].startswith("error:"), result.output
    assert "Traceback" not in result.output
    for needle in needles:
        assert needle in lines[0], lines[0]
