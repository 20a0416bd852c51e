"""Errors that are the user's to fix: the CLI prints them as one line, no traceback."""

from __future__ import annotations

from pathlib import Path


class UserError(Exception):
    """Bad input or a bad option. `path` names the file at fault when there is one."""

    exit_code = 2

    def __init__(self, message: str, path: str | Path | None = None):
        self.path = None if path is None else Path(path)
        super().__init__(f"{self.path}: {message}" if self.path is not None else message)


class InputError(UserError):
    """A file of the input scene is missing, corrupt or inconsistent."""


class ConfigError(UserError):
    """A configuration file or option is invalid."""


class OutputError(UserError):
    """An output could not be written (a full disk, a folder gone): the run itself may have worked."""

    exit_code = 1
