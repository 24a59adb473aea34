"""What a checkpoint of a training run holds: a registry of named parts, saved and restored by one loop,
and resuming a run from its newest checkpoint.

Each part has `state_dict()` and `load_state_dict(state)`: the agents, replays, driver and episode
statistics are parts themselves; the small adapters below make parts of the loop's counters,
torch's random generators, the metrics gathered since the last log line and the config. Which
parts a training run registers, and in which order: director/run/checkpointing.py.

A run on several ranks (docs/distributed.md) has parts that every rank holds alike (the agent, the
counters) and parts of each rank's own (`local`: its envs, replay shard, random streams, pending
metrics). Its checkpoint has the layout of a one-process checkpoint with rank 0's own parts, plus
`world`: {'size': W, 'ranks': [the own parts of rank 1, ..., rank W-1]}.
"""

from __future__ import annotations

import pathlib
from collections import defaultdict
from collections.abc import Callable
from typing import Any, Protocol

import numpy as np
import torch

from director import distributed
from director.checkpoint import CheckpointDir, CheckpointError, CheckpointMismatch, check_usable, load, load_into
from director.logger import to_scalar

WORLD = "world"  # the checkpoint entry of a run on several ranks


class Part(Protocol):
    def state_dict(self) -> Any: ...
    def load_state_dict(self, state: Any) -> None: ...


class RunState:
    """Named parts, saved and loaded in the order they were added.

    `add(missing=f, **parts)` makes the parts optional: loading a checkpoint that lacks one calls
    `f()` instead (`keep` leaves the fresh value). A part saved as None counts as missing.
    `add(local=True, ...)` marks parts that each rank of a distributed run holds for itself.
    """

    def __init__(self):
        self.parts: dict[str, Part] = {}
        self.missing: dict[str, Callable[[], None]] = {}
        self.local: list[str] = []

    def add(self, missing: Callable[[], None] | None = None, local: bool = False, **parts: Part) -> None:
        self.parts.update(parts)
        if missing is not None:
            self.missing.update(dict.fromkeys(parts, missing))
        if local:
            self.local.extend(parts)

    def state_dict(self, names: list[str] | None = None) -> dict[str, Any]:
        """The parts' states (only those in `names`, when given)."""
        return {name: part.state_dict() for name, part in self.parts.items() if names is None or name in names}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        absent = [name for name in self.parts if state.get(name) is None and name not in self.missing]
        if absent:
            raise CheckpointError(f"the checkpoint has no {', '.join(absent)}; was it written by director train?")
        for name, part in self.parts.items():
            if state.get(name) is None:
                self.missing[name]()
            else:
                load_into(part, state[name], name)


def checkpoint_state(state: RunState) -> dict[str, Any] | None:
    """What the lead writes as the checkpoint (a collective on several ranks; None on the other ranks)."""
    if not distributed.active():
        return state.state_dict()
    lead = distributed.world().lead
    own = state.state_dict() if lead else state.state_dict(state.local)
    ranks = distributed.gather(None if lead else distributed.to_cpu(own))
    if not lead:
        return None
    own[WORLD] = {"size": len(ranks), "ranks": ranks[1:]}
    return own


def for_rank(saved: dict[str, Any], where: distributed.World, directory: pathlib.Path) -> dict[str, Any]:
    """The parts rank `where.rank` loads from a checkpoint; CheckpointMismatch if another world size wrote it."""
    world = saved.get(WORLD) or {"size": 1, "ranks": []}
    size = int(world["size"])
    if size != where.size:
        how = ("run it without torchrun (or with one process)" if size == 1 else
               f"run it with torchrun on {size} processes in all (nodes x processes per node)")
        raise CheckpointMismatch(
            f"the checkpoints in {directory} were written by a run on {size} process{'es' * (size > 1)}, and this "
            f"one has {where.size}: every process keeps its own replay shard and random streams, so the run "
            f"continues only on {size}; {how}, or train in a new logdir")
    if where.rank == 0:
        return saved
    return {**saved, **world["ranks"][where.rank - 1]}


