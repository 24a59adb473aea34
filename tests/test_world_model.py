"""World model (docs/algorithm.md §1): shapes, RSSM bookkeeping, KL balance, loss terms, optimiser, learning, bf16."""

import contextlib
import math

import gymnasium as gym
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from director import config as cfg
from director.dists import symlog
from director.envs import make_env
from director.world_model import WorldModel, preprocess

ACT = 5  # Pin Pad's 5 discrete actions
IMAGE = gym.spaces.Box(0, 255, (64, 64, 3), np.uint8)


def make_config(**overrides):
    return cfg.build(["pinpad", "debug"], {"agent": "dreamer", "task": "pinpad_three", **overrides})


def image_space():
    return gym.spaces.Dict({"image": IMAGE})


def vector_space():
    """An image, a vector [5] and a scalar observation."""
    return gym.spaces.Dict({"image": IMAGE, "vec": gym.spaces.Box(-1, 1, (5,), np.float32),
                            "speed": gym.spaces.Box(-1, 1, (), np.float32)})


def random_batch(b, t, seed=0, vectors=False):
    """A numpy batch [B, T] as the replay gives it (is_first at t = 0, zero action there)."""
    rng = np.random.default_rng(seed)
    batch = {
        "image": rng.integers(0, 256, (b, t, 64, 64, 3), dtype=np.uint8),
        "action": np.eye(ACT, dtype=np.float32)[rng.integers(0, ACT, (b, t))],
        "reward": (rng.random((b, t)) < 0.3).astype(np.float32) * 10.0,
        "is_first": np.zeros((b, t), bool), "is_last": np.zeros((b, t), bool),
        "is_terminal": rng.random((b, t)) < 0.2,
    }
    batch["is_first"][:, 0] = True
    batch["action"][:, 0] = 0
    if vectors:
        batch["vec"] = rng.uniform(-1, 1, (b, t, 5)).astype(np.float32)
        batch["speed"] = rng.uniform(-1, 1, (b, t)).astype(np.float32)
    return batch


def pinpad_batch(b, t, seed=0):
    """Real Pin Pad data [B, T]: B episodes from reset, random actions; action[t] produced obs t."""
    env = make_env("pinpad_three")
    rng = np.random.default_rng(seed)
    keys = ("image", "action", "reward", "is_first", "is_last", "is_terminal")
    batch = {k: [] for k in keys}
    for i in range(b):
        obs, _ = env.reset(seed=seed * 1000 + i)
        rows = {k: [] for k in keys}
        action, reward, first, terminal = np.zeros(ACT, np.float32), 0.0, True, False
        for _ in range(t):
            for k, v in zip(keys, (obs["image"], action, reward, first, False, terminal)):
                rows[k].append(v)
            index = int(rng.integers(ACT))
            obs, reward, terminal, _, _ = env.step(index)
            action, first = np.eye(ACT, dtype=np.float32)[index], False
        for k in keys:
            batch[k].append(rows[k])
    env.close()
    out = {k: np.asarray(v) for k, v in batch.items()}
    out["reward"] = out["reward"].astype(np.float32)
    return out




@pytest.fixture(scope="module")
def wm():
    torch.manual_seed(0)
    return WorldModel(make_config(), image_space(), ACT)


def random_state(rssm, b, generator=None):
    deter = torch.tanh(torch.randn(b, rssm.deter, generator=generator))
    index = torch.randint(0, rssm.classes, (b, rssm.stoch), generator=generator)
    return {"deter": deter, "stoch": F.one_hot(index, rssm.classes).float(),
            "logit": torch.randn(b, rssm.stoch, rssm.classes, generator=generator)}


# --------------------------------------------------------------------------- preprocessing


def test_preprocess_scales_images_adds_cont_and_drops_log_keys():
    batch = random_batch(2, 3)
    batch["log_score"] = np.ones((2, 3), np.float32)
    batch["bytes"] = np.full((2, 3, 4), 200, np.uint8)  # a uint8 vector [B, T, 4] is not an image
    data = preprocess(batch, torch.device("cpu"))
    assert "log_score" not in data
    assert data["image"].dtype == torch.float32
    torch.testing.assert_close(data["image"], torch.as_tensor(batch["image"]).float() / 255.0)  # not −0.5
    assert torch.equal(data["bytes"], torch.full((2, 3, 4), 200.0))
    assert data["is_first"].dtype == torch.float32 and torch.equal(data["is_first"][:, 0], torch.ones(2))
    assert torch.equal(data["cont"], 1.0 - torch.as_tensor(batch["is_terminal"]).float())
    # One policy step [N, H, W, C] is scaled like a batch [B, T, H, W, C].
    step = preprocess({k: v[:, 0] for k, v in batch.items()}, torch.device("cpu"))
    torch.testing.assert_close(step["image"], data["image"][:, 0])


# --------------------------------------------------------------------------- shapes


