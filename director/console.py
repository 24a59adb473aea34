"""Printing that survives a reader that has gone away (`director train | head`, a `tee` that died).

Python ignores SIGPIPE, so writing to a pipe whose reader has exited raises
BrokenPipeError, in the middle of whatever the program was doing: a training
loop, or a signal handler that should have saved a checkpoint. A `PipeSafe`
stream catches that error, points the stream's file descriptor at /dev/null
(so later writes, and the interpreter's last flush, are silently dropped) and
lets the program carry on. `pipe_safe_streams()` makes sys.stdout and
sys.stderr such streams for the length of a command; `say` is `print` through
one, for code that may run outside that (a signal handler in a library call).
"""

from __future__ import annotations

import contextlib
import errno
import os
import sys

_silenced: set[int] = set()  # file descriptors pointed at /dev/null after their reader went away


class PipeSafe:
    """A text stream whose `write` and `flush` drop the output once the reader has gone."""

    def __init__(self, stream):
        self.stream = stream

    @property
    def gone(self) -> bool:
        return _fileno(self.stream) in _silenced

    def write(self, text: str) -> int:
        if not self.gone:
            with self._dropping_a_gone_reader():
                return self.stream.write(text)
        return len(text)

    def flush(self) -> None:
        if not self.gone:
            with self._dropping_a_gone_reader():
                self.stream.flush()

    def __getattr__(self, name: str):
        return getattr(self.stream, name)

    @contextlib.contextmanager
    def _dropping_a_gone_reader(self):
        try:
            yield
        except OSError as error:  # BrokenPipeError is EPIPE; a closed descriptor is EBADF
            if error.errno not in (errno.EPIPE, errno.EBADF):
                raise
            silence(self.stream)


@contextlib.contextmanager
def pipe_safe_streams():
    """Within the block, sys.stdout and sys.stderr are PipeSafe: no print raises for a closed pipe."""
    saved = sys.stdout, sys.stderr
    sys.stdout, sys.stderr = (s if s is None or isinstance(s, PipeSafe) else PipeSafe(s) for s in saved)
    try:
        yield
    finally:
        sys.stdout, sys.stderr = saved


def say(*values, file=None, sep: str = " ", end: str = "\n") -> bool:
    """print(*values, file=file, flush=True); False when the stream's reader is gone."""
    stream = file if file is not None else sys.stdout
    if stream is None:  # started with the stream closed (`>&-`)
        return False
    safe = stream if isinstance(stream, PipeSafe) else PipeSafe(stream)
    try:
        print(*values, file=safe, sep=sep, end=end, flush=True)
    except ValueError:  # the stream object was closed
        return False
    return not safe.gone


def silence(stream) -> None:
    """Sends whatever is still buffered for `stream`, and all later writes, to /dev/null."""
    fd = _fileno(stream)
    if fd is None:
        return
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, fd)
    finally:
        os.close(devnull)
    _silenced.add(fd)


def _fileno(stream) -> int | None:
    try:
        return stream.fileno()
    except (OSError, ValueError, AttributeError):  # closed, or an in-memory stream
        return None
