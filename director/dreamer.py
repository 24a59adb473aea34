"""The flat Dreamer baseline: the world model plus one actor-critic on extrinsic reward.

It shares every piece with Director except the hierarchy: the same world model,
imagination from every posterior state of the batch, and the same actor-critic
(docs/algorithm.md §7) with a single `extr` critic on the reward head's predictions.
"""

from __future__ import annotations

import torch

from director.actor_critic import ImagActorCritic
from director.agent import LatentAgent
from director.world_model import WorldModel, imagine


class Dreamer(LatentAgent):
    def __init__(self, config, obs_space, act_space, device):
        super().__init__(config, obs_space, act_space, device)
        self.wm = self.own("wm", WorldModel(config, obs_space, act_space.shape[0]))
        grad = config.actor_grad_disc if act_space.discrete else config.actor_grad_cont
        self.ac = self.own("ac", ImagActorCritic(
            config, in_dim=self.wm.rssm.feat_dim, inputs=["deter", "stoch"], act_shape=act_space.shape,
            discrete=act_space.discrete, scales={"extr": 1.0}, grad=grad))
        self.horizon = config.imag_horizon
        self.imag_discount = config.imag_discount
        self.nets.to(self.device)

    def initial_carry(self, n: int):
        return None

    def act(self, latent, carry, is_first, mode: str, video: bool):
        dist = self.ac.policy(latent)
        action = dist.mode() if mode == "eval" else dist.sample()
        return {"action": action}, carry

    def update_behavior(self, post, data) -> dict[str, torch.Tensor]:
        start = {k: v.reshape(-1, *v.shape[2:]) for k, v in post.items()}  # [B*T, ...]
        is_terminal = data["is_terminal"].reshape(-1)

        def policy(state, t):
            return self.ac.policy(state).rsample(), {}

        backprop = self.ac.grad == "backprop"
        with self.autocast(), torch.set_grad_enabled(backprop):
            traj = imagine(self.wm, policy, start, is_terminal, self.horizon, self.imag_discount)
            reward = self.wm.predict({k: traj[k][1:] for k in ("deter", "stoch")}, "reward")
        traj["reward_extr"] = reward.float()
        traj = {k: v.float() if v.is_floating_point() else v for k, v in traj.items()}
        with self.autocast():
            return self.ac.update(traj)
