"""The logdir lock: one holder at a time, the holder named, released on any exit, never stale."""

import errno
import fcntl
import json
import os
import signal
import subprocess
import sys

import pytest

from director.checkpoint import StorageError
from director.lock import LOCK_NAME, LogdirLock, LogdirLocked

HOLD = """
import sys, time
from director.lock import LogdirLock
LogdirLock(sys.argv[1]).acquire()
print("locked", flush=True)
time.sleep(600)
"""


def test_second_lock_fails_at_once_naming_the_holder(tmp_path):
    with LogdirLock(tmp_path, "train") as first:
        assert first.held
        with pytest.raises(LogdirLocked, match=rf"{tmp_path} is in use by process {os.getpid()} "):
            LogdirLock(tmp_path, "eval").acquire()
        record = json.loads((tmp_path / LOCK_NAME).read_text())
        assert record["pid"] == os.getpid() and record["purpose"] == "train"
    with LogdirLock(tmp_path) as again:  # released on leaving the block
        assert again.held


def test_lock_is_released_when_the_block_raises(tmp_path):
    with pytest.raises(RuntimeError, match="inside"):
        with LogdirLock(tmp_path):
            raise RuntimeError("inside")
    LogdirLock(tmp_path).acquire().release()


def test_lock_of_a_killed_process_is_not_stale(tmp_path):
    holder = subprocess.Popen([sys.executable, "-c", HOLD, str(tmp_path)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        with pytest.raises(LogdirLocked, match=rf"process {holder.pid} \(.*-c {tmp_path}\)"):
            LogdirLock(tmp_path).acquire()
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
        holder.stdout.close()
    with LogdirLock(tmp_path):  # the kernel dropped the dead process's lock
        assert json.loads((tmp_path / LOCK_NAME).read_text())["pid"] == os.getpid()


def test_lock_that_created_the_logdir_removes_it_when_nothing_else_was_written(tmp_path):
    fresh = tmp_path / "runs" / "fresh"
    LogdirLock(fresh).acquire().release()
    assert not fresh.exists()
    used = tmp_path / "used"
    with LogdirLock(used):
        (used / "metrics.jsonl").write_text("")
    assert sorted(p.name for p in used.iterdir()) == [LOCK_NAME, "metrics.jsonl"]
    existing = tmp_path / "existing"
    existing.mkdir()
    LogdirLock(existing).acquire().release()
    assert existing.is_dir()  # a folder the lock did not create is left in place


def test_a_start_that_locks_the_file_a_releasing_holder_removed_takes_the_new_one(tmp_path, monkeypatch):
    # The race: a second start opens `.lock`; the first holder (which created the logdir) removes the file and
    # releases; only then does the second lock its open file, which is no longer in the folder.
    logdir = tmp_path / "fresh"
    first = LogdirLock(logdir).acquire()
    real_flock, opened = fcntl.flock, []

    def release_first_in_between(fd, operation):
        if not opened:
            opened.append(fd)
            first.release()
        return real_flock(fd, operation)
    monkeypatch.setattr(fcntl, "flock", release_first_in_between)
    second = LogdirLock(logdir).acquire()
    monkeypatch.setattr(fcntl, "flock", real_flock)
    with pytest.raises(LogdirLocked, match=f"in use by process {os.getpid()}"):
        LogdirLock(logdir).acquire()  # a third start is kept out: the second holds the file in the folder
    second.release()


def test_a_lock_file_that_cannot_be_written_fails_cleanly_and_lets_go(tmp_path, monkeypatch):
    # A full disk: the lock file opens and locks, but its record cannot be written.
    def full(fd, data, offset):
        raise OSError(errno.ENOSPC, "No space left on device")
    monkeypatch.setattr(os, "pwrite", full)
    fresh = tmp_path / "fresh"
    with pytest.raises(StorageError, match=rf"cannot write {fresh / LOCK_NAME}: the disk is full"):
        LogdirLock(fresh).acquire()
    assert not fresh.exists()  # the logdir this start created is gone again
    existing = tmp_path / "existing"
    existing.mkdir()
    with pytest.raises(StorageError):
        LogdirLock(existing).acquire()
    monkeypatch.undo()
    LogdirLock(existing).acquire().release()  # the failed start holds no lock
    with open(existing / LOCK_NAME) as file:
        fcntl.flock(file, fcntl.LOCK_EX | fcntl.LOCK_NB)
