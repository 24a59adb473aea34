"""The metrics of one log line of the training loop, from every rank.

A line holds the means of the metrics gathered since the last one (episode statistics and update losses, of
every rank), the agent's reports when due (`report/` on a train batch, `eval/` on an eval replay batch), the
env steps per second, the replay's and the envs' statistics (summed over the ranks) and the update counters.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from director import distributed
from director.agent import Agent
from director.replay import Replay
from director.run.driver import Driver
from director.run.learner import Learner
from director.run.state import PendingMetrics


def agent_reports(agent: Agent, batch: dict, eval_replay: Replay | None, batch_size: int) -> dict[str, Any]:
    """The agent's report on the train `batch` (`report/`) and on a fresh batch of the eval replay (`eval/`)."""
    metrics = {f"report/{k}": v for k, v in agent.report(batch).items()}
    if eval_replay is not None and eval_replay.episodes:
        eval_batch = eval_replay.sample(batch_size)
        metrics.update({f"eval/{k}": v for k, v in agent.report(eval_batch).items()})
    return metrics


def gather_metrics(pending: PendingMetrics, replay: Replay, driver: Driver, learner: Learner,
                   reports: Callable[[], dict[str, Any]], fps: Callable[[], float | None]) -> dict[str, Any] | None:
    """The line's metrics, emptying `pending`; `reports()` and `fps()` are called only where the line is written.

    On several ranks a collective: every rank sends its pending metrics and statistics to the lead, the others
    get None.
    """
    ranks = distributed.gather((pending.take(), replay.stats(), driver.stats()))
    if ranks is None:
        return None
    for scalars, _, _ in ranks:
        pending.extend(scalars)
    metrics: dict[str, Any] = pending.means()
    metrics.update(reports())
    rate = fps()
    if rate is not None:
        metrics["fps"] = rate
    metrics.update({f"replay/{k}": v for k, v in distributed.summed(r[1] for r in ranks).items()})
    metrics.update(distributed.summed(r[2] for r in ranks))
    metrics.update({"train/updates": learner.updates, "train/nonfinite_updates": learner.nonfinite_updates})
    return metrics
