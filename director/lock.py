"""One writer per logdir: an exclusive OS advisory lock on `<logdir>/.lock`.

`LogdirLock(logdir).acquire()` takes `flock(LOCK_EX | LOCK_NB)` on the lock file and
writes the holder's pid and command line into it; a second process (or a second
lock in the same process) fails at once with `LogdirLocked`, naming the holder.
The kernel releases the lock when its file descriptor closes: on `release()`, on
any exit of the process, and after a crash or SIGKILL, so a lock is never stale;
the file and the pid it names stay behind and are overwritten by the next holder.
The descriptor is not inherited by programs the holder starts (close-on-exec),
and env workers started with `forkserver` or `spawn` do not hold it.

A lock that created its logdir removes the folder again on `release()` when
nothing but the lock file is in it, so a start that failed leaves no trace.
"""

from __future__ import annotations

import errno
import fcntl
import json
import os
import pathlib
import sys
import time

from director.checkpoint import storage_error

LOCK_NAME = ".lock"


class LogdirLocked(RuntimeError):
    """Another process holds the logdir's lock."""


class LogdirLock:
    def __init__(self, logdir: str | pathlib.Path, purpose: str = "train"):
        self.logdir = pathlib.Path(logdir)
        self.path = self.logdir / LOCK_NAME
        self.purpose = purpose
        self._fd: int | None = None
        self._created_logdir = False

    @property
    def held(self) -> bool:
        return self._fd is not None

    def acquire(self) -> LogdirLock:
        """Takes the lock or raises LogdirLocked at once (no waiting); StorageError if the folder is unusable or the
        lock file cannot be written (a full disk), the lock then released and a logdir it created removed."""
        if self._fd is not None:
            return self
        self._created_logdir = not self.logdir.exists()
        fd = self._open_and_lock()
        while not _is_at(fd, self.path):
            # Locked a file that a releasing holder had just removed (see `release`); the next start would
            # create and lock a new one, so this lock would not keep it out. Take the file that is there now.
            os.close(fd)
            fd = self._open_and_lock()
        record = {"pid": os.getpid(), "purpose": self.purpose, "command": " ".join(sys.argv),
                  "since": time.strftime("%Y-%m-%d %H:%M:%S")}
        self._fd = fd
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, (json.dumps(record) + "\n").encode(), 0)
        except OSError as error:  # a full disk: let go of the lock (and the logdir this start created)
            self.release()
            raise storage_error(error, f"cannot write {self.path}") from None
        return self

    def _open_and_lock(self) -> int:
        try:
            self.logdir.mkdir(parents=True, exist_ok=True)
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        except OSError as error:  # a read-only folder, a name too long, a file in the way
            raise storage_error(error, f"the logdir {self.logdir} is not writable") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as error:
            holder = _read_holder(fd)
            os.close(fd)
            if error.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise
            raise LogdirLocked(f"the logdir {self.logdir} is in use by {holder}; wait for it to finish, "
                               f"stop it, or choose another --logdir") from None
        return fd

    def release(self) -> None:
        if self._fd is None:
            return
        fd, self._fd = self._fd, None
        if self._created_logdir and _only_entry(self.logdir, LOCK_NAME):
            # Unlinked while still held: a start that opened the file before this can lock it only after the
            # close, and then finds it gone from the folder and opens a new one (`acquire`).
            _remove_quietly(self.path)
            os.close(fd)
            try:
                self.logdir.rmdir()
            except OSError:
                pass
            return
        os.close(fd)  # closing the descriptor releases the lock

    def __enter__(self) -> LogdirLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def _read_holder(fd: int) -> str:
    """'process 1234 (director train ...)' from the lock file, or a plain description."""
    try:
        record = json.loads(os.pread(fd, 4096, 0).decode())
        pid, command = int(record["pid"]), str(record.get("command", ""))
    except (OSError, ValueError, KeyError, TypeError, UnicodeDecodeError):
        return "another process (which has not yet written its pid)"
    return f"process {pid}" + (f" ({command})" if command else "")


def _is_at(fd: int, path: pathlib.Path) -> bool:
    """Whether the open file `fd` is the file that `path` names now."""
    try:
        here = os.stat(path)
    except OSError:
        return False
    mine = os.fstat(fd)
    return (mine.st_dev, mine.st_ino) == (here.st_dev, here.st_ino)


def _only_entry(folder: pathlib.Path, name: str) -> bool:
    try:
        return [p.name for p in folder.iterdir()] == [name]
    except OSError:
        return False


def _remove_quietly(path: pathlib.Path) -> None:
    try:
        path.unlink()
    except OSError:
        pass
