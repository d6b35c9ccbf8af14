"""User-facing errors: the CLI prints their message as one line and exits non-zero."""
from __future__ import annotations

import difflib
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


def error_reason(exc: BaseException) -> str:
    """The first line of what a failed database or file operation says: the driver's message under a
    SQLAlchemy error, an OSError's strerror, else the exception's own text."""
    return str(getattr(exc, "orig", None) or getattr(exc, "strerror", None) or exc).splitlines()[0]


def did_you_mean(word: str, options: Any) -> str:
    """' (did you mean 'quick'?)' when one of `options` is close to `word`, else ''."""
    close = difflib.get_close_matches(word, list(options), n=1, cutoff=0.6)
    return f" (did you mean {close[0]!r}?)" if close else ""
