"""One behaviour for every command: ``--version``, ``--debug``, lists after flags, exit codes.

Exit codes (docs/cli.md):

- 0: success;
- 1: a failure while running (a store that does not match, a full disk, a worker that died);
- 2: usage or bad input (an unknown setting, a malformed input file, ``--out`` naming a file);
- 130: interrupted (Ctrl-C); what was written is kept and the same command resumes.

Every expected failure is one line on stderr that names the path and the problem; ``--debug`` or
``XMODAL_DEBUG=1`` adds the traceback. An unexpected exception (a bug) keeps its traceback.
"""

from __future__ import annotations

import errno
import functools
import inspect
import os
import sys
import traceback
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import NoReturn

import typer

from kitti_xmodal.cli._args import expand_list_flags

EXIT_OK, EXIT_FAILURE, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130

# Flags that take several values after one occurrence in every command that has them.
LIST_FLAGS = ("--set",)

# Typer's own control flow (an exit code, an abort, a usage error it prints itself) passes through.
_PASS_THROUGH = tuple(
    c for c in (typer.Exit, getattr(typer, "Abort", None), getattr(typer, "TyperException", None), SystemExit) if c
)

BROKEN_POOL_MESSAGE = (
    "a worker process died (killed or out of memory); what was written is kept; rerun the same command to resume"
)


def _no_value_type_on_flags() -> None:
    """Typer's rich help prints a value type beside every option, ``--check <bool>`` included,
    though a flag takes no value (its plain help does not); the help shows none for flags."""
    from typer.core import TyperOption

    shown = TyperOption.display_type_rich
    if getattr(shown, "flags_untyped", False):
        return

    def display_type_rich(self, ctx):
        return None if self.is_flag else shown(self, ctx)

    display_type_rich.flags_untyped = True
    TyperOption.display_type_rich = display_type_rich


_no_value_type_on_flags()


class UsageError(Exception):
    """A command line that cannot run as given (exit 2); raised by the commands themselves."""


def usage_error(message: str) -> NoReturn:
    raise UsageError(message)


def version_string(command: str) -> str:
    from kitti_xmodal import __version__

    return f"xmodal-{command} {__version__}"


def _version_callback(command: str) -> Callable[[bool], None]:
    def cb(value: bool) -> None:
        if value:
            typer.echo(version_string(command))
            raise typer.Exit(EXIT_OK)

    return cb


def version_option(command: str):
    """An eager ``--version`` option, for commands whose group callback carries it."""
    return typer.Option(
        False,
        "--version",
        is_eager=True,
        expose_value=True,
        callback=_version_callback(command),
        help=f"print 'xmodal-{command} VERSION' and exit",
    )


_OS_PROBLEMS = {
    errno.ENOSPC: "no space left on device",
    errno.EROFS: "read-only file system",
    errno.EACCES: "permission denied",
    errno.EPERM: "operation not permitted",
    errno.ENOTDIR: "a part of this path is a file, not a folder",
    errno.EISDIR: "is a folder, not a file",
    errno.EEXIST: "already exists",
    errno.ENOENT: "no such file or folder",
    errno.EDQUOT: "disk quota exceeded",
}


def describe_os_error(exc: OSError) -> str:
    """'PATH: problem', the path first, as a user fixes it."""
    problem = _OS_PROBLEMS.get(exc.errno) or (exc.strerror or str(exc)).lower()
    path = exc.filename
    if path is None:
        return problem if exc.strerror else str(exc)
    if exc.filename2 is not None:
        return f"{path} -> {exc.filename2}: {problem}"
    return f"{path}: {problem}"


