"""The errors a motion file can raise, each a ``ValueError`` whose message starts with the file."""

from __future__ import annotations


class MotionFormatError(ValueError):
    """A motion file cannot be read; the message starts with the file and gives the reason."""


class WrongRobotError(MotionFormatError):
    """The file is a valid motion, but for another robot (its joints do not match)."""


class UnsafePickleError(MotionFormatError):
    """A pickle asks for something other than numpy array reconstruction; nothing was executed."""


def format_error(path, msg) -> MotionFormatError:
    """``MotionFormatError("<path>: <msg>")``."""
    return MotionFormatError(f"{path}: {msg}")
