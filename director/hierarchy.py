"""Director: a manager that picks goals every K steps and a worker that reaches them (docs/algorithm.md).

The manager chooses a skill z, a code of the goal autoencoder, every K = 8 steps from the current
model state; the decoded goal (a deter vector) conditions the worker until the next choice. Both
learn from one imagined rollout of H = 16 steps: the worker on the split trajectory (two K-step
segments, goal reward), the manager on the abstract trajectory (3 abstract states, extrinsic and
exploration rewards). Trajectories are time-major, `[H+1, N, ...]` (director/trajectory.py).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from director.actor_critic import ImagActorCritic
from director.agent import LatentAgent
from director.config import ConfigError
from director.goal_autoencoder import GoalAutoencoder
from director.goal_rewards import SKILL_REWARDS, STEPWISE, goal_reward, resolve
from director.trajectory import abstract_traj, split_traj
from director.world_model import WorldModel, imagine

REWARDS = ("extr", "expl", "goal")
SUCCESS = 0.7  # a goal reward above this counts as reaching the goal (diagnostics only)


def skill_usage(skill: torch.Tensor) -> torch.Tensor:
    """Entropy (nats) of the skills chosen across the batch, averaged over latents: skill [N, L, C]."""
    freq = skill.float().mean(0)  # [L, C]
    return -(freq * torch.log(freq.clamp(min=1e-12))).sum(-1).mean()


class Director(LatentAgent):
    def __init__(self, config, obs_space, act_space, device):
        super().__init__(config, obs_space, act_space, device)
        self.wm = self.own("wm", WorldModel(config, obs_space, act_space.shape[0]))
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
        # Without the autoencoder's skills (appendix B ablation) the autoencoder is still trained, as
        # the source of the exploration reward; the manager then emits goals in (-1, 1)^D directly.
        if self.goal_name in SKILL_REWARDS and not self.use_ae:
            raise ValueError(f"goal_reward '{self.goal_name}' compares the manager's skill with the goal "
                             "autoencoder's code of the goal, and goal_autoencoder: false has no skills")
        self.goal_ae = self.own("goal_ae", GoalAutoencoder(config, deter))
        self.skill_shape = tuple(config.skill_shape) if self.use_ae else (deter,)
        self.manager = self.own("manager", ImagActorCritic(
            config, in_dim=feat, inputs=["deter", "stoch"], act_shape=self.skill_shape, discrete=self.use_ae,
            scales=self.manager_rews, grad="reinforce", actent_target=config.manager_actent))
        inputs = list(config.worker_inputs)
        sizes = {"deter": deter, "stoch": feat - deter, "goal": deter, "delta": deter}
        if not inputs or any(k not in sizes for k in inputs):
            raise ValueError(f"worker_inputs {inputs} must name one or more of {', '.join(sizes)}")
        self.worker = self.own("worker", ImagActorCritic(
            config, in_dim=sum(sizes[k] for k in inputs), inputs=inputs, act_shape=act_space.shape,
            discrete=act_space.discrete, scales=self.worker_rews,
            grad=config.actor_grad_disc if act_space.discrete else config.actor_grad_cont))
        self.has_image = bool(self.wm.decoder.cnn_keys)
        self.nets.to(self.device)

    # --- acting (Algorithm 1, lines 3-7; algorithm.md §3) -----------------
    def initial_carry(self, n: int) -> dict[str, torch.Tensor]:
        """Per env: the goal clock `step` (on the host), the current skill and goal."""
        return {"step": torch.zeros(n, dtype=torch.int64),
                "skill": torch.zeros(n, *self.skill_shape, device=self.device),
                "goal": torch.zeros(n, self.config.rssm.deter, device=self.device)}

    def act(self, latent, carry, is_first, mode: str, video: bool):
        step = carry["step"].cpu()  # a no-op, except for a carry restored from an older checkpoint
        if self.reset_clock:  # each env's goal clock restarts with its episode (docs/configs.md)
            step = torch.where(is_first, torch.zeros_like(step), step)
        due = step % self.env_k == 0  # [N] bool, on the host: deciding needs no device sync
        carry = dict(carry)
        if due.any():
            skill, goal = self._propose(latent, sample=not (self.greedy_manager and mode == "eval"))
            due = due.to(self.device)
            carry["skill"] = torch.where(due.reshape(-1, *([1] * (skill.ndim - 1))), skill.float(), carry["skill"])
            carry["goal"] = torch.where(due[:, None], goal.float(), carry["goal"])
        dist = self.worker.policy(self._worker_state(latent, carry["goal"]))
        outputs = {"action": dist.mode() if mode == "eval" else dist.sample()}
        if video and self.has_image:
            outputs["log_goal"] = self.goal_image(carry["goal"]).float()
        carry["step"] = step + 1
        return outputs, carry

    def _propose(self, latent, sample: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
        """The manager's skill (or direct goal) at `latent` and the goal it decodes to."""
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

    # --- learning (Algorithm 1, lines 13-19; algorithm.md §8) -------------
    def update_behavior(self, post, data) -> dict[str, Any]:
        """Goal autoencoder, imagination, rewards, worker, manager, diagnostics, in this order."""
        start = {k: v.reshape(-1, *v.shape[2:]) for k, v in post.items()}  # [B*T, ...]
        metrics = self.goal_ae.train_step(start["deter"], self.autocast)  # eq. 4, before the policies
        traj = self.imagine(start, data["is_terminal"].reshape(-1))
        metrics.update(self.update_worker(traj))
        metrics.update(self.update_manager(traj))
        metrics.update(self.diagnostics(traj))
        return metrics

    def imagine(self, start, is_terminal) -> dict[str, torch.Tensor]:
        """H steps of the hierarchy from N starts, with their rewards (algorithm.md §4, §5).

        The manager proposes at t = 0, K, 2K, ...; the worker's actions keep their
        reparameterised gradient when it learns by backpropagation.
        """
        goal = {}

        def policy(state, t):
            if t % self.imag_k == 0:
                goal["skill"], goal["goal"] = self._propose(state)
            action = self.worker.policy(self._worker_state(state, goal["goal"])).rsample()
            return action, {"skill": goal["skill"].float(), "goal": goal["goal"].float()}

        with self.autocast(), torch.set_grad_enabled(self.worker.grad == "backprop"):
            traj = imagine(self.wm, policy, start, is_terminal, self.horizon, self.imag_discount)
            traj.update(self.rewards(traj))
        return {k: v.float() if v.is_floating_point() else v for k, v in traj.items()}

    def rewards(self, traj) -> dict[str, torch.Tensor]:
        """reward_extr (head), reward_expl (eq. 6), reward_goal (eq. 8), [H, N] for arriving at s_1 .. s_H."""
        needed = {k for k in REWARDS if self.manager_rews[k] or self.worker_rews[k]}
        rewards = {}
        if "extr" in needed:
            reward = self.wm.predict({k: traj[k][1:] for k in ("deter", "stoch")}, "reward")
            rewards["reward_extr"] = reward.float()
        if "expl" in needed:
            rewards["reward_expl"] = self.goal_ae.expl_reward(traj["deter"][1:])
        skill = traj["skill"] if self.use_ae else None
        rewards["reward_goal"] = goal_reward(self.goal_name, traj["goal"], traj["deter"], skill, self.goal_ae)
        return rewards

    def update_worker(self, traj) -> dict[str, torch.Tensor]:
        """Eqs. 10-12 for the worker on the split trajectory: K-step segments, each with one goal."""
        # `delta` before split_traj, as the reference: a segment's bootstrap entry keeps goal_K − deter_K
        # with the next goal, while its `goal` is swapped back to the segment's own.
        traj = {**traj, "delta": traj["goal"] - traj["deter"]}
        with self.autocast():
            wtraj = split_traj(traj, self.imag_k, self.discount)
            return {f"worker_{k}": v for k, v in self.worker.update(wtraj).items()}

    def update_manager(self, traj) -> dict[str, torch.Tensor]:
        """Eqs. 10-12 for the manager on the abstract trajectory: one step per K, skills as actions."""
        with self.autocast():
            mtraj = abstract_traj({k: v.detach() for k, v in traj.items()}, self.imag_k, self.discount)
            return {f"manager_{k}": v for k, v in self.manager.update(mtraj).items()}

    @torch.no_grad()
    def diagnostics(self, traj) -> dict[str, torch.Tensor]:
        """How near new goals lie to their state, how often pursued goals are reached, skills in use, reward means."""
        # With H a multiple of K the goal at s_H was just drawn there: how close new goals lie to their state.
        metrics = {"success_manager": (traj["reward_goal"][-1] > SUCCESS).float().mean()}
        if self.goal_name in STEPWISE:
            # Reaching the goal a segment pursued, at the segment's end (before the next goal is drawn).
            ends = list(range(self.imag_k, self.horizon + 1, self.imag_k))
            pursued = traj["goal"][[e - 1 for e in ends]]
            reached = STEPWISE[self.goal_name](pursued, traj["deter"][ends])
            metrics["goal_reach_rate"] = (reached > SUCCESS).float().mean()
        if self.use_ae:
            metrics["skill_usage"] = skill_usage(traj["skill"][0])
        for key in REWARDS:
            if f"reward_{key}" in traj:
                metrics[f"reward_{key}_mean"] = traj[f"reward_{key}"].mean()
        return metrics

    # --- report (algorithm.md §3) -----------------------------------------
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

    def _goal_video(self, start, goal) -> np.ndarray:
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


def _strip(video: np.ndarray) -> np.ndarray:
    """A PNG-friendly summary of a goal video: frames 0, 8, 16, 32, 64 side by side."""
    picks = [i for i in (0, 8, 16, 32, 64) if i < len(video)]
    return np.concatenate([video[i] for i in picks], axis=1)
