"""Director (director/hierarchy.py, docs/algorithm.md §3-§8): acting with goals, what its update hands each level."""

import math

import gymnasium as gym
import numpy as np
import pytest
import torch

from director import config as cfg
from director import goal_rewards as gr
from director.envs import make_env
from director.hierarchy import skill_usage
from director.run.build import make_agent
from director.spaces import ActionSpace
from director.trajectory import abstract_traj, split_traj

IMAGE = gym.spaces.Dict({"image": gym.spaces.Box(0, 255, (64, 64, 3), np.uint8)})
TINY = {"rssm.deter": 32}  # the update's bookkeeping does not depend on the sizes


def director_config(*presets, **overrides):
    return cfg.build(["pinpad", "debug", *presets], {"agent": "director", "task": "pinpad_three", **TINY, **overrides})


def make_director(*presets, continuous=False, **overrides):
    torch.manual_seed(0)
    config = director_config(*presets, **overrides)
    if continuous:
        return make_agent(config, IMAGE, ActionSpace(gym.spaces.Box(-1, 1, (2,), np.float32)), torch.device("cpu"))
    env = make_env(config.task)
    return make_agent(config, env.observation_space, ActionSpace(env.action_space), torch.device("cpu"))


def pinpad_batch(b=4, t=12, seed=0, continuous=False):
    rng = np.random.default_rng(seed)
    env = make_env("pinpad_three")
    obs, _ = env.reset(seed=seed)
    keys = {"image": [], "reward": [], "is_first": [], "is_last": [], "is_terminal": [], "action": []}
    for i in range(b * t):
        a = 0 if i % t == 0 else int(rng.integers(5))
        if i % t:
            obs, reward, *_ = env.step(a)
        else:
            reward = 0.0
        keys["image"].append(obs["image"])
        keys["reward"].append(reward)
        keys["is_first"].append(i % t == 0)
        keys["is_last"].append(False)
        keys["is_terminal"].append(False)
        action = rng.uniform(-1, 1, 2).astype(np.float32) if continuous else np.eye(5, dtype=np.float32)[a]
        keys["action"].append(action * (i % t != 0))
    return {k: np.asarray(v).reshape(b, t, *np.asarray(v).shape[1:]) for k, v in keys.items()}


def obs_at(batch, t, first):
    obs = {k: v[:, t] for k, v in batch.items() if k != "action"}
    obs["is_first"] = np.asarray(first)
    return obs


def capture(agent):
    """Records the trajectory `imagine` returns and the ones the worker's and the manager's updates receive."""
    seen = {}
    for name, owner, method in (("traj", agent, "imagine"), ("worker", agent.worker, "update"),
                                ("manager", agent.manager, "update")):
        original = getattr(owner, method)

        def wrapped(*args, original=original, name=name):
            if name != "traj":
                seen[name] = dict(args[0])
            out = original(*args)
            if name == "traj":
                seen[name] = out
            return out
        setattr(owner, method, wrapped)
    return seen


# --------------------------------------------------------------------------- acting


def test_skill_usage_entropy():
    skills = torch.eye(8)[torch.arange(8)][:, None].repeat(1, 8, 1)  # each latent uses all 8 classes once
    assert skill_usage(skills).item() == pytest.approx(math.log(8), rel=1e-5)
    same = torch.eye(8)[torch.zeros(8, dtype=torch.long)][:, None].repeat(1, 8, 1)
    assert skill_usage(same).item() == pytest.approx(0.0, abs=1e-6)


def test_goals_switch_every_k_steps_per_env():
    agent = make_director(env_skill_duration=4)
    batch = pinpad_batch(b=2)
    state, goals = None, []
    # Env 1 starts its episode 2 steps after env 0: different phases.
    for t in range(12):
        first = [t == 0, t == 2]
        out, state = agent.policy(obs_at(batch, t, first), state)
        goals.append(state["carry"]["goal"].clone())
        steps = state["carry"]["step"]
        assert steps.device.type == "cpu"  # the goal clock lives on the host
        assert steps.tolist() == [t + 1, (t - 2 + 1) if t >= 2 else t + 1]
    changed = [[not torch.equal(goals[t][i], goals[t - 1][i]) for i in range(2)] for t in range(1, 12)]
    env0 = [t for t in range(1, 12) if changed[t - 1][0]]
    env1 = [t for t in range(1, 12) if changed[t - 1][1]]
    assert env0 == [4, 8]  # every K = 4 steps from its episode start
    assert env1 == [2, 6, 10]  # re-chosen at its episode start, then every 4 steps


