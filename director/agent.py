"""The interface every agent implements, the random agent, and what Dreamer and Director share.

Batches are numpy dicts `[B, T, ...]` in the replay's layout; observations are numpy dicts `[N, ...]`
of the driver's latest step of N envs, with `is_first` marking episode starts.
"""

from __future__ import annotations

import contextlib
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch
from torch import nn

from director import nets
from director.dists import symlog
from director.hardware import resolve_precision
from director.optim import Optimizer
from director.spaces import ActionSpace
from director.world_model import preprocess

# Reward transforms applied to every batch and observation (config `transform_rewards`).
REWARD_TRANSFORMS = {"off": None, "sign": torch.sign, "tanh": torch.tanh, "symlog": symlog}


@runtime_checkable
class Agent(Protocol):
    """What the training loop, `director eval` and `director bench` use of an agent."""

    def policy(self, obs: dict[str, np.ndarray], state: Any = None, mode: str = "train", video: bool = False
               ) -> tuple[dict[str, np.ndarray], Any]:
        """Actions for N envs: outputs['action'] [N, A] (one-hot rows for discrete spaces, [-1, 1] for
        boxes) and the next policy state. mode 'train' samples, 'eval' takes modes. With `video` the
        outputs also hold `log_<name>` images [N, H, W, C] in [0, 1] to show next to the frames."""

    def update(self, batch: dict[str, np.ndarray]) -> dict[str, Any]:
        """One training step on a replay batch; returns metrics (tensors or numbers)."""

    def report(self, batch: dict[str, np.ndarray]) -> dict[str, Any]:
        """Metrics, images [H, W, C] and videos [T, H, W, C] about a batch; changes nothing."""

    def optimizers(self) -> dict[str, Optimizer]:
        """Every optimiser by its module path; an agent without any has nothing to learn."""

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue: weights, optimiser moments, counters, generators."""

    def load_state_dict(self, state: dict[str, Any]) -> None: ...


class RandomAgent:
    """Uniform random actions; fills the replay and is the floor of every curve."""

    def __init__(self, act_space: ActionSpace, seed: int = 0):
        self.act_space = act_space
        self.seed = seed
        self.rng = np.random.default_rng(seed)

    def reseed(self, *tag: int) -> None:
        """Starts a new action stream from the seed and `tag`."""
        self.rng = np.random.default_rng([self.seed, *tag])

    def policy(self, obs: dict[str, np.ndarray], state: Any = None, mode: str = "train", video: bool = False):
        n = len(obs["is_first"])
        return {"action": self.act_space.sample(n, self.rng)}, state

    def update(self, batch: dict[str, np.ndarray]) -> dict[str, Any]:
        return {}

    def report(self, batch: dict[str, np.ndarray]) -> dict[str, Any]:
        return {}

    def optimizers(self) -> dict[str, Optimizer]:
        return {}

    def state_dict(self) -> dict[str, Any]:
        return {"rng": self.rng.bit_generator.state}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.rng.bit_generator.state = state["rng"]


class LatentAgent:
    """What Dreamer and Director share: the world model, acting from its latent state, updates, state.

    Subclasses add their networks with `own(name, module)` (a world model as `wm` first), then
    implement `initial_carry(n)`, `act(latent, carry, is_first, mode, video) -> (outputs, carry)`
    and `update_behavior(post, data) -> metrics`. `is_first` given to `act` is a CPU bool tensor [N],
    so per-env clocks can be kept on the host.
    """

    def __init__(self, config, obs_space, act_space: ActionSpace, device: torch.device):
        self.config = config
        self.obs_space, self.act_space = obs_space, act_space
        self.device = torch.device(device)
        self.precision, self.precision_reason = resolve_precision(config.precision, self.device)
        self.reward_transform = REWARD_TRANSFORMS[config.transform_rewards]
        self.nets = nn.ModuleDict()  # every network; its module paths name the optimisers and checkpoint keys

    def own(self, name: str, module: nn.Module) -> nn.Module:
        self.nets[name] = module
        return module

    def compile_networks(self) -> None:
        """`torch.compile` of the hot paths (config `compile`): the RSSM's posterior step (the observe
        loop's body) and prior step (imagination's), and the layers of every MLP, encoder and decoder.

        Each compiles at its first call, which makes the first train step slow (`director bench` reports
        it), and is reused by later calls; a new input shape (the policy's batch, say) compiles once more.
        """
        # Every MLP shares its Sequential's code, and dynamo counts each instance and shape as a
        # recompilation of that code: allow one per network and shape instead of the default 8.
        torch._dynamo.config.recompile_limit = max(torch._dynamo.config.recompile_limit, 256)
        torch._dynamo.config.accumulated_recompile_limit = max(
            torch._dynamo.config.accumulated_recompile_limit, 4096)
        rssm = self.wm.rssm
        rssm._post_step = torch.compile(rssm._post_step)
        rssm.img_step = torch.compile(rssm.img_step)
        for module in self.nets.modules():
            if isinstance(module, nets.MLP):
                module.layers.compile()
            elif isinstance(module, (nets.ConvEncoder, nets.ConvDecoder)):
                module.net.compile()

    def autocast(self):
        if self.precision == "bf16":
            return torch.autocast(self.device.type, dtype=torch.bfloat16)
        return contextlib.nullcontext()

    def preprocess(self, batch: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
        data = preprocess(batch, self.device)
        if self.reward_transform is not None and "reward" in data:
            data["reward"] = self.reward_transform(data["reward"])
        return data

    def initial_state(self, n: int) -> dict[str, Any]:
        return {"latent": self.wm.rssm.initial_state(n),
                "action": torch.zeros(n, *self.act_space.shape, device=self.device),
                "carry": self.initial_carry(n)}

    @torch.no_grad()
    def policy(self, obs: dict[str, np.ndarray], state: Any = None, mode: str = "train", video: bool = False):
        data = self.preprocess(obs)
        is_first = torch.as_tensor(np.asarray(obs["is_first"], bool))
        if state is None:
            state = self.initial_state(len(is_first))
        elif isinstance(state, tuple):  # (latent, action, carry), as checkpoints of earlier versions hold it
            state = dict(zip(("latent", "action", "carry"), state))
        # The policy runs in float32 whatever `precision` is: at the driver's few envs a step is bound by
        # overhead, and autocast would cast every weight to bf16 again at each call (docs/benchmarks.md).
        embed = self.wm.encoder(data)
        latent = self.wm.rssm.obs_step(state["latent"], state["action"], embed, data["is_first"],
                                       any_first=bool(is_first.any()))
        outputs, carry = self.act(latent, state["carry"], is_first, mode, video)
        action = outputs["action"].float()
        numpy = {k: v.float().cpu().numpy() for k, v in outputs.items()}
        return numpy, {"latent": latent, "action": action, "carry": carry}

    def update(self, batch: dict[str, np.ndarray]) -> dict[str, Any]:
        data = self.preprocess(batch)
        post, metrics = self.wm.train_step(data, self.autocast)
        metrics.update(self.update_behavior(post, data))
        return metrics

    def report(self, batch: dict[str, np.ndarray]) -> dict[str, Any]:
        data = self.preprocess(batch)
        return self.wm.report(data, self.autocast)

    def optimizers(self) -> dict[str, Optimizer]:
        return {name: module.opt for name, module in self.nets.named_modules()
                if isinstance(getattr(module, "opt", None), Optimizer)}

    def state_dict(self) -> dict[str, Any]:
        return {"modules": self.nets.state_dict(),
                "optimizers": {k: v.state_dict() for k, v in self.optimizers().items()}}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.nets.load_state_dict(state["modules"])
        optimizers = self.optimizers()
        if set(optimizers) != set(state["optimizers"]):
            raise KeyError(f"optimizers differ: checkpoint has {sorted(state['optimizers'])}, "
                           f"agent has {sorted(optimizers)}")
        for name, opt in optimizers.items():
            opt.load_state_dict(state["optimizers"][name])
