"""Conventions shared by every command: the parser, the common options, and the error guard.

Every command's ``main(argv=None)`` runs its ``run(argv)`` under :func:`guard`: a bad argument
or a bad input file ends the process with exit code 2 and one line ``<prog>: error: <what>``
on stderr, never a traceback (``TRIPOD_TRACEBACK=1`` shows it, for debugging); a job that
finishes returns ``None`` (exit code 0: the console scripts call ``sys.exit(main())``, which
would print any other value and exit 1). ``run`` is the same job for scripts and tests: it
raises instead of exiting and returns its result (a run folder, a JSON path, …).
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import sys

from tripod.fem.pipeline import SimulationError

#: Exceptions that mean "the input is wrong" (missing or malformed file, bad value, unknown
#: name): exit code 2. ``MeshError``, ``DataError``, ``SweepError`` and JSON decode errors are
#: ``ValueError`` subclasses.
USER_ERRORS = (ValueError, KeyError, FileNotFoundError, FileExistsError, IsADirectoryError,
               NotADirectoryError, PermissionError, UnicodeDecodeError)


class UsageError(Exception):
    """A bad argument found after parsing (exit code 2, one line)."""


class ArgumentParser(argparse.ArgumentParser):
    """``argparse`` with a one-line error (``<prog>: error: <message>``, exit code 2) instead
    of the usage block, and the docstring's examples kept as written."""

    def __init__(self, *args, **kw):
        kw.setdefault("formatter_class", argparse.RawDescriptionHelpFormatter)
        super().__init__(*args, **kw)

    def error(self, message):  # noqa: D401 - argparse's hook
        self.exit(2, f"{self.prog}: error: {message}\n")


def add_common(p: argparse.ArgumentParser, out: str | None = "runs", seed: int | None = 0,
               progress: bool = True, out_help: str | None = None) -> None:
    """The options every job shares: ``--out`` (where results go), ``--seed``, and
    ``--no-progress``."""
    if out is not False:
        p.add_argument("--out", default=out, help=out_help or "output folder (default %(default)s)")
    if seed is not False:
        p.add_argument("--seed", type=int, default=seed, help="random seed (default %(default)s)")
    if progress:
        p.add_argument("--no-progress", action="store_true", help="no progress bars")


def key_values(items, flag: str, cast=str) -> dict:
    """``KEY=VALUE`` strings → dict (values through ``cast``); a malformed item is a
    :class:`UsageError` naming ``flag``."""
    out = {}
    for it in items or []:
        if "=" not in it or not it.split("=", 1)[0]:
            raise UsageError(f"{flag}: expected KEY=VALUE, got {it!r}")
        k, v = it.split("=", 1)
        try:
            out[k] = cast(v)
        except ValueError:
            raise UsageError(f"{flag} {k}: cannot read {v!r}") from None
    return out


def read_json(path, what: str):
    """A JSON file's content; a missing, unreadable or malformed file is a ``ValueError`` /
    ``FileNotFoundError`` naming ``what`` and the path."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{what} {path} not found")
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{what} {path} is not valid JSON: {err}") from None


def _one_line(err: BaseException) -> str:
    msg = str(err.args[0]) if isinstance(err, KeyError) and err.args else str(err)
    msg = " ".join(msg.split()) or type(err).__name__
    return msg


def guard(prog: str):
    """Decorator for a command's ``main``: success → ``None`` (exit 0; ``run``'s result is
    dropped); user errors → exit 2 with one line; a simulation that diverged → exit 1 with one
    line; Ctrl-C → exit 130."""

    def deco(run):
        @functools.wraps(run)
        def main(argv=None):
            if os.environ.get("TRIPOD_TRACEBACK"):
                run(argv)
                return None
            try:
                run(argv)
                return None
            except (UsageError, *USER_ERRORS) as err:
                print(f"{prog}: error: {_one_line(err)}", file=sys.stderr)
                raise SystemExit(2) from None
            except SimulationError as err:
                print(f"{prog}: error: {_one_line(err)}", file=sys.stderr)
                raise SystemExit(1) from None
            except KeyboardInterrupt:
                print(f"{prog}: interrupted", file=sys.stderr)
                raise SystemExit(130) from None

        return main

    return deco
