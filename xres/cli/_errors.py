"""Turn user-fixable errors raised inside a command into one line and exit code 2."""

from __future__ import annotations

import functools

import click

from xres.errors import XresError


def one_line_errors(func):
    """Decorator for click commands: XresError / missing files -> click error (exit 2)."""

    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        try:
            return func(*args, **kwargs)
        except (XresError, FileNotFoundError, NotADirectoryError, IsADirectoryError,
                PermissionError) as exc:
            msg = " ".join(str(exc).split()) or type(exc).__name__
            raise UsageLine(msg) from None

    return wrapper


class UsageLine(click.ClickException):
    """A ClickException that prints 'error: ...' on one line and exits with 2."""

    exit_code = 2

    def show(self, file=None):
        click.echo(f"error: {self.format_message()}", err=True)
