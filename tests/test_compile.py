"""`compile: true` (torch.compile of the hot paths) computes what eager mode computes."""

import numpy as np
import pytest
import torch

from director import config as cfg
from director.bench import synthetic_batch
from director.envs import make_env
from director.run.build import make_agent
from director.spaces import ActionSpace


def build(compile_: bool):
    config = cfg.build(["pinpad", "debug"], {"agent": "director", "compile": compile_})
    env = make_env(config.task)
    obs_space, act_space = env.observation_space, ActionSpace(env.action_space)
    env.close()
    torch.manual_seed(0)
    agent = make_agent(config, obs_space, act_space, torch.device("cpu"))
    batch = synthetic_batch(obs_space, act_space, 2, 4, np.random.default_rng(0))
    return agent, agent.preprocess(batch)


@pytest.fixture(scope="module")
def agents():
    torch._dynamo.reset()
    yield build(False), build(True)
    torch._dynamo.reset()


def test_compiled_networks_and_rssm_steps_match_eager(agents):
    (eager, data), (compiled, _) = agents
    for a, b in zip(eager.nets.parameters(), compiled.nets.parameters()):
        assert torch.equal(a, b)  # the same weights, so any difference comes from compilation
    close = dict(rtol=1e-5, atol=1e-5)
    with torch.no_grad():
        embed = eager.wm.encoder(data)
        torch.testing.assert_close(compiled.wm.encoder(data), embed, **close)
        rssm_e, rssm_c = eager.wm.rssm, compiled.wm.rssm
        start = rssm_e.initial_state(2)
        action_in, embed_in = rssm_e._project_inputs(data["action"][:, 1], embed[:, 1], data["is_first"][:, 1])
        args = (start, start, data["is_first"][:, 1], action_in, embed_in)
        post = rssm_e._post_step(*args, sample=False)
        post_c = rssm_c._post_step(*args, sample=False)
        prior = rssm_e.img_step(post, data["action"][:, 2], sample=False)
        prior_c = rssm_c.img_step(post, data["action"][:, 2], sample=False)
        for key in ("deter", "logit"):
            torch.testing.assert_close(post_c[key], post[key], **close)
            torch.testing.assert_close(prior_c[key], prior[key], **close)
        feat = rssm_e.features(prior)
        torch.testing.assert_close(compiled.wm.decoder(feat)["image"].mode(), eager.wm.decoder(feat)["image"].mode(),
                                   **close)
        torch.testing.assert_close(compiled.wm.heads["reward"](feat).mean, eager.wm.heads["reward"](feat).mean,
                                   **close)
    # The compiled functions are in place of the eager ones (compilation happened, not a silent fallback).
    assert rssm_c._post_step is not rssm_e._post_step.__func__
    assert hasattr(rssm_c.img_step, "_torchdynamo_orig_callable")
    assert compiled.wm.decoder.cnn.net._compiled_call_impl is not None
    assert compiled.wm.heads["reward"].layers._compiled_call_impl is not None
