"""Imagined trajectories and the two views the hierarchy learns from (docs/algorithm.md §4, §6).

A trajectory is a time-major dict: states `deter [L+1, N, D]`, `stoch [L+1, N, S, C]`, `logit`,
`action [L+1, N, ...]` (the action taken at each state), `cont [L+1, N]`, `weight [L+1, N]`, the
policy's extras (Director: `skill`, `goal`) and one `reward_<name> [L, N]` per reward, where
`reward_<name>[t]` is the reward for the transition s_t -> s_{t+1}.

`split_traj` cuts it into the worker's K-step segments, `abstract_traj` keeps every K-th state for
the manager; docs/algorithm.md §6 works through both index by index.
"""

from __future__ import annotations

import torch


def cumulative_weight(cont: torch.Tensor, discount: float) -> torch.Tensor:
    """weight_t = Π_{i<=t} (γ·cont_i) / γ over the time axis 0, so weight_0 = cont_0."""
    return torch.cumprod(discount * cont, 0) / discount


def _segments(traj: dict[str, torch.Tensor], k: int) -> int:
    steps = traj["action"].shape[0] - 1
    if steps % k:
        raise ValueError(f"imagined trajectory of {steps} steps does not split into segments of {k}")
    return steps // k


def split_traj(traj: dict[str, torch.Tensor], k: int, discount: float) -> dict[str, torch.Tensor]:
    """Worker view: [L+1, N] -> [K+1, (L/K)·N] overlapping K-step segments.

    Segment j covers states K·j .. K·j+K (index K·j+K is shared with the next segment);
    segments are stacked segment-major on the batch axis. Rewards get a leading zero
    before cutting, then drop it, so each segment keeps the K rewards for arriving at
    K·j+1 .. K·j+K. The last goal of each segment is replaced by its first, so the
    bootstrap value is evaluated with the goal the worker followed. The weight restarts
    at each segment's first cont (a quirk of the reference, algorithm.md §10).
    """
    segments = _segments(traj, k)
    out = {}
    for key, value in traj.items():
        reward = key.startswith("reward_")
        if reward:
            value = torch.cat([torch.zeros_like(value[:1]), value], 0)
        windows = torch.stack([value[j * k: j * k + k + 1] for j in range(segments)], 1)  # [K+1, S, N, ...]
        value = windows.reshape(k + 1, segments * value.shape[1], *value.shape[2:])
        out[key] = value[1:] if reward else value
    if "goal" in out:
        out["goal"] = torch.cat([out["goal"][:-1], out["goal"][:1]], 0)
    out["weight"] = cumulative_weight(out["cont"], discount)
    return out


def abstract_traj(traj: dict[str, torch.Tensor], k: int, discount: float) -> dict[str, torch.Tensor]:
    """Manager view: [L+1, N] -> [L/K+1, N] states s_0, s_K, ..., s_L.

    The action is the skill; reward R_j = (1/K)·Σ_i w_{j,i}·r_{Kj+i} with
    w_{j,i} = Π_{m<=i} cont_{Kj+m} (an average, restarting each segment);
    cont_j = Π of the segment's continuations; one manager step is discounted
    once by γ.
    """
    segments, n = _segments(traj, k), traj["cont"].shape[1]
    cont = traj["cont"]
    weights = torch.cumprod(cont[:-1].reshape(segments, k, n), 1)  # [S, K, N]
    out = {}
    for key, value in traj.items():
        if key.startswith("reward_"):
            out[key] = (weights * value.reshape(segments, k, n)).mean(1)
        elif key not in ("cont", "weight", "action"):
            out[key] = value[::k]
    out["action"] = traj["skill"][::k]
    out["cont"] = torch.cat([cont[:1], cont[1:].reshape(segments, k, n).prod(1)], 0)
    out["weight"] = cumulative_weight(out["cont"], discount)
    return out
