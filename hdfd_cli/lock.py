"""One writer per output folder: a lock file holding the writer's PID.

``synth``, ``train`` and ``infer`` hold :func:`folder_lock` on their output folder while they
write. The lock is an advisory ``flock`` on ``<folder>/.hdfd.lock`` (or a name of the
caller's choosing, e.g. one per ``synth`` shard), and the file holds the holder's PID and
command for the refusal message. The kernel drops a ``flock`` when its process dies, even by
SIGKILL, so a lock file left by a dead process (a *stale* lock) is simply taken over; a live
holder makes a second writer refuse at once with one line naming the folder and the PID.

Holding the lock is also what makes it safe to delete a folder's orphaned temporary files
(:func:`remove_orphans`): no other writer can be half-way through one.

Layer 0: standard library only.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import functools
import inspect
import logging
import os
import re
import stat
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

from hdfd_cli.errors import InputError

logger = logging.getLogger(__name__)

LOCK_NAME = ".hdfd.lock"
"""Default lock file name inside the locked folder."""

TEMP_TAG = "hdfd-tmp-"
"""Marks `hdfd_cli.io.atomic_path`'s temporary names: ``.<stem>.hdfd-tmp-<hex><suffix>``."""
TEMP_HEX_DIGITS = 16
"""Random hex digits after `TEMP_TAG`."""
ORPHAN_PATTERNS = (f".*.{TEMP_TAG}*", ".hdfd-write-test-*")
"""Globs of the temporary names of `hdfd_cli.io.atomic_path` and of the infer write test."""
_ORPHAN_NAME = re.compile(
    rf"^\.[^/]*\.{re.escape(TEMP_TAG)}[0-9a-f]{{{TEMP_HEX_DIGITS}}}(\.[^./]+)?$"
    r"|^\.hdfd-write-test-[^/]+$"
)
"""The exact shape of those names: only files this tool named are ever removed."""


def lock_holder(path: str | os.PathLike[str]) -> int | None:
    """The PID written in a lock file (None when absent, empty or unreadable)."""
    try:
        first = Path(path).read_text(encoding="utf-8", errors="replace").split()[:1]
    except OSError:
        return None
    return int(first[0]) if first and first[0].isdigit() else None


LOCK_GLOB = ".hdfd*.lock"
"""Every lock file name this tool uses (`LOCK_NAME`, the synth shards' ``.hdfd.shard-*``)."""
NESTED_SCAN_DEPTH = 4
"""How deep below an output folder the writers of nested folders are looked for."""
NESTED_SCAN_FOLDERS = 20_000
"""At most this many folders are looked into below an output folder."""
_BUSY_RETRIES = 5
"""Attempts at a lock that another process holds: a probe of a nested folder's lock holds it
for microseconds, so a writer retries briefly (20 ms apart) before refusing."""


@contextlib.contextmanager
def folder_lock(
    folder: str | os.PathLike[str], name: str = LOCK_NAME, shared: bool = False
) -> Iterator[Path]:
    """Hold the write lock of ``folder`` (created when missing) for the ``with`` block.

    Yields the lock file's path. The file is removed when the block ends (a ``shared`` one
    only by its last holder), and so is the folder when this call created it and it is
    still empty (a run refused for bad input leaves nothing behind).

    ``shared`` takes the lock together with other shared holders (the shards of one synth
    run) but never with an exclusive one (an unsharded run). A folder inside another that a
    live process is writing, or one holding such a folder, is refused as well: two writers
    never touch one tree (the outer one's clean-up would delete the inner one's
    temporaries).

    Raises:
        InputError: another live process holds the lock or writes a nested folder, or the
            folder cannot be written.
    """
    path = Path(folder) / name
    created = not path.parent.exists()
    fd = _acquire(path, shared)
    try:
        _refuse_nested_writers(path.parent)
        yield path
    finally:
        _release(fd, path, shared)
        if created:
            with contextlib.suppress(OSError):
                path.parent.rmdir()


def _release(fd: int, path: Path, shared: bool) -> None:
    """Remove the lock file (when no other shared holder remains) and drop the lock."""
    last = True
    if shared:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # only when nobody else holds it
        except OSError:
            last = False
    if last and _same_file(fd, path):
        with contextlib.suppress(OSError):
            path.unlink()
    os.close(fd)