def test_module_shapes_image_only(wm):
    b, t = 2, 3
    data = preprocess(random_batch(b, t), torch.device("cpu"))
    assert wm.encoder.cnn_keys == ["image"] and wm.encoder.mlp_keys == []
    assert wm.decoder.cnn_keys == ["image"] and wm.decoder.mlp_keys == []
    embed = wm.encoder(data)
    # debug: depth 16, kernels 4,4,4,4: 64 -> 31 -> 14 -> 6 -> 2, channels 128 -> 2·2·128.
    assert embed.shape == (b, t, 512)
    post, prior = wm.rssm.observe(embed, data["action"], data["is_first"])
    assert post["deter"].shape == (b, t, 1024) and post["deter"].abs().max() < 1
    assert post["stoch"].shape == (b, t, 8, 8)
    assert torch.equal(post["stoch"].sum(-1), torch.ones(b, t, 8))  # one-hot
    assert set(prior) == {"deter", "logit"} and torch.equal(post["deter"], prior["deter"])
    for state in (post, prior):
        assert state["logit"].shape == (b, t, 8, 8) and state["logit"].dtype == torch.float32
    feat = wm.rssm.features(post)
    assert feat.shape == (b, t, wm.rssm.feat_dim) == (b, t, 1024 + 64)
    torch.testing.assert_close(feat, torch.cat([post["deter"], post["stoch"].reshape(b, t, 64)], -1))
    image = wm.decoder(feat)["image"].mode()
    assert image.shape == (b, t, 64, 64, 3) and image.dtype == torch.float32
    assert image.min() >= 0 and image.max() <= 1  # sigmoid mean
    assert wm.heads["reward"](feat).mean.shape == (b, t)
    cont = wm.heads["cont"](feat).mean
    assert cont.shape == (b, t) and cont.min() > 0 and cont.max() < 1


def test_module_shapes_image_and_vectors():
    torch.manual_seed(0)
    config = make_config(**{"encoder.mlp_keys": ".*", "decoder.mlp_keys": ".*"})
    model = WorldModel(config, vector_space(), ACT)
    # '.*' also feeds reward and is_terminal to the encoder (algorithm.md §1.2); the decoder
    # reconstructs rank-1 vectors only (never scalars, never reward/is_*).
    assert model.encoder.mlp_keys == ["speed", "vec", "reward", "is_terminal"]  # gymnasium sorts Dict keys
    assert model.encoder.mlp.in_dim == 5 + 1 + 1 + 1
    assert model.decoder.mlp_keys == ["vec"]
    b, t = 2, 3
    data = preprocess(random_batch(b, t, vectors=True), torch.device("cpu"))
    embed = model.encoder(data)
    assert embed.shape == (b, t, 512 + 512)  # CNN 512 ++ MLP 512 (debug keeps encoder.mlp_units)
    post, _ = model.rssm.observe(embed, data["action"], data["is_first"])
    feat = model.rssm.features(post)
    dists = model.decoder(feat)
    assert set(dists) == {"image", "vec"}
    assert dists["vec"].mean.shape == (b, t, 5) and dists["image"].mean.shape == (b, t, 64, 64, 3)
    # The vector loss is the summed squared error over its 5 dims.
    torch.manual_seed(1)
    loss, post, metrics = model.loss(data)
    vec = model.decoder(model.rssm.features(post))["vec"].mean
    torch.testing.assert_close(metrics["vec_loss_mean"], ((vec - data["vec"]) ** 2).sum(-1).mean())
    # Only the named keys when the pattern names them.
    only = WorldModel(make_config(**{"encoder.mlp_keys": "vec", "decoder.mlp_keys": "vec"}), vector_space(), ACT)
    assert only.encoder.mlp_keys == ["vec"] and only.encoder.mlp.in_dim == 5
    assert only.decoder.mlp_keys == ["vec"]


def test_decoding_in_chunks_gives_the_loss_metrics_and_gradients_of_one_pass():
    # decoder.chunk only changes how many frames' activations are alive at once: 14 frames in chunks of
    # 5, 5, 4 (one smaller) against all 14 in one pass, image and vector keys, the same RSSM samples.
    b, t = 2, 7
    models = {}
    for chunk in (0, 5):
        torch.manual_seed(0)
        models[chunk] = WorldModel(make_config(**{"encoder.mlp_keys": ".*", "decoder.mlp_keys": ".*",
                                                  "decoder.chunk": chunk}), vector_space(), ACT)
    data = preprocess(random_batch(b, t, vectors=True), torch.device("cpu"))
    results = {}
    for chunk, model in models.items():
        torch.manual_seed(1)
        loss, _, metrics = model.loss(data, update_kl=False)
        params = [p for p in model.parameters() if p.requires_grad]
        grads = torch.autograd.grad(loss, params, allow_unused=True)
        results[chunk] = loss, metrics, dict(zip([n for n, p in model.named_parameters() if p.requires_grad],
                                                 grads))
    (loss_one, metrics_one, grads_one), (loss_chunked, metrics_chunked, grads_chunked) = results[0], results[5]
    torch.testing.assert_close(loss_chunked, loss_one, rtol=1e-6, atol=0)
    for key in ("image_loss_mean", "image_loss_std", "vec_loss_mean", "vec_loss_std", "model_loss_mean"):
        torch.testing.assert_close(metrics_chunked[key], metrics_one[key], rtol=1e-6, atol=0)
    assert any(name.startswith("decoder.cnn") for name in grads_one)
    for name, grad in grads_one.items():
        if grad is None:
            assert grads_chunked[name] is None or not grads_chunked[name].any(), name
            continue
        # encoder and RSSM weights get the decoder's gradient through feat, the decoder's through Σ p·g_p;
        # only the order of the sums differs, so the error is float32 rounding of the largest entries
        assert (grads_chunked[name] - grad).abs().max() <= 1e-5 * grad.abs().max(), name
    assert grads_one["decoder.cnn.net.0.weight"].abs().sum() > 0


