"""Artifacts on disk: written whole or not at all, read back with errors that name the file.

Every stage writes its outputs through :func:`atomic_path` (or the helpers built on it): the
bytes go to a hidden temporary file in the target's folder, are flushed to disk (``fsync``),
and only then take the target's name with ``os.replace``, which is atomic on POSIX and
Windows. A run killed mid-write therefore leaves the previous file (or no file) under the
target's name, never half a file that the next stage would read as valid; at worst a hidden
``.NAME.<pid>-<token>.tmp<suffix>`` file is left behind, which no reader looks at.

::

    with atomic_path(out / "ds.parquet") as tmp:
        df.to_parquet(tmp, index=False)

The readers (:func:`read_json`, :func:`load_torch`) turn a truncated or foreign file into one
``ValueError`` naming the file, instead of the parser's own exception.

A folder that a long command writes has one owner at a time: :func:`folder_lock` holds an
operating-system lock on ``FOLDER/.vdmadrl.lock`` (which records the owner's PID, host, start
time and command) for as long as the command runs. A second command on the same folder
refuses with :class:`FolderInUse`, naming the owner. The lock dies with its process, however
it ends (a kill included), so a lock file left by a killed run never blocks the next one.
"""

from __future__ import annotations

import errno
import json
import os
import secrets
import shutil
import socket
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

__all__ = [
    "LOCK_FILE",
    "FolderInUse",
    "atomic_path",
    "check_writable",
    "damaged",
    "disk_full",
    "folder_lock",
    "load_npz",
    "load_torch",
    "read_json",
    "save_torch",
    "write_bytes",
    "write_json",
    "write_text",
]


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


DISK_FULL = (errno.ENOSPC, errno.EDQUOT)
"""The ``errno`` values of a write that found no space (a full disk, a user's quota)."""


def disk_full(path: str | os.PathLike[str], exc: OSError, *, folder: bool = False) -> OSError:
    """The error for ``exc``, a write of ``path`` (with ``folder``: of a file somewhere under
    the folder ``path``) that found no space: it names the file, its folder's free space and
    what to do (the finished stages are kept). Other errors are returned as they are."""
    if exc.errno not in DISK_FULL:
        return exc
    path = Path(path)
    where = path if folder else path.parent
    while not where.exists() and where != where.parent:
        where = where.parent
    try:
        free = f"{shutil.disk_usage(where).free / 1e6:.0f} MB free there now"
    except OSError:
        free = "its free space unknown"
    what = f"under {path}" if folder else str(path)
    out = OSError(f"no space left on the disk while writing {what} ({free}); free some "
                  "space and rerun the same command (what was finished is kept)")
    out.errno = exc.errno  # the message without "[Errno 28]", the errno kept
    return out


def _temporary_name(path: Path) -> Path:
    """The hidden temporary file next to ``path`` that :func:`atomic_path` writes."""
    return path.with_name(f".{path.name}.{os.getpid()}-{secrets.token_hex(4)}.tmp{path.suffix}")


@contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; on success it replaces ``path`` atomically.

    The temporary name keeps ``path``'s suffix (writers such as XGBoost pick the format by
    it). If the body raises, the temporary file is removed and ``path`` is left as it was;
    a full disk (or quota) raises ``OSError`` (``ENOSPC``) naming ``path`` and saying so
    (:func:`disk_full`). The folder must exist.
    """
    path = Path(path)
    tmp = _temporary_name(path)
    try:
        yield tmp
        _fsync(tmp)
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        if exc.errno in DISK_FULL:
            raise disk_full(path, exc) from None
        raise
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    try:  # make the rename itself durable; not possible on every platform
        _fsync(path.parent)
    except OSError:
        pass


def write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically; returns the path."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def write_text(path: str | os.PathLike[str], text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically; returns the path."""
    return write_bytes(path, text.encode("utf-8"))


def write_json(path: str | os.PathLike[str], obj: Any, *, indent: int | None = 1) -> Path:
    """Write ``obj`` as JSON to ``path`` atomically (a trailing newline); returns the path."""
    return write_text(path, json.dumps(obj, indent=indent) + "\n")


