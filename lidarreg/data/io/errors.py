"""Exceptions and warnings raised by :mod:`lidarreg.data.io`.

All errors about a file's *content* derive from :class:`PointFileError`, which
is a :class:`ValueError`, so ``except ValueError`` keeps working. A missing file
raises the built-in :class:`FileNotFoundError`.
"""

from __future__ import annotations

__all__ = ["NonFinitePointsWarning", "PointFileError", "TruncatedFileError", "UnsupportedFormatError"]


class PointFileError(ValueError):
    """A point file is malformed, of an unsupported kind, or inconsistent."""


class UnsupportedFormatError(PointFileError):
    """The file's extension is not one that :func:`read_points` / :func:`write_points` handles."""


class TruncatedFileError(PointFileError):
    """A binary point file holds fewer bytes than its header (or layout) requires.

    Attributes:
        path: the file.
        expected_bytes: the size in bytes the file should have (at least).
        actual_bytes: the size it has.
    """

    def __init__(self, path: str, expected_bytes: int, actual_bytes: int, detail: str = "") -> None:
        self.path = path
        self.expected_bytes = int(expected_bytes)
        self.actual_bytes = int(actual_bytes)
        self.detail = detail
        msg = (
            f"{path}: truncated file: expected {self.expected_bytes} bytes, "
            f"got {self.actual_bytes} bytes"
        )
        if detail:
            msg += f" ({detail})"
        super().__init__(msg)

    def __reduce__(self):  # keep the exception picklable (e.g. across DataLoader workers)
        return (type(self), (self.path, self.expected_bytes, self.actual_bytes, self.detail))


class NonFinitePointsWarning(UserWarning):
    """Points with a NaN or infinite x, y or z were dropped while reading a file."""
