"""Printing that survives a reader that has gone away (`director train | head`, a `tee` that died).

Python ignores SIGPIPE, so writing to a pipe whose reader has exited raises
BrokenPipeError, in the middle of whatever the program was doing: a training
loop, or a signal handler that should have saved a checkpoint. `say` prints like
`print` but, when the stream is broken, points its file descriptor at
/dev/null (so later writes, and the interpreter's last flush, are silently
dropped) and returns False; the program carries on.
"""

from __future__ import annotations

import errno
import os
import sys

_silenced: set[int] = set()  # file descriptors pointed at /dev/null after their reader went away


def say(*values, file=None, sep: str = " ", end: str = "\n") -> bool:
    """print(*values, file=file, flush=True); False when the stream's reader is gone."""
    stream = file if file is not None else sys.stdout
    if stream is None or _fileno(stream) in _silenced:  # closed at start (`>&-`), or reader gone
        return False
    try:
        print(*values, file=stream, sep=sep, end=end, flush=True)
        return True
    except BrokenPipeError:
        silence(stream)
        return False
    except OSError as error:
        if error.errno not in (errno.EPIPE, errno.EBADF):
            raise
        silence(stream)
        return False
    except ValueError:  # the stream object was closed
        return False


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