def test_a_decoder_without_keys_adds_nothing_to_the_loss():
    # Patterns that select no key leave the model loss to the reward, continue and KL terms.
    torch.manual_seed(0)
    model = WorldModel(make_config(**{"decoder.cnn_keys": "$^", "decoder.mlp_keys": "$^", "decoder.chunk": 5}),
                       image_space(), ACT)
    data = preprocess(random_batch(2, 7), torch.device("cpu"))
    loss, _, metrics = model.loss(data, update_kl=False)
    assert "image_loss_mean" not in metrics
    expected = metrics["reward_loss_mean"] + metrics["cont_loss_mean"] + metrics["kl_loss_mean"]
    torch.testing.assert_close(loss, expected)


def test_auto_keys_follow_the_observation_space():
    # The default `auto`: images to the CNN, vectors (and scalars) to the encoder's MLP, rank-1 vectors to the
    # decoder's; never the reward or the flags the driver adds. No suite preset is needed.
    config = cfg.build(["debug"], {"agent": "dreamer"})
    assert config.encoder.cnn_keys == config.encoder.mlp_keys == "auto"
    model = WorldModel(config, vector_space(), ACT)
    assert model.encoder.cnn_keys == ["image"] and model.encoder.mlp_keys == ["speed", "vec"]
    assert model.encoder.mlp.in_dim == 1 + 5
    assert model.decoder.cnn_keys == ["image"] and model.decoder.mlp_keys == ["vec"]
    vectors_only = gym.spaces.Dict({"vector": gym.spaces.Box(-1, 1, (4,), np.float32)})  # e.g. gym:CartPole-v1
    model = WorldModel(config, vectors_only, ACT)
    assert model.encoder.cnn_keys == [] and model.encoder.mlp_keys == ["vector"]
    assert not hasattr(model.decoder, "cnn") and model.decoder.mlp_keys == ["vector"]
    # A preset's patterns still win over auto.
    model = WorldModel(make_config(), vector_space(), ACT)
    assert model.encoder.mlp_keys == [] and model.decoder.mlp_keys == []


# --------------------------------------------------------------------------- RSSM


def test_img_step_by_hand(wm):
    rssm = wm.rssm
    gen = torch.Generator().manual_seed(3)
    prev = random_state(rssm, 4, gen)
    action = F.one_hot(torch.randint(0, ACT, (4,), generator=gen), ACT).float()
    out = rssm.img_step(prev, action, sample=False)
    x = rssm.img_in(torch.cat([prev["stoch"].reshape(4, -1), action], -1))
    deter = rssm.gru(x, prev["deter"])
    logit = rssm.img_stats(rssm.img_out(deter)).reshape(4, 8, 8)
    torch.testing.assert_close(out["deter"], deter)
    torch.testing.assert_close(out["logit"], logit)
    assert torch.equal(out["stoch"], F.one_hot(logit.argmax(-1), 8).float())
    # obs_step: the posterior logits come from obs_out over [prior deter, embed]; post deter = prior deter.
    embed = torch.randn(4, rssm.obs_out.linear.in_features - rssm.deter, generator=gen)
    post = rssm.obs_step(prev, action, embed, torch.zeros(4), sample=False)
    torch.testing.assert_close(post["deter"], deter)
    post_logit = rssm.obs_stats(rssm.obs_out(torch.cat([deter, embed], -1))).reshape(4, 8, 8)
    torch.testing.assert_close(post["logit"], post_logit)
    assert torch.equal(post["stoch"], F.one_hot(post_logit.argmax(-1), 8).float())
    torch.testing.assert_close(rssm.prior_logit(post["deter"]), logit)


def test_initial_state_and_get_stoch_is_the_prior_mode(wm):
    rssm = wm.rssm
    with torch.no_grad():
        rssm.initial.copy_(torch.randn(rssm.deter))
    try:
        state = rssm.initial_state(3)
        torch.testing.assert_close(state["deter"], torch.tanh(rssm.initial).expand(3, -1))
        assert torch.equal(state["logit"], torch.zeros(3, 8, 8))
        deter = torch.tanh(torch.randn(5, rssm.deter))
        logit = rssm.img_stats(rssm.img_out(deter)).reshape(5, 8, 8)
        assert torch.equal(rssm.get_stoch(deter), F.one_hot(logit.argmax(-1), 8).float())
        assert torch.equal(state["stoch"], rssm.get_stoch(state["deter"]))
    finally:
        with torch.no_grad():
            rssm.initial.zero_()


def test_a_zeros_initial_state_is_zero_and_not_learned():
    rssm = WorldModel(make_config(**{"rssm.initial": "zeros"}), image_space(), ACT).rssm
    state = rssm.initial_state(3)
    assert all(torch.equal(state[k], torch.zeros_like(state[k])) for k in ("deter", "stoch", "logit"))
    assert state["stoch"].shape == (3, 8, 8) and not rssm.initial.requires_grad


