"""When the loop acts: `Every`, the named clocks and their state, stop requests."""

import io
import signal
import sys

import pytest

from director.run.control import Clocks, Every, Interrupted, StopSignals


def test_every_fires_first_then_each_period_without_drift():
    every = Every(10)
    fired = [step for step in (3, 5, 12, 13, 14, 29, 33, 42, 43) if every(step)]
    # first call fires and sets last = 3; then >= 13 (last 13), >= 23 -> 29 (last 23), >= 33, >= 43
    assert fired == [3, 13, 29, 33, 43]
    assert every.last == 43


def test_every_catches_up_by_whole_periods_after_a_jump():
    every = Every(4)
    assert every(0)
    assert every(11)          # last -> 8 (0 + 2 * 4), not 11
    assert not every(11)
    assert every(12)


def test_every_zero_never_fires():
    every = Every(0)
    assert not any(every(step) for step in range(5))


def test_clocks_state_round_trip_and_the_older_names():
    clocks = Clocks(train=4, log=10)
    assert clocks["train"](3) and clocks["log"](3) and not clocks["train"](5) and clocks["train"](7)
    assert clocks.state_dict() == {"train": 7, "log": 3}
    fresh = Clocks(train=4, log=10)
    fresh.load_state_dict({"should_train": 7, "should_log": 3})  # as checkpoints of earlier versions name them
    assert fresh.state_dict() == {"train": 7, "log": 3}
    assert not fresh["train"](10) and fresh["train"](11)


def test_a_stop_request_saves_only_once_training_began(capsys):
    stop = StopSignals()
    stop.raise_if_asked(5, save=None)  # no signal: nothing happens
    stop.signal = signal.SIGTERM
    saved = []
    with pytest.raises(Interrupted, match="stopped by SIGTERM at step 1,234; saved ckpt; the same command continues"):
        stop.raise_if_asked(1234, save=lambda: saved.append(1) or "ckpt")
    assert saved == [1]
    with pytest.raises(Interrupted, match="while prefilling, which no checkpoint holds; the same command prefills"):
        stop.raise_if_asked(7, save=None)
    assert "[train] stopped by SIGTERM" in capsys.readouterr().out


def test_on_several_ranks_the_agreed_signal_decides_not_the_own_one():
    stop = StopSignals()
    stop.signal = signal.SIGTERM  # arrived after the ranks agreed on no signal: waits for the next agreement
    stop.raise_if_asked(5, save=None, agreed=0)
    stop.signal = None
    with pytest.raises(Interrupted, match=r"stopped by SIGINT \(sent to another rank\) at step 9; saved ckpt"):
        stop.raise_if_asked(9, save=lambda: "ckpt", agreed=signal.SIGINT)
    stop.signal = signal.SIGINT
    with pytest.raises(Interrupted, match="stopped by SIGINT at step 9"):
        stop.raise_if_asked(9, save=lambda: "ckpt", agreed=signal.SIGINT)


def test_a_repeated_signal_interrupts_at_once_unless_a_launcher_forwards_signals():
    with StopSignals() as stop:
        signal.raise_signal(signal.SIGINT)
        with pytest.raises(KeyboardInterrupt):
            signal.raise_signal(signal.SIGINT)
    with StopSignals(repeated=False) as stop:  # torchrun: Ctrl-C arrives twice, the step still ends whole
        signal.raise_signal(signal.SIGINT)
        signal.raise_signal(signal.SIGINT)
        assert stop.signal == signal.SIGINT


class _SignalInsideAWrite(io.RawIOBase):
    """A raw stream that receives SIGTERM in the middle of its first write (its buffer's lock held)."""

    def __init__(self):
        self.written, self.signalled = bytearray(), False

    def writable(self):
        return True

    def write(self, data):
        if not self.signalled:
            self.signalled = True
            signal.raise_signal(signal.SIGTERM)
        self.written += bytes(data)
        return len(data)


def test_a_signal_in_the_middle_of_a_write_to_stdout_still_stops_the_loop(monkeypatch, capfd):
    raw = _SignalInsideAWrite()
    monkeypatch.setattr(sys, "stdout", io.TextIOWrapper(io.BufferedWriter(raw)))
    with StopSignals() as stop:
        print("a progress line", flush=True)  # the handler's own message cannot re-enter this write
        assert stop.signal == signal.SIGTERM
    assert raw.written == b"a progress line\n"
    assert "[train] SIGTERM: stopping after this step" in capfd.readouterr().err


def test_signals_are_caught_inside_the_block_and_restored_after():
    before = signal.getsignal(signal.SIGTERM)
    with StopSignals() as stop:
        signal.raise_signal(signal.SIGTERM)
        assert stop.signal == signal.SIGTERM and stop.name == "SIGTERM"
    assert signal.getsignal(signal.SIGTERM) == before
