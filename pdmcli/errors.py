"""User-facing errors.

A :class:`UserError` is a mistake the user can fix (a missing file, a bad config key, a corrupt image). The CLI
prints its message as one line and exits with code 2, without a traceback unless ``--debug`` is given. Library
code raises it (or a plain ``ValueError`` for programming errors inside the library); it never calls
``sys.exit`` itself.

Library messages name what the user gives neutrally, through :func:`option` (``option("mask")``): ``str(err)``
says ``mask`` (the Python argument; a caller of the library never typed ``--mask``), and the CLI, which
words every message it shows (:func:`cli_wording`: the error line, and :class:`~pdmcli.console.UI`'s
warnings and notes), says ``--mask``. A stage command in a fix (``pdm train --run R``) is the same for both:
the stages are what writes a run directory.
"""

from __future__ import annotations

import re
import reprlib
from typing import Any

#: The longest a value the user gave is shown in a message (:func:`shown`), and the longest a message gets.
SHOWN_CHARS = 80
MESSAGE_CHARS = 1000


def shown(value: Any, limit: int = SHOWN_CHARS) -> str:
    """``repr(value)`` for an error message, bounded: nested containers are abbreviated (:mod:`reprlib`, whose
    cost does not grow with the value: a 700-byte YAML alias bomb expands to gigabytes in a plain repr) and
    the text is cut to ``limit`` characters with ``...``."""

    r = reprlib.Repr()
    r.maxlevel, r.maxlist, r.maxtuple, r.maxdict, r.maxset = 3, 4, 4, 4, 4
    r.maxstring, r.maxother, r.maxlong = limit, limit, limit
    text = r.repr(value)
    return text if len(text) <= limit else text[:limit - 3] + "..."


def clip(text: Any, limit: int = SHOWN_CHARS) -> str:
    """``str(text)`` (a user's option value or path) cut to ``limit`` characters with ``...``."""
    text = str(text)
    return text if len(text) <= limit else text[:limit - 3] + "..."


#: How :func:`option` marks an input's name inside a message until it is worded (a character pair no path,
#: value or option text holds).
_OPTION = re.compile("\u27ea([a-z][a-z0-9_]*)\u27eb")


def option(name: str) -> str:
    """An input the user gives, named in a message: its Python name (``mesh_format``), worded ``mesh_format``
    by ``str(err)`` and ``--mesh-format`` by the CLI (:func:`cli_wording`)."""
    if not re.fullmatch("[a-z][a-z0-9_]*", name):
        raise ValueError(f"option name {name!r}: lowercase letters, digits and '_' only")
    return f"\u27ea{name}\u27eb"


def marked(text: Any) -> str:
    """The text of ``text`` with its :func:`option` marks: of a :class:`UserError` its ``message``, of a
    :class:`Worded` its ``marked``, else ``str(text)``."""
    if isinstance(text, UserError):
        return text.message
    return getattr(text, "marked", None) or str(text)


def cli_wording(text: Any) -> Any:
    """``text`` with each :func:`option` worded as the CLI's option (``--mesh-format``); anything but a string
    (a rich renderable) is returned as it is."""
    if not isinstance(text, str):
        return text
    return _OPTION.sub(lambda m: "--" + m.group(1).replace("_", "-"), marked(text))


def library_wording(text: Any) -> str:
    """``text`` with each :func:`option` worded as the library's argument (``mesh_format``)."""
    return _OPTION.sub(lambda m: m.group(1), marked(text))


class Worded(str):
    """A note or warning the library hands its caller (a ``warn`` callable, ``Reconstructor.notes``): a plain
    string in the library's wording, whose ``marked`` text lets the CLI word it as its options."""

    marked: str

    def __new__(cls, text: Any) -> "Worded":
        raw = marked(text)
        obj = super().__new__(cls, library_wording(raw))
        obj.marked = raw
        return obj


class UserError(Exception):
    """A mistake in the user's input. ``str(err)`` is one line naming the thing and the fix, inputs named as
    the library's arguments; :attr:`cli_message` names them as the CLI's options; :attr:`message` keeps the
    marks (for a message that wraps this one)."""

    exit_code = 2

    def __init__(self, message: str, *, hint: str | None = None):
        message = marked(message)
        # Keep it on one line: the CLI prints it verbatim.
        message = " ".join(message.split())
        if hint:
            message = f"{message} ({' '.join(hint.split())})"
        if len(message) > MESSAGE_CHARS:
            # A value echoed without shown(): keep the start (the thing) and the end (the fix).
            message = f"{message[:MESSAGE_CHARS * 2 // 3]} ... {message[-MESSAGE_CHARS // 3:]}"
        self.message = message
        super().__init__(library_wording(message))

    @property
    def cli_message(self) -> str:
        return cli_wording(self.message)


class ConfigError(UserError):
    """A config file or ``--set`` override is invalid."""


class RunDirError(UserError):
    """The run directory is locked, read-only, or holds a stage run with another config."""


class DataError(UserError):
    """A dataset root, an image, a mask, a mesh or a cloud is missing or malformed."""


class CheckpointError(UserError):
    """A checkpoint is missing, corrupt, unsafe, or of another architecture."""