def is_held(path: str | os.PathLike[str]) -> bool:
    """Whether a live process holds the lock file ``path`` exclusively (no symlink followed;
    a missing, stale or shared-only lock is not held)."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC)
    except OSError:
        return False
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            return False
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except OSError as err:
        return err.errno in (errno.EAGAIN, errno.EACCES)
    finally:
        os.close(fd)
    return False


def _refuse_nested_writers(folder: Path) -> None:
    """Refuse when a live writer holds a folder above ``folder`` or one below it."""
    try:
        here = folder.resolve()
    except OSError:
        return
    for parent in here.parents:
        for lock in _lock_files(parent):
            if is_held(lock):
                raise InputError(
                    f"{folder}: inside {parent}, which {_holder(lock)} is writing (lock "
                    f"{lock.name}); choose an output folder outside it"
                )
    for lock in _nested_lock_files(here):
        if is_held(lock):
            raise InputError(
                f"{folder}: {lock.parent} inside it is being written by {_holder(lock)} "
                f"(lock {lock.name}); choose another output folder or wait"
            )


def _lock_files(folder: Path) -> list[Path]:
    try:
        return sorted(folder.glob(LOCK_GLOB))
    except OSError:
        return []


def _nested_lock_files(root: Path) -> Iterator[Path]:
    """Lock files in the folders below ``root`` (breadth first, bounded, no symlinks)."""
    level, seen = [root], 0
    for _ in range(NESTED_SCAN_DEPTH):
        below = []
        for folder in level:
            try:
                entries = list(os.scandir(folder))
            except OSError:
                continue
            for entry in entries:
                if seen >= NESTED_SCAN_FOLDERS:
                    return
                if entry.is_dir(follow_symlinks=False):
                    seen += 1
                    child = Path(entry.path)
                    below.append(child)
                    yield from _lock_files(child)
        level = below


def _holder(lock: Path) -> str:
    pid = lock_holder(lock)
    return f"process {pid}" if pid is not None else "another process"


def _acquire(path: Path, shared: bool = False) -> int:
    """Open, ``flock`` and stamp the lock file; returns its descriptor (kept open)."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise InputError(
            f"{path.parent}: output folder is not writable ({err.strerror or err})"
        ) from None
    while True:
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_NONBLOCK, 0o644)
        except OSError as err:
            if err.errno == errno.ELOOP:
                raise InputError(
                    f"{path}: the lock file is a symbolic link; refusing to follow it (remove it)"
                ) from None
            raise InputError(
                f"{path.parent}: output folder is not writable (lock file: {err.strerror or err})"
            ) from None
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            os.close(fd)
            raise InputError(f"{path}: the lock file is not a regular file (remove it)")
        try:
            _flock_briefly_retried(fd, fcntl.LOCK_SH if shared else fcntl.LOCK_EX)
        except OSError as err:
            os.close(fd)
            if err.errno not in (errno.EAGAIN, errno.EACCES):
                raise InputError(f"{path}: cannot lock ({err.strerror or err})") from None
            raise InputError(_busy_message(path)) from None
        if _same_file(fd, path):  # not unlinked by a holder releasing it meanwhile
            break
        os.close(fd)
    stamp = f"{os.getpid()} {' '.join(sys.argv)[:400]}\n".encode()
    os.ftruncate(fd, 0)
    os.pwrite(fd, stamp, 0)
    return fd


def _flock_briefly_retried(fd: int, kind: int) -> None:
    """``flock`` without blocking, retried a few times 20 ms apart (see `_BUSY_RETRIES`)."""
    for attempt in range(_BUSY_RETRIES):
        try:
            fcntl.flock(fd, kind | fcntl.LOCK_NB)
            return
        except OSError as err:
            if err.errno not in (errno.EAGAIN, errno.EACCES) or attempt == _BUSY_RETRIES - 1:
                raise
            time.sleep(0.02)


def _same_file(fd: int, path: Path) -> bool:
    try:
        return os.fstat(fd).st_ino == os.stat(path).st_ino
    except FileNotFoundError:
        return False


def _busy_message(path: Path) -> str:
    pid = lock_holder(path)
    who = f"process {pid}" if pid is not None else "another process"
    return (
        f"{path.parent}: {who} is writing this folder (lock {path.name}); wait for it "
        "to finish or choose another output folder"
    )


def remove_orphans(folder: str | os.PathLike[str], recursive: bool = True) -> list[Path]:
    """Delete temporary files a killed writer left in ``folder`` (hold its lock first).

    Matches `ORPHAN_PATTERNS` in ``folder`` (and, with ``recursive``, in every sub-folder).

    Returns:
        The removed paths, sorted.
    """
    root = Path(folder)
    if not root.is_dir():
        return []
    removed = []
    for pattern in ORPHAN_PATTERNS:
        for path in root.rglob(pattern) if recursive else root.glob(pattern):
            ours = _ORPHAN_NAME.match(path.name) is not None
            if ours and path.is_file() and not path.is_symlink():
                with contextlib.suppress(FileNotFoundError):
                    path.unlink()
                    removed.append(path)
    return sorted(removed)


def writes_folder(parameter: str) -> Callable:
    """Decorator: hold the lock of the folder passed as ``parameter`` during the call, and
    first remove the orphaned temporary files a killed writer left in it.

    For entry points whose whole body writes one output folder (``infer``).
    """

    def wrap(func: Callable) -> Callable:
        signature = inspect.signature(func)

        @functools.wraps(func)
        def locked(*args, **kwargs):
            folder = Path(signature.bind(*args, **kwargs).arguments[parameter])
            with folder_lock(folder):
                for orphan in remove_orphans(folder):
                    logger.info("removed %s (left by a killed run)", orphan)
                return func(*args, **kwargs)

        return locked

    return wrap
