"""Output folders of ``eval``, ``build-sap``, ``train`` and ``demo``: checked, created and locked.

Two processes writing one folder interleave their records (every episode twice, or one agent's
records under another's ``run.json``), so a run holds an exclusive ``fcntl.flock`` on
``{folder}/.tagavlm.lock`` for its whole lifetime; the OS drops it when the process dies, so a
killed run never leaves a stale lock. A second process is refused at once with the holder's PID
(written into the lock file while held, emptied again on a clean release, so a refused command
changes no file).

Before locking, :func:`open_run_folder` refuses what would write somewhere unintended: an empty
path (``--set output=``, which would be the current folder), a path that is a file, a path under a
file, a folder that cannot be written, and a non-empty folder that is not a run folder of the
same kind (a checkpoint, a SAP build, a home directory). A folder is "ours" when it holds the lock
file of the same kind or one of that command's own marker files (``run.json`` for ``eval``...).

Under a multi-process launcher only the process of global rank 0 takes the lock
(:func:`is_main_process`); the other ranks work inside the folder it holds.
"""
from __future__ import annotations

import errno
import fcntl
import json
import os
import socket
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from tagavlm_plugin.config_utils import ConfigError
from tagavlm_plugin.errors import writing

LOCK_FILENAME = ".tagavlm.lock"
RANK_ENV = "RANK"
"""Global rank set by ``torchrun`` / ``accelerate launch``; absent in a single process."""


def write_bytes_atomic(path: Path, data: bytes) -> None:
    """``path`` replaced by ``data`` whole through a temporary file and a rename, or left as it was:
    a killed run leaves the old file or the new one, never half of one, and a failed write (a full
    disk) is one ``OutputWriteError`` naming ``path``, the temporary file removed."""
    tmp = path.with_name(path.name + ".tmp")
    with writing(path, partial=tmp):
        tmp.write_bytes(data)
        os.replace(tmp, path)


def write_json_atomic(path: Path, data: Any, sort_keys: bool = False) -> None:
    """:func:`write_bytes_atomic` of ``data`` as indented JSON plus a newline."""
    write_bytes_atomic(path, (json.dumps(data, indent=2, sort_keys=sort_keys) + "\n").encode("utf-8"))


class RunFolderError(ConfigError):
    """The output folder cannot be used (in use, unrelated content, not writable); names the folder."""


def is_main_process() -> bool:
    """True unless a launcher marks this process as a rank other than 0."""
    return os.environ.get(RANK_ENV, "0") in ("", "0")


def check_output_path(path: Path | str | None, what: str = "output") -> Path:
    """``path`` as a Path, refusing an empty one (it would be the current folder)."""
    if path is None or str(path).strip() in ("", "."):
        raise RunFolderError(f"{what}: empty (it would write into the current folder); name an output folder")
    return Path(path)


def _lock_kind(lock_path: Path) -> str | None:
    try:
        text = lock_path.read_text(encoding="utf-8").strip()
    except OSError:
        return None
    if not text:
        return None
    try:
        info = json.loads(text)
    except ValueError:
        return None
    return info.get("kind") if isinstance(info, dict) else None


def _check_contents(folder: Path, kind: str, markers: Iterable[str], what: str) -> None:
    """Refuse a non-empty folder that is not a ``kind`` run folder (see the module docstring)."""
    entries = sorted(p.name for p in folder.iterdir())
    if not entries:
        return
    markers = set(markers)
    lock_path = folder / LOCK_FILENAME
    if lock_path.is_file():
        other = _lock_kind(lock_path)
        if other not in (None, kind):
            raise RunFolderError(f"{what}: {folder} is a tagavlm {other} folder, not a {kind} one; "
                                 "choose another folder")
        if markers & set(entries) or entries == [LOCK_FILENAME]:
            return
    if markers & set(entries):
        return
    shown = ", ".join(entries[:5]) + (f", ... ({len(entries)} entries)" if len(entries) > 5 else "")
    raise RunFolderError(f"{what}: {folder} is not empty and is not a tagavlm {kind} folder (holds {shown}); "
                         "choose a new or empty folder")


