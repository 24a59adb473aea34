"""The agent interface shared by the random, Dreamer and Director agents.

    policy(obs, state, mode) -> (outputs, state)
        obs: dict of numpy arrays [N, ...] (the driver's latest observations of
        N envs, with `is_first` marking episode starts); outputs['action'] is
        [N, A] (one-hot rows for discrete spaces, [-1, 1] for boxes); other
        outputs are `log_*` arrays for visualisation (e.g. `log_goal` images).
        mode: 'train' (sample), 'eval' (mode actions).
    train(batch) -> metrics        batch: dict of numpy arrays [B, T, ...]
    report(batch) -> metrics       scalars, images [H, W, C] and videos [T, H, W, C]
    state_dict() / load_state_dict(state)
"""

from __future__ import annotations

import contextlib
from typing import Any

import numpy as np
import torch
from torch import nn

from director.config import ConfigError
from director.hardware import resolve_precision
from director.optim import Optimizer
from director.run.driver import ActionSpace

AGENTS = ("director", "dreamer", "random")


class RandomAgent:
    """Uniform random actions; fills the replay and is the floor of every curve."""

    def __init__(self, act_space: ActionSpace, seed: int = 0):
        self.act_space = act_space
        self.rng = np.random.default_rng(seed)

    def policy(self, obs: dict[str, np.ndarray], state: Any = None, mode: str = "train"):
        n = len(obs["is_first"])
        return {"action": self.act_space.sample(n, self.rng)}, state

    def train(self, batch: dict[str, np.ndarray]) -> dict[str, Any]:
        return {}

    def report(self, batch: dict[str, np.ndarray]) -> dict[str, Any]:
        return {}

    def state_dict(self) -> dict[str, Any]:
        return {"rng": self.rng.bit_generator.state}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.rng.bit_generator.state = state["rng"]


class LatentAgent(nn.Module):
    """What the Dreamer and Director agents share: the world model, acting, state, precision.

    Subclasses build `self.wm` (a WorldModel) and implement `initial_carry(n)`,
    `act(latent, carry, is_first, mode) -> (outputs, carry)` and
    `train_behavior(post, data) -> metrics`.
    """

    def __init__(self, config, obs_space, act_space: ActionSpace):
        super().__init__()
        from director.run.train import resolve_device
        self.config = config
        self.obs_space, self.act_space = obs_space, act_space
        self.device = resolve_device(config.device)
        self.precision, self.precision_reason = resolve_precision(config.precision, self.device)

    def autocast(self):
        if self.precision == "bf16":
            return torch.autocast(self.device.type, dtype=torch.bfloat16)
        return contextlib.nullcontext()

    def preprocess(self, batch: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
        from director.world_model import preprocess
        return preprocess(batch, self.device)

    @torch.no_grad()
    def policy(self, obs: dict[str, np.ndarray], state: Any = None, mode: str = "train"):
        data = self.preprocess(obs)
        n = data["is_first"].shape[0]
        if state is None:
            latent = self.wm.rssm.initial_state(n)
            prev_action = torch.zeros(n, *self.act_space.shape, device=self.device)
            carry = self.initial_carry(n)
        else:
            latent, prev_action, carry = state
        with self.autocast():
            embed = self.wm.encoder(data)
            latent = self.wm.rssm.obs_step(latent, prev_action, embed, data["is_first"])
            outputs, carry = self.act(latent, carry, data["is_first"], mode)
        action = outputs["action"].float()
        numpy = {k: v.float().cpu().numpy() for k, v in outputs.items()}
        return numpy, (latent, action, carry)

    def train(self, batch: dict[str, np.ndarray] | bool = True) -> dict[str, Any]:
        if isinstance(batch, bool):  # nn.Module.train(mode)
            return super().train(batch)
        data = self.preprocess(batch)
        post, metrics = self.wm.train_step(data, self.autocast)
        metrics.update(self.train_behavior(post, data))
        return metrics

    def report(self, batch: dict[str, np.ndarray]) -> dict[str, Any]:
        data = self.preprocess(batch)
        return self.wm.report(data, self.autocast)

    def optimizers(self) -> dict[str, Any]:
        """Every optimiser of the agent, keyed by its module path."""
        return {name or "agent": module.opt for name, module in self.named_modules()
                if isinstance(getattr(module, "opt", None), Optimizer)}

    def state_dict(self, *args, **kwargs) -> dict[str, Any]:
        if args or kwargs:
            return super().state_dict(*args, **kwargs)
        return {"modules": super().state_dict(),
                "optimizers": {k: v.state_dict() for k, v in self.optimizers().items()}}

    def load_state_dict(self, state: dict[str, Any], strict: bool = True):
        super().load_state_dict(state["modules"], strict=strict)
        optimizers = self.optimizers()
        if set(optimizers) != set(state["optimizers"]):
            raise KeyError(f"optimizers differ: checkpoint has {sorted(state['optimizers'])}, "
                           f"agent has {sorted(optimizers)}")
        for name, opt in optimizers.items():
            opt.load_state_dict(state["optimizers"][name])

    def diverged(self, limit: int) -> str | None:
        """The name of a module whose loss was non-finite `limit` times in a row."""
        for name, opt in self.optimizers().items():
            if opt.skipped >= limit:
                return name
        return None


def make_agent(config, obs_space, act_space: ActionSpace):
    """Builds the agent named by `config.agent`.

    A config value the networks cannot be built from (an unknown name, a shape that does not fit the
    observations) raises ConfigError with the builder's message, which the CLI prints without a traceback.
    """
    from director.run.train import resolve_device
    name = config.agent
    if name == "random":
        return RandomAgent(act_space, config.seed)
    if name not in AGENTS:
        raise ConfigError(f"unknown agent '{name}'; known: {', '.join(AGENTS)}")
    try:
        if name == "dreamer":
            from director.dreamer import Dreamer
            agent = Dreamer(config, obs_space, act_space)
        else:
            from director.hierarchy import Director
            agent = Director(config, obs_space, act_space)
    except ConfigError:
        raise
    except (ValueError, KeyError) as error:
        message = error.args[0] if isinstance(error, KeyError) and error.args else str(error)
        raise ConfigError(f"cannot build the {name} agent from this config: {message}") from error
    return agent.to(resolve_device(config.device))
