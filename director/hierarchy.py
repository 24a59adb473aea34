"""Director (spec §3): a manager that picks goals every K steps and a worker that reaches them.

The manager chooses a code z of the goal autoencoder every K = 8 steps from
the current model state; the decoded goal (a deter vector) conditions the
worker until the next choice. Both learn from one imagined rollout of H = 16
steps: the worker on `split_traj` (two K-step segments, goal reward), the
manager on `abstract_traj` (3 abstract states, extrinsic + exploration reward).

Trajectories are time-major, `[H+1, N, ...]` (see actor_critic.py).
"""

from __future__ import annotations

from typing import Any

import torch

from director.actor_critic import ImagActorCritic, cumulative_weight
from director.agent import LatentAgent
from director.config import ConfigError
from director.goal_autoencoder import GoalAutoencoder
from director.goal_rewards import STEPWISE, goal_reward, resolve
from director.world_model import WorldModel, imagine

REWARDS = ("extr", "expl", "goal")


def split_traj(traj: dict[str, torch.Tensor], k: int, discount: float) -> dict[str, torch.Tensor]:
    """Worker view (spec §3.5): [L+1, N] -> [K+1, (L/K)·N] overlapping K-step segments.

    Segment j covers states K·j .. K·j+K (index K is shared by neighbours);
    segments are stacked segment-major on the batch axis. Rewards get a leading
    zero before cutting, then drop it, so each segment keeps the K rewards for
    arriving at K·j+1 .. K·j+K. The last goal of each segment is replaced by
    its first, so the bootstrap value is evaluated with the goal the worker
    followed. The weight restarts at each segment's first cont (quirk).
    """
    steps = traj["action"].shape[0] - 1
    if steps % k:
        raise ValueError(f"imagined trajectory of {steps} steps does not split into segments of {k}")
    segments = steps // k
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
    """Manager view (spec §3.6): [L+1, N] -> [L/K+1, N] states s_0, s_K, ..., s_L.

    The action is the skill; reward R_j = (1/K)·Σ_i w_{j,i}·r_{Kj+i} with
    w_{j,i} = Π_{m<=i} cont_{Kj+m} (an average, restarting each segment);
    cont_j = Π of the segment's continuations; one manager step is discounted
    once by γ.
    """
    steps = traj["action"].shape[0] - 1
    if steps % k:
        raise ValueError(f"imagined trajectory of {steps} steps does not split into segments of {k}")
    segments, n = steps // k, traj["cont"].shape[1]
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


def code_usage(skill: torch.Tensor) -> torch.Tensor:
    """Entropy (nats) of the codes chosen across the batch, averaged over latents: skill [N, L, C]."""
    freq = skill.float().mean(0)  # [L, C]
    return -(freq * torch.log(freq.clamp(min=1e-12))).sum(-1).mean()


