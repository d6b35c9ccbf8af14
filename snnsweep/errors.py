"""User-facing errors: the CLI prints their message as one line and exits non-zero."""
from __future__ import annotations

from typing import Any

ECHO_CHARS = 80  # what an error message quotes of the user's input at most


class UserError(Exception):
    """Bad input from the user (spec, parameters, database, checkpoint): one clear line, exit code 2."""


def echo(value: Any, limit: int = ECHO_CHARS) -> str:
    """repr(value) for an error message, cut to `limit` characters (a 10,000-character name stays one short line)."""
    text = repr(value)
    if len(text) <= limit:
        return text
    return f"{text[:limit]}... ({len(text):,} characters)"
