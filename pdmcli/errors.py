"""User-facing errors.

A :class:`UserError` is a mistake the user can fix (a missing file, a bad config key, a corrupt image). The CLI
prints its message as one line and exits with code 2, without a traceback unless ``--debug`` is given. Library
code raises it (or a plain ``ValueError`` for programming errors inside the library); it never calls
``sys.exit`` itself.
"""

from __future__ import annotations


class UserError(Exception):
    """A mistake in the user's input. ``str(err)`` is one line naming the thing and the fix."""

    exit_code = 2

    def __init__(self, message: str, *, hint: str | None = None):
        # Keep it on one line: the CLI prints it verbatim.
        message = " ".join(str(message).split())
        if hint:
            message = f"{message} ({' '.join(hint.split())})"
        super().__init__(message)


class ConfigError(UserError):
    """A config file or ``--set`` override is invalid."""


class RunDirError(UserError):
    """The run directory is locked, read-only, or holds a stage run with another config."""


class DataError(UserError):
    """A dataset root, an image, a mask, a mesh or a cloud is missing or malformed."""


class CheckpointError(UserError):
    """A checkpoint is missing, corrupt, unsafe, or of another architecture."""