class Director(LatentAgent):
    def __init__(self, config, obs_space, act_space):
        super().__init__(config, obs_space, act_space)
        self.wm = WorldModel(config, obs_space, act_space.shape[0])
        deter, feat = config.rssm.deter, self.wm.rssm.feat_dim
        self.goal_name = resolve(config.goal_reward)
        self.env_k, self.imag_k = config.env_skill_duration, config.train_skill_duration
        self.horizon = config.imag_horizon
        if self.horizon % self.imag_k:
            raise ValueError(f"imag_horizon {self.horizon} must be a multiple of train_skill_duration {self.imag_k}")
        self.discount, self.imag_discount = config.discount, config.imag_discount
        self.reset_clock, self.greedy_manager = config.reset_goal_clock, config.greedy_manager
        self.use_ae, self.delta = config.goal_autoencoder, config.manager_delta
        # The reference's alternatives to these two (training the autoencoder on imagined states, a
        # disagreement ensemble as the exploration reward) are not implemented; refuse rather than ignore.
        for key, supported in (("vae_replay", True), ("expl_rew", "adver")):
            if config[key] != supported:
                raise ConfigError(f"{key}: only {supported!r} is implemented (the reference's default), "
                                  f"got {config[key]!r}")
        self.manager_rews = {k: config.manager_rews[k] for k in REWARDS}
        self.worker_rews = {k: config.worker_rews[k] for k in REWARDS}
        # Without the autoencoder's codes (appendix B ablation) the autoencoder is still trained, as
        # the source of the exploration reward; the manager then emits goals in (-1, 1)^D directly.
        self.goal_ae = GoalAutoencoder(config, deter)
        self.skill_shape = tuple(config.skill_shape) if self.use_ae else (deter,)
        self.manager = ImagActorCritic(config, feat, ["deter", "stoch"], self.skill_shape, self.use_ae,
                                       self.manager_rews, "reinforce", config.manager_actent)
        grad = config.actor_grad_disc if act_space.discrete else config.actor_grad_cont
        inputs = list(config.worker_inputs)
        worker_dim = sum({"deter": deter, "stoch": feat - deter, "goal": deter, "delta": deter}[k] for k in inputs)
        self.worker = ImagActorCritic(config, worker_dim, inputs, act_space.shape, act_space.discrete,
                                      self.worker_rews, grad)
        self.has_image = bool(self.wm.decoder.cnn_keys)

    # --- the hierarchical policy (spec §3.2) ------------------------------
    def initial_carry(self, n: int) -> dict[str, torch.Tensor]:
        deter = self.config.rssm.deter
        carry = {"step": torch.zeros(n, dtype=torch.int64, device=self.device),
                 "skill": torch.zeros(n, *self.skill_shape, device=self.device),
                 "goal": torch.zeros(n, deter, device=self.device)}
        if self.has_image:
            shape = self.wm.decoder.shapes[self.wm.decoder.cnn_keys[0]]
            carry["goal_image"] = torch.zeros(n, *shape, device=self.device)
        return carry

    def _propose(self, latent, sample: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
        """Manager code (or direct goal) and the decoded goal at `latent`."""
        dist = self.manager.policy(latent)
        skill = dist.sample() if sample else dist.mode()
        goal = self.goal_ae.decode(skill) if self.use_ae else skill
        if self.delta:
            goal = latent["deter"].float() + goal
        return skill.detach(), goal.detach()

    def _worker_state(self, latent, goal) -> dict[str, torch.Tensor]:
        return {"deter": latent["deter"], "stoch": latent["stoch"], "goal": goal.to(latent["deter"].dtype),
                "delta": (goal - latent["deter"]).to(latent["deter"].dtype)}

    def goal_image(self, goal: torch.Tensor) -> torch.Tensor:
        """Decoded image of the model state {deter: goal, stoch: get_stoch(goal)} in [0, 1]."""
        goal = goal.to(self.wm.rssm.initial.dtype)
        return self.wm.decode_image({"deter": goal, "stoch": self.wm.rssm.get_stoch(goal)})

    def act(self, latent, carry, is_first, mode: str):
        step = carry["step"]
        if self.reset_clock:  # each env's goal clock restarts with its episode (docs/configs.md)
            step = torch.where(is_first.bool(), torch.zeros_like(step), step)
        update = step % self.env_k == 0
        carry = dict(carry)
        if bool(update.any()):
            greedy = self.greedy_manager and mode == "eval"
            skill, goal = self._propose(latent, sample=not greedy)
            mask = update.reshape(-1, *([1] * (skill.ndim - 1)))
            carry["skill"] = torch.where(mask, skill.float(), carry["skill"])
            carry["goal"] = torch.where(update[:, None], goal.float(), carry["goal"])
            if self.has_image:
                image = self.goal_image(carry["goal"]).float()
                carry["goal_image"] = torch.where(update[:, None, None, None], image, carry["goal_image"])
        dist = self.worker.policy(self._worker_state(latent, carry["goal"]))
        action = dist.mode() if mode == "eval" else dist.sample()
        carry["step"] = step + 1
        outputs = {"action": action}
        if self.has_image:
            outputs["log_goal"] = carry["goal_image"]
        return outputs, carry

    # --- training (spec §3.8) ---------------------------------------------
    def imagine_carry(self, start, is_terminal) -> dict[str, torch.Tensor]:
        """Rolls the hierarchy out for H steps from N starts; goals switch at t = 0, K, 2K."""
        n = is_terminal.shape[0]
        carry = {"skill": None, "goal": None}
        t = 0

        def policy(state):
            nonlocal t
            if t % self.imag_k == 0:  # every imagined trajectory shares the clock
                carry["skill"], carry["goal"] = self._propose(state)
            t += 1
            dist = self.worker.policy(self._worker_state(state, carry["goal"]))
            return dist.rsample(), {"skill": carry["skill"].float(), "goal": carry["goal"].float(),
                                    "step": torch.full((n,), t, device=self.device)}

        return imagine(self.wm, policy, start, is_terminal, self.horizon, self.imag_discount)

    def _rewards(self, traj) -> dict[str, torch.Tensor]:
        """reward_extr / reward_expl / reward_goal [H, N] for arriving at s_1 .. s_H (spec §3.4)."""
        needed = {k for k in REWARDS if self.manager_rews[k] or self.worker_rews[k]} | {"goal"}
        rewards = {}
        if "extr" in needed:
            reward = self.wm.predict({k: traj[k][1:] for k in ("deter", "stoch")}, "reward")
            rewards["reward_extr"] = reward.float()
        if "expl" in needed:
            rewards["reward_expl"] = self.goal_ae.expl_reward(traj["deter"][1:])
        skill = traj["skill"] if self.use_ae else None
        rewards["reward_goal"] = goal_reward(self.goal_name, traj["goal"], traj["deter"], skill, self.goal_ae)
        return rewards

    def train_behavior(self, post, data) -> dict[str, Any]:
        start = {k: v.reshape(-1, *v.shape[2:]) for k, v in post.items()}  # [B*T, ...]
        is_terminal = data["is_terminal"].reshape(-1)
        metrics = self.goal_ae.train_step(start["deter"], self.autocast)  # spec §2, before the policies
        backprop = self.worker.grad == "backprop"
        with self.autocast(), torch.set_grad_enabled(backprop):
            traj = self.imagine_carry(start, is_terminal)
            traj.update(self._rewards(traj))
        traj = {k: v.float() if v.is_floating_point() else v for k, v in traj.items()}
        # Before split_traj, as the reference: a segment's bootstrap entry keeps goal_K − deter_K with the
        # next goal, while its `goal` is swapped back to the segment's own.
        traj["delta"] = traj["goal"] - traj["deter"]
        with self.autocast():
            wtraj = split_traj(traj, self.imag_k, self.discount)
            metrics.update({f"worker_{k}": v for k, v in self.worker.update(wtraj).items()})
            mtraj = abstract_traj({k: v.detach() for k, v in traj.items()}, self.imag_k, self.discount)
            metrics.update({f"manager_{k}": v for k, v in self.manager.update(mtraj).items()})
        goal_rew = traj["reward_goal"].detach()
        metrics["success_manager"] = (goal_rew[-1] > 0.7).float().mean()
        if self.goal_name in STEPWISE:
            # Reaching the goal a segment pursued, at the segment's end (before the next goal is drawn).
            ends = list(range(self.imag_k, self.horizon + 1, self.imag_k))
            pursued = traj["goal"][[e - 1 for e in ends]].detach()
            reached = STEPWISE[self.goal_name](pursued, traj["deter"][ends].detach())
            metrics["goal_reach_rate"] = (reached > 0.7).float().mean()
        if self.use_ae:
            metrics["code_usage"] = code_usage(traj["skill"][0])
        for key in ("extr", "expl", "goal"):
            if f"reward_{key}" in traj:
                metrics[f"reward_{key}_mean"] = traj[f"reward_{key}"].detach().mean()
        return metrics

    # --- report (spec §3.9) -----------------------------------------------
    @torch.no_grad()
    def report(self, batch) -> dict[str, Any]:
        data = self.preprocess(batch)
        metrics = self.wm.report(data, self.autocast)
        if not self.has_image:
            return metrics
        n = min(6, data["is_first"].shape[0])
        sub = {k: v[:n] for k, v in data.items()}
        with self.autocast():
            embed = self.wm.encoder(sub)
            context = min(5, sub["is_first"].shape[1])
            post, _ = self.wm.rssm.observe(embed[:, :context], sub["action"][:, :context],
                                           sub["is_first"][:, :context])
            start = {k: v[:, -1] for k, v in post.items()}
            proposals = {"manager": lambda: self._propose(start)[1]}
            if self.use_ae:
                proposals["prior"] = lambda: self.goal_ae.decode(self.goal_ae.prior((n,)).sample())
                proposals["replay"] = lambda: self.goal_ae.decode(
                    self.goal_ae.encode(post["deter"][torch.randperm(n, device=self.device), -1]).sample())
            for name, propose in proposals.items():
                goal = propose().float()
                video = self._goal_video(start, goal)
                metrics[f"task_impl_{name}_image"] = video
                if name == "manager":
                    metrics["goal_strip"] = _strip(video)
        return metrics

    def _goal_video(self, start, goal) -> Any:
        """Rows [start; goal; worker rollout] for 1 + worker_report_horizon frames, samples on width."""
        state, frames = dict(start), []
        for _ in range(self.config.worker_report_horizon):
            action = self.worker.policy(self._worker_state(state, goal)).sample()
            state = self.wm.rssm.img_step(state, action)
            frames.append(state)
        rollout = {k: torch.stack([start[k]] + [f[k] for f in frames], 1) for k in ("deter", "stoch")}
        roll = self.wm.decode_image(rollout).float()  # [n, F, H, W, C]
        first = roll[:, :1].expand_as(roll)
        target = self.goal_image(goal).float()[:, None].expand_as(roll)
        video = torch.cat([first, target, roll], 2)  # [n, F, 3H, W, C]
        video = video.permute(1, 2, 0, 3, 4).reshape(video.shape[1], video.shape[2], -1, video.shape[-1])
        return (video.clamp(0, 1) * 255).to(torch.uint8).cpu().numpy()


def _strip(video) -> Any:
    """A PNG-friendly summary of a goal video: frames 0, 8, 16, 32, 64 side by side."""
    import numpy as np
    picks = [i for i in (0, 8, 16, 32, 64) if i < len(video)]
    return np.concatenate([video[i] for i in picks], axis=1)