def test_obs_step_at_is_first_uses_initial_state_and_zero_action(wm):
    rssm = wm.rssm
    gen = torch.Generator().manual_seed(4)
    with torch.no_grad():
        rssm.initial.copy_(torch.randn(rssm.deter, generator=gen))
    try:
        prev = random_state(rssm, 3, gen)
        action = F.one_hot(torch.randint(0, ACT, (3,), generator=gen), ACT).float()
        embed = torch.randn(3, 512, generator=gen)
        torch.manual_seed(9)
        reset_post = rssm.obs_step(prev, action, embed, torch.ones(3))
        torch.manual_seed(9)
        init_post = rssm.obs_step(rssm.initial_state(3), torch.zeros(3, ACT), embed, torch.zeros(3))
        for key in reset_post:
            assert torch.equal(reset_post[key], init_post[key]), key
        # Mixed batch: only rows with is_first are reset (deterministic mode to compare row-wise).
        mixed = rssm.obs_step(prev, action, embed, torch.tensor([1.0, 0.0, 1.0]), sample=False)
        kept = rssm.obs_step(prev, action, embed, torch.zeros(3), sample=False)
        reset = rssm.obs_step(prev, action, embed, torch.ones(3), sample=False)
        for key in mixed:
            assert torch.equal(mixed[key][[0, 2]], reset[key][[0, 2]]), key
            assert torch.equal(mixed[key][1], kept[key][1]), key
        assert not torch.allclose(kept["deter"][0], reset["deter"][0])
    finally:
        with torch.no_grad():
            rssm.initial.zero_()


def test_learned_initial_vector_gets_gradient_through_the_reset(wm):
    rssm = wm.rssm
    gen = torch.Generator().manual_seed(5)
    prev = random_state(rssm, 3, gen)
    action = F.one_hot(torch.randint(0, ACT, (3,), generator=gen), ACT).float()
    embed = torch.randn(3, 512, generator=gen)

    def grad(is_first, start=None):
        act = action if start is None else torch.zeros_like(action)
        post = rssm.obs_step(start or prev, act, embed, is_first, sample=False)
        loss = post["deter"].pow(2).sum() + post["logit"].pow(2).sum() + rssm.prior_logit(post["deter"]).pow(3).sum()
        (g,) = torch.autograd.grad(loss, [rssm.initial], allow_unused=True)
        return torch.zeros(rssm.deter) if g is None else g

    assert rssm.initial.requires_grad
    assert torch.equal(grad(torch.zeros(3)), torch.zeros(rssm.deter))  # no reset, no gradient
    through_reset = grad(torch.ones(3))
    assert through_reset.abs().sum() > 0
    # The same gradient as when the learned initial state is passed in explicitly.
    explicit = grad(torch.zeros(3), rssm.initial_state(3))
    torch.testing.assert_close(through_reset, explicit)


def test_observe_equals_a_manual_obs_step_loop(wm):
    data = preprocess(random_batch(2, 5, seed=2), torch.device("cpu"))
    data["is_first"][1, 3] = 1.0  # an episode start inside the chunk
    embed = wm.encoder(data)
    torch.manual_seed(11)
    post, prior = wm.rssm.observe(embed, data["action"], data["is_first"])
    torch.manual_seed(11)
    state = wm.rssm.initial_state(2)
    for t in range(5):
        # action[t] is the action that produced obs t: it is fed together with embed[t].
        state = wm.rssm.obs_step(state, data["action"][:, t], embed[:, t], data["is_first"][:, t])
        # observe projects the actions and embeddings of all steps in one matmul; a matmul over more
        # rows may sum in another order, so a step agrees to float32 rounding, not bit for bit.
        for key in ("deter", "logit"):
            torch.testing.assert_close(post[key][:, t], state[key], rtol=1e-5, atol=1e-5)
        assert torch.equal(post["stoch"][:, t], state["stoch"]), t
        torch.testing.assert_close(prior["logit"][:, t], wm.rssm.prior_logit(state["deter"]), rtol=1e-5, atol=1e-5)


def test_imagine_scans_img_step(wm):
    gen = torch.Generator().manual_seed(6)
    start = random_state(wm.rssm, 2, gen)
    actions = F.one_hot(torch.randint(0, ACT, (2, 4), generator=gen), ACT).float()
    torch.manual_seed(2)
    states = wm.rssm.imagine(actions, start)
    torch.manual_seed(2)
    state = start
    for t in range(4):
        state = wm.rssm.img_step(state, actions[:, t])
        for key in state:
            assert torch.equal(states[key][:, t], state[key])


# --------------------------------------------------------------------------- loss


def _patched_logits(model, monkeypatch, post_logit, prior_logit):
    """Makes observe return the given leaf logits, so that only the KL term depends on them."""
    original = model.rssm.observe

    def observe(*args, **kwargs):
        post, prior = original(*args, **kwargs)
        return {**post, "logit": post_logit}, {**prior, "logit": prior_logit}

    monkeypatch.setattr(model.rssm, "observe", observe)


