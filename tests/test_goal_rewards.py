"""Goal rewards (paper eq. 8 and appendix C, docs/algorithm.md §5): closed forms, indexing, stop-gradient."""

import math

import numpy as np
import pytest
import torch

from director import goal_rewards as gr
from director.dists import OneHotDist

H, N = 16, 3


@pytest.mark.parametrize("name", sorted(gr.STEPWISE))
def test_stepwise_goal_rewards_closed_forms(name):
    g = torch.tensor([[3.0, 4.0, 0.0]])
    f = torch.tensor([[1.0, 2.0, 2.0]])
    gn, fn = 5.0, 3.0
    dot = 11.0
    expected = {
        "cosine_max": dot / max(gn, fn) ** 2,
        "cosine_max_pos": dot / 25,
        "dot": dot,
        "normed_inner": dot / gn**2,
        "normed_inner_clip": min(dot / gn**2, 1.0),
        "normed_inner_clip_pos": min(max(dot / gn**2, 0.0), 1.0),
        "norm": -math.sqrt(4 + 4 + 4),
        "squared": -12.0,
        "normed_squared": -(12.0 / 25) / 3,
        "dir": dot / gn,
        "cosine_lower": dot / gn / max(gn, fn),
        "cosine_lower_pos": dot / gn / 5,
        "cosine_frac": dot / (gn * fn) * (fn / gn),
        "cosine_frac_pos": dot / (gn * fn) * (fn / gn),
        "epsilon": float(np.mean([2.0, 2.0, -2.0]) < 1e-3),
    }[name]
    assert gr.STEPWISE[name](g, f).item() == pytest.approx(expected, rel=1e-5)


@pytest.mark.parametrize("name", sorted(gr.STEPWISE))
def test_stepwise_goal_rewards_past_the_goal_and_opposite_it(name):
    # g = (3, 4, 0), |g| = 5. Opposite: f = -2g (|f| = 10, g.f = -50, g - f = (9, 12, 0)); past it: f = 3g
    # (|f| = 15, g.f = 75, g - f = (-6, -8, 0)). These reach the clips, the positive parts, the larger norm
    # of cosine_lower and the sign of epsilon's mean, which one pair in the same direction does not.
    expected = {  # name: (opposite, past)
        "cosine_max": (-50 / 100, 75 / 225), "cosine_max_pos": (0.0, 75 / 225), "dot": (-50.0, 75.0),
        "normed_inner": (-2.0, 3.0), "normed_inner_clip": (-1.0, 1.0), "normed_inner_clip_pos": (0.0, 1.0),
        "norm": (-15.0, -10.0), "squared": (-225.0, -100.0),
        "normed_squared": (-(81 + 144) / 25 / 3, -(36 + 64) / 25 / 3), "dir": (-10.0, 15.0),
        "cosine_lower": (-50 / 5 / 10, 75 / 5 / 15), "cosine_lower_pos": (0.0, 1.0),
        "cosine_frac": (-1.0 * 5 / 10, 1.0 * 5 / 15), "cosine_frac_pos": (0.0, 5 / 15),
        "epsilon": (0.0, 1.0),  # mean(g - f) = 7 and -14/3: only a mean below 1e-3 counts
    }[name]
    g = torch.tensor([[3.0, 4.0, 0.0], [3.0, 4.0, 0.0]])
    f = torch.tensor([[-6.0, -8.0, 0.0], [9.0, 12.0, 0.0]])
    assert gr.STEPWISE[name](g, f).tolist() == pytest.approx(list(expected), rel=1e-5)


def test_cosine_max_is_one_only_at_the_goal():
    g = torch.tensor([0.6, -0.3, 0.5])
    assert gr.cosine_max(g, g).item() == pytest.approx(1.0)
    for scale in (0.5, 0.9, 1.1, 2.0):  # under- and overshooting the goal's magnitude
        assert gr.cosine_max(g, scale * g).item() < 1.0 - 1e-3
    assert gr.cosine_max(g, torch.tensor([0.5, -0.3, 0.6])).item() < 1.0
    # Inner products reward overshooting; cosine-max does not.
    assert gr.dot(g, 2 * g) > gr.dot(g, g)
    assert gr.cosine_max(g, 2 * g) < gr.cosine_max(g, g)


