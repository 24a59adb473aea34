"""One log line's metrics (director/run/metrics.py), in one process."""

import numpy as np

from director.run.metrics import agent_reports, gather_metrics
from director.run.state import PendingMetrics


class Stats:
    def __init__(self, stats):
        self._stats = stats

    def stats(self):
        return self._stats


class Learner:
    updates, nonfinite_updates = 12, 1


class ReportingAgent:
    def __init__(self):
        self.batches = []

    def report(self, batch):
        self.batches.append(batch)
        return {"loss": float(batch["n"])}


class EvalReplay:
    def __init__(self, episodes):
        self.episodes, self.sampled = episodes, []

    def sample(self, batch_size):
        self.sampled.append(batch_size)
        return {"n": 100 + batch_size}


def test_a_line_holds_the_means_reports_rate_statistics_and_counters_in_order():
    pending = PendingMetrics()
    pending.add({"episode/score": 2.0, "train/loss": float("nan")})
    pending.add({"episode/score": 4.0, "train/loss": 1.0})
    called = []
    metrics = gather_metrics(pending, Stats({"replay_steps": 30.0}), Stats({"driver/env_restarts": 2.0}),
                             Learner(), lambda: called.append("reports") or {"report/loss": 0.5},
                             lambda: called.append("fps") or 7.5)
    assert metrics == {"episode/score": 3.0, "train/loss": 1.0, "report/loss": 0.5, "fps": 7.5,
                       "replay/replay_steps": 30.0, "driver/env_restarts": 2.0,
                       "train/updates": 12, "train/nonfinite_updates": 1}
    assert list(metrics) == ["episode/score", "train/loss", "report/loss", "fps", "replay/replay_steps",
                             "driver/env_restarts", "train/updates", "train/nonfinite_updates"]
    assert called == ["reports", "fps"] and pending.means() == {}  # pending was emptied


def test_a_line_without_a_rate_has_no_fps():
    metrics = gather_metrics(PendingMetrics(), Stats({}), Stats({}), Learner(), dict, lambda: None)
    assert "fps" not in metrics and metrics["train/updates"] == 12


def test_reports_on_the_train_batch_and_on_an_eval_batch_when_the_eval_replay_has_episodes():
    agent, replay = ReportingAgent(), EvalReplay(episodes=2)
    assert agent_reports(agent, {"n": 1}, replay, 8) == {"report/loss": 1.0, "eval/loss": 108.0}
    assert replay.sampled == [8]
    assert agent_reports(agent, {"n": 1}, EvalReplay(episodes=0), 8) == {"report/loss": 1.0}
    assert agent_reports(agent, {"n": 3}, None, 8) == {"report/loss": 3.0}
    assert np.array_equal([b["n"] for b in agent.batches], [1, 108, 1, 3])