def test_with_rssm_unimix_the_kl_and_entropies_are_those_of_the_mixed_latents(monkeypatch):
    torch.manual_seed(0)
    u = 0.1
    model = WorldModel(make_config(**{"rssm.unimix": u}), image_space(), ACT)
    b, t = 2, 3
    data = preprocess(random_batch(b, t), torch.device("cpu"))
    gen = torch.Generator().manual_seed(7)
    post_logit, prior_logit = (2.0 * torch.randn(b, t, 8, 8, generator=gen) for _ in range(2))
    _patched_logits(model, monkeypatch, post_logit, prior_logit)
    _, _, metrics = model.loss(data, update_kl=False)
    p = (1 - u) * torch.softmax(post_logit, -1) + u / 8  # the probabilities the RSSM samples from
    q = (1 - u) * torch.softmax(prior_logit, -1) + u / 8
    torch.testing.assert_close(metrics["kl"], (p * (p.log() - q.log())).sum((-2, -1)).mean())
    torch.testing.assert_close(metrics["post_ent"], -(p * p.log()).sum((-2, -1)).mean())
    torch.testing.assert_close(metrics["prior_ent"], -(q * q.log()).sum((-2, -1)).mean())


def test_kl_balance_value_and_gradient_shares(monkeypatch):
    torch.manual_seed(0)
    model = WorldModel(make_config(), image_space(), ACT)
    b, t = 2, 3
    data = preprocess(random_batch(b, t), torch.device("cpu"))
    gen = torch.Generator().manual_seed(7)
    post_logit = (0.5 * torch.randn(b, t, 8, 8, generator=gen)).requires_grad_()
    prior_logit = (0.5 * torch.randn(b, t, 8, 8, generator=gen)).requires_grad_()
    _patched_logits(model, monkeypatch, post_logit, prior_logit)
    loss, _, metrics = model.loss(data)
    # Hand computation with softmaxes: per categorical KL, summed over the 8 latents.
    p, q = torch.softmax(post_logit.detach(), -1), torch.softmax(prior_logit.detach(), -1)
    kl_cat = (p * (p.log() - q.log())).sum(-1)  # [B, T, 8]
    kl = kl_cat.sum(-1)  # [B, T]
    torch.testing.assert_close(metrics["kl"], kl.mean())
    torch.testing.assert_close(metrics["wmkl_mean"], kl.mean())  # both balance sides have the KL's value
    # AutoAdapt is updated before use: mean KL < 3.5/1.1 -> scale 1/1.1 from its initial 1.0.
    assert kl.mean() < 3.5 / 1.1
    scale = 1 / 1.1
    torch.testing.assert_close(metrics["wmkl_scale_mean"], torch.tensor(scale))
    torch.testing.assert_close(metrics["kl_loss_mean"], scale * kl.mean())
    # Gradients: post logits get the 0.2 share of dKL/dpost, prior logits the 0.8 share of dKL/dprior.
    g_post, g_prior = torch.autograd.grad(loss, [post_logit, prior_logit])
    d_post = p * (p.log() - q.log() - kl_cat[..., None])  # dKL(p || q)/dpost logits
    d_prior = q - p  # dKL(p || q)/dprior logits
    n = b * t
    torch.testing.assert_close(g_post, scale * 0.2 * d_post / n)
    torch.testing.assert_close(g_prior, scale * 0.8 * d_prior / n)


def test_kl_scale_is_capped_and_not_updated_by_report(monkeypatch):
    torch.manual_seed(0)
    model = WorldModel(make_config(), image_space(), ACT)
    data = preprocess(random_batch(2, 6), torch.device("cpu"))
    gen = torch.Generator().manual_seed(8)
    big = (3 * torch.randn(2, 6, 8, 8, generator=gen)).requires_grad_()
    _patched_logits(model, monkeypatch, big, torch.zeros(2, 6, 8, 8))
    _, _, metrics = model.loss(data)
    assert metrics["wmkl_mean"] > 3.5 * 1.1  # would grow the scale, but it is capped at 1.0
    assert model.kl_adapt.scale == 1.0
    with torch.no_grad():
        model.kl_adapt.scale.fill_(0.5)
    model.report(data, contextlib.nullcontext)
    assert model.kl_adapt.scale == 0.5


def test_loss_terms_by_hand(wm):
    data = preprocess(random_batch(2, 4, seed=3), torch.device("cpu"))
    torch.manual_seed(3)
    loss, post, metrics = wm.loss(data, update_kl=False)
    feat = wm.rssm.features(post)
    image = wm.decoder(feat)["image"].mean
    image_loss = ((image - data["image"]) ** 2).sum((-3, -2, -1))  # summed, not averaged
    reward_raw = wm.heads["reward"](feat).pred
    reward_loss = (reward_raw - symlog(data["reward"])) ** 2
    cont_logit = torch.special.logit(wm.heads["cont"](feat).mean.double()).float()
    cont_loss = F.binary_cross_entropy_with_logits(cont_logit, data["cont"], reduction="none")
    torch.testing.assert_close(metrics["image_loss_mean"], image_loss.mean())
    torch.testing.assert_close(metrics["reward_loss_mean"], reward_loss.mean())
    torch.testing.assert_close(metrics["cont_loss_mean"], cont_loss.mean(), rtol=1e-4, atol=1e-5)
    total = sum(metrics[f"{k}_loss_mean"] for k in ("image", "reward", "cont", "kl"))
    torch.testing.assert_close(loss, total)
    assert loss.dtype == torch.float32 and loss.ndim == 0
    assert metrics["model_loss_mean"] == loss.detach()
    for name in ("prior_ent", "post_ent", "reward_pos_loss", "reward_neg_acc", "cont_rate", "kl_loss_std",
                 "wmkl_scale_std"):
        assert name in metrics
    torch.testing.assert_close(metrics["cont_avg"], data["cont"].mean())
    assert 0 < metrics["prior_ent"] <= 8 * math.log(8) + 1e-5


