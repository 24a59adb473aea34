"""One TensorBoard event file per run (director/event_file.py): a resumed run cuts the events after its
checkpoint and appends to the same file, which TensorBoard's own reader reads."""

import pathlib

import numpy as np
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from director.event_file import cut_after, event_files, read_events
from director.logger import Logger


def load(logdir: pathlib.Path) -> EventAccumulator:
    """TensorBoard's reader of the logdir's event files, keeping every event (it samples by default)."""
    accumulator = EventAccumulator(str(logdir), size_guidance={"scalars": 0, "images": 0})
    accumulator.Reload()
    return accumulator


def scalars(logdir: pathlib.Path, tag: str) -> list[tuple[int, float]]:
    return [(event.step, event.value) for event in load(logdir).Scalars(tag)]


def run(logdir: pathlib.Path, resume: int | None, steps: list[int]) -> None:
    logger = Logger(logdir, terminal=False)
    if resume is not None:
        logger.resume(resume)
    for step in steps:
        logger.log(step, {"a": float(step), "image": np.full((4, 6, 3), step / 100, np.float32)})
    logger.close()


def test_a_resumed_run_continues_its_one_event_file_without_the_steps_after_the_checkpoint(tmp_path):
    run(tmp_path, None, [10, 20, 30])
    first = event_files(tmp_path)
    run(tmp_path, 20, [25, 40])   # resumed from a checkpoint at 20: the events at 30 are gone
    run(tmp_path, 40, [50])
    assert event_files(tmp_path) == first and len(first) == 1
    assert scalars(tmp_path, "a") == [(10, 10.0), (20, 20.0), (25, 25.0), (40, 40.0), (50, 50.0)]
    images = load(tmp_path).Images("image")
    assert [image.step for image in images] == [10, 20, 25, 40, 50]
    assert (images[0].width, images[0].height) == (6, 4)


def test_a_record_cut_by_a_crash_is_removed_before_the_run_appends(tmp_path):
    run(tmp_path, None, [10, 20])
    (path,) = event_files(tmp_path)
    whole = path.stat().st_size
    with open(path, "ab") as file:  # a crash in the middle of a record
        file.write(b"\x30\x00\x00\x00\x00\x00\x00\x00partial")
    assert len(list(read_events(path))) == 1 + 2 * 2  # the file version, a scalar and an image per step
    assert cut_after(path, 20) == len(b"\x30\x00\x00\x00\x00\x00\x00\x00partial") and path.stat().st_size == whole
    run(tmp_path, 20, [30])
    assert scalars(tmp_path, "a") == [(10, 10.0), (20, 20.0), (30, 30.0)]


def test_a_damaged_last_record_ends_the_file(tmp_path):
    run(tmp_path, None, [10, 20])
    (path,) = event_files(tmp_path)
    data = bytearray(path.read_bytes())
    data[-6] ^= 0xFF  # inside the last record's data: its CRC no longer matches
    path.write_bytes(bytes(data))
    steps = [event.step for _, _, event in read_events(path)]
    assert steps == [0, 10, 10, 20]  # the file version, the image and scalar of 10, the image of 20
    run(tmp_path, 20, [30])
    assert scalars(tmp_path, "a") == [(10, 10.0), (30, 30.0)]
    assert [image.step for image in load(tmp_path).Images("image")] == [10, 20, 30]


def test_runs_with_one_file_per_resume_keep_their_purges_and_continue_the_newest_file(tmp_path):
    # Earlier versions started a file per resume whose SessionLog.START at the resume step hides the older
    # files' events from that step on; cutting every file after the checkpoint keeps that meaning.
    from torch.utils.tensorboard import SummaryWriter
    for purge, steps in ((None, [10, 20, 30]), (21, [21, 30, 40])):
        writer = SummaryWriter(str(tmp_path), purge_step=purge, filename_suffix=f".{purge}")
        for step in steps:
            writer.add_scalar("a", float(step) + (0.5 if purge else 0.0), step)
        writer.close()
    legacy = event_files(tmp_path)
    assert scalars(tmp_path, "a") == [(10, 10.0), (20, 20.0), (21, 21.5), (30, 30.5), (40, 40.5)]
    run(tmp_path, 30, [35])
    assert event_files(tmp_path) == legacy
    assert scalars(tmp_path, "a") == [(10, 10.0), (20, 20.0), (21, 21.5), (30, 30.5), (35, 35.0)]
