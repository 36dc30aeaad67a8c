"""User-facing errors.

A :class:`UserError` is a mistake the user can fix (a missing file, a bad config key, a corrupt image). The CLI
prints its message as one line and exits with code 2, without a traceback unless ``--debug`` is given. Library
code raises it (or a plain ``ValueError`` for programming errors inside the library); it never calls
``sys.exit`` itself.
"""

from __future__ import annotations

from typing import Any

#: The longest a value the user gave is shown in a message (:func:`shown`), and the longest a message gets.
SHOWN_CHARS = 80
MESSAGE_CHARS = 1000


def shown(value: Any, limit: int = SHOWN_CHARS) -> str:
    """``repr(value)`` for an error message, bounded: nested containers are abbreviated (:mod:`reprlib`, whose
    cost does not grow with the value: a 700-byte YAML alias bomb expands to gigabytes in a plain repr) and
    the text is cut to ``limit`` characters with ``...``."""
    import reprlib

    r = reprlib.Repr()
    r.maxlevel, r.maxlist, r.maxtuple, r.maxdict, r.maxset = 3, 4, 4, 4, 4
    r.maxstring, r.maxother, r.maxlong = limit, limit, limit
    text = r.repr(value)
    return text if len(text) <= limit else text[:limit - 3] + "..."


def clip(text: Any, limit: int = SHOWN_CHARS) -> str:
    """``str(text)`` (a user's option value or path) cut to ``limit`` characters with ``...``."""
    text = str(text)
    return text if len(text) <= limit else text[:limit - 3] + "..."


class UserError(Exception):
    """A mistake in the user's input. ``str(err)`` is one line naming the thing and the fix."""

    exit_code = 2

    def __init__(self, message: str, *, hint: str | None = None):
        # Keep it on one line: the CLI prints it verbatim.
        message = " ".join(str(message).split())
        if hint:
            message = f"{message} ({' '.join(hint.split())})"
        if len(message) > MESSAGE_CHARS:
            # A value echoed without shown(): keep the start (the thing) and the end (the fix).
            message = f"{message[:MESSAGE_CHARS * 2 // 3]} ... {message[-MESSAGE_CHARS // 3:]}"
        super().__init__(message)


class ConfigError(UserError):
    """A config file or ``--set`` override is invalid."""


class RunDirError(UserError):
    """The run directory is locked, read-only, or holds a stage run with another config."""


class DataError(UserError):
    """A dataset root, an image, a mask, a mesh or a cloud is missing or malformed."""


class CheckpointError(UserError):
    """A checkpoint is missing, corrupt, unsafe, or of another architecture."""