@pytest.mark.parametrize("head", ["image", "reward", "cont"])
def test_heads_backprop_into_the_rssm_and_encoder(head):
    # grad_heads = [decoder, reward, cont]: with every other loss scale (the KL's too) at zero, the
    # model loss of one head alone still trains the encoder and the RSSM through the posterior.
    scales = {f"loss_scales.{k}": float(k == head) for k in ("kl", "image", "reward", "cont")}
    torch.manual_seed(0)
    model = WorldModel(make_config(**scales), image_space(), ACT)
    data = preprocess(random_batch(2, 3), torch.device("cpu"))
    loss, _, metrics = model.loss(data)
    torch.testing.assert_close(loss, metrics[f"{head}_loss_mean"])
    shared = [model.encoder.cnn.net[0].weight, model.rssm.obs_out.linear.weight, model.rssm.gru.linear.weight,
              model.rssm.initial]
    grads = torch.autograd.grad(loss, shared + [model.rssm.img_stats.weight], allow_unused=True)
    assert all(g is not None and g.abs().sum() > 0 for g in grads[:-1])
    assert grads[-1] is None or not grads[-1].any()  # the prior head is trained by the KL only


def test_imagined_rewards_are_symexp_of_the_head_and_cont_a_probability(wm):
    gen = torch.Generator().manual_seed(9)
    states = random_state(wm.rssm, 6, gen)
    with torch.no_grad():
        wm.heads["reward"].head.out.bias.fill_(1.5)  # a non-zero raw output, symexp(1.5) = e^1.5 − 1
    try:
        reward, cont = wm.predict(states, "reward"), wm.predict(states, "cont")
        feat = wm.rssm.features(states)
        raw = wm.heads["reward"].head.out(wm.heads["reward"].layers(feat))[..., 0]
        torch.testing.assert_close(reward, torch.sign(raw) * torch.expm1(raw.abs()))
        logit = wm.heads["cont"].head.out(wm.heads["cont"].layers(feat))[..., 0]
        torch.testing.assert_close(cont, torch.sigmoid(logit))  # the mean, never a sample
    finally:
        with torch.no_grad():
            wm.heads["reward"].head.out.bias.zero_()


def test_model_optimizer_covers_the_world_model_and_decays_only_kernels():
    config = make_config(**{"model_opt.wd": 0.5, "model_opt.lr": 0.1, "encoder.mlp_keys": ".*",
                            "decoder.mlp_keys": ".*"})
    torch.manual_seed(0)
    model = WorldModel(config, vector_space(), ACT)  # with an MLP encoder/decoder too
    named = dict(model.named_parameters())
    assert {id(p) for p in model.opt.params} == {id(p) for p in named.values()}
    for prefix in ("encoder.cnn", "encoder.mlp", "rssm.", "decoder.cnn", "decoder.mlp", "decoder.heads",
                   "heads.reward", "heads.cont"):
        assert any(n.startswith(prefix) for n in named), prefix
    assert "rssm.initial" in named
    data = preprocess(random_batch(2, 3, vectors=True), torch.device("cpu"))
    before = {n: p.detach().clone() for n, p in named.items()}
    loss, _, _ = model.loss(data)
    model.opt.step(0.0 * loss)  # zero gradients: the Adam step is exactly zero, only the decay acts
    factor = 1.0 - 0.5 * 0.1
    decayed = [n for n, p in named.items() if not torch.equal(p, before[n])]
    for name in decayed:
        torch.testing.assert_close(named[name], before[name] * factor, rtol=0, atol=1e-7)
    assert set(decayed) == {n for n, p in named.items() if p.ndim >= 2}
    kept = set(named) - set(decayed)
    assert "rssm.initial" in kept
    assert {"rssm.gru.norm.weight", "rssm.gru.norm.bias", "rssm.img_stats.bias",
            "heads.reward.head.out.bias"} <= kept
    assert {"encoder.cnn.net.1.norm.weight", "decoder.cnn.net.1.norm.bias"} <= kept  # conv channel norms


# --------------------------------------------------------------------------- learning and report


def _fit(steps, b, t):
    torch.manual_seed(0)
    model = WorldModel(make_config(), image_space(), ACT)
    data = preprocess(pinpad_batch(b, t), torch.device("cpu"))
    history = []
    for _ in range(steps):
        _, metrics = model.train_step(data, contextlib.nullcontext)
        history.append({k: float(metrics[k]) for k in ("image_loss_mean", "model_loss_mean",
                                                        "cont_loss_mean", "model_grad_steps")})
    return history


