"""Trajectory views (docs/algorithm.md §6): weights, the worker's split and the manager's abstract trajectory."""

import pytest
import torch

from director.trajectory import abstract_traj, cumulative_weight, split_traj

H, N, K = 16, 3, 8


def test_cumulative_weight():
    cont = torch.tensor([[1.0, 0.0], [0.5, 1.0], [0.8, 1.0]])
    weight = cumulative_weight(cont, 0.9)
    # weight_t = Π_{i<=t} (γ·cont_i) / γ: weight_0 = cont_0.
    expected = torch.tensor([[1.0, 0.0], [0.9 * 0.5, 0.0], [0.9 * 0.5 * 0.9 * 0.8, 0.0]])
    torch.testing.assert_close(weight, expected)


def hand_traj():
    """A 17-step trajectory whose entries encode their own indices."""
    t = torch.arange(H + 1, dtype=torch.float32)
    n = torch.arange(N, dtype=torch.float32)
    value = t[:, None] * 10 + n[None]  # [17, N]: 10·t + n
    cont = torch.full((H + 1, N), 0.9)
    cont[0] = 1.0
    cont[5, 1] = 0.5
    return {
        "deter": value[..., None].repeat(1, 1, 2),
        "goal": 1000 + value[..., None].repeat(1, 1, 2),
        "skill": value[..., None, None].repeat(1, 1, 2, 2),
        "action": value[..., None],
        "cont": cont,
        "weight": torch.ones(H + 1, N),
        "reward_goal": value[1:] / 10,  # reward for arriving at s_t is t (+ n/10)
    }


def test_split_traj_segments_and_ordering():
    traj = hand_traj()
    out = split_traj(traj, K, 0.99)
    assert out["deter"].shape == (K + 1, 2 * N, 2)
    assert out["reward_goal"].shape == (K, 2 * N)
    # Segment-major: columns 0..N-1 are segment 0, N..2N-1 segment 1.
    for j in range(2):
        for b in range(N):
            col = j * N + b
            assert out["deter"][:, col, 0].tolist() == [10 * (8 * j + i) + b for i in range(K + 1)]
            # 8 rewards for arriving at 8j+1 .. 8j+8.
            expected = [(8 * j + i) + b / 10 for i in range(1, K + 1)]
            assert out["reward_goal"][:, col].tolist() == pytest.approx(expected)
    # Index 8 is shared: the last state of segment 0 is the first of segment 1.
    assert torch.equal(out["deter"][-1, :N], out["deter"][0, N:])
    # Goal bootstrap: the last goal of each segment is its first goal.
    assert torch.equal(out["goal"][-1], out["goal"][0])
    assert out["goal"][-1, N, 0].item() == 1000 + 80  # segment 1 starts at t = 8
    assert out["goal"][-2, 0, 0].item() == 1000 + 70  # the others untouched
    # Weight restarts at each segment's first cont (quirk): segment 1 starts at cont_8.
    cont = traj["cont"]
    seg1 = torch.cumprod(0.99 * cont[8:17, 1], 0) / 0.99
    assert torch.allclose(out["weight"][:, N + 1], seg1)
    assert out["weight"][0, N + 1].item() == pytest.approx(cont[8, 1].item())


def test_split_traj_needs_whole_segments():
    traj = {k: v[:-1] for k, v in hand_traj().items()}
    with pytest.raises(ValueError, match="segments of 8"):
        split_traj(traj, K, 0.99)


def test_abstract_traj_rewards_cont_and_discount():
    traj = hand_traj()
    out = abstract_traj(traj, K, 0.99)
    assert out["deter"][:, :, 0].tolist() == [[10 * t + b for b in range(N)] for t in (0, 8, 16)]
    assert torch.equal(out["action"], traj["skill"][[0, 8, 16]])
    cont = traj["cont"]
    r = traj["reward_goal"]
    for j in range(2):
        for b in range(N):
            w = torch.cumprod(cont[8 * j: 8 * j + 8, b], 0)  # cont of the departing states
            expected = (w * r[8 * j: 8 * j + 8, b]).sum() / 8  # an average, not a sum
            assert out["reward_goal"][j, b].item() == pytest.approx(expected.item(), rel=1e-6)
    assert out["cont"][0].tolist() == pytest.approx(cont[0].tolist())
    assert out["cont"][1].tolist() == pytest.approx(cont[1:9].prod(0).tolist())
    assert out["cont"][2].tolist() == pytest.approx(cont[9:17].prod(0).tolist())
    # One manager step is discounted once by γ.
    expected_w = torch.cumprod(0.99 * out["cont"], 0) / 0.99
    assert torch.allclose(out["weight"], expected_w)


