"""Numerics that follow the authors' implementation: float32 heads under bf16 autocast, the worker's `delta`
input, and the `enc_normed_*` goal rewards (the Keras Adam is in test_optim.py)."""

import gymnasium as gym
import numpy as np
import pytest
import torch

from director import config as cfg
from director.actor_critic import ImagActorCritic, VFunction
from director.dists import DistHead, symlog
from director.envs import make_env
from director.goal_autoencoder import GoalAutoencoder
from director.goal_rewards import goal_reward
from director.nets import concat_inputs
from director.run.build import make_agent
from director.spaces import ActionSpace
from director.world_model import WorldModel

BF16 = {"device_type": "cpu", "dtype": torch.bfloat16}


def debug_config(agent="director", **overrides):
    return cfg.build(["pinpad", "debug"], {"agent": agent, "task": "pinpad_three", **overrides})


def fixed_states(config, n=6, seed=0):
    gen = torch.Generator().manual_seed(seed)
    r = config.rssm
    stoch = torch.nn.functional.one_hot(torch.randint(0, r.classes, (n, r.stoch), generator=gen), r.classes)
    return {"deter": torch.rand(n, r.deter, generator=gen) * 2 - 1, "stoch": stoch.float()}


# --------------------------------------------------------------------------- float32 under bf16 autocast


def test_critic_value_under_bf16_equals_float32():
    torch.manual_seed(0)
    config = debug_config()
    critic = VFunction("extr", config.rssm.deter + config.rssm.stoch * config.rssm.classes,
                       ["deter", "stoch"], config)
    with torch.no_grad():
        critic.net.head.out.bias.fill_(symlog(torch.tensor(300.0)).item())  # V ≈ 300, where bf16 steps ≈ 9
        critic.target_net.load_state_dict(critic.net.state_dict())
    inputs = concat_inputs(fixed_states(config), ["deter", "stoch"])
    full = critic._value(inputs, slow=False)
    with torch.autocast(**BF16):
        half = critic._value(inputs, slow=False)
        slow = critic._value(inputs, slow=True)
    assert half.dtype == torch.float32 and full.abs().min() > 100
    torch.testing.assert_close(half, full, rtol=1e-5, atol=0)
    torch.testing.assert_close(slow, full, rtol=1e-5, atol=0)


def test_reward_and_continue_heads_under_bf16_equal_float32():
    torch.manual_seed(0)
    config = debug_config()
    model = WorldModel(config, gym.spaces.Dict({"image": gym.spaces.Box(0, 255, (64, 64, 3), np.uint8)}), 5)
    with torch.no_grad():
        model.heads["reward"].head.out.bias.fill_(4.0)  # rewards ≈ e⁴ − 1 ≈ 54
    states = fixed_states(config)
    for head in ("reward", "cont"):
        full = model.predict(states, head)
        with torch.autocast(**BF16):
            half = model.predict(states, head)
        torch.testing.assert_close(half, full, rtol=1e-5, atol=0)


def test_actor_hidden_layers_stay_bf16_and_its_output_layer_runs_in_float32():
    torch.manual_seed(0)
    config = debug_config()
    ac = ImagActorCritic(config, in_dim=16, inputs=["deter"], act_shape=(5,), discrete=True, scales={"extr": 1.0},
                         grad="reinforce")
    seen = {}
    ac.actor.layers.register_forward_hook(lambda m, i, out: seen.setdefault("hidden", out.dtype) and None)
    ac.actor.head.out.register_forward_hook(lambda m, i, out: seen.setdefault("out", out.dtype) and None)
    with torch.autocast(**BF16):
        dist = ac.policy({"deter": torch.randn(4, 16)})
    assert seen == {"hidden": torch.bfloat16, "out": torch.float32} and dist.logits.dtype == torch.float32
    # Given the same features, the head gives float32's logits exactly.
    head = DistHead(16, (3, 4), "onehot", outscale=1.0)
    feat = torch.randn(5, 16)
    with torch.autocast(**BF16):
        half = head(feat).logits
    assert torch.equal(half, head(feat).logits)


def test_bf16_train_step_runs_every_distribution_output_layer_in_float32():
    """A whole Director train step under bf16: output layers of distributions and the float32 networks
    produce float32, the other layers bf16."""
    torch.manual_seed(0)
    config = debug_config(precision="bf16")
    env = make_env(config.task)
    agent = make_agent(config, env.observation_space, ActionSpace(env.action_space), torch.device("cpu"))
    dtypes = {}
    for name, module in agent.nets.named_modules():
        if isinstance(module, (torch.nn.Linear, torch.nn.ConvTranspose2d, torch.nn.Conv2d)):
            module.register_forward_hook(lambda m, i, out, name=name: dtypes.setdefault(name, set()).add(out.dtype))
    agent.update(_batch(env.action_space.n))
    last_conv = f"wm.decoder.cnn.net.{len(agent.wm.decoder.cnn.net) - 1}"
    outputs = {n for n in dtypes if n.endswith((".head.out", ".head.std_layer", "_stats")) or n == last_conv}
    full = {n for n in dtypes if n.startswith(("wm.heads.", "worker.critics.", "manager.critics."))}
    assert {"wm.rssm.img_stats", "wm.rssm.obs_stats", "worker.actor.head.out", "goal_ae.dec.head.out",
            "wm.heads.reward.layers.0.linear", "manager.critics.extr.net.layers.1.linear"} <= outputs | full
    for name in outputs | full:
        assert dtypes[name] == {torch.float32}, name
    for name in set(dtypes) - outputs - full:
        assert dtypes[name] == {torch.bfloat16}, name


