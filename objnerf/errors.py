"""The one error type a stage reports to its user.

docs/interface.md: bad input ends a stage with a non-zero exit and *one line* naming the file or key
and what is wrong. Every check in the package raises :class:`ObjnerfError` with such a line;
:func:`objnerf.cli.stage_main` turns it into that exit. Anything else escaping a stage is a bug
and keeps its traceback.
"""

from __future__ import annotations


class ObjnerfError(Exception):
    """A problem with the user's input, described in one line: ``"where: what is wrong"``."""

    def __init__(self, where: str, what: str):
        self.where = str(where)
        self.what = what
        super().__init__(f"{self.where}: {what}")


class DatasetError(ObjnerfError):
    """A dataset folder that does not follow docs/interface.md ("Dataset folder")."""


class ConfigError(ObjnerfError):
    """A config key with a value a stage cannot use."""