def col(values):
    """A [time, N = 1] tensor of one trajectory's values."""
    return torch.tensor(values)[:, None]


def test_the_worked_example_of_algorithm_md_section_6():
    """docs/algorithm.md §6, H = 4, K = 2, one trajectory, written out entry by entry.

    Unlike `hand_traj`, the start's continuation c_0 is not 1, so the tables pin where c_0 enters: the first
    weight of segment 0 and of the manager, and the manager's first reward and continuation.
    """
    g = 0.9
    c = [0.5, 0.9, 0.8, 0.7, 0.6]  # c_0 .. c_4
    r = [1.0, 2.0, 3.0, 4.0]  # r_1 .. r_4, the reward for arriving at s_1 .. s_4
    A, B, C = 100.0, 200.0, 300.0
    traj = {
        "deter": col([0.0, 1.0, 2.0, 3.0, 4.0])[..., None],  # s_t = t
        "goal": col([A, A, B, B, C])[..., None],
        "skill": col([A, A, B, B, C])[..., None],
        "action": col([10.0, 11.0, 12.0, 13.0, 14.0])[..., None],
        "cont": col(c),
        "weight": cumulative_weight(col(c), g),
        "reward_extr": col(r),
    }
    worker = split_traj(traj, 2, g)
    assert worker["deter"][..., 0].T.tolist() == [[0.0, 1.0, 2.0], [2.0, 3.0, 4.0]]
    assert worker["reward_extr"].T.tolist() == [[1.0, 2.0], [3.0, 4.0]]
    assert worker["goal"][..., 0].T.tolist() == [[A, A, A], [B, B, B]]  # the bootstrap goal is the segment's
    expected = [[c[0], g * c[0] * c[1], g**2 * c[0] * c[1] * c[2]],
                [c[2], g * c[2] * c[3], g**2 * c[2] * c[3] * c[4]]]  # each segment restarts (§10)
    torch.testing.assert_close(worker["weight"].T, torch.tensor(expected))

    manager = abstract_traj(traj, 2, g)
    assert manager["deter"][:, 0, 0].tolist() == [0.0, 2.0, 4.0]
    assert manager["action"][:, 0, 0].tolist() == [A, B, C]
    torch.testing.assert_close(manager["reward_extr"][:, 0], torch.tensor([
        (c[0] * r[0] + c[0] * c[1] * r[1]) / 2,
        (c[2] * r[2] + c[2] * c[3] * r[3]) / 2]))
    torch.testing.assert_close(manager["cont"][:, 0], torch.tensor([c[0], c[1] * c[2], c[3] * c[4]]))
    torch.testing.assert_close(manager["weight"][:, 0], torch.tensor([
        c[0], g * c[0] * c[1] * c[2], g**2 * c[0] * c[1] * c[2] * c[3] * c[4]]))


def test_a_terminal_start_weighs_nothing_in_the_managers_view_or_the_workers_first_segment():
    """cont_0 = 1 − is_terminal of the start (algorithm.md §4): imagined from a terminal state, a trajectory
    has zero weight at every manager step and in segment 0, and the manager's first reward is 0. Segment 1
    restarts at its own first continuation (§6, §10), so it keeps a weight."""
    traj = hand_traj()
    traj["cont"][0, 2] = 0.0  # trajectory 2 starts at a terminal state
    manager = abstract_traj(traj, K, 0.99)
    assert manager["cont"][0].tolist() == [1.0, 1.0, 0.0]
    assert manager["weight"][:, 2].tolist() == [0.0, 0.0, 0.0]
    assert manager["reward_goal"][0, 2].item() == 0.0
    assert manager["reward_goal"][1, 2].item() > 0.0
    worker = split_traj(traj, K, 0.99)
    assert worker["weight"][:, 2].tolist() == [0.0] * (K + 1)
    assert (worker["weight"][:, N + 2] > 0).all()