def test_reference_clock_is_not_reset_at_episode_start():
    agent = make_director(env_skill_duration=4, reset_goal_clock=False)
    batch = pinpad_batch(b=2)
    state = None
    for t in range(6):
        _, state = agent.policy(obs_at(batch, t, [t == 0, t in (0, 2)]), state)
    assert state["carry"]["step"].tolist() == [6, 6]  # one global clock


def test_goal_images_are_decoded_only_while_a_video_is_recorded():
    agent = make_director()
    calls = []
    original = agent.goal_image
    agent.goal_image = lambda goal: calls.append(goal) or original(goal)
    batch = pinpad_batch(b=2)
    out, state = agent.policy(obs_at(batch, 0, [True, True]))
    assert "log_goal" not in out and not calls
    out, state = agent.policy(obs_at(batch, 1, [False, False]), state, video=True)
    assert len(calls) == 1 and out["log_goal"].shape == (2, 64, 64, 3)
    torch.testing.assert_close(torch.as_tensor(out["log_goal"]), original(state["carry"]["goal"]).float())


def test_a_greedy_manager_takes_its_mode_in_eval_mode_only():
    agent = make_director(greedy_manager=True)
    obs = obs_at(pinpad_batch(b=2), 0, [True, True])

    def mode_goal(latent):
        with torch.no_grad():
            return agent.goal_ae.decode(agent.manager.policy(latent).mode())

    _, state = agent.policy(obs, None, "eval")
    torch.testing.assert_close(state["carry"]["goal"], mode_goal(state["latent"]))
    _, state = agent.policy(obs, None, "train")  # sampled: another skill than the mode for some latent
    assert not torch.equal(state["carry"]["goal"], mode_goal(state["latent"]))


# --------------------------------------------------------------------------- learning


def test_imagination_passes_the_step_index_and_switches_goals_at_multiples_of_k():
    agent = make_director()
    seen = capture(agent)
    agent.update(pinpad_batch())
    traj = seen["traj"]
    assert traj["deter"].shape[0] == 17
    for t in range(17):
        # A goal stays what it was unless t is a multiple of K = 8.
        same = torch.equal(traj["goal"][t], traj["goal"][t - 1]) if t else False
        assert same == (t % 8 != 0), t


def test_a_reinforce_worker_imagines_off_the_tape_and_no_level_sees_the_others_gradient():
    agent = make_director()
    seen = capture(agent)
    agent.update(pinpad_batch())
    assert agent.worker.grad == "reinforce"
    assert not any(v.requires_grad for v in seen["traj"].values())
    assert not any(v.requires_grad for v in seen["worker"].values())
    assert not any(v.requires_grad for v in seen["manager"].values())


def test_a_backprop_worker_learns_through_the_dynamics_but_not_through_the_managers_choices():
    agent = make_director(continuous=True)
    actor = list(agent.worker.actor.parameters())
    reaches = {}

    def reaches_actor(value):
        grads = torch.autograd.grad(value.sum(), actor, retain_graph=True, allow_unused=True)
        return any(g is not None and g.abs().sum() > 0 for g in grads)

    original = agent.worker.update

    def update(traj):  # look at the graph before the worker's own step frees it
        n = traj["deter"].shape[1] // 2
        reaches.update(states=reaches_actor(traj["deter"][1]), starts=reaches_actor(traj["deter"][0, :n]),
                       reward=reaches_actor(traj["reward_goal"]))
        return original(traj)

    agent.worker.update = update
    seen = capture(agent)
    agent.update(pinpad_batch(continuous=True))
    assert agent.worker.grad == "backprop"
    worker, manager = seen["worker"], seen["manager"]
    # The worker's actions, and through the dynamics the states and goal rewards after them, carry the
    # actor's gradient; the imagination starts (segment 0's first states) do not.
    assert worker["action"].requires_grad and reaches == {"states": True, "starts": False, "reward": True}
    assert not worker["goal"].requires_grad and not worker["skill"].requires_grad  # the manager's choices
    assert not any(v.requires_grad for v in manager.values())  # the manager learns from a detached trajectory


def test_the_update_leaves_the_world_model_to_its_own_loss():
    agent = make_director()
    data = agent.preprocess(pinpad_batch())
    before = [p.detach().clone() for p in agent.wm.parameters()]
    post, _ = agent.wm.train_step(data, agent.autocast)
    after_wm = [p.detach().clone() for p in agent.wm.parameters()]
    agent.update_behavior(post, data)
    assert all(torch.equal(a, b) for a, b in zip(after_wm, agent.wm.parameters()))
    assert any(not torch.equal(a, b) for a, b in zip(before, after_wm))


