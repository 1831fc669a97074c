"""Options that several verbs share, written once.

Nothing heavy is imported here, so ``--help`` stays instant (numpy is not loaded).
"""

from __future__ import annotations

from collections.abc import Callable

import click

# = xres.eval.bootstrap.DEFAULT_RESAMPLES / DEFAULT_SEED (tests/test_bootstrap.py checks it)
BOOTSTRAP_RESAMPLES = 1000
BOOTSTRAP_SEED = 0


def results_options(common_pairs_help: str, bootstrap_help: str) -> Callable:
    """``--common-pairs``, ``--bootstrap N`` and ``--bootstrap-seed`` (the areas, intervals
    and X a verb shows), with each verb's own words on what they change there."""

    def decorate(command: Callable) -> Callable:
        for option in reversed(
            (
                click.option("--common-pairs", is_flag=True, help=common_pairs_help),
                click.option(
                    "--bootstrap",
                    "bootstrap",
                    type=int,
                    default=BOOTSTRAP_RESAMPLES,
                    show_default=True,
                    help=bootstrap_help,
                ),
                click.option(
                    "--bootstrap-seed",
                    type=int,
                    default=BOOTSTRAP_SEED,
                    show_default=True,
                    help="Seed of the bootstrap resamples.",
                ),
            )
        ):
            command = option(command)
        return command

    return decorate


def memory_budget_option(help_text: str) -> Callable:
    """``--memory-budget GB``: xrcnet's coarse-stage budget (``xres match``, ``xres sweep``);
    the matches do not depend on it (``xres.devices.memory_budget_bytes``)."""
    return click.option(
        "--memory-budget", type=click.FloatRange(min=0), default=None, help=help_text
    )