def test_pinpad_batch_layout():
    batch = pinpad_batch(2, 5)
    assert batch["image"].shape == (2, 5, 64, 64, 3) and batch["image"].dtype == np.uint8
    assert batch["is_first"][:, 0].all() and not batch["is_first"][:, 1:].any()
    assert (batch["action"][:, 0] == 0).all() and (batch["action"][:, 1:].sum(-1) == 1).all()
    # The image changes from one step to the next only where the player moved.
    assert batch["image"].std() > 0


def test_world_model_loss_falls_on_real_pinpad_data():
    # Measured (B 2, T 8): image loss 2325 -> 974 after 40 steps, 668 after 60 (0.25 s a step).
    history = _fit(60, 2, 8)
    assert history[-1]["model_grad_steps"] == 60
    assert history[-1]["image_loss_mean"] < 0.5 * history[0]["image_loss_mean"]
    assert history[-1]["model_loss_mean"] < 0.5 * history[0]["model_loss_mean"]


@pytest.mark.slow
def test_world_model_loss_falls_far_within_200_steps():
    # Measured (B 4, T 8): image loss 2326 -> 89 after 200 steps; cont loss 0.61 -> 0.02.
    history = _fit(200, 4, 8)
    assert history[-1]["image_loss_mean"] < 0.1 * history[0]["image_loss_mean"]
    assert history[-1]["cont_loss_mean"] < 0.25 * history[0]["cont_loss_mean"]


def test_report_open_loop_video(wm):
    data = preprocess(random_batch(7, 8), torch.device("cpu"))
    scale = wm.kl_adapt.scale.clone()
    out = wm.report(data, contextlib.nullcontext)
    video = out["openl_image"]
    # [T, 3H (truth, model, error), 6W (six sequences), C] uint8.
    assert video.shape == (8, 3 * 64, 6 * 64, 3) and video.dtype == np.uint8
    truth = (data["image"][:6].numpy() * 255).astype(np.uint8)
    np.testing.assert_allclose(video[:, :64, 64:128].astype(int), truth[1].astype(int), atol=1)
    assert "image_loss_mean" in out and torch.equal(wm.kl_adapt.scale, scale)
    # The middle row is the model's (an untrained one: far from the truth, open loop too), the bottom row
    # (model - truth + 1) / 2 of the two rows above it, up to their uint8 rounding.
    top, middle, bottom = (video[:, i * 64:(i + 1) * 64].astype(float) / 255 for i in range(3))
    assert np.abs(middle[5:] - top[5:]).mean() > 0.1
    np.testing.assert_allclose(bottom, np.clip((middle - top + 1) / 2, 0, 1), atol=1.5 / 255)
    # The still: frames 4, 5, 6, 7 (from the last context step on) side by side.
    strip = out["openl_image_strip"]
    assert strip.shape == (3 * 64, 4 * 6 * 64, 3)
    np.testing.assert_array_equal(strip[:, : 6 * 64], video[4])
    np.testing.assert_array_equal(strip[:, -6 * 64:], video[7])


@pytest.mark.parametrize("t", [2, 5, 6])
def test_report_of_a_short_chunk_predicts_at_least_its_last_step_open_loop(wm, t, monkeypatch):
    # Chunks of 6 steps or less observe all but the last step (5 steps from 6 on).
    data = preprocess(random_batch(2, t), torch.device("cpu"))
    calls = []
    imagine = wm.rssm.imagine
    monkeypatch.setattr(wm.rssm, "imagine", lambda action, state: calls.append(action.shape[1]) or
                        imagine(action, state))
    out = wm.report(data, contextlib.nullcontext)
    video = out["openl_image"]
    assert calls == [t - min(5, t - 1)]  # the steps predicted open loop
    assert video.shape == (t, 3 * 64, 2 * 64, 3)
    truth = (torch.cat(list(data["image"]), 2) * 255).round().to(torch.uint8).numpy()  # [T, H, 2W, C]
    np.testing.assert_allclose(video[:, :64].astype(int), truth.astype(int), atol=1)
    assert out["openl_image_strip"].shape[0] == 3 * 64


@pytest.mark.parametrize("key", ["encoder.cnn_keys", "encoder.mlp_keys", "decoder.cnn_keys", "decoder.mlp_keys"])
def test_a_key_pattern_that_is_no_regular_expression_is_a_value_error(key):
    # A ValueError, which the agent's builder reports as a config error (not a traceback of re.error).
    with pytest.raises(ValueError, match=r"the key pattern '\[vec' is not a regular expression"):
        WorldModel(make_config(**{key: "[vec"}), vector_space(), ACT)


def test_image_keys_of_different_sizes_are_refused_when_the_model_is_built():
    two = gym.spaces.Dict({"image": IMAGE, "map": gym.spaces.Box(0, 255, (32, 32, 3), np.uint8)})
    with pytest.raises(ValueError, match="one size"):
        WorldModel(make_config(**{"encoder.cnn_keys": ".*", "decoder.cnn_keys": "image"}), two, ACT)
    with pytest.raises(ValueError, match="one size"):
        WorldModel(make_config(**{"encoder.cnn_keys": "image", "decoder.cnn_keys": ".*"}), two, ACT)
    model = WorldModel(make_config(**{"encoder.cnn_keys": "image", "decoder.cnn_keys": "image"}), two, ACT)
    assert model.encoder.cnn_keys == model.decoder.cnn_keys == ["image"]