def test_diagnostics_score_each_segments_own_goal_at_its_end_and_the_new_goal_at_the_last_state():
    """algorithm.md §8 step 7 on a hand-made trajectory (H = 16, K = 8, one-hot states and goals e_i):
    `goal_reach_rate` compares the goal a segment pursued, goal_{end−1}, with the state at its end;
    `success_manager` reads the last goal reward, of the goal just drawn at s_16; `skill_usage` is the entropy
    of the skills chosen at t = 0."""
    agent = make_director()
    e = torch.eye(agent.config.rssm.deter)
    goal = torch.stack([torch.cat([e[0].expand(8, -1), e[1].expand(8, -1), e[i][None]]) for i in (2, 1)], 1)
    deter = e[5].expand(17, 2, -1).clone()
    deter[8] = torch.stack([e[0], -e[0]])  # segment 0: reached by trajectory 0 only
    deter[16] = e[1]  # segment 1: reached by both; trajectory 1's new goal at s_16 is where it stands
    skill = torch.zeros(17, 2, 8, 8)
    skill[:, 0, :, 0] = 1.0
    skill[0, 1, :, 1] = 1.0  # the two trajectories start with different skills ...
    skill[1:, 1, :, 0] = 1.0  # ... and end with the same
    traj = {"goal": goal, "deter": deter, "skill": skill,
            "reward_goal": gr.goal_reward("cosine_max", goal, deter)}
    metrics = agent.diagnostics(traj)
    assert metrics["goal_reach_rate"].item() == pytest.approx(3 / 4)
    assert metrics["success_manager"].item() == pytest.approx(1 / 2)
    assert metrics["skill_usage"].item() == pytest.approx(math.log(2), rel=1e-5)


def test_a_delta_manager_proposes_goals_relative_to_the_state():
    # algorithm.md §3: with `manager_delta` the goal is g = h_t + dec(z).
    agent = make_director(manager_delta=True)
    deter = torch.tanh(torch.randn(3, agent.config.rssm.deter) * 3)
    latent = {"deter": deter, "stoch": agent.wm.rssm.get_stoch(deter)}
    with torch.no_grad():
        skill, goal = agent._propose(latent)
        torch.testing.assert_close(goal, deter + agent.goal_ae.decode(skill))


PRESETS = ["no_goal_ae", "goal_reward_cosine_max", "goal_reward_inner", "goal_reward_inner_normed",
           "goal_reward_l2", "expl_manager", "expl_worker", "expl_both", "expl_none", "worker_task_reward"]


@pytest.mark.parametrize("preset", PRESETS)
def test_each_reward_reaches_the_critics_its_preset_routes_it_to(preset):
    agent = make_director(preset)
    config = director_config(preset)
    seen = capture(agent)
    expl_calls = []
    expl_reward = agent.goal_ae.expl_reward

    def recorded_expl_reward(deter):  # the exploration reward is sampled: keep what the update computed
        expl_calls.append((deter.detach().clone(), expl_reward(deter)))
        return expl_calls[-1][1]
    agent.goal_ae.expl_reward = recorded_expl_reward
    metrics = agent.update(pinpad_batch())
    traj, worker, manager = seen["traj"], seen["worker"], seen["manager"]
    states = {k: traj[k][1:] for k in ("deter", "stoch")}
    with torch.no_grad():  # recomputed from the imagined states: the model did not change since
        extr = agent.wm.predict(states, "reward")
        skill = traj["skill"] if config.goal_autoencoder else None
        goal = gr.goal_reward(config.goal_reward, traj["goal"], traj["deter"], skill, agent.goal_ae)
    torch.testing.assert_close(traj["reward_goal"], goal)
    if "reward_extr" in traj:
        torch.testing.assert_close(traj["reward_extr"], extr)
    if "reward_expl" in traj:  # eq. 6 of the states arrived at, s_1 .. s_H
        ((deter, reward),) = expl_calls
        torch.testing.assert_close(deter, traj["deter"][1:])
        torch.testing.assert_close(traj["reward_expl"], reward.float())
        assert traj["reward_expl"].shape == goal.shape and (traj["reward_expl"] >= 0).all()
    else:
        assert not expl_calls
    for level, received, view, scales in (("worker", worker, split_traj, config.worker_rews),
                                          ("manager", manager, abstract_traj, config.manager_rews)):
        expected = view(traj, 8, config.discount)
        critics = {k for k in ("extr", "expl", "goal") if scales[k]}
        assert set(getattr(agent, level).critics) == critics, level
        for key in critics:
            torch.testing.assert_close(received[f"reward_{key}"], expected[f"reward_{key}"])
            # The critic of `key` trained on exactly this reward.
            torch.testing.assert_close(metrics[f"{level}_{key}_imag_reward_mean"], received[f"reward_{key}"].mean())
        assert not {f"{level}_{k}_critic_loss" for k in ("extr", "expl", "goal") if not scales[k]} & set(metrics)
    # The manager's action is its skill: an 8x8 code, or with no goal autoencoder the goal itself.
    torch.testing.assert_close(manager["action"], traj["skill"][::8])
    if not config.goal_autoencoder:
        assert manager["action"].shape[-1] == config.rssm.deter
        torch.testing.assert_close(traj["goal"], traj["skill"])


