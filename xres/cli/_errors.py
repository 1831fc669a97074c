"""Turn user-fixable errors raised inside a command into one line and exit code 2."""

from __future__ import annotations

import functools
import sqlite3
import sys

import click

from xres.errors import XresError


def one_line_errors(func):
    """Decorator for click commands: XresError / missing files -> click error (exit 2).

    SQLite errors that escape the store (a locked, full or read-only database) become one line
    saying what to do; the rows already committed are kept by SQLite.
    """

    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        try:
            return func(*args, **kwargs)
        except (
            XresError,
            FileNotFoundError,
            NotADirectoryError,
            IsADirectoryError,
            PermissionError,
            FileExistsError,
        ) as exc:
            msg = " ".join(str(exc).split()) or type(exc).__name__
            raise UsageLine(msg) from None
        except sqlite3.Error as exc:
            from xres.store import explain_sqlite_error

            raise UsageLine(explain_sqlite_error(exc)) from None

    return wrapper


def one_line(message: str, code: int = 2) -> None:
    """Print ``error: MESSAGE`` as one line on stderr and exit with ``code``."""
    click.echo(f"error: {' '.join(str(message).split())}", err=True)
    sys.exit(code)


class UsageLine(click.ClickException):
    """A ClickException that prints 'error: ...' on one line and exits with 2."""

    exit_code = 2

    def show(self, file=None):
        click.echo(f"error: {' '.join(self.format_message().split())}", err=True)