class RunFolder:
    """An output folder held with an exclusive lock; release with :meth:`close` (or use ``with``)."""

    def __init__(self, path: Path, kind: str, fd: int | None, created: bool, created_parents: int = 0) -> None:
        self.path = path
        self.kind = kind
        self._fd = fd
        self._created = created
        self._created_parents = created_parents  # parent folders this run created (``runs/`` of ``runs/x``)

    @property
    def locked(self) -> bool:
        return self._fd is not None

    def close(self, keep: bool = True) -> None:
        """Release the lock; ``keep=False`` removes the folder when this run created it and left it empty."""
        if self._fd is None:
            return
        lock_path = self.path / LOCK_FILENAME
        os.ftruncate(self._fd, 0)
        os.close(self._fd)  # closing the descriptor drops the flock
        self._fd = None
        if self._created and not keep:
            try:
                lock_path.unlink()
                self.path.rmdir()
                for parent in self.path.parents[:self._created_parents]:
                    parent.rmdir()
            except OSError:
                pass  # something else was written there: keep it

    @property
    def holder(self) -> dict | None:
        """``{"pid", "host"}`` of this process while it holds the lock, else None."""
        return {"pid": os.getpid(), "host": socket.gethostname()} if self.locked else None

    def release(self) -> None:
        """:meth:`close`, removing the folder when this run created it and wrote nothing (a refused run)."""
        leftover = self._created and self.locked and [p.name for p in self.path.iterdir()] == [LOCK_FILENAME]
        self.close(keep=not leftover)

    def __enter__(self) -> "RunFolder":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.release()


def verify_holder(path: Path, holder: dict | None) -> None:
    """On a rank other than 0: check that the folder's lock is held by rank 0's process ``holder``.

    The PID can only be checked on rank 0's host (another node of a multi-node launch sees the
    folder over a shared file system); there, a lock file naming another process means two
    launches share the folder.
    """
    if holder is None:
        raise RunFolderError(f"output: {path}: rank 0 holds no lock on the run folder")
    if holder.get("host") != socket.gethostname():
        return
    lock_path = Path(path) / LOCK_FILENAME
    pid = _holder_pid(lock_path)
    if pid != str(holder.get("pid")):
        raise RunFolderError(f"output: {path} is locked by PID {pid}, not by rank 0 (PID {holder.get('pid')})")


def _holder_pid(lock_path: Path) -> str:
    try:
        info = json.loads(lock_path.read_text(encoding="utf-8"))
        return str(info.get("pid", "unknown"))
    except (OSError, ValueError, AttributeError):
        return "unknown"


def open_run_folder(path: Path | str | None, kind: str, markers: Iterable[str] = (), what: str = "output",
                    lock: bool | None = None) -> RunFolder:
    """Check, create and lock the ``kind`` run folder ``path`` (see the module docstring).

    ``markers``: file or folder names that only a ``kind`` run writes (an existing non-empty folder
    must hold one of them, or our lock file). ``lock=None`` locks on the main process only.
    Raises :class:`RunFolderError` naming ``what`` and the folder.
    """
    folder = check_output_path(path, what)
    markers = tuple(markers)
    if lock is None:
        lock = is_main_process()
    if not lock:  # another rank of a launcher: rank 0 checks, creates and holds the folder
        return RunFolder(folder, kind, None, False)
    if folder.exists() and not folder.is_dir():
        raise RunFolderError(f"{what}: {folder} exists and is not a folder")
    created = not folder.exists()
    created_parents = 0
    while created and not folder.parents[created_parents].exists():
        created_parents += 1
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise RunFolderError(f"{what}: cannot create folder {folder}: {exc.strerror or exc}") from None
    if not created:
        _check_contents(folder, kind, markers, what)
    if not os.access(folder, os.W_OK | os.X_OK):
        raise RunFolderError(f"{what}: cannot write into {folder}: permission denied")
    return RunFolder(folder, kind, lock_file(folder / LOCK_FILENAME, kind, what, folder), created, created_parents)


def lock_file(lock_path: Path, kind: str, what: str = "output", target: Path | None = None) -> int:
    """Take the exclusive ``flock`` on ``lock_path`` and write the holder (PID, host, ``kind``) into
    it; returns the descriptor (closing it releases the lock). A lock held by another process is
    refused naming ``what``, ``target`` (the folder or file it guards) and the holder's PID."""
    target = target if target is not None else lock_path
    try:
        fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as exc:
        raise RunFolderError(f"{what}: cannot write into {lock_path.parent}: {exc.strerror or exc}") from None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as exc:
        os.close(fd)
        if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
            raise RunFolderError(f"{what}: {target} is in use by another tagavlm process (PID "
                                 f"{_holder_pid(lock_path)}); wait for it to finish or choose another "
                                 f"{'folder' if target.is_dir() else 'output'}") from None
        raise RunFolderError(f"{what}: cannot lock {lock_path}: {exc.strerror or exc}") from None
    os.ftruncate(fd, 0)
    os.pwrite(fd, (json.dumps({"pid": os.getpid(), "host": socket.gethostname(), "kind": kind}) + "\n").encode(), 0)
    return fd