def classify(exc: BaseException) -> tuple[int, str]:
    """(exit code, one-line message) of an expected failure; raises nothing, returns (-1, '') for a bug."""
    from kitti_xmodal.errors import XmodalError

    if isinstance(exc, UsageError):
        return EXIT_USAGE, str(exc)
    code = getattr(exc, "exit_code", None)
    if isinstance(exc, XmodalError) and isinstance(code, int):
        return code, str(exc)
    # Bad settings and bad input files are ValueErrors (InputError is one); the library raises
    # other errors for failures while running.
    if isinstance(exc, ValueError):
        return EXIT_USAGE, str(exc)
    if isinstance(exc, XmodalError):
        return EXIT_FAILURE, str(exc)
    if isinstance(exc, BrokenProcessPool):
        return EXIT_FAILURE, BROKEN_POOL_MESSAGE
    if isinstance(exc, OSError):
        return EXIT_FAILURE, describe_os_error(exc)
    if isinstance(exc, MemoryError):
        return EXIT_FAILURE, "out of memory; what was written is kept; fewer --workers or a smaller batch need less"
    return -1, ""


def _debug_wanted(flag: bool) -> bool:
    return flag or os.environ.get("XMODAL_DEBUG", "").strip() not in ("", "0")


def _fail(code: int, message: str, exc: BaseException | None, debug: bool) -> NoReturn:
    if debug and exc is not None:
        traceback.print_exception(exc, file=sys.stderr)
    # One line, whatever the library's message held (a path with a newline would split it).
    typer.echo(f"error: {' '.join(message.split())}", err=True)
    raise typer.Exit(code)


def command(
    name: str, *, kept: str = "what was written is kept; rerun the same command to resume", version: bool = True
) -> Callable:
    """Decorate a Typer command: adds ``--version`` and ``--debug`` and maps errors to exit codes.

    ``kept`` is what an interrupted run says it kept; it may name the command's arguments
    (``{out}``). The decorator sits under ``@app.command()`` so that Typer sees the two options.
    """

    def deco(fn: Callable) -> Callable:
        sig = inspect.signature(fn)
        extra = [
            inspect.Parameter(
                "xmodal_debug",
                inspect.Parameter.KEYWORD_ONLY,
                annotation=bool,
                default=typer.Option(False, "--debug", help="show the traceback of an error (also XMODAL_DEBUG=1)"),
            )
        ]
        if version:
            extra.append(
                inspect.Parameter(
                    "xmodal_version", inspect.Parameter.KEYWORD_ONLY, annotation=bool, default=version_option(name)
                )
            )

        @functools.wraps(fn)
        def wrapper(*args, **kwargs):
            kwargs.pop("xmodal_version", None)
            debug = _debug_wanted(kwargs.pop("xmodal_debug", False))
            try:
                return fn(*args, **kwargs)
            except _PASS_THROUGH:
                raise
            except KeyboardInterrupt:
                bound = sig.bind_partial(*args, **kwargs).arguments
                try:
                    what = kept.format(**bound)
                except (KeyError, IndexError):
                    what = kept
                typer.echo(f"interrupted: {what}", err=True)
                raise typer.Exit(EXIT_INTERRUPTED) from None
            except Exception as exc:
                from kitti_xmodal.optional import as_missing_extra

                code, message = classify(as_missing_extra(exc, f"xmodal-{name}"))
                if code < 0:
                    raise
                _fail(code, message, exc, debug)

        wrapper.__signature__ = sig.replace(parameters=[*sig.parameters.values(), *extra])
        wrapper.__annotations__ = {**fn.__annotations__, **{p.name: bool for p in extra}}
        return wrapper

    return deco


def check_out_path(path: Path | None, flag: str = "--out") -> None:
    """``--out`` must name a folder or a place one can be made: a file there is a usage error."""
    if path is None:
        return
    p = Path(path)
    for q in (p, *p.parents):
        if q.exists() or q.is_symlink():
            if not q.is_dir():
                where = "is a file" if q == p else f"lies under {q}, which is a file"
                usage_error(f"{flag} {p}: {where}, not a folder")
            return


def run(app: typer.Typer, command: str, argv: Sequence[str] | None = None, list_flags: Iterable[str] = ()) -> None:
    """The console-script entry point: ``--flag A B`` lists, then the app under its own name."""
    args = list(sys.argv[1:] if argv is None else argv)
    args = expand_list_flags(args, (*LIST_FLAGS, *list_flags))
    app(args=args, prog_name=f"xmodal-{command}")
