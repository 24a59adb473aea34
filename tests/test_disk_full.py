"""A full disk: on a small tmpfs where this machine lets an unprivileged user namespace mount one,
else through a file system that raises ENOSPC. Every write ends in a StorageError naming the path."""

import errno
import functools
import os
import shutil
import subprocess
import sys

import pytest


@functools.cache
def can_mount_tmpfs() -> bool:
    """Whether `unshare -rm` may mount a tmpfs here (user and mount namespaces allowed)."""
    if shutil.which("unshare") is None:
        return False
    probe = subprocess.run(["unshare", "-rm", "sh", "-c", "mount -t tmpfs -o size=64k tmpfs /mnt"],
                           capture_output=True)
    return probe.returncode == 0


def run_on_tmpfs(mount_point, code: str, size: str = "256k", timeout: float = 300.0):
    """Runs `python -c code DIR` with DIR a fresh tmpfs of `size`, private to the child's mount namespace."""
    mount_point.mkdir(parents=True, exist_ok=True)
    script = 'mount -t tmpfs -o size="$1" tmpfs "$2" && shift 2 && exec "$@"'
    return subprocess.run(["unshare", "-rm", "sh", "-c", script, "sh", size, str(mount_point),
                           sys.executable, "-c", code, str(mount_point)],
                          capture_output=True, text=True, timeout=timeout, env=os.environ)


TENSORBOARD_UNTIL_FULL = """
import pathlib, sys
from director.checkpoint import StorageError
from director.logger import TensorBoardOutput
output = TensorBoardOutput(pathlib.Path(sys.argv[1]) / "run")
try:
    for step in range(1_000_000):
        output(step, {"a": float(step), "b": 1.0})
    output.flush()
except StorageError as error:
    print(error)
    try:
        output.close()
    except StorageError:
        pass
"""


def test_tensorboard_on_a_full_tmpfs_raises_a_storage_error_and_no_thread_traceback(tmp_path):
    if not can_mount_tmpfs():
        pytest.skip("this machine does not allow mounting a tmpfs in a user namespace")
    result = run_on_tmpfs(tmp_path / "mnt", TENSORBOARD_UNTIL_FULL)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == f"cannot write TensorBoard events to {tmp_path / 'mnt' / 'run'}: the disk is full"
    assert result.stderr == ""  # the writer thread's own traceback is kept quiet


def test_tensorboard_writes_that_raise_enospc_are_storage_errors(tmp_path, monkeypatch):
    from director import checkpoint as ckpt
    from director.checkpoint import StorageError
    from director.logger import Logger
    logger = Logger(tmp_path, terminal=False)
    logger.log(0, {"a": 0.0})  # the event file exists

    def full(fd, data):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
    monkeypatch.setattr(ckpt, "_write_all", full)
    message = f"cannot write TensorBoard events to {tmp_path}: the disk is full"
    with pytest.raises(StorageError, match=message):
        logger.tensorboard(1, {"a": 1.0})
    with pytest.raises(StorageError, match=message):
        logger.close()  # the events that could not be written are still queued
    logger.close(quiet=True)  # while another error is reported, closing adds none


def test_an_output_that_never_wrote_leaves_no_event_file(tmp_path):
    from director.logger import Logger
    logger = Logger(tmp_path, terminal=False)
    logger.resume(10)
    logger.flush()
    logger.close()
    assert list(tmp_path.iterdir()) == []


VIZ_ONTO_A_FULL_DISK = """
import json, pathlib, sys
from director.viz import main
run = pathlib.Path(sys.argv[1]).parent / "run"
run.mkdir(exist_ok=True)
with open(run / "metrics.jsonl", "w") as f:
    for step in range(0, 10000, 1000):
        f.write(json.dumps({"step": step, "episode/score": float(step)}) + "\\n")
sys.exit(main(["--logdir", str(run), "--out", str(pathlib.Path(sys.argv[1]) / "curve.png")]))
"""


def test_viz_onto_a_full_disk_ends_with_one_line_and_status_2(tmp_path):
    if not can_mount_tmpfs():
        pytest.skip("this machine does not allow mounting a tmpfs in a user namespace")
    result = run_on_tmpfs(tmp_path / "mnt", VIZ_ONTO_A_FULL_DISK, size="4k")
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert lines[-1].startswith(f"error: cannot write {tmp_path / 'mnt' / 'curve'}") and "disk is full" in lines[-1]
    assert "Traceback" not in result.stderr
