"""The agent on a CUDA device computes what it computes on the CPU (skipped without CUDA).

`DIRECTOR_TEST_DEVICE=cpu pytest tests/test_cuda.py` runs the same checks with a second CPU agent, which
checks the test itself on a machine without a GPU.
"""

import os

import numpy as np
import pytest
import torch

from director import config as cfg
from director.bench import synthetic_batch
from director.envs import make_env
from director.run.build import make_agent
from director.spaces import ActionSpace

DEVICE = os.environ.get("DIRECTOR_TEST_DEVICE", "cuda")
pytestmark = pytest.mark.skipif(DEVICE == "cuda" and not torch.cuda.is_available(), reason="needs CUDA")


def pair(agent_name: str, precision: str = "32"):
    """The same debug-size agent on the CPU and on DEVICE (identical weights), and a replay-shaped batch."""
    config = cfg.build(["pinpad", "debug"], {"agent": agent_name, "precision": precision})
    env = make_env(config.task)
    obs_space, act_space = env.observation_space, ActionSpace(env.action_space)
    env.close()
    torch.manual_seed(0)
    cpu = make_agent(config, obs_space, act_space, torch.device("cpu"))
    dev = make_agent(config, obs_space, act_space, torch.device(DEVICE))
    dev.load_state_dict(cpu.state_dict())
    batch = synthetic_batch(obs_space, act_space, config.batch_size, config.replay.chunk, np.random.default_rng(0))
    return cpu, dev, batch


def test_networks_and_rssm_steps_agree_with_the_cpu():
    cpu, dev, batch = pair("director")
    data_c, data_d = cpu.preprocess(batch), dev.preprocess(batch)
    close = dict(rtol=1e-4, atol=1e-4)  # TF32 is off by default for matmuls; convolutions may differ slightly
    with torch.no_grad():
        embed_c, embed_d = cpu.wm.encoder(data_c), dev.wm.encoder(data_d)
        torch.testing.assert_close(embed_d.cpu(), embed_c, **close)
        post_c = cpu.wm.rssm.obs_step(cpu.wm.rssm.initial_state(8), data_c["action"][:, 0], embed_c[:, 0],
                                      data_c["is_first"][:, 0], sample=False)
        post_d = dev.wm.rssm.obs_step(dev.wm.rssm.initial_state(8), data_d["action"][:, 0], embed_d[:, 0],
                                      data_d["is_first"][:, 0], sample=False)
        for key in post_c:
            torch.testing.assert_close(post_d[key].cpu(), post_c[key], **close)
        feat_c = cpu.wm.rssm.features(post_c)
        feat_d = feat_c.to(DEVICE)
        torch.testing.assert_close(dev.wm.decoder(feat_d)["image"].mode().cpu(),
                                   cpu.wm.decoder(feat_c)["image"].mode(), **close)
        torch.testing.assert_close(dev.worker.critics["goal"].net(
            torch.cat([feat_d, post_d["deter"]], -1)).mean.cpu(),
            cpu.worker.critics["goal"].net(torch.cat([feat_c, post_c["deter"]], -1)).mean, **close)


@pytest.mark.parametrize("agent_name, precision", [("dreamer", "32"), ("director", "32"), ("director", "bf16")])
def test_a_few_train_steps_on_the_device_match_the_cpu(agent_name, precision):
    """Latent samples come from each device's own generator, so the losses agree in their statistics, not
    bit for bit: at initialisation the image reconstruction term, which dominates the model loss, hardly
    depends on the sampled latents."""
    cpu, dev, batch = pair(agent_name, precision)
    losses = {"cpu": [], "dev": []}
    for _ in range(3):
        for name, agent in (("cpu", cpu), ("dev", dev)):
            metrics = agent.update(batch)
            optimised = [v for k, v in metrics.items() if k.endswith(("model_loss", "critic_loss", "actor_loss"))]
            assert optimised and all(torch.isfinite(torch.as_tensor(v)).all() for v in optimised), name
            losses[name].append(float(metrics["model_loss"]))
    torch.testing.assert_close(torch.tensor(losses["dev"]), torch.tensor(losses["cpu"]), rtol=0.02, atol=0)
    # The model learns on the device too. Measured on the CPU: the two updates (lr 1e-4) lower the model loss
    # by about 1.5%; with every learning rate 0 it moved by under 0.2% (the director's fell 0.15%, so a
    # bare `<` passed with no learning), and the rtol above is wider than either.
    assert losses["dev"][-1] < 0.995 * losses["dev"][0]
    assert all(p.device.type == torch.device(DEVICE).type for p in dev.nets.parameters())
