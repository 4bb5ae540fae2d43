"""Where a command writes: one run per output folder at a time, and outputs that are what they claim.

Every command that writes takes :func:`output_folder` on its output folder before it reads what is
there (identity checks, the clean-up of a killed run's temporaries). It holds a lock file,
``.wnm3d.lock``, naming the process. A second run on the same folder is refused in one line while
that process lives; a lock whose process is gone (a SIGKILLed run) is broken and taken over. The
lock file goes away when the command ends, and so does any folder the command created and left
empty (a refused request leaves nothing behind).

Several processes may share one folder by design (``--shard-index`` / ``--num-shards``, torchrun's
ranks): each shard set takes a lock of its own.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import socket
import sys
from pathlib import Path
from typing import Iterator

from .errors import UserError

LOCK_NAME = ".wnm3d.lock"
LOCK_PREFIX = ".wnm3d"
LOCK_SUFFIX = ".lock"


def is_lock_file(name: str) -> bool:
    """Whether a folder entry is one of the output locks (ignored when a folder is checked for emptiness)."""
    return name.startswith(LOCK_PREFIX) and name.endswith(LOCK_SUFFIX)


def lock_name(shard_index: int = 0, num_shards: int = 1) -> str:
    return LOCK_NAME if num_shards <= 1 else f"{LOCK_PREFIX}.shard-{shard_index}-of-{num_shards}{LOCK_SUFFIX}"


def _unwritable(path: Path, exc: OSError, flag: str) -> UserError:
    why = {errno.EROFS: "read-only file system", errno.EACCES: "permission denied", errno.EPERM: "not permitted",
           errno.ENOSPC: "no space left", errno.EDQUOT: "disk quota exceeded"}.get(exc.errno, exc.strerror or str(exc))
    return UserError(f"{flag} {path} cannot be written ({why}); choose a writable folder")


def _pid_alive(pid: int) -> bool:
    """Whether the process runs. A killed one that its parent has not reaped yet (a zombie: a chain
    restarted right after a SIGKILL) still answers ``kill(pid, 0)`` but holds nothing: not alive."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # it exists, under another user
        return True
    try:
        with open(f"/proc/{pid}/stat", "rb") as fh:
            # "pid (comm) state ...": comm may hold spaces and parentheses, the state follows the last ')'
            return fh.read().rsplit(b")", 1)[1].split()[0] != b"Z"
    except (OSError, IndexError):  # no /proc (macOS): trust kill()
        return True


def _holder(text: str) -> dict:
    try:
        doc = json.loads(text)
        return doc if isinstance(doc, dict) else {}
    except json.JSONDecodeError:
        return {}


def _refusal(folder: Path, lock: Path, holder: dict, flag: str) -> UserError:
    who = f"pid {holder.get('pid')}" + (f" on {holder['host']}" if holder.get("host") not in (None, socket.gethostname()) else "")
    what = f", {holder['command']}" if holder.get("command") else ""
    return UserError(f"{flag} {folder} is in use by another wnm3d run ({who}{what}); wait for it to finish, "
                     f"or delete {lock} if no such run is going on")


@contextlib.contextmanager
def folder_lock(folder: Path, name: str = LOCK_NAME, flag: str = "--out") -> Iterator[Path]:
    """Hold ``folder/name`` for the block; ``folder`` must exist. UserError if a live run holds it,
    this process included (a flock per open file: a second acquisition in one process conflicts too)."""
    path = (folder / name).absolute()
    host = socket.gethostname()
    while True:
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        except IsADirectoryError:
            raise UserError(f"{flag} {folder}: {path} is a folder; remove it") from None
        except OSError as exc:
            raise _unwritable(folder, exc, flag) from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:  # a live process holds it
            text = os.pread(fd, 4096, 0).decode(errors="replace")
            os.close(fd)
            raise _refusal(folder, path, _holder(text), flag) from None
        try:  # the file may have been unlinked by its releasing holder between our open and flock
            if os.stat(path).st_ino != os.fstat(fd).st_ino:
                os.close(fd)
                continue
        except FileNotFoundError:
            os.close(fd)
            continue
        break
    try:
        holder = _holder(os.pread(fd, 4096, 0).decode(errors="replace"))
        pid = holder.get("pid")
        # no flock on it, but its process lives: a holder that did not flock it; respect it
        if isinstance(pid, int) and pid != os.getpid() and holder.get("host") == host and _pid_alive(pid):
            raise _refusal(folder, path, holder, flag)
        command = f"wnm3d {sys.argv[1]}" if len(sys.argv) > 1 and not sys.argv[1].startswith("-") else None
        body = json.dumps({"pid": os.getpid(), "host": host, "command": command})
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, (body + "\n").encode(), 0)
            os.fsync(fd)
        except OSError as exc:
            raise _unwritable(folder, exc, flag) from None
    except BaseException:
        _release(path, fd)
        raise
    try:
        yield path
    finally:
        _release(path, fd)


def _release(path: Path, fd: int) -> None:
    try:
        if os.stat(path).st_ino == os.fstat(fd).st_ino:
            path.unlink()
    except OSError:
        pass
    os.close(fd)


@contextlib.contextmanager
def output_folder(folder: str | Path, flag: str = "--out", shard_index: int = 0, num_shards: int = 1,
                  lock: bool = True) -> Iterator[Path]:
    """The command's output folder, created if needed and locked for the block (see the module doc).

    Refuses a path that is a file, or one that cannot be written, in one line. Folders this call
    created are removed again at the end if nothing was written into them. ``lock=False`` (the
    non-main ranks of a training run, which write nothing) only checks the path.
    """
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise UserError(f"{flag} {folder} is a file, not a folder; give a folder path")
    if not lock:
        yield folder
        return
    created = []
    for parent in reversed([folder, *folder.parents]):
        if parent.exists():
            if not parent.is_dir():
                raise UserError(f"{flag} {folder}: {parent} is a file, not a folder")
            continue
        try:
            parent.mkdir()
        except FileExistsError:
            continue
        except OSError as exc:
            _remove_empty(created)
            raise _unwritable(folder, exc, flag) from None
        created.append(parent)
    try:
        with folder_lock(folder, lock_name(shard_index, num_shards), flag):
            yield folder
    finally:
        _remove_empty(created)


def _remove_empty(created: list[Path]) -> None:
    for path in reversed(created):
        try:
            path.rmdir()  # only when empty
        except OSError:
            break


def output_file(path: str | Path, flag: str) -> Path:
    """Check a file the command is about to write: not a folder, its folder not a file."""
    path = Path(path)
    if path.is_dir():
        raise UserError(f"{flag} {path} is a folder; give a file path")
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise UserError(f"{flag} {path}: {parent} is a file, not a folder")
            break
    return path


def input_file(path: str | Path, flag: str) -> Path:
    """Check a file the command reads: it exists and is not a folder."""
    path = Path(path)
    if path.is_dir():
        raise UserError(f"{flag} {path} is a folder; give the file itself")
    if not path.exists():
        raise UserError(f"{flag} {path} not found")
    return path
