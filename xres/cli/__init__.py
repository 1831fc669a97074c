"""The ``xres`` command: one click group, one module per verb.

Heavy imports (torch, cv2, matplotlib) happen inside the commands so ``--help`` is instant.
Errors the user can fix (XresError, FileNotFoundError, ValueError raised on input) become one
line on stderr and exit code 2.
"""

from __future__ import annotations

import importlib
import sys

import click

# verb -> module under xres.cli that defines a click command named ``command``
VERBS = {
    "match": "match",
    "info": "info",
    "sweep": "sweep",
    "report": "report",
    "runs": "runs",
    "export": "export",
    "synth": "synth",
    "plot": "plot",
    "heatmap": "heatmap",
    "compare": "compare",
    "train": "train",
    "inloc-score": "inloc_score",
}


INTERRUPTED = "interrupted; everything already stored is kept; rerun the same command to continue"


class LazyGroup(click.Group):
    """Imports a verb's module only when that verb runs (or its help is asked).

    Its ``main`` makes every ending the user can cause one line: click's usage errors
    (``error: ...``, exit 2) and Ctrl-C anywhere, start-up and final summary included
    (``error: interrupted ...``, exit 130).
    """

    def main(self, args=None, prog_name=None, complete_var=None, standalone_mode=True, **extra):
        if not standalone_mode:
            return super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        from xres.cli._errors import UsageLine, one_line

        try:  # without standalone mode click returns ctx.exit's code (0 for --help)
            code = super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        except (click.exceptions.Abort, KeyboardInterrupt):
            one_line(INTERRUPTED, 130)
        except UsageLine as exc:
            exc.show()
            sys.exit(exc.exit_code)
        except click.UsageError as exc:
            hint = f" (see '{exc.ctx.command_path} --help')" if exc.ctx is not None else ""
            one_line(exc.format_message() + hint, exc.exit_code)
        except click.ClickException as exc:
            one_line(exc.format_message(), exc.exit_code)
        sys.exit(code if isinstance(code, int) else 0)

    def list_commands(self, ctx):
        return [v for v in VERBS if importlib.util.find_spec(f"xres.cli.{VERBS[v]}")]

    def get_command(self, ctx, name):
        if name not in VERBS or not importlib.util.find_spec(f"xres.cli.{VERBS[name]}"):
            return None
        return importlib.import_module(f"xres.cli.{VERBS[name]}").command


@click.group(cls=LazyGroup, invoke_without_command=True)
@click.version_option(package_name="xres")
@click.pass_context
def cli(ctx):
    """xres: up-sample test images to the optimal resolution X, and find X."""
    if ctx.invoked_subcommand is None:
        # the main job on the embedded default
        ctx.invoke(cli.get_command(ctx, "sweep"))


def main() -> None:
    from xres.console import fail
    from xres.errors import XresError

    try:
        cli.main(standalone_mode=True)
    except (XresError, FileNotFoundError, NotADirectoryError, PermissionError) as exc:
        fail(str(exc))