def test_trajectory_goal_rewards_and_aliases():
    goal = torch.randn(H + 1, N, 4)
    deter = torch.randn(H + 1, N, 4)
    out = gr.goal_reward("cosine_max", goal, deter)
    assert out.shape == (H, N)
    assert torch.allclose(out[3], gr.cosine_max(goal[4], deter[4]))  # index t-1 = arrival at s_t
    diff = gr.goal_reward("diff", goal, deter)
    unit = goal[2] / goal[2].norm(dim=-1, keepdim=True)
    assert torch.allclose(diff[2], (unit * (deter[3] - deter[2])).sum(-1), atol=1e-6)
    assert torch.equal(gr.goal_reward("inner", goal, deter), gr.goal_reward("dot", goal, deter))
    assert torch.equal(gr.goal_reward("l2", goal, deter), gr.goal_reward("norm", goal, deter))
    assert gr.resolve("inner_normed") == "normed_inner"
    with pytest.raises(ValueError, match="unknown goal_reward 'cosin'; known: cosine_max"):
        gr.goal_reward("cosin", goal, deter)
    with pytest.raises(ValueError, match="needs the goal autoencoder"):
        gr.goal_reward("enclogprob", goal, deter)


def test_goal_reward_does_not_reach_the_goal():
    goal = torch.randn(H + 1, N, 4, requires_grad=True)
    deter = torch.randn(H + 1, N, 4, requires_grad=True)
    gr.goal_reward("cosine_max", goal, deter).sum().backward()
    assert goal.grad is None and deter.grad is not None


class KnownEncoder:
    """Stands in for the goal autoencoder: q(z | g) has the same known probabilities for every goal."""

    def __init__(self, probs):
        self.probs = probs  # [latents, classes]
        self.seen = None

    def encode(self, goal):
        self.seen = goal
        logits = self.probs.log().expand(*goal.shape[:-1], *self.probs.shape)
        return OneHotDist(logits, event_dims=2)


def skills(index, latents=2, classes=3):
    """One-hot skills [H+1, N, latents, classes] with class `index` in every latent."""
    return torch.nn.functional.one_hot(torch.full((H + 1, N, latents), index), classes).float()


def test_encoder_log_probability_rewards_of_the_skill_at_the_goal():
    probs = torch.tensor([[0.5, 0.3, 0.2], [0.1, 0.6, 0.3]])
    encoder = KnownEncoder(probs)
    goal, deter = torch.randn(H + 1, N, 4), torch.randn(H + 1, N, 4)
    logprob = gr.goal_reward("enclogprob", goal, deter, skills(1), encoder)
    assert logprob.shape == (H, N)
    torch.testing.assert_close(logprob, torch.full((H, N), math.log(0.3) + math.log(0.6)))
    assert torch.equal(encoder.seen, goal[1:])  # the goals of s_1 .. s_H, not the states
    prob = gr.goal_reward("encprob", goal, deter, skills(1), encoder)
    torch.testing.assert_close(prob, torch.full((H, N), 0.3 * 0.6))


@pytest.mark.parametrize("name, at_the_skill", [("enc_normed_cos", 1.0), ("enc_normed_squared", 0.0)])
def test_normed_encoder_rewards_are_best_when_the_encoder_is_sure_of_the_skill(name, at_the_skill):
    goal, deter = torch.randn(H + 1, N, 4), torch.randn(H + 1, N, 4)
    sure = KnownEncoder(torch.tensor([[1e-6, 1.0, 1e-6], [1e-6, 1.0, 1e-6]]))
    torch.testing.assert_close(gr.goal_reward(name, goal, deter, skills(1), sure), torch.full((H, N), at_the_skill),
                               atol=1e-4, rtol=0)
    assert (gr.goal_reward(name, goal, deter, skills(0), sure) < at_the_skill - 0.1).all()  # sure of another skill


def test_encoder_rewards_score_the_skill_in_use_at_each_arrival():
    """Entry t − 1 is the reward for arriving at s_t (algorithm.md §5), so it scores skill_t: skills that change
    every step, and a known q(z | g). enc_normed_squared is −mean over latents × classes of (p − z)², divided
    by ‖p‖² = Σ p² (a mean, where enc_normed_cos sums)."""
    probs = torch.tensor([[0.5, 0.3, 0.2], [0.1, 0.6, 0.3]])
    encoder = KnownEncoder(probs)
    goal, deter = torch.randn(H + 1, N, 4), torch.randn(H + 1, N, 4)
    index = torch.arange(H + 1) % 3  # the class of skill_t, in both latents
    skill = torch.nn.functional.one_hot(index[:, None, None].expand(H + 1, N, 2), 3).float()
    logprob = gr.goal_reward("enclogprob", goal, deter, skill, encoder)
    expected = probs.log()[0, index[1:]] + probs.log()[1, index[1:]]  # [H]
    torch.testing.assert_close(logprob, expected[:, None].expand(H, N))
    code = skill[1:, 0]  # [H, 2, 3]
    expected = -((probs - code) ** 2).mean((-2, -1)) / probs.square().sum()
    squared = gr.goal_reward("enc_normed_squared", goal, deter, skill, encoder)
    torch.testing.assert_close(squared, expected[:, None].expand(H, N))
