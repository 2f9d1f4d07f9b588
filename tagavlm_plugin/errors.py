"""The project's error contract: which exceptions are the user's to fix and which are our bugs.

A :class:`UserInputError` (``ConfigError``, ``CheckpointError``, ``ImageStoreError`` and the
harness's data errors subclass it) is a bad config, flag or file; its message names the file or field
and the ``tagavlm`` CLI prints it as one line (``tagavlm <cmd>: error: ...``, exit 2). Anything else
that escapes a command is a bug: the CLI prints the traceback and asks for a report (exit 1), so a
traceback in a test means a bug, never a bad input.

:func:`is_user_error` also accepts the plain ``ValueError`` / ``FileNotFoundError`` / ... that our
own modules raise on purpose (a ``raise`` statement in ``tagavlm_plugin`` or ``harness_adapters``),
and any ``OSError`` the operating system raised for a named file (a read-only folder, a path under a
file, a full disk): those are the user's environment, not our code. The same types raised *inside* a
library (torch, numpy, PIL) without our code translating them stay bugs: they need a domain error.
"""
from __future__ import annotations

import contextlib
import dis
import errno
import json
import os
from collections.abc import Iterator
from pathlib import Path
from types import TracebackType

OWN_PACKAGES = ("tagavlm_plugin", "harness_adapters")
"""Top-level packages whose deliberate ``raise`` of a plain built-in error is a user error."""

DELIBERATE_TYPES = (ValueError, LookupError, TypeError, OSError, ImportError)
"""Built-in error types our modules raise on purpose with a message for the user (a missing file,
a bad value, an optional dependency that is not installed)."""


class UserInputError(Exception):
    """Bad input (config value, flag, file): the message names it; the CLI prints one line, exit 2."""


class DataFileError(UserInputError, ValueError):
    """A data file (annotations, connectivity, manifests, run records) that cannot be read as it must be."""


def read_text_file(path: str | os.PathLike, what: str, error: type[Exception] = DataFileError) -> str:
    """The UTF-8 text of ``path``; a file that is not UTF-8 raises ``error`` naming the file and ``what`` it is."""
    try:
        return Path(path).read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise error(f"{path}: not UTF-8 text ({what}: {exc.reason} at byte {exc.start})") from None


def read_json_file(path: str | os.PathLike, what: str, error: type[Exception] = DataFileError) -> object:
    """The parsed JSON of ``path``; non-UTF-8 or invalid JSON raises ``error`` naming the file and ``what`` it is."""
    text = read_text_file(path, what, error)
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise error(f"{path}: not valid JSON ({what}: {exc})") from None
    except RecursionError:
        raise error(f"{path}: JSON nested too deeply to read ({what}; no data file of this project nests "
                    "more than a few levels)") from None


def parse_json_line(line: str | bytes) -> object:
    """One JSON record of a ``.jsonl`` file; ``ValueError`` for anything that is not one (invalid
    JSON, or nested too deeply for the parser: a ``RecursionError`` there is a bad line, not a bug)."""
    try:
        return json.loads(line)
    except RecursionError:
        raise ValueError("JSON nested too deeply") from None


class OutputWriteError(UserInputError):
    """An output file could not be written (a full disk, a quota, a read-only mount); names the file."""


def write_error(path: str | os.PathLike, exc: OSError) -> OutputWriteError:
    """The one-line error for a failed write of ``path`` (``write()`` errors carry no file name)."""
    reason = exc.strerror or str(exc).strip() or type(exc).__name__
    full = exc.errno == errno.ENOSPC or os.strerror(errno.ENOSPC) in str(exc) or f"errno = {errno.ENOSPC}" in str(exc)
    hint = "; free some space and run the same command again (it resumes)" if full else ""
    return OutputWriteError(f"{path}: cannot write ({reason}){hint}")


@contextlib.contextmanager
def writing(path: str | os.PathLike, partial: str | os.PathLike | None = None) -> Iterator[None]:
    """Turn an ``OSError`` while writing ``path`` into :func:`write_error`; ``partial`` (the temporary
    file of an atomic write) is removed first, so nothing half-written is kept as if it were whole."""
    try:
        yield
    except OSError as exc:
        if partial is not None:
            with contextlib.suppress(OSError):
                Path(partial).unlink()
        raise write_error(path, exc) from None


def relative_path_note(path: str | os.PathLike) -> str:
    """`` (relative paths resolve against the current directory /x/y)`` for a relative ``path``, else ``""``.

    The rule for every path in a config or on the command line: a relative path is taken from the
    directory the command runs in (not from the YAML's folder), so a not-found error on a relative
    path says which directory that was.
    """
    if Path(path).is_absolute():
        return ""
    return f" (relative paths resolve against the current directory {Path.cwd()})"


def missing_path_message(field: str, path: str | os.PathLike, what: str = "not found", hint: str = "") -> str:
    """``{field}: {what}: {path}`` + the relative-path note + ``; {hint}``: the one line for a missing input."""
    return f"{field}: {what}: {path}{relative_path_note(path)}" + (f"; {hint}" if hint else "")


def _own_roots() -> tuple[Path, ...]:
    return tuple(Path(__file__).resolve().parent.parent / name for name in OWN_PACKAGES)


def _innermost(tb: TracebackType | None) -> TracebackType | None:
    while tb is not None and tb.tb_next is not None:
        tb = tb.tb_next
    return tb


_RAISE = dis.opmap["RAISE_VARARGS"]
"""The opcode of a ``raise`` statement (``raise X``, ``raise X from Y``, a bare ``raise``)."""


def raised_deliberately(exc: BaseException) -> bool:
    """True when ``exc`` left a ``raise`` statement of our own packages (not a library, not a
    failing expression such as ``d[key]`` in our code).

    Read from the bytecode, not the source: the innermost frame's last instruction (``tb_lasti``) is
    ``RAISE_VARARGS`` exactly when a ``raise`` statement raised it, so this holds in installs without
    source files (``.pyc`` only, zip imports) and whatever the line layout of the statement.
    """
    tb = _innermost(exc.__traceback__)
    if tb is None:
        return False
    code = tb.tb_frame.f_code
    filename = Path(code.co_filename).resolve()
    if not any(filename.is_relative_to(root) for root in _own_roots()):
        return False
    return 0 <= tb.tb_lasti < len(code.co_code) and code.co_code[tb.tb_lasti] == _RAISE


def is_os_refusal(exc: BaseException) -> bool:
    """An ``OSError`` raised by the operating system for a named file (errno and filename set)."""
    return isinstance(exc, OSError) and exc.errno is not None and exc.filename is not None


def is_user_error(exc: BaseException) -> bool:
    """Whether ``exc`` is the user's to fix (one line, exit 2) rather than a bug (traceback, exit 1)."""
    if isinstance(exc, UserInputError) or is_os_refusal(exc):
        return True
    return isinstance(exc, DELIBERATE_TYPES) and raised_deliberately(exc)


def user_message(exc: BaseException) -> str:
    """The one-line text of a user error (``KeyError`` quotes its argument; an OS error names its file)."""
    if is_os_refusal(exc) and not raised_deliberately(exc):
        target = f"{exc.filename} -> {exc.filename2}" if getattr(exc, "filename2", None) else str(exc.filename)
        return f"{target}: {exc.strerror or exc}"
    if isinstance(exc, KeyError) and len(exc.args) == 1:
        return str(exc.args[0])
    return str(exc).strip() or type(exc).__name__
