"""Errors the user can fix. The CLI prints them as one line and exits with code 2."""


class XresError(ValueError):
    """Bad input: the message says what was expected, what came, and how to fix it."""
