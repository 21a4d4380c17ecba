"""The exceptions that mean "the user asked for something that cannot work", not "a bug".

The entry points (``fmdepth_jax.runtime.cli``) print these as one ``error: ...`` line without a traceback;
anything else keeps its traceback. This module imports nothing, so every layer can raise them.
"""

from __future__ import annotations


class UserError(Exception):
    """A problem the user can fix: the message says what was wrong and what to do."""


class ConfigError(UserError, ValueError):
    """A config value that breaks a rule (the message names the field and the rule), or a config
    that disagrees with the run it is asked to resume."""


class UsageError(UserError, ValueError):
    """A command line that cannot work (no inputs, an unknown file type, a file where a folder goes)."""


class DataError(UserError, ValueError):
    """A data file that a split names is missing or cannot be decoded (the message names the file,
    and the split line where there is one)."""


class StorageError(UserError, OSError):
    """A file or folder that cannot be written: a full disk or quota, a read-only place, missing
    permissions (the message names the path and says what to do). ``errno`` is the cause's."""

    def __init__(self, message: str, code: int | None = None):
        super().__init__(message)
        self.errno = code


class WorkdirInUse(UserError):
    """Another process holds the lock of a run folder (the message names that process)."""


#: Built-in errors that, raised by our code, are about the user's files (the message names them).
FILE_ERRORS = (
    FileNotFoundError,
    NotADirectoryError,
    IsADirectoryError,
    PermissionError,
    FileExistsError,
)

#: What the entry points print as a message rather than a traceback.
USER_ERRORS = (UserError, *FILE_ERRORS)


def first_line(error: BaseException, limit: int = 300) -> str:
    """``Type: first line of the message``, at most ``limit`` characters: orbax and TensorStore put
    whole JSON specs into their messages."""
    text = str(error).strip().splitlines()[0] if str(error).strip() else ""
    if len(text) > limit:
        text = text[: limit - 3] + "..."
    return f"{type(error).__name__}: {text}" if text else type(error).__name__
