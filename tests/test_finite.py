"""No non-finite value enters the agent's state: normalisers, adaptive scales, slow critics and
optimiser moments fold in only finite values, and a batch with a NaN observation leaves the whole
agent state finite and the next finite batch trains normally."""

import gymnasium as gym
import numpy as np
import pytest
import torch

from director import config as cfg
from director.actor_critic import VFunction
from director.checkpoint import nonfinite_entries
from director.normalize import Normalize
from director.optim import AutoAdapt
from director.run.build import make_agent
from director.spaces import ActionSpace


def _state(module):
    return {k: v.clone() for k, v in module.state_dict().items()}


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_normalize_skips_a_nonfinite_batch_and_counts_it(bad):
    norm = Normalize("mean_std", decay=0.9)
    norm(torch.tensor([1.0, 2.0, 3.0]))
    before = _state(norm)
    x = torch.tensor([1.0, bad, 3.0])
    out = norm(x)
    assert all(torch.equal(before[k], v) for k, v in norm.state_dict().items())
    assert norm.skipped.item() == 1 and norm.step.item() == 1
    # The transform still applies the (unchanged) finite statistics to the finite elements.
    mean, scale = norm.stats()
    torch.testing.assert_close(out[0].double(), (1.0 - mean) * scale, check_dtype=False)
    norm(torch.tensor([4.0, 5.0]))
    assert norm.step.item() == 2 and torch.isfinite(norm.mean) and torch.isfinite(norm.sqs)
    assert "skipped" not in norm.state_dict()  # checkpoints of earlier versions still load


def test_normalize_matches_a_run_that_never_saw_the_bad_batch():
    clean, dirty = Normalize("std", decay=0.99), Normalize("std", decay=0.99)
    batches = [torch.randn(8) for _ in range(4)]
    for i, x in enumerate(batches):
        if i == 2:
            dirty(torch.full((8,), float("nan")))
        clean(x)
        dirty(x)
    for key, value in clean.state_dict().items():
        assert torch.equal(value, dirty.state_dict()[key]), key


@pytest.mark.parametrize("impl", ["mult", "prop"])
@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_autoadapt_keeps_its_scale_on_a_nonfinite_regulariser(impl, bad):
    adapt = AutoAdapt((2,), target=1.0, min=1e-3, max=10.0, vel=0.5, impl=impl)
    adapt(torch.tensor([[3.0, 3.0]]))
    before = adapt.scale.clone()
    adapt(torch.tensor([[3.0, 3.0], [bad, 3.0]]))  # one dimension's mean is not finite
    assert torch.equal(adapt.scale, before) and adapt.skipped.item() == 1
    adapt(torch.tensor([[3.0, 3.0]]))
    assert not torch.equal(adapt.scale, before) and torch.isfinite(adapt.scale).all()


def test_slow_critic_is_not_copied_from_a_nonfinite_critic():
    config = cfg.build(["pinpad", "debug"], {"agent": "dreamer"})
    critic = VFunction("extr", 4, ["deter"], config)
    critic.updates = critic.slow_every  # a copy is due
    with torch.no_grad():
        next(critic.net.parameters())[0].fill_(float("nan"))
    target = [p.clone() for p in critic.target_net.parameters()]
    assert critic._update_slow() is False
    assert all(torch.equal(a, b) for a, b in zip(target, critic.target_net.parameters()))
    assert critic.slow_skipped == 1 and critic.updates == critic.slow_every  # still due
    with torch.no_grad():
        next(critic.net.parameters())[0].fill_(0.5)
    assert critic._update_slow() is True
    assert all(torch.isfinite(p).all() for p in critic.target_net.parameters())


OBS_SPACE = gym.spaces.Dict({"image": gym.spaces.Box(0, 255, (64, 64, 3), np.uint8),
                             "vector": gym.spaces.Box(-np.inf, np.inf, (3,), np.float32)})


def _agent(name):
    torch.manual_seed(0)
    keys = {"encoder.mlp_keys": "vector", "decoder.mlp_keys": "vector"}
    config = cfg.build(["pinpad", "debug"], {"agent": name, **keys})
    return make_agent(config, OBS_SPACE, ActionSpace(gym.spaces.Discrete(4)), torch.device("cpu"))


def _batch(agent, seed=0, b=2, t=8):
    rng = np.random.default_rng(seed)
    batch = {
        "image": rng.integers(0, 256, (b, t, 64, 64, 3), dtype=np.uint8),
        "vector": rng.normal(size=(b, t, 3)).astype(np.float32),
        "action": agent.act_space.sample(b * t, rng).reshape(b, t, *agent.act_space.shape),
        "reward": rng.normal(size=(b, t)).astype(np.float32),
        "is_first": np.zeros((b, t), bool), "is_last": np.zeros((b, t), bool),
        "is_terminal": np.zeros((b, t), bool),
    }
    batch["is_first"][:, 0] = True
    return batch


def _copy(state):
    if isinstance(state, dict):
        return {k: _copy(v) for k, v in state.items()}
    if isinstance(state, (list, tuple)):
        return type(state)(_copy(v) for v in state)
    return state.clone() if torch.is_tensor(state) else state


@pytest.mark.parametrize("name", ["dreamer", "director"])
def test_a_nan_in_one_observation_leaves_every_state_finite(name):
    agent = _agent(name)
    agent.update(_batch(agent, seed=1))
    before = _copy(agent.state_dict())
    bad = _batch(agent, seed=2)
    bad["vector"][1, 3, 0] = np.nan
    agent.update(bad)
    after = agent.state_dict()
    assert nonfinite_entries(after) == []
    # Every optimiser skipped: the NaN reaches each loss through the posterior states. Nothing
    # moved but the slow critics' update counters (their modules' extra state).
    assert all(opt.skipped == 1 for opt in agent.optimizers().values())
    moved = [k for k, v in after["modules"].items() if not torch.equal(v, before["modules"][k])]
    assert moved and all(k.endswith("._extra_state") for k in moved), moved
    agent.update(_batch(agent, seed=3))
    assert nonfinite_entries(agent.state_dict()) == []
    assert all(opt.skipped == 0 for opt in agent.optimizers().values())
