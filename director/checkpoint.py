"""Atomic files and checkpoints.

Every file the library writes goes through `atomic_write_bytes`: the data is
written to a temporary file in the same folder, flushed to disk and renamed
over the target, and the folder is synced, so a crash leaves either the old
file or the new one, never a truncated one (only a `.<name>.<random>.tmp` leftover, which
`remove_partial_writes` deletes on restart). Append-only files (metrics.jsonl)
go through `append_bytes`, which cuts a failed append off again. A full disk
or an unwritable folder raises `StorageError` naming the path. Checkpoints are
torch state dicts loaded with `weights_only=True`; `CheckpointDir` writes only
finite ones and falls back past (and renames aside) those it cannot use.
"""

from __future__ import annotations

import errno
import io
import os
import pathlib
import re
import tempfile
import warnings
from typing import Any

import torch


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be read or does not fit the agent."""


class CheckpointMismatch(CheckpointError):
    """A sound checkpoint that this run must not continue from as it was started (e.g. on another number
    of processes): `CheckpointDir.load_latest` raises it at once, sets nothing aside and tries no older one."""


class StorageError(OSError):
    """The logdir cannot be written (full disk, permissions); str() is the message alone."""

    def __str__(self) -> str:
        return self.strerror or super().__str__()


TEMP_SUFFIX = ".tmp"  # temporary files are `.<name>.<random>.tmp` next to their target


def _file_mode() -> int:
    """The mode `open()` would give a new file: 0o666 less the process umask (mkstemp's is 0o600)."""
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


def atomic_write_bytes(path: str | pathlib.Path, data: bytes) -> None:
    """Writes `data` to `path` via a temporary file and a rename."""
    path = pathlib.Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=TEMP_SUFFIX)
    except OSError as error:
        raise StorageError(error.errno, f"cannot write to {path.parent}: {_reason(error)}") from error
    try:
        try:
            _write_all(fd, data)
            os.fchmod(fd, _file_mode())  # readable like any other file, e.g. by a TensorBoard server
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
        _sync_directory(path.parent)  # the rename itself on the disk, before anything relies on it
    except OSError as error:
        _remove_quietly(tmp)
        raise StorageError(error.errno, f"cannot write {path}: {_reason(error)}") from error
    except BaseException:
        _remove_quietly(tmp)
        raise


