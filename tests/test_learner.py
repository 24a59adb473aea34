"""Agent updates on replay batches (director/run/learner.py): counting, skipped steps, divergence."""

import pytest

from director.run.learner import Learner, TrainingDiverged


class Opt:
    def __init__(self):
        self.steps, self.skipped = 0, 0


class FakeAgent:
    """Its update applies or skips one step of each optimiser, as `finite` says."""

    def __init__(self):
        self.opts = {"wm": Opt(), "actor": Opt()}
        self.finite = {"wm": True, "actor": True}
        self.batches = []

    def optimizers(self):
        return self.opts

    def update(self, batch):
        self.batches.append(batch)
        for name, opt in self.opts.items():
            if self.finite[name]:
                opt.steps, opt.skipped = opt.steps + 1, 0
            else:
                opt.skipped += 1
        return {"loss": 1.0}


class FakeReplay:
    def __init__(self):
        self.sampled = []

    def sample(self, batch):
        self.sampled.append(batch)
        return {"n": batch}


def test_updates_are_counted_and_the_last_batch_kept():
    agent, replay = FakeAgent(), FakeReplay()
    learner = Learner(agent, replay, batch_size=4, max_nonfinite=3)
    assert learner.update() == {"loss": 1.0} and learner.update() == {"loss": 1.0}
    assert learner.updates == 2 and replay.sampled == [4, 4] and learner.last_batch == {"n": 4}
    assert learner.nonfinite_updates == 0 and learner.diverged() is None


def test_updates_with_a_skipped_step_are_counted_and_a_run_of_them_diverges():
    agent = FakeAgent()
    learner = Learner(agent, FakeReplay(), batch_size=2, max_nonfinite=3)
    agent.finite["actor"] = False
    learner.update()
    learner.update()
    assert learner.nonfinite_updates == 2 and learner.diverged() is None
    agent.finite["actor"] = True
    learner.update()  # a finite update resets the run but not the count
    assert learner.nonfinite_updates == 2 and agent.opts["actor"].skipped == 0
    agent.finite["actor"] = False
    for _ in range(3):
        learner.update()
    assert learner.diverged() == "actor" and learner.nonfinite_updates == 5


def test_an_agent_without_optimisers_samples_nothing():
    class Random:
        def optimizers(self):
            return {}

    replay = FakeReplay()
    learner = Learner(Random(), replay, batch_size=2, max_nonfinite=3)
    assert learner.update() == {} and learner.updates == 0 and replay.sampled == []


def test_divergence_stops_with_a_checkpoint_only_once_a_module_diverged():
    agent = FakeAgent()
    learner = Learner(agent, FakeReplay(), batch_size=2, max_nonfinite=2)
    saved = []
    agent.finite["wm"] = False
    learner.update()
    learner.stop_if_diverged(1234, lambda: saved.append(1) or "ckpt")  # one skip of two: goes on
    assert saved == []
    learner.update()
    with pytest.raises(TrainingDiverged, match="the wm loss was non-finite for 2 consecutive updates; "
                                               "stopped at step 1,234 with a checkpoint in ckpt"):
        learner.stop_if_diverged(1234, lambda: saved.append(1) or "ckpt")
    assert saved == [1]
