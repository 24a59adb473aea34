"""The live progress bar of `director train` (director/run/progress.py) on a pseudo-terminal."""

import fcntl
import os
import pty
import select
import struct
import termios

import pytest

from director.run.progress import ProgressBar


@pytest.fixture
def terminal():
    """(a text stream to a pseudo-terminal of 0 columns, a function that returns what it showed so far)."""
    master, slave = pty.openpty()
    stream = open(slave, "w", buffering=1)

    def shown() -> str:
        stream.flush()
        data = b""
        while select.select([master], [], [], 0.2)[0]:
            data += os.read(master, 65536)
        return data.decode("utf-8", "replace")
    yield stream, shown
    stream.close()
    os.close(master)


def resize(stream, columns: int) -> None:
    fcntl.ioctl(stream.fileno(), termios.TIOCSWINSZ, struct.pack("HHHH", 24, columns, 0, 0))


def test_the_bar_shows_the_step_and_the_latest_values_also_where_the_terminal_has_no_width(terminal):
    stream, shown = terminal  # a pty that reports 0 columns, as `script` or `docker exec -t` may give
    with ProgressBar(1000, stream=stream, description="prefill") as bar:
        bar.note({"train/updates": 7, "episode/score": 2.5, "other": 1.0})
        bar.update(500)
        bar.bar.refresh()
        text = shown()
    assert "prefill" in text and "500/1.00k" in text and "updates=7" in text and "score=2.5" in text


def test_printed_lines_go_above_the_bar(terminal, monkeypatch, capsys):
    stream, shown = terminal
    resize(stream, 100)
    with capsys.disabled():
        monkeypatch.setattr("sys.stdout", stream)
        with ProgressBar(1000, stream=stream) as bar:
            bar.update(10)
            print("step 10/1,000 | score 1")
            bar.update(20)
        text = shown()
    # The bar is cleared before the line, which starts a line of its own, and drawn again after it.
    line = next(part for part in text.split("\n") if "step 10/1,000" in part)
    assert line.rstrip("\r").rsplit("\r", 1)[-1] == "step 10/1,000 | score 1"  # the pty ends lines with \r\n
    assert text.index("step 10/1,000") < text.rindex("20.0/1.00k")


def test_no_bar_without_a_terminal(tmp_path, capsys):
    with open(tmp_path / "log", "w") as stream, ProgressBar(100, stream=stream) as bar:
        bar.update(50)
        print("a line")
    assert (tmp_path / "log").read_text() == "" and capsys.readouterr().out == "a line\n"