def read_json(path: str | os.PathLike[str], *, what: str = "file",
              required: tuple[str, ...] | None = None) -> Any:
    """Parse the JSON file ``path``; with ``required``, it must be a JSON object with those
    keys (``()``: an object, any keys).

    Raises:
        FileNotFoundError: ``path`` does not exist (the message names it and ``what``).
        ValueError: the file is not valid JSON (truncated, not UTF-8, not a JSON file), or
            not an object with the ``required`` keys (the message names the first missing).
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{what} {path} does not exist")
    try:
        obj = json.loads(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError:
        raise ValueError(f"{what} {path} is damaged or not JSON (not UTF-8 text)") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"{what} {path} is damaged or not JSON ({exc})") from None
    if required is not None:
        if not isinstance(obj, dict):
            raise ValueError(f"{what} {path} is damaged or not a {what} (a JSON "
                             f"{type(obj).__name__}, not an object)")
        missing = [k for k in required if k not in obj]
        if missing:
            raise ValueError(f"{what} {path} has no field {missing[0]!r} (damaged, or written "
                             "by other code)")
    return obj


def load_npz(path: str | os.PathLike[str], *, what: str,
             required: tuple[str, ...] = ()) -> dict[str, Any]:
    """Every array of the ``.npz`` archive ``path``, read now, never unpickling.

    A truncated, foreign or tampered file raises one ``ValueError`` naming the file (never
    numpy's advice to load it with ``allow_pickle``, which would run code from the file).

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ValueError: the file is not a NumPy archive of plain arrays, is damaged, or lacks
            one of the ``required`` arrays.
    """
    import zipfile

    import numpy as np

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{what} {path} does not exist")
    try:
        with np.load(path, allow_pickle=False) as z:
            if not hasattr(z, "files"):
                raise ValueError("a single array, not an .npz archive")
            arrays = {k: z[k] for k in z.files}
    except (PermissionError, IsADirectoryError):
        raise
    except zipfile.BadZipFile as exc:
        raise damaged(path, what, f"BadZipFile: cut short or not a zip archive ({exc})") from None
    except ValueError as exc:  # numpy's message names allow_pickle: not repeated
        cause = ("not a NumPy archive of plain arrays" if "pickle" in str(exc) else exc)
        raise damaged(path, what, cause) from None
    except Exception as exc:  # a damaged member: zlib.error, EOFError, OSError, ...
        raise damaged(path, what, exc) from None
    missing = [k for k in required if k not in arrays]
    if missing:
        raise damaged(path, what, f"no array {missing[0]!r}")
    return arrays


def save_torch(obj: Any, path: str | os.PathLike[str]) -> Path:
    """``torch.save(obj)`` to ``path`` atomically; returns the path."""
    import torch

    with atomic_path(path) as tmp, tmp.open("wb") as fh:
        # through a Python file: a full disk is an OSError (ENOSPC), which atomic_path names,
        # not torch's "[enforce fail at inline_container.cc ...]"
        torch.save(obj, fh)
    return Path(path)


def load_torch(path: str | os.PathLike[str], *, what: str = "vdmadrl checkpoint") -> Any:
    """``torch.load(path, weights_only=True)`` on the CPU, with one clear error for bad files.

    ``weights_only`` refuses to run code from the file; a tampered, truncated or foreign file
    raises ``ValueError("<path> is not a <what> or is damaged (<cause>)")``, the cause being the
    first line of torch's message (``UnpicklingError``, ``PytorchStreamReader failed ...``).

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ValueError: the file cannot be loaded.
    """
    import torch

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{what} {path} does not exist")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except (PermissionError, IsADirectoryError):  # the path, not the content: as it is
        raise
    except Exception as exc:  # a cut file can even give OSError(EINVAL) from a seek
        raise damaged(path, what, exc) from None


def damaged(path: str | os.PathLike[str], what: str, cause: BaseException | str) -> ValueError:
    """The error for a file that is not a ``what`` or is damaged, with the cause in one line."""
    if isinstance(cause, BaseException):
        lines = str(cause).strip().splitlines()
        cause = f"{type(cause).__name__}: {lines[0]}" if lines else type(cause).__name__
    return ValueError(f"{path} is not a {what} or is damaged ({cause})")


def check_writable(path: str | os.PathLike[str], *, folder: bool = False) -> Path:
    """Fail now, with a clear message, if ``path`` cannot be written later.

    For a file (``folder=False``): ``path`` must not be a folder and its folder must be
    writable; for a folder: ``path`` must not be a file and must be writable. A folder that
    does not exist yet is judged by its nearest existing parent (the writer creates it;
    this check creates nothing). Writability is tested by creating and removing a hidden
    empty file, the only test that holds for every user and file system (``os.access``
    ignores read-only mounts and access-control lists).

    Raises:
        IsADirectoryError, NotADirectoryError, PermissionError, OSError: with a message that
            names ``path``.
    """
    path = Path(path)
    if folder:
        if path.exists() and not path.is_dir():
            raise NotADirectoryError(f"{path} is a file, not a folder")
        target = path
    else:
        if path.is_dir():
            raise IsADirectoryError(f"{path} is a folder; give a file name in it "
                                    f"(e.g. {path / 'general.parquet'})")
        target = path.parent
    existing = target
    while not existing.exists():
        existing = existing.parent
    if not existing.is_dir():
        raise NotADirectoryError(f"cannot write to {target}: {existing} is a file")
    probe = existing / f".vdmadrl-write-test-{os.getpid()}-{secrets.token_hex(4)}"
    try:
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        reason = exc.strerror or str(exc)
        raise type(exc)(f"cannot write to {target}: {reason}") from None
    return path


LOCK_FILE = ".vdmadrl.lock"
"""The lock file of a folder owned by a running command (:func:`folder_lock`)."""


class FolderInUse(OSError):
    """Another running command owns the folder (:func:`folder_lock`)."""


def _try_lock(fd: int) -> bool:
    """An exclusive, non-blocking lock on the open file ``fd``; False when another process
    holds one. The operating system releases it when the process ends, however it ends."""
    try:
        import fcntl
    except ImportError:  # Windows
        import msvcrt

        try:
            msvcrt.locking(fd, msvcrt.LK_NBLCK, 1)
        except OSError:
            return False
        return True
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return False
    except OSError as exc:  # a file system without locks: run, but say so
        import logging

        logging.getLogger(__name__).warning(
            "cannot lock the run folder (%s): a second command on it would not be refused",
            exc.strerror or exc)
    return True


def _owner(path: Path) -> str:
    """The owner a lock file records, in words (``"pid 12 on host h since ... (cmd)"``)."""
    try:
        rec = json.loads(path.read_text(encoding="utf-8"))
        when = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime(float(rec["started"])))
        return f"pid {int(rec['pid'])} on {rec['host']}, since {when}: {rec['command']}"
    except (OSError, ValueError, KeyError, TypeError):
        return "its owner's record is being written or is unreadable"


@contextmanager
def folder_lock(folder: str | os.PathLike[str], *, option: str = "--out") -> Iterator[Path]:
    """Own ``folder`` (created if needed) while the body runs; yields the lock file's path.

    The lock is an operating-system lock (``flock``) on ``folder/.vdmadrl.lock``; the file
    records this process (PID, host, start time, command line) for the message another
    command gets. A lock whose process is dead (killed, crashed, its machine rebooted) does
    not block: the operating system released it with the process, and the file it left is
    taken over. The file is removed when the body ends.

    Raises:
        FolderInUse: another running process owns ``folder`` (the message names it, and
            ``option``, the command-line option that chose the folder).
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / LOCK_FILE
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        if not _try_lock(fd):
            os.close(fd)
            raise FolderInUse(f"{folder} is in use by another vdmadrl command ({_owner(path)}); "
                              f"wait for it to end, or give another {option}")
        try:  # the file may have been removed by its previous owner between open and lock
            same = os.fstat(fd).st_ino == os.stat(path).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    try:
        record = {"pid": os.getpid(), "host": socket.gethostname(), "started": time.time(),
                  "command": " ".join([os.path.basename(sys.argv[0]), *sys.argv[1:]])}
        os.ftruncate(fd, 0)
        os.write(fd, (json.dumps(record) + "\n").encode("utf-8"))
        yield path
    finally:
        try:
            path.unlink()  # while still locked: a waiting opener sees another inode and retries
        except OSError:
            pass
        os.close(fd)