def _fsync(path: str | pathlib.Path, tolerate: tuple[int, ...] = ()) -> None:
    """fsync of a file or folder by its path; an OSError whose errno is in `tolerate` is ignored."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    except OSError as error:
        if error.errno not in tolerate:
            raise
    finally:
        os.close(fd)


def _sync_directory(directory: pathlib.Path) -> None:
    """fsync of a folder, which makes the renames in it durable; a file system that cannot sync a folder
    (EINVAL, as some network file systems answer) is left as it is."""
    _fsync(directory, tolerate=(errno.EINVAL, errno.ENOTSUP, errno.EBADF))


def append_bytes(path: str | pathlib.Path, data: bytes) -> None:
    """Appends `data` to `path` whole or not at all: a failed write is cut off again."""
    path = pathlib.Path(path)
    created = not path.exists()
    try:
        fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    except OSError as error:
        raise StorageError(error.errno, f"cannot append to {path}: {_reason(error)}") from error
    try:
        size = os.fstat(fd).st_size
        try:
            _write_all(fd, data)
        except OSError as error:
            try:
                os.ftruncate(fd, size)  # no partial record stays behind
            except OSError:
                pass
            if created:
                _remove_quietly(str(path))
            raise StorageError(error.errno, f"cannot append to {path}: {_reason(error)}") from error
    finally:
        os.close(fd)


def sync_file(path: str | pathlib.Path | None) -> None:
    """Waits until what was appended to `path` is on the disk (fsync); a path that is None or absent is skipped."""
    if path is None or not os.path.exists(path):
        return
    try:
        _fsync(path)
    except OSError as error:
        raise StorageError(error.errno, f"cannot sync {path}: {_reason(error)}") from error


def check_writable(directory: str | pathlib.Path) -> None:
    """Creates `directory` if needed and checks that files can be created in it."""
    directory = pathlib.Path(directory)
    try:
        directory.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=directory, prefix=".write_probe.", suffix=TEMP_SUFFIX)
        os.close(fd)
        os.unlink(probe)
    except OSError as error:
        message = f"the logdir {directory} is not writable: {_reason(error)}"
        raise StorageError(error.errno, message) from error


def remove_partial_writes(directory: str | pathlib.Path) -> list[pathlib.Path]:
    """Deletes the temporary files that writes cut short by a crash left under `directory`."""
    directory = pathlib.Path(directory)
    if not directory.is_dir():
        return []
    removed = [p for p in directory.rglob(f".*{TEMP_SUFFIX}") if p.is_file()]
    for path in removed:
        _remove_quietly(str(path))
    return removed


def _write_all(fd: int, data: bytes) -> None:
    """os.write until every byte is written (the one place the library writes file contents)."""
    view = memoryview(data)
    while view:
        written = os.write(fd, view)
        view = view[written:]


def storage_error(error: OSError, what: str) -> StorageError:
    """StorageError('<what>: <reason>') for an OSError of a write, e.g. 'cannot write X: the disk is full'."""
    return StorageError(error.errno, f"{what}: {_reason(error)}")


def _reason(error: OSError) -> str:
    if error.errno == errno.ENOSPC:
        return "the disk is full"
    return error.strerror or str(error)


def _remove_quietly(path: str) -> None:
    try:
        os.unlink(path)
    except OSError:
        pass


def save(path: str | pathlib.Path, state: dict[str, Any]) -> None:
    """Saves a (nested) state dict atomically."""
    buffer = io.BytesIO()
    torch.save(state, buffer)
    atomic_write_bytes(path, buffer.getvalue())


# A device or host short of memory while a checkpoint loads: nothing is wrong with the file, so these pass
# through every handler that would call the checkpoint damaged.
OUT_OF_MEMORY = (torch.cuda.OutOfMemoryError, MemoryError)


def load(path: str | pathlib.Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Loads a state dict saved by `save`; a bad file raises CheckpointError."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except OUT_OF_MEMORY:
        raise
    except Exception as error:  # torch raises many types for a damaged file
        raise CheckpointError(
            f"checkpoint {path} is corrupt or was not written by director "
            f"({type(error).__name__}: {str(error).splitlines()[0] if str(error) else ''})"
        ) from None


def load_into(module: Any, state: dict[str, Any], name: str) -> None:
    """`module.load_state_dict(state)` with an error that names what differs."""
    try:
        module.load_state_dict(state)
    except OUT_OF_MEMORY:
        raise
    except (RuntimeError, KeyError, ValueError, TypeError) as error:
        first = str(error).strip().splitlines()
        detail = " ".join(line.strip() for line in first[:4])
        raise CheckpointError(
            f"checkpoint does not fit the {name} built from this config "
            f"(was it trained with other sizes or another agent?): {detail}") from None


def nonfinite_entries(state: Any, prefix: str = "") -> list[str]:
    """Dotted names of the floating-point tensors in a nested state that hold a NaN or an inf."""
    if isinstance(state, dict):
        return [name for key, value in state.items() for name in nonfinite_entries(value, f"{prefix}{key}.")]
    if isinstance(state, (list, tuple)):
        return [name for i, value in enumerate(state) for name in nonfinite_entries(value, f"{prefix}{i}.")]
    if torch.is_tensor(state) and state.is_floating_point() and not bool(torch.isfinite(state).all()):
        return [prefix.rstrip(".")]
    return []


def _describe_nonfinite(names: list[str]) -> str:
    return ", ".join(names[:3]) + (f" and {len(names) - 3} more" if len(names) > 3 else "")


# What applying a state that lacks entries or holds wrong types raises (beyond CheckpointError).
APPLY_ERRORS = (KeyError, TypeError, ValueError, IndexError, RuntimeError, AttributeError)

UNUSABLE_SUFFIX = ".unusable"


class CheckpointDir:
    """Numbered checkpoints `ckpt_<step>.pt` in a folder; keeps the newest `keep`.

    Only finite states are written. A checkpoint that cannot be used (unreadable,
    incomplete, of other shapes, non-finite) while an older one can is renamed to
    `<name>.unusable`: kept for inspection, never again loaded, rotated or counted.
    """

    PATTERN = re.compile(r"ckpt_(\d+)\.pt$")

    def __init__(self, directory: str | pathlib.Path, keep: int = 3):
        self.directory = pathlib.Path(directory)
        self.keep = max(1, keep)

    def paths(self) -> list[pathlib.Path]:
        if not self.directory.is_dir():
            return []
        found = [(int(m.group(1)), p) for p in self.directory.iterdir()
                 if (m := self.PATTERN.match(p.name))]
        return [p for _, p in sorted(found)]

    def latest(self) -> pathlib.Path | None:
        paths = self.paths()
        return paths[-1] if paths else None

    def save(self, step: int, state: dict[str, Any]) -> pathlib.Path:
        """Writes `ckpt_<step>.pt` atomically, then deletes all but the newest `keep` (never this one).

        A state with a non-finite tensor raises CheckpointError and writes and deletes nothing.
        """
        bad = nonfinite_entries(state)
        if bad:
            raise CheckpointError(f"refusing to write the checkpoint of step {step:,}: "
                                  f"non-finite values in {_describe_nonfinite(bad)}")
        path = self.directory / f"ckpt_{step:012d}.pt"
        save(path, state)
        for old in self.paths()[:-self.keep]:
            if old != path:
                _remove_quietly(str(old))
        return path

    def load_latest(self, map_location: str | torch.device = "cpu", use=None, set_aside: bool = True
                    ) -> tuple[pathlib.Path, dict[str, Any]] | None:
        """(path, state) of the newest usable checkpoint, or None when there is none.

        Usable: readable, every floating tensor finite, and `use(state)` (which applies the state,
        e.g. loads it into the agent) returns without an error. Each newer unusable file is reported
        and, with `set_aside`, renamed to `<name>.unusable`. When no checkpoint is usable nothing is
        renamed (a config that does not fit any of them is more likely than damage to all of them)
        and the newest one's error is raised. A CheckpointMismatch from `use` is raised at once.
        """
        errors: list[tuple[pathlib.Path, CheckpointError]] = []
        for path in reversed(self.paths()):
            try:
                state = load(path, map_location)
                check_usable(path, state, use)
            except CheckpointMismatch:
                raise
            except CheckpointError as error:
                errors.append((path, error))
                warnings.warn(f"{error}; trying an older checkpoint", RuntimeWarning, stacklevel=2)
                continue
            for unusable, _ in errors if set_aside else ():
                aside = unusable.with_name(unusable.name + UNUSABLE_SUFFIX)
                os.replace(unusable, aside)
                warnings.warn(f"renamed the unusable checkpoint {unusable.name} to {aside.name}",
                              RuntimeWarning, stacklevel=2)
            return path, state
        if errors:
            path, error = errors[0]
            if len(errors) > 1:
                raise CheckpointError(f"{error} (none of the {len(errors)} checkpoints in "
                                      f"{self.directory} could be used)") from None
            raise error
        return None


def check_usable(path: pathlib.Path, state: dict[str, Any], use) -> None:
    """Raises CheckpointError when `state` (read from `path`) is not finite or `use(state)` fails."""
    bad = nonfinite_entries(state)
    if bad:
        raise CheckpointError(f"checkpoint {path} holds non-finite values in {_describe_nonfinite(bad)}")
    if use is None:
        return
    try:
        use(state)
    except CheckpointMismatch:
        raise
    except CheckpointError as error:
        raise CheckpointError(f"{path}: {error}") from None
    except OUT_OF_MEMORY:
        raise
    except APPLY_ERRORS as error:
        detail = f"{type(error).__name__}: {error}".splitlines()[0]
        raise CheckpointError(f"checkpoint {path} is incomplete or not a director checkpoint "
                              f"({detail})") from None