@pytest.mark.parametrize("name", gr.SKILL_REWARDS)
def test_skill_goal_rewards_are_refused_without_the_goal_autoencoder(name):
    # They score the manager's skill, which the no_goal_ae manager does not have: refused when built,
    # not at the first update after the prefill.
    with pytest.raises(cfg.ConfigError, match=f"goal_reward '{name}'.*goal_autoencoder: false"):
        make_director("no_goal_ae", goal_reward=name)
    assert make_director(goal_reward=name).goal_name == name


def test_worker_inputs_are_checked_and_taken_in_any_order():
    for inputs in (["deter", "skill"], []):
        with pytest.raises(cfg.ConfigError, match="worker_inputs .* one or more of deter, stoch, goal, delta"):
            make_director(worker_inputs=inputs)
    agent = make_director(worker_inputs=["stoch", "goal", "deter"])
    batch = pinpad_batch()
    _, state = agent.policy(obs_at(batch, 0, [True] * 4))
    latent, goal = state["latent"], state["carry"]["goal"]
    flat = torch.cat([latent["stoch"].flatten(-2), goal, latent["deter"]], -1)
    with torch.no_grad():
        torch.testing.assert_close(agent.worker.policy(agent._worker_state(latent, goal)).logits,
                                   agent.worker.actor(flat).logits)
    metrics = agent.update(batch)
    assert torch.isfinite(metrics["worker_actor_loss"]) and metrics["worker_actor_grad_overflow"] == 0


# --------------------------------------------------------------------------- report


def test_report_goal_videos_hold_start_goal_and_rollout_rows():
    agent = make_director(worker_report_horizon=8)
    report = agent.report(pinpad_batch())
    for name in ("manager", "prior", "replay"):
        video = report[f"task_impl_{name}_image"]
        assert video.shape == (9, 3 * 64, 4 * 64, 3) and video.dtype == np.uint8
        start, goal, rollout = video[:, :64], video[:, 64:128], video[:, 128:]
        assert (start == start[0]).all() and (goal == goal[0]).all()  # start and goal are held
        np.testing.assert_array_equal(rollout[0], start[0])  # the rollout begins at the start
    strip = report["goal_strip"]
    np.testing.assert_array_equal(strip[:, :4 * 64], report["task_impl_manager_image"][0])


def test_goal_video_rows_are_the_start_the_decoded_goal_and_the_worker_rollout():
    agent = make_director(worker_report_horizon=4)
    torch.manual_seed(1)
    deter = torch.randn(2, agent.config.rssm.deter) * 3  # two distinct starts, goals and rollouts
    start = {"deter": torch.tanh(deter), "stoch": agent.wm.rssm.get_stoch(torch.tanh(deter))}
    goal = torch.tanh(torch.randn(2, agent.config.rssm.deter) * 3)
    torch.manual_seed(2)
    with torch.no_grad():
        video = agent._goal_video(start, goal)
        torch.manual_seed(2)  # the rollout again, step by step: the worker's samples and the prior's
        states = [start]
        for _ in range(4):
            action = agent.worker.policy(agent._worker_state(states[-1], goal)).sample()
            states.append(agent.wm.rssm.img_step(states[-1], action))
        frames = [agent.wm.decode_image({k: s[k][:, None] for k in ("deter", "stoch")})[:, 0] for s in states]
        target = agent.goal_image(goal)

    def row(images):  # [2, H, W, C] in [0, 1] -> the video's uint8 row, samples side by side
        return (images.clamp(0, 1) * 255).to(torch.uint8).permute(1, 0, 2, 3).reshape(64, 2 * 64, 3).numpy()
    assert video.shape == (5, 3 * 64, 2 * 64, 3)
    for t, frame in enumerate(frames):
        np.testing.assert_array_equal(video[t, :64], row(frames[0]))    # the start, held
        np.testing.assert_array_equal(video[t, 64:128], row(target))    # the decoded goal, held
        np.testing.assert_allclose(video[t, 128:], row(frame), atol=1)  # the rollout's frame t (rounding)
    assert not np.array_equal(video[4, 128:], video[0, 128:])  # it moves