# --------------------------------------------------------------------------- precision

# Measured on this CPU (the fixed Pin Pad batch below, B 4, T 8, untrained debug model, sampling seeds 0-7):
# |bf16 − float32| was <= 1.6e-4 relative for the image and model loss, and <= 1.9e-2 relative for the KL,
# which moves whenever a sampled latent flips (0-4.7% of the 2048 latents flip between the two precisions);
# the reward and continue losses, also moved by flips, by <= 11% relative. Wrong casts this catches: feeding the
# bf16-rounded image as the target moves the image loss by 1.1e-3 relative (2x the bound) at seed 0.
BF16_TOLERANCE = {"image_loss_mean": (5e-4, 0.0), "model_loss_mean": (5e-4, 0.0),
                  "kl_loss_mean": (4e-2, 0.0), "reward_loss_mean": (0.15, 0.01), "cont_loss_mean": (0.15, 0.01)}


def test_bf16_losses_match_float32():
    torch.manual_seed(0)
    model = WorldModel(make_config(), image_space(), ACT)
    data = preprocess(pinpad_batch(4, 8), torch.device("cpu"))

    def losses(context):
        torch.manual_seed(0)
        with torch.no_grad(), context:
            embed = model.encoder(data)
            _, post, metrics = model.loss(data, update_kl=False)
        return embed.dtype, post, {k: float(metrics[k]) for k in BF16_TOLERANCE}

    dtype32, post32, full = losses(contextlib.nullcontext())
    dtype16, post16, half = losses(torch.autocast("cpu", dtype=torch.bfloat16))
    assert dtype32 == torch.float32 and dtype16 == torch.bfloat16  # autocast really ran in bf16
    assert post16["logit"].dtype == torch.float32  # logits, KL and losses stay float32
    for key, (rtol, atol) in BF16_TOLERANCE.items():
        assert abs(half[key] - full[key]) <= rtol * abs(full[key]) + atol, (key, full[key], half[key])
    assert half["image_loss_mean"] != full["image_loss_mean"]


def test_rssm_sampler_matches_the_categorical_and_passes_straight_through_gradients():
    from director.rssm import RSSM
    rssm = RSSM(8, 4, 5, 8, 2, 8, unimix=0.1)
    torch.manual_seed(0)
    logit = torch.randn(1, 4, 5).expand(100000, 4, 5).clone().requires_grad_()
    sample = rssm._sample(logit)
    assert torch.equal(sample.sum(-1), torch.ones(100000, 4))  # exactly one-hot
    probs = 0.9 * torch.softmax(logit[0], -1) + 0.1 / 5
    assert (sample.mean(0) - probs).abs().max() < 0.01  # 3 standard errors at 1e5 draws
    weights = torch.randn(4, 5)
    (sample * weights).sum().backward()
    grad_st = logit.grad.clone()
    logit.grad = None
    mixed = 0.9 * torch.softmax(logit, -1) + 0.1 / 5
    (mixed * weights).sum().backward()
    torch.testing.assert_close(grad_st, logit.grad)  # gradient of the probs
    mode = rssm._sample(logit[:1], sample=False)
    assert torch.equal(mode.argmax(-1), logit[0].argmax(-1)[None])


def test_rssm_without_norm_counts_each_dense_bias_once():
    """With `rssm.norm: none` the Dense layers carry biases (docs/algorithm.md §1.1); obs_step's split projections
    (§1.3, `Dense.partial`) must equal img_in / obs_out applied to the concatenations, each bias added once."""
    from director.rssm import RSSM
    torch.manual_seed(0)
    rssm = RSSM(deter=6, stoch=3, classes=4, units=5, act_dim=2, embed_dim=7, norm="none")
    with torch.no_grad():
        for layer in (rssm.img_in.linear, rssm.obs_out.linear):
            layer.bias.copy_(torch.linspace(-1.0, 1.0, layer.bias.numel()))
    gen = torch.Generator().manual_seed(1)
    prev = random_state(rssm, 4, gen)
    action, embed = torch.randn(4, 2, generator=gen), torch.randn(4, 7, generator=gen)
    post = rssm.obs_step(prev, action, embed, torch.zeros(4), sample=False)
    deter = rssm.gru(rssm.img_in(torch.cat([prev["stoch"].reshape(4, -1), action], -1)), prev["deter"])
    logit = rssm.obs_stats(rssm.obs_out(torch.cat([deter, embed], -1))).reshape(4, 3, 4)
    torch.testing.assert_close(post["deter"], deter)
    torch.testing.assert_close(post["logit"], logit)
    torch.manual_seed(2)
    observed, _ = rssm.observe(embed[:, None], action[:, None], torch.zeros(4, 1), state=prev)
    torch.testing.assert_close(observed["deter"][:, 0], deter)
    torch.testing.assert_close(observed["logit"][:, 0], logit)
