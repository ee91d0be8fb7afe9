"""The typer application and the error policy shared by every command.

User errors (a missing or truncated file, a bad option, an unknown config key) print
one line naming the problem and exit with status 2; anything else is a bug and shows
its traceback.
"""

from __future__ import annotations

import contextlib
import json
import sys
from typing import Iterator, Sequence

import typer

__all__ = ["UserError", "app", "echo_json", "user_errors"]

app = typer.Typer(
    name="lidarreg",
    help="LiDAR point-cloud registration with RegFormer / RegFormer++ layers.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


class UserError(Exception):
    """A problem with the user's input: reported as one line, no traceback, exit 2."""


@contextlib.contextmanager
def user_errors(context: str = "") -> Iterator[None]:
    """Turn input errors raised inside the block into :class:`UserError`.

    ``FileNotFoundError``, ``IsADirectoryError``, ``PermissionError`` and the library's
    input-validation errors (``ValueError``/``TypeError`` raised while reading or
    checking the user's files and options) become one-line messages.
    """
    try:
        yield
    except UserError:
        raise
    except (FileNotFoundError, IsADirectoryError, PermissionError, ValueError, TypeError, KeyError) as exc:
        msg = str(exc) if not isinstance(exc, KeyError) else f"missing key {exc}"
        raise UserError(f"{context}: {msg}" if context else msg) from exc


def echo_json(data: object) -> None:
    """Print machine-readable JSON (one document) on stdout."""
    typer.echo(json.dumps(data, indent=2, default=float))


def run(argv: Sequence[str] | None = None) -> None:
    """Run the app with the error policy (``argv``: the arguments, default ``sys.argv[1:]``);
    exits with the command's status."""
    try:
        app(args=None if argv is None else [str(a) for a in argv])
    except UserError as exc:
        typer.echo(f"error: {exc}", err=True)
        sys.exit(2)
