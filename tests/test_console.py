"""Printing into a pipe whose reader has gone: the program goes on, without a traceback."""

import subprocess
import sys

import pytest

from director.console import say

WRITER = """
import sys
from director.console import say
stream = getattr(sys, sys.argv[1])
sys.stdin.readline()  # the parent has closed its end of the pipe
results = [say("x" * 200, file=stream) for _ in range(2000)]
sys.stdout.flush()
open(sys.argv[2], "w").write(f"{results[0]} {all(results[1:])} {any(results[1:])}")
"""


@pytest.mark.parametrize("stream", ["stdout", "stderr"])
def test_say_into_a_closed_pipe_carries_on_and_exits_cleanly(tmp_path, stream):
    result = tmp_path / "result"
    other = subprocess.DEVNULL
    child = subprocess.Popen([sys.executable, "-c", WRITER, stream, str(result)], stdin=subprocess.PIPE,
                             stdout=subprocess.PIPE if stream == "stdout" else other,
                             stderr=subprocess.PIPE if stream == "stderr" else other)
    pipe = child.stdout if stream == "stdout" else child.stderr
    pipe.close()  # the reader goes away, as `head` does
    child.stdin.write(b"go\n")
    child.stdin.close()
    assert child.wait(timeout=60) == 0
    assert result.read_text() == "False False False"  # every write failed, none raised


def test_say_prints_like_print(capsys):
    assert say("a", 1, sep="-", end="!\n") is True
    assert say("to stderr", file=sys.stderr) is True
    captured = capsys.readouterr()
    assert captured.out == "a-1!\n" and captured.err == "to stderr\n"