def _batch(actions, b=2, t=3, seed=0):
    rng = np.random.default_rng(seed)
    batch = {"image": rng.integers(0, 256, (b, t, 64, 64, 3), dtype=np.uint8),
             "action": np.eye(actions, dtype=np.float32)[rng.integers(actions, size=(b, t))],
             "reward": np.zeros((b, t), np.float32), "is_first": np.zeros((b, t), bool),
             "is_last": np.zeros((b, t), bool), "is_terminal": np.zeros((b, t), bool)}
    batch["is_first"][:, 0] = True
    return batch


# --------------------------------------------------------------------------- the worker's delta input


def test_delta_is_computed_before_the_split_and_keeps_the_next_goal():
    torch.manual_seed(0)
    config = debug_config(**{"worker_inputs": ["deter", "stoch", "goal", "delta"]})
    env = make_env(config.task)
    agent = make_agent(config, env.observation_space, ActionSpace(env.action_space), torch.device("cpu"))
    b, t = 2, 3
    batch = _batch(5, b, t)
    seen = {}
    imagine, update = agent.imagine, agent.worker.update
    agent.imagine = lambda *a: seen.setdefault("traj", imagine(*a))
    agent.worker.update = lambda wtraj: seen.setdefault("wtraj", wtraj) and update(wtraj)
    agent.update(batch)
    traj, wtraj, k, n = seen["traj"], seen["wtraj"], agent.imag_k, b * t
    goal, deter = traj["goal"].float(), traj["deter"].float()
    assert not torch.equal(goal[k], goal[0])  # a new goal at t = K
    for segment in range(agent.horizon // k):
        rows = slice(segment * n, (segment + 1) * n)
        first, last = segment * k, segment * k + k
        # The bootstrap entry: goal swapped back to the segment's own, delta with the next goal.
        torch.testing.assert_close(wtraj["goal"][k, rows], goal[first])
        torch.testing.assert_close(wtraj["delta"][k, rows], goal[last] - deter[last])
        torch.testing.assert_close(wtraj["delta"][:k, rows], goal[first:last] - deter[first:last])


# --------------------------------------------------------------------------- enc_normed_* goal rewards


@pytest.fixture
def encoder_with_known_probs():
    """A goal autoencoder with 2 latents × 3 classes whose encoder outputs p = [[.5 .25 .25], [.2 .3 .5]]
    for every goal (zero output kernel, log p as the bias)."""
    torch.manual_seed(0)
    ae = GoalAutoencoder(debug_config(skill_shape=[2, 3]), deter=4)
    probs = torch.tensor([[0.5, 0.25, 0.25], [0.2, 0.3, 0.5]])
    with torch.no_grad():
        ae.enc.head.out.weight.zero_()
        ae.enc.head.out.bias.copy_(probs.log().flatten())
    return ae


def codes(*classes):
    return torch.nn.functional.one_hot(torch.tensor(classes), 3).float()  # [2, 3]


@pytest.mark.parametrize("name, expected", [
    # ‖p‖² = .25 + .0625 + .0625 + .04 + .09 + .25 = .755.
    # Codes (0, 2): p·z = .5 + .5 = 1 -> 1/.755; codes (1, 2): p·z = .25 + .5 = .75 -> .75/.755.
    ("enc_normed_cos", [1 / 0.755, 0.75 / 0.755]),
    # Σ(p − z)² = ‖p‖² − 2·p·z + ‖z‖²: .755 − 2 + 2 = .755 and .755 − 1.5 + 2 = 1.255; mean over the 6 entries.
    ("enc_normed_squared", [-(0.755 / 6) / 0.755, -(1.255 / 6) / 0.755]),
])
def test_enc_normed_rewards_divide_probs_and_code_by_the_probs_norm(encoder_with_known_probs, name, expected):
    goal = torch.randn(3, 1, 4)  # L + 1 = 3 steps, one trajectory
    skill = torch.stack([codes(2, 2), codes(0, 2), codes(1, 2)])[:, None]  # the code at step 0 is not used
    reward = goal_reward(name, goal, torch.randn(3, 1, 4), skill, encoder_with_known_probs)
    assert reward.shape == (2, 1)
    torch.testing.assert_close(reward[:, 0], torch.tensor(expected), rtol=1e-5, atol=0)
