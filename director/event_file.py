"""TensorBoard event files that a resumed run continues, so that a run keeps one file.

An event file is a sequence of records, each an `Event` protocol buffer framed as a TFRecord:

    length (uint64, little-endian) | masked CRC-32C of length (uint32) | data | masked CRC-32C of data (uint32)

TensorBoard's own writer starts a new file in every process. `EventFile` appends to the newest event file
of the logdir instead (it creates one at the first write of a new run), and `cut_after(step)` removes the
events after a checkpoint's step: a run writes its events in step order, so they are each file's tail, and
the file is truncated in place before the resumed run appends. A record cut short by a crash, or one whose
length does not match its CRC, ends the file there too, so nothing is appended after a damaged record.
Appends go through `checkpoint.append_bytes`, whole or not at all.
"""

from __future__ import annotations

import os
import pathlib
import socket
import struct
import time
from collections.abc import Iterator

from tensorboard.compat.proto.event_pb2 import Event
from tensorboard.compat.proto.summary_pb2 import Summary
from tensorboard.compat.tensorflow_stub.pywrap_tensorflow import masked_crc32c

from director.checkpoint import append_bytes

PATTERN = "events.out.tfevents.*"
FILE_VERSION = "brain.Event:2"  # the format TensorBoard reads (a SessionLog.START purges later steps)
HEADER = 12  # length and its CRC
FOOTER = 4   # the data's CRC


def event_files(logdir: pathlib.Path) -> list[pathlib.Path]:
    """The logdir's event files, oldest first (their names start with the creation time, in fixed width)."""
    return sorted(path for path in logdir.glob(PATTERN) if path.is_file())


def encode_record(data: bytes) -> bytes:
    length = struct.pack("<Q", len(data))
    return length + struct.pack("<I", masked_crc32c(length)) + data + struct.pack("<I", masked_crc32c(data))


def read_events(path: pathlib.Path) -> Iterator[tuple[int, int, Event]]:
    """(start, end, event) of each record of the file in order, up to the first one that is cut or damaged.

    Every length is checked against its CRC; the data's CRC only of the last record (computing it in
    Python takes ~0.3 s per MB, and a crash damages the tail), and every record must parse as an Event.
    """
    size = path.stat().st_size
    with open(path, "rb") as file:
        offset = 0
        while offset + HEADER + FOOTER <= size:
            header = file.read(HEADER)
            (length,), (length_crc,) = struct.unpack("<Q", header[:8]), struct.unpack("<I", header[8:])
            end = offset + HEADER + length + FOOTER
            if length_crc != masked_crc32c(header[:8]) or end > size:
                return
            data = file.read(length)
            (data_crc,) = struct.unpack("<I", file.read(FOOTER))
            if end == size and data_crc != masked_crc32c(data):
                return
            try:
                event = Event.FromString(data)
            except Exception:  # google.protobuf.message.DecodeError, whose module path varies by version
                return
            yield offset, end, event
            offset = end


def cut_after(path: pathlib.Path, step: int) -> int:
    """Truncates the file at its first event with a step after `step`, or at its first damaged record;
    returns how many bytes were removed."""
    size = path.stat().st_size
    keep = 0
    for _, end, event in read_events(path):
        if event.step > step:
            break
        keep = end
    if keep < size:
        os.truncate(path, keep)
    return size - keep


class EventFile:
    """Events of one run, appended to the logdir's newest event file; `flush()` writes what `add` queued."""

    def __init__(self, logdir: str | pathlib.Path):
        self.logdir = pathlib.Path(logdir)
        self.path: pathlib.Path | None = None
        self._queued = bytearray()

    def cut_after(self, step: int) -> int:
        """Drops the events after `step` from every event file of the logdir (a resumed run's checkpoint step);
        returns how many bytes that removed."""
        return sum(cut_after(path, step) for path in event_files(self.logdir))

    def add_scalars(self, step: int, scalars: dict[str, float]) -> None:
        self._add(step, Summary(value=[Summary.Value(tag=tag, simple_value=value) for tag, value in scalars.items()]))

    def add_image(self, step: int, tag: str, encoded: bytes, shape: tuple[int, ...]) -> None:
        """A PNG or (animated) GIF image of `shape` (height, width, channels)."""
        image = Summary.Image(height=shape[0], width=shape[1], colorspace=shape[2], encoded_image_string=encoded)
        self._add(step, Summary(value=[Summary.Value(tag=tag, image=image)]))

    def _add(self, step: int, summary: Summary) -> None:
        if self.path is None:
            existing = event_files(self.logdir)
            if existing:
                self.path = existing[-1]
            else:
                name = f"events.out.tfevents.{int(time.time()):010d}.{socket.gethostname()}.{os.getpid()}"
                self.logdir.mkdir(parents=True, exist_ok=True)
                self.path = self.logdir / name
                self._queue(Event(wall_time=time.time(), file_version=FILE_VERSION))
        self._queue(Event(wall_time=time.time(), step=int(step), summary=summary))

    def _queue(self, event: Event) -> None:
        self._queued += encode_record(event.SerializeToString())

    def flush(self) -> None:
        """Appends the queued events (kept queued when the write fails, e.g. on a full disk)."""
        if self._queued:
            append_bytes(self.path, bytes(self._queued))
            self._queued.clear()