def restore(state: RunState, checkpoints: CheckpointDir, device: str | torch.device) -> pathlib.Path | None:
    """Loads the newest usable checkpoint into `state`; returns its path, or None when there is none.

    A newer checkpoint that cannot be loaded into `state` is renamed aside (CheckpointDir.load_latest);
    nothing else is written. On several ranks the lead chooses the checkpoint, every rank loads its
    parts from it (the logdir must be on a file system they share), and all fail when one does.
    """
    where = distributed.world()

    def use(saved: dict[str, Any]) -> None:
        state.load_state_dict(for_rank(saved, where, checkpoints.directory))

    def newest() -> pathlib.Path | None:
        found = checkpoints.load_latest(map_location=device, use=use)
        return found[0] if found is not None else None

    path = distributed.from_lead(newest)
    error = None
    if path is not None and not where.lead:
        try:
            if not path.is_file():
                raise CheckpointError(f"rank 0 continues from {path}, which this rank cannot see: the logdir must "
                                      f"be on a file system that every rank shares")
            check_usable(path, load(path, device), use)
        except CheckpointError as failed:
            error = failed
    distributed.raise_if_any(error, f"the ranks cannot all continue from {path}")
    return path


def keep() -> None:
    """For `RunState.add(..., missing=keep)`: a part a checkpoint lacks keeps its fresh value."""


class Attribute:
    """One integer attribute of `owner` as a part."""

    def __init__(self, owner: Any, name: str):
        self.owner, self.name = owner, name

    def state_dict(self) -> int:
        return getattr(self.owner, self.name)

    def load_state_dict(self, state: Any) -> None:
        setattr(self.owner, self.name, int(state))


class TorchRNG:
    """torch's CPU generator."""

    def state_dict(self) -> torch.Tensor:
        return torch.get_rng_state()

    def load_state_dict(self, state: torch.Tensor) -> None:
        torch.set_rng_state(state.cpu())


class CudaRNG:
    """The CUDA generators, with the index of the run's device (`device`; None for a run on the CPU).

    All of them are restored onto as many devices; the run's own generator continues on the device of the
    resumed run, whichever it is and however many there are (`--device cuda:1` after `cuda:0`, another machine).
    """

    def __init__(self, device: str | torch.device | None = None):
        self.device = torch.device(device) if device is not None else None

    def _index(self) -> int | None:
        if self.device is None or self.device.type != "cuda":
            return None
        return self.device.index if self.device.index is not None else torch.cuda.current_device()

    def state_dict(self) -> dict[str, Any] | None:
        if not torch.cuda.is_available():
            return None
        return {"states": torch.cuda.get_rng_state_all(), "device": self._index()}

    def load_state_dict(self, state: dict[str, Any] | list[torch.Tensor]) -> None:
        if not torch.cuda.is_available():
            return
        # Earlier versions saved the list alone, without the device.
        states, used = (state["states"], state["device"]) if isinstance(state, dict) else (state, None)
        if len(states) == torch.cuda.device_count():
            torch.cuda.set_rng_state_all([s.cpu() for s in states])
        index = self._index()
        if used is not None and index is not None and 0 <= int(used) < len(states):
            torch.cuda.set_rng_state(states[int(used)].cpu(), index)


class Saved:
    """A value saved with the run for its readers (the config); loading leaves it alone."""

    def __init__(self, value: Any):
        self.value = value

    def state_dict(self) -> Any:
        return self.value

    def load_state_dict(self, state: Any) -> None:
        pass


class PendingMetrics:
    """Metrics gathered since the last log line: {name: values}, logged as their mean."""

    def __init__(self):
        self.values: dict[str, list] = defaultdict(list)

    def add(self, metrics: dict[str, Any], prefix: str = "") -> None:
        for key, value in metrics.items():
            self.values[prefix + key].append(value)

    def means(self) -> dict[str, float]:
        """The mean of each metric's scalars (NaNs ignored unless all are NaN); empties the buffer."""
        means = {}
        for key, values in self.values.items():
            scalars = [s for s in map(to_scalar, values) if s is not None]
            if scalars:
                means[key] = float(np.nanmean(scalars)) if not all(np.isnan(scalars)) else float("nan")
        self.values.clear()
        return means

    def state_dict(self) -> dict[str, list[float]]:
        return {key: [s for s in map(to_scalar, values) if s is not None] for key, values in self.values.items()}

    def take(self) -> dict[str, list[float]]:
        """The scalars gathered so far (as `state_dict`), emptying the buffer: what a rank sends to the lead."""
        scalars = self.state_dict()
        self.values.clear()
        return scalars

    def extend(self, scalars: dict[str, list[float]]) -> None:
        """Adds the scalars another rank took."""
        for key, values in scalars.items():
            self.values[key].extend(values)

    def load_state_dict(self, state: dict[str, list[float]]) -> None:
        self.values = defaultdict(list, {k: list(v) for k, v in state.items()})
