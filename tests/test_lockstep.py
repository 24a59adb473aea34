"""The loop's decisions at each vector step (director/run/lockstep.py), in one process: stops and timers."""

import signal

import pytest

from director.run.control import Interrupted
from director.run.driver import EnvFailed
from director.run.lockstep import Lockstep


class Clock:
    def __init__(self):
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def lockstep_with_clock(log_seconds=10.0, save_seconds=0.0):
    lockstep, clock = Lockstep(log_seconds, save_seconds), Clock()
    for timer in lockstep.timers.values():
        timer.clock = clock
        timer.restart()
    return lockstep, clock


def test_an_env_failure_stops_with_a_checkpoint_once_training_began():
    lockstep = Lockstep(0, 0)
    lockstep.begin(together=True, save=None)  # one process: "together" runs alone
    assert lockstep.collect(5, lambda: "transitions") == "transitions"

    def broken():
        raise EnvFailed("env 1 failed 3 times")

    with pytest.raises(EnvFailed, match="env 1 failed 3 times; stopped at step 7 while prefilling, which no"):
        lockstep.collect(7, broken)
    saved = []
    lockstep.begin(together=True, save=lambda: saved.append(1) or "ckpt_9")
    with pytest.raises(EnvFailed, match="stopped at step 1,234 with a checkpoint in ckpt_9; the same command") as error:
        lockstep.collect(1234, broken)
    assert saved == [1] and isinstance(error.value.__cause__, EnvFailed)


def test_a_signal_stops_before_the_next_envs_step_with_a_checkpoint_once_training_began(capsys):
    lockstep = Lockstep(0, 0)
    calls = []
    with lockstep.watch(lambda: "nowhere"):
        lockstep.begin(together=True, save=lambda: "ckpt")
        signal.raise_signal(signal.SIGTERM)  # caught: only noted
        with pytest.raises(Interrupted, match="stopped by SIGTERM at step 3; saved ckpt"):
            lockstep.collect(3, lambda: calls.append(1))
    assert calls == []  # the envs did not step again
    assert "stopping after this step" in capsys.readouterr().out


def test_a_lost_rank_is_told_where_the_run_stopped():
    from director import distributed
    lockstep = Lockstep(0, 0)
    with pytest.raises(distributed.PeerLost, match="lost contact; stopped at step 8; the newest checkpoint is x"):
        with lockstep.watch(lambda: "stopped at step 8; the newest checkpoint is x"):
            raise distributed.PeerLost("lost contact")


def test_the_step_clock_or_else_the_timer_decides_and_restarts_the_timer():
    lockstep, clock = lockstep_with_clock(log_seconds=10.0)
    assert not lockstep.due("log", clock_fired=False)
    clock.now = 6.0
    assert lockstep.due("log", clock_fired=True)   # the step clock: the timer starts over at 6
    clock.now = 12.0
    assert not lockstep.due("log", clock_fired=False)  # 6 s after the restart, not 10
    clock.now = 16.0
    assert lockstep.due("log", clock_fired=False)
    assert not lockstep.due("log", clock_fired=False)
    assert not lockstep.due("save", clock_fired=False)  # save_seconds 0: the timer never fires
    clock.now = 1e6
    assert not lockstep.due("save", clock_fired=False) and lockstep.due("save", clock_fired=True)
