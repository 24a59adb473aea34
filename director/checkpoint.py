"""Atomic files and checkpoints.

Every file the library writes goes through `atomic_write_bytes`: the data is
written to a temporary file in the same folder, flushed to disk and renamed
over the target, so a crash leaves either the old file or the new one, never a
truncated one. Checkpoints are torch state dicts loaded with
`weights_only=True`.
"""

from __future__ import annotations

import errno
import io
import os
import pathlib
import re
import tempfile
from typing import Any

import torch


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be read or does not fit the agent."""


class StorageError(OSError):
    """The logdir cannot be written (full disk, permissions)."""


def atomic_write_bytes(path: str | pathlib.Path, data: bytes) -> None:
    """Writes `data` to `path` via a temporary file and a rename."""
    path = pathlib.Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    except OSError as error:
        raise StorageError(error.errno, f"cannot write to {path.parent}: {error.strerror}") from error
    try:
        with os.fdopen(fd, "wb") as file:
            file.write(data)
            file.flush()
            os.fsync(file.fileno())
        os.replace(tmp, path)
    except OSError as error:
        _remove_quietly(tmp)
        reason = "the disk is full" if error.errno == errno.ENOSPC else error.strerror
        raise StorageError(error.errno, f"cannot write {path}: {reason}") from error
    except BaseException:
        _remove_quietly(tmp)
        raise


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


def load(path: str | pathlib.Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Loads a state dict saved by `save`; a bad file raises CheckpointError."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except Exception as error:  # torch raises many types for a damaged file
        raise CheckpointError(
            f"checkpoint {path} is corrupt or was not written by director "
            f"({type(error).__name__}: {str(error).splitlines()[0] if str(error) else ''})"
        ) from None


def load_into(module: Any, state: dict[str, Any], name: str) -> None:
    """`module.load_state_dict(state)` with an error that names what differs."""
    try:
        module.load_state_dict(state)
    except (RuntimeError, KeyError, ValueError, TypeError) as error:
        first = str(error).strip().splitlines()
        detail = " ".join(line.strip() for line in first[:4])
        raise CheckpointError(
            f"checkpoint does not fit the {name} built from this config "
            f"(was it trained with other sizes or another agent?): {detail}") from None


class CheckpointDir:
    """Numbered checkpoints `ckpt_<step>.pt` in a folder; keeps the newest `keep`."""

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
        path = self.directory / f"ckpt_{step:012d}.pt"
        save(path, state)
        for old in self.paths()[:-self.keep]:
            _remove_quietly(str(old))
        return path
