"""Pin Pad environment (docs/envs.md): layouts, dynamics, rendering, episode bookkeeping."""

import re
import warnings

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from scripts import load_script

from director.envs import EnvError, make_env
from director.envs.pinpad import LAYOUTS, PinPad, make

NOOP, DOWN, UP, RIGHT, LEFT = range(5)

# The reference's layouts as a table, written out independently of the code (eight = seven + pad 8).
LAYOUT_TABLE = {
    "three": "1: x1–4,y1–4; 2: x6–9,y9–12; 3: x11–14,y1–4",
    "four": "1: x1–4,y1–4; 2: x11–14,y9–12; 3: x1–4,y9–12; 4: x11–14,y1–4",
    "five": "1: x1–3,y2–5; 2: x11–14,y10–12; 3: x1–3,y8–11; 4: x11–14,y1–3; 5: x12–14,y5–8",
    "six": "1: x1–3,y1–3; 2: x12–14,y10–12; 3: x1–2,y5–8; 4: x1–3,y10–12; 5: x12–14,y1–3; 6: x13–14,y5–8",
    "seven": "1: x1–3,y1–2 + x1–2,y3; 2: x13–14,y10 + x12–14,y11–12; 3: x1–2,y5–8; "
             "4: x12–14,y1–2 + x13–14,y3; 5: x13–14,y5–8; 6: x1–2,y10 + x1–3,y11–12; 7: x6–9,y11–12",
}
LAYOUT_TABLE["eight"] = LAYOUT_TABLE["seven"] + "; 8: x6–9,y1–2"

# Hand computed: full colour, and floor(0.1 * c + 0.9 * 255) for the tint (0 -> 229, 128 -> 242).
FULL = {1: (255, 0, 0), 2: (0, 255, 0), 3: (0, 0, 255), 4: (255, 255, 0),
        5: (255, 0, 255), 6: (0, 255, 255), 7: (128, 0, 128), 8: (0, 128, 128)}
TINT = {1: (255, 229, 229), 2: (229, 255, 229), 3: (229, 229, 255), 4: (255, 255, 229),
        5: (255, 229, 255), 6: (229, 255, 255), 7: (242, 229, 242), 8: (229, 242, 242)}
WHITE, GREEN, GRAY, BLACK = (255, 255, 255), (223, 255, 223), (192, 192, 192), (0, 0, 0)


def table_pad_cells(row: str) -> dict[int, set[tuple[int, int]]]:
    """Parses one table row into {label: {(x, y), ...}}."""
    pads = {}
    for entry in row.split(";"):
        label, boxes = entry.split(":")
        cells = set()
        for box in boxes.split("+"):
            x0, x1, y0, y1 = re.fullmatch(r"\s*x(\d+)(?:–(\d+))?,y(\d+)(?:–(\d+))?\s*", box).groups()
            for x in range(int(x0), int(x1 or x0) + 1):
                for y in range(int(y0), int(y1 or y0) + 1):
                    cells.add((x, y))
        pads[int(label)] = cells
    return pads


def cell(image, x, y):
    """The 4x4 pixel block [4, 4, 3] of cell (x, y)."""
    return image[4 * y:4 * y + 4, 4 * x:4 * x + 4]


def assert_cell(image, x, y, color):
    block = cell(image, x, y)
    assert (block == np.array(color, np.uint8)).all(), f"cell {(x, y)}: {block[0, 0]} != {color}"


def fresh(layout="three", seed=0):
    env = PinPad(layout)
    env.reset(seed=seed)
    return env


def visit(env, *cells):
    """Puts the player on each cell and stands still there once; returns the rewards."""
    rewards = []
    for xy in cells:
        env.player = xy
        rewards.append(env.step(NOOP)[1])
    return rewards


@pytest.mark.parametrize("layout", list(LAYOUT_TABLE))
def test_layout_pad_cells_match_the_table(layout):
    expected = table_pad_cells(LAYOUT_TABLE[layout])
    tiles = PinPad(layout).tiles
    assert tiles.shape == (14, 16)
    assert len(LAYOUTS[layout]) == len(expected)
    for label, cells in expected.items():
        got = {(int(x), int(y)) for y, x in zip(*np.nonzero(tiles == label))}
        assert got == cells, f"{layout} pad {label}"
    ring = np.ones((14, 16), bool)
    ring[1:-1, 1:-1] = False
    assert (tiles[ring] == -1).all() and (tiles[~ring] >= 0).all()
    pad_cells = set().union(*expected.values())
    assert (tiles > 0).sum() == len(pad_cells)                 # everything else interior is floor


def test_moves_follow_the_action_table():
    env = fresh()
    for action, delta in [(NOOP, (0, 0)), (DOWN, (0, 1)), (UP, (0, -1)), (RIGHT, (1, 0)), (LEFT, (-1, 0))]:
        env.player = (7, 6)                                   # open floor
        env.step(action)
        assert env.player == (7 + delta[0], 6 + delta[1])


def test_walls_block():
    env = fresh()
    for start, action in [((1, 1), UP), ((1, 1), LEFT), ((14, 12), DOWN), ((14, 12), RIGHT),
                          ((7, 1), UP), ((7, 12), DOWN), ((1, 6), LEFT), ((14, 6), RIGHT)]:
        env.player = start
        env.step(action)
        assert env.player == start, (start, action)


def test_noop_on_pad_registers_it_once():
    env = fresh()
    env.player = (2, 2)                                       # pad 1; setting the player registers nothing
    assert list(env.history) == []
    for _ in range(3):
        env.step(NOOP)
        assert list(env.history) == [1]


def test_walking_within_or_back_into_the_same_pad_does_not_reregister():
    env = fresh()
    env.player = (1, 1)
    for action in [RIGHT, RIGHT, DOWN, DOWN, RIGHT]:          # (2,1) ... (4,3), all pad 1
        env.step(action)
        assert list(env.history) == [1]
    env.player = (4, 4)
    env.step(RIGHT)                                           # floor (5, 4)
    env.step(LEFT)                                            # back onto pad 1
    assert list(env.history) == [1]


def test_history_keeps_only_the_last_n_pads():
    env = fresh()                                             # three pads, target 1, 2, 3
    pad = {1: (2, 2), 2: (7, 10), 3: (12, 2)}
    rewards = visit(env, pad[1], pad[3], pad[1], pad[2])
    assert list(env.history) == [3, 1, 2] and rewards == [0.0] * 4
    rewards = visit(env, pad[3])                              # last three are now 1, 2, 3
    assert list(env.history) == [1, 2, 3] and rewards == [10.0]


def test_completing_the_sequence_by_walking_rewards_exactly_once():
    env = fresh()
    env.player = (4, 4)                                       # corner of pad 1
    path = [NOOP, RIGHT] + [DOWN] * 5 + [RIGHT] + [UP] * 5 + [RIGHT] * 5 + [NOOP] * 40
    rewards = [env.step(a)[1] for a in path]
    assert rewards[17] == 10.0                                # step that enters pad 3 at (11, 4)
    assert sum(rewards) == 10.0                               # standing on pad 3 afterwards gives nothing
    assert all(isinstance(r, float) for r in rewards)


def test_countdown_shows_green_for_ten_frames_then_teleports_and_clears():
    destinations = set()
    for seed in range(8):
        env = fresh(seed=seed)
        frames, rewards = [], []
        env.player = (2, 2)
        env.step(NOOP)
        env.player = (7, 10)
        env.step(NOOP)
        env.player = (12, 2)
        for _ in range(11):
            obs, reward, *_ = env.step(NOOP)
            frames.append(obs["image"])
            rewards.append(reward)
            if len(frames) < 11:                             # during the countdown nothing moves or clears
                assert env.player == (12, 2) and tuple(env.history) == (1, 2, 3)
        assert rewards == [10.0] + [0.0] * 10
        floor = [(x, y) for y, x in zip(*np.nonzero(env.tiles == 0))]
        for i, frame in enumerate(frames):
            expected = GREEN if i < 10 else WHITE
            player = (12, 2) if i < 10 else env.player
            for x, y in floor:
                if (x, y) != player:
                    assert_cell(frame, x, y, expected)
            assert_cell(frame, 0, 0, GRAY)                    # walls stay gray
        tile = int(env.tiles[env.player[1], env.player[0]])
        assert tile != -1
        assert list(env.history) == ([tile] if tile > 0 else [])
        assert env.countdown == 0
        destinations.add(env.player)
    assert len(destinations) > 1                              # a random cell, not a fixed one


def test_move_after_teleport_starts_from_the_new_cell():
    for seed in range(6):
        ends = {}
        for action in (NOOP, RIGHT):
            env = fresh(seed=seed)
            visit(env, (2, 2), (7, 10), (12, 2))              # reward, countdown 10
            for _ in range(9):
                env.step(NOOP)
            env.step(action)                                  # countdown hits 0: teleport, then move
            ends[action] = env.player
        x, y = ends[NOOP]
        blocked = env.tiles[y, x + 1] == -1
        assert ends[RIGHT] == ((x, y) if blocked else (x + 1, y))


@pytest.mark.parametrize("layout, stand_on", [("six", 3), ("eight", 7), ("eight", 8)])
def test_pixel_colours_of_pads_player_walls_and_status_bar(layout, stand_on):
    env = fresh(layout)
    pads = table_pad_cells(LAYOUT_TABLE[layout])
    env.player = (7, 6)                                   # open floor, no pad under the player
    image = env.step(NOOP)[0]["image"]
    assert image.shape == (64, 64, 3) and image.dtype == np.uint8
    for label, cells in pads.items():
        for x, y in cells:
            assert_cell(image, x, y, TINT[label])
    assert_cell(image, 7, 6, BLACK)
    assert_cell(image, 8, 6, WHITE)
    for x, y in [(0, 0), (15, 0), (0, 13), (15, 13), (5, 0), (0, 7)]:
        assert_cell(image, x, y, GRAY)
    for x in range(16):                                   # empty status bar
        assert_cell(image, x, 14, GRAY)
        assert_cell(image, x, 15, GRAY)
    # Standing on a pad draws all of that pad in full colour, the others stay tinted.
    x0, y0 = min(pads[stand_on])
    env.player = (x0, y0)
    image = env.step(NOOP)[0]["image"]
    assert_cell(image, x0, y0, BLACK)
    for label, cells in pads.items():
        for x, y in cells - {(x0, y0)}:
            assert_cell(image, x, y, FULL[label] if label == stand_on else TINT[label])


def test_status_bar_draws_history_entry_i_at_x_2i_plus_1():
    env = fresh("eight")
    pads = table_pad_cells(LAYOUT_TABLE["eight"])
    order = [8, 2, 7, 1, 3, 4, 6, 5]
    visit(env, *[min(pads[label]) for label in order])
    env.player = (7, 6)
    image = env.step(NOOP)[0]["image"]
    assert list(env.history) == order
    for i, label in enumerate(order):
        assert_cell(image, 2 * i + 1, 14, FULL[label])
        assert_cell(image, 2 * i, 14, GRAY)
    for x in range(16):
        assert_cell(image, x, 15, GRAY)


def test_render_returns_the_current_frame_and_frames_are_not_shared():
    env = fresh()
    obs, *_ = env.step(RIGHT)
    np.testing.assert_array_equal(env.render(), obs["image"])
    obs["image"][:] = 7                                       # the caller owns the returned array
    np.testing.assert_array_equal(env.step(NOOP)[0]["image"], env.render())
    assert env.render()[0, 0, 0] == 192


def test_episode_truncates_at_2000_steps_and_never_terminates():
    env = fresh("five")
    rng = np.random.default_rng(0)
    for t in range(1, 2001):
        _, _, terminated, truncated, _ = env.step(int(rng.integers(5)))
        assert terminated is False
        assert truncated == (t == 2000), t
    env = PinPad("three", length=5)
    env.reset(seed=0)
    assert [env.step(NOOP)[3] for _ in range(5)] == [False] * 4 + [True]


def test_reset_with_seed_is_reproducible():
    def rollout(seed):
        env = PinPad("four")
        obs, _ = env.reset(seed=seed)
        frames, rewards = [obs["image"]], []
        rng = np.random.default_rng(123)
        for _ in range(300):
            obs, reward, *_ = env.step(int(rng.integers(5)))
            frames.append(obs["image"])
            rewards.append(reward)
        return np.stack(frames), rewards
    a, b = rollout(5), rollout(5)
    np.testing.assert_array_equal(a[0], b[0])
    assert a[1] == b[1]
    spawns = set()
    for seed in range(10):
        env = PinPad("four")
        env.reset(seed=seed)
        spawns.add(env.player)
    assert len(spawns) > 1


def test_reset_spawns_on_every_non_wall_cell_and_clears_state():
    env = fresh()
    visit(env, (2, 2), (7, 10), (12, 2))
    env.reset()
    assert list(env.history) == [] and env.countdown == 0 and env.steps == 0
    spawns = set()
    for _ in range(4000):
        env.reset()
        spawns.add(env.player)
    free = {(int(x), int(y)) for y, x in zip(*np.nonzero(env.tiles != -1))}
    assert len(free) == 14 * 12
    assert spawns == free                                     # pads included, walls never


def test_gymnasium_api_checker_passes():
    env = PinPad("seven")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env, skip_render_check=True)
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    assert env.action_space.n == 5


def test_make_takes_size_and_repeat_and_rejects_bad_values():
    env = make("pinpad_five", size=[64, 64], repeat=1)
    assert isinstance(env, PinPad) and env.layout == "five" and env.target == (1, 2, 3, 4, 5)
    assert make("pinpad_three", size=(64, 64)).layout == "three"
    for size in [(32, 32), [64, 48], 64, "64x64"]:
        with pytest.raises(EnvError, match="64"):
            make("pinpad_three", size=size)
    with pytest.raises(EnvError, match="repeat"):
        make("pinpad_three", repeat=2)
    with pytest.raises(EnvError, match="pinpad_three"):
        make("pinpad_nine")


def test_registry_builds_pinpad_with_a_time_limit():
    env = make_env("pinpad_six", size=[64, 64], repeat=1, length=7)
    env.reset(seed=0)
    assert [env.step(NOOP)[3] for _ in range(7)] == [False] * 6 + [True]
    with pytest.raises(EnvError, match="repeat"):
        make_env("pinpad_six", repeat=4)
    # An option Pin Pad does not take fails and names the ones it takes.
    with pytest.raises(EnvError, match="task 'pinpad_six' takes no env option camera, gray; it takes: size, repeat, "
                                       "length"):
        make_env("pinpad_six", gray=True, camera=1)


def _results_script(name):
    return load_script(f"docs/results/{name}.py")


def test_the_results_script_scores_only_the_last_full_length_episodes():
    visits = _results_script("pinpad_visits")
    lengths = [2001, 2001, 300, 2001, 2001, 90]  # the short ones were cut by stops of the run
    rewards = [40.0, 10.0, 0.0, 20.0, 30.0, 0.0]
    mean, spread, count = visits.last_full_episodes(lengths, rewards, n=3)
    assert count == 3 and mean == 20.0  # episodes 2, 4 and 5: 10, 20, 30
    assert spread == pytest.approx(10.0 / np.sqrt(3))  # sample std 10 over sqrt(3)
    assert visits.last_full_episodes(lengths, rewards, n=20)[:2] == (25.0, pytest.approx(np.std(
        [40, 10, 20, 30], ddof=1) / 2))


def test_the_results_script_reads_the_sequence_prefixes_and_rewards_from_the_frames():
    # docs/results/pinpad_visits.py reads the pad under the player and the env's history from the frames
    # alone; the full sequence 1 -> 2 -> 3 it counts there must be the env's own rewards, over a random episode.
    visits = _results_script("pinpad_visits")
    # Histories as the status bar shows them: 1, 2, 3 registered (the reward), then 1 while the countdown
    # runs, then the clear at the teleport and 2 after it.
    histories = [[], [1], [1], [1, 2], [1, 2, 3], [2, 3, 1], [], [2], [2, 3]]
    assert visits.registered_pads(histories, 3) == [1, 2, 3, 1, 0, 2, 3]
    assert visits.prefix_counts(visits.registered_pads(histories, 3), 3) == [1, 1]  # the clear ends the run
    # Cleared, and pad 3 registered in the same step:
    assert visits.registered_pads([[], [1], [1, 2], [1, 2, 3], [3]], 3) == [1, 2, 3, 0, 3]
    assert visits.prefix_counts([2, 1, 2, 1, 2, 3, 3, 1, 3], 3) == [2, 1]  # 1-2 twice, 1-2-3 once
    assert visits.prefix_counts([1, 2, 3, 2, 3], 3) == [1, 1]  # after a completion the sequence restarts
    env = make_env("pinpad_three")
    rng = np.random.default_rng(0)
    rewarded = 0
    for seed in range(4):  # random episodes of 2,000 steps (about one reward each)
        obs, _ = env.reset(seed=seed)
        frames, reward, histories, rewards, players = [obs["image"]], 0.0, [[]], [0.0], [env.player]
        for _ in range(2000):
            obs, r, *_ = env.step(int(rng.integers(5)))
            frames.append(obs["image"])
            histories.append(list(env.history))
            players.append(env.player)
            rewards.append(r)
            reward += r
        labels = visits.pad_under_player(np.stack(frames), LAYOUTS["three"])
        tiles = env.unwrapped.tiles
        assert labels.tolist() == [max(int(tiles[y, x]), 0) for x, y in players], seed  # the pad under the player
        registered = visits.registered_pads(visits.history_in_status_bar(np.stack(frames), 3), 3)
        prefixes = visits.prefix_counts(registered, 3)
        assert prefixes[-1] == reward / 10 and prefixes[0] >= prefixes[-1], seed
        # The status bar holds the env's history at every frame, and the progress read from it is 3
        # (the whole sequence) at the rewarded steps.
        assert visits.history_in_status_bar(np.stack(frames), 3) == histories, seed
        x, y = visits.player_xy(np.stack(frames))  # the player's cell at every frame, from the pixels alone
        assert list(zip(x.tolist(), y.tolist())) == [tuple(p) for p in players], seed
        progress = visits.sequence_progress(np.stack(frames), 3)
        rewards = np.array(rewards)
        assert (progress[rewards > 0] == 3).all() and ((progress == 2).sum() > 0), seed
        assert set(np.unique(progress)) <= {0, 1, 2, 3}
        rewarded += reward > 0
    env.close()
    assert rewarded >= 2


def test_the_results_script_does_not_count_a_pad_the_player_spawned_on_and_left(tmp_path, capsys):
    # The reset frame shows pad 1 lit under the player, but the env registers a pad only in a step that
    # ends on it: leaving pad 1 with the first move, then entering pads 2 and 3, is no 1 -> 2 -> 3.
    visits = _results_script("pinpad_visits")
    env = fresh()
    env.player = (4, 4)                                       # corner of pad 1
    frames, rewards = [env.render()], [0.0]
    for a in [RIGHT] + [DOWN] * 5 + [RIGHT] + [UP] * 5 + [RIGHT] * 5:
        obs, r, *_ = env.step(a)
        frames.append(obs["image"])
        rewards.append(r)
    assert list(env.history) == [2, 3] and sum(rewards) == 0
    (tmp_path / "replay").mkdir()
    np.savez(tmp_path / "replay" / "episode.npz", image=np.stack(frames), reward=np.array(rewards, np.float32),
             action=np.zeros((len(frames), 5), np.float32))
    visits.main([str(tmp_path)])
    assert "prefixes 1-2: 0, 1-3: 0 reward 0" in capsys.readouterr().out


def _rewarded_episode():
    """A Pin Pad Three episode as the replay stores it (action[t] led to obs t): pads 1 and 2 registered at
    steps 1 and 8, the +10 at step 18, the teleport that clears the history at step 28."""
    env = fresh()
    env.player = (4, 4)                                       # corner of pad 1, as in the walking test above
    path = [NOOP, RIGHT] + [DOWN] * 5 + [RIGHT] + [UP] * 5 + [RIGHT] * 5 + [NOOP] * 12
    frames, rewards, actions = [env.render()], [0.0], [np.zeros(5, np.float32)]
    for a in path:
        obs, r, *_ = env.step(a)
        frames.append(obs["image"])
        rewards.append(r)
        actions.append(np.eye(5, dtype=np.float32)[a])
    n = len(frames)
    return {"image": np.stack(frames), "reward": np.array(rewards, np.float32), "action": np.stack(actions),
            "is_first": np.arange(n) == 0, "is_last": np.arange(n) == n - 1, "is_terminal": np.zeros(n, bool)}


def test_the_prior_script_steps_the_prior_as_the_world_model_loss_does(tmp_path):
    # docs/results/pinpad_prior.py measures the one-step prior at each step from the posterior before it;
    # its KL must be the one the world model's own observe loop (and so its loss) computes.
    import torch

    from director.dists import kl_onehot
    prior_script = _results_script("pinpad_prior")
    agent, _ = prior_script.world_model_agent(["pinpad", "debug"], {}, seed=0)
    episode = _rewarded_episode()
    assert episode["reward"][18] == 10.0 and episode["reward"].sum() == 10.0
    with torch.no_grad():
        data = prior_script.episode_batch(agent, episode)
        post, prior = agent.wm.rssm.observe(agent.wm.encoder(data), data["action"], data["is_first"])
        post = {k: v[0] for k, v in post.items()}
        expected = kl_onehot(post["logit"][1:], prior["logit"][0, 1:]).numpy()
    kl = prior_script.one_step_kl(agent, episode, post)
    assert kl.shape == (len(episode["reward"]) - 1,)
    np.testing.assert_allclose(kl, expected, rtol=1e-4, atol=1e-4)
    shifted = {k: torch.roll(v, 1, 0) for k, v in post.items()}  # the prior from s_{t-2}: must differ
    assert np.abs(prior_script.one_step_kl(agent, episode, shifted)[1:] - kl[1:]).max() > 1e-2
    with torch.no_grad():  # shift 1: the prior of step t takes action[t-1]
        before = {k: post[k][:-1] for k in ("deter", "stoch", "logit")}
        previous = agent.wm.rssm.img_step(before, data["action"][0, :-1])
    np.testing.assert_allclose(prior_script.one_step_kl(agent, episode, post, shift=1),
                               kl_onehot(post["logit"][1:], previous["logit"]).numpy(), rtol=1e-4, atol=1e-4)
    events = prior_script.step_events(episode, 3)  # for t = 1 .. T-1
    assert len(events) == len(kl)
    assert {t + 1: e for t, e in enumerate(events) if e != "other"} == {
        1: "pad registered", 8: "pad registered", 18: "rewarded", 28: "history cleared"}
    summary = prior_script.evaluate(agent, [episode])
    assert set(summary) >= {"posterior reward head where rewarded", "KL(post||prior) at rewarded steps",
                            "one-step prior before a reward: share of samples > 5"}
    # step 18 has 16 steps before it; an untrained prior draws no green floor, so no reward head on such samples
    assert all(np.isfinite(v) for k, v in summary.items() if not k.endswith("on those")), summary


def test_the_prior_script_trains_on_all_but_the_held_out_episodes_and_logs_each_interval(tmp_path, monkeypatch,
                                                                                          capsys):
    import json
    import sys
    prior_script = _results_script("pinpad_prior")
    (tmp_path / "run" / "replay").mkdir(parents=True)
    for i in range(3):
        np.savez(tmp_path / "run" / "replay" / f"{i}.npz", **_rewarded_episode())
    out = tmp_path / "prior.jsonl"
    monkeypatch.setattr("sys.argv", ["pinpad_prior.py", str(tmp_path / "run"), "--out", str(out), "--configs",
                                     "pinpad", "debug", "--updates", "3", "--every", "2", "--held", "1",
                                     "--set", "wmkl.impl=fixed", "wmkl.scale=0.5"])
    prior_script.main()
    assert "training on 2 episodes (62 steps), evaluating on 1 (1 rewarded steps)" in capsys.readouterr().out
    rows = [json.loads(line) for line in out.read_text().splitlines()]
    assert [row["update"] for row in rows] == [1, 2]
    assert all(row["wmkl_scale_mean"] == 0.5 for row in rows)  # --set reached the world model
    assert all(np.isfinite(row["KL(post||prior) at rewarded steps"]) for row in rows)
    # --save keeps the weights, the optimiser and the update count; --load continues from them, counting on;
    # --updates 0 only evaluates; --strip draws the two events.
    import torch
    weights, strip, more = tmp_path / "wm.pt", tmp_path / "strip.png", tmp_path / "more.pt"
    argv = sys.argv[:]
    monkeypatch.setattr("sys.argv", argv + ["--updates", "1", "--save", str(weights)])
    prior_script.main()
    saved = torch.load(weights)
    assert saved["updates"] == 1 and saved["optimizer"]["steps"] == 1
    monkeypatch.setattr("sys.argv", argv + ["--updates", "2", "--load", str(weights), "--save", str(more)])
    saves, save = [], prior_script.save  # --save also writes at every line, so that a stopped run can continue

    def recorded_save(agent, path, updates):
        saves.append(updates)
        save(agent, path, updates)
    monkeypatch.setattr(prior_script, "save", recorded_save)
    prior_script.main()
    assert saves == [2, 3, 3]
    assert [json.loads(line)["update"] for line in out.read_text().splitlines()] == [2, 3]
    assert torch.load(more)["updates"] == 3 and torch.load(more)["optimizer"]["steps"] == 3
    monkeypatch.setattr("sys.argv", argv + ["--updates", "0", "--load", str(weights), "--strip", str(strip)])
    prior_script.main()
    [row] = [json.loads(line) for line in out.read_text().splitlines()]
    assert row["update"] == 1 and "kl" not in row
    for load, same in ((True, True), (False, False)):  # the row is the loaded model's evaluation
        agent, _ = prior_script.world_model_agent(["pinpad", "debug"], {}, seed=0)
        if load:
            agent.wm.load_state_dict(saved["world_model"])
        summary = prior_script.evaluate(agent, [_rewarded_episode()])
        logged = {k: v for k, v in row.items() if k in summary}
        assert (json.dumps(summary, sort_keys=True) == json.dumps(logged, sort_keys=True)) == same  # NaN alike
    import imageio.v3 as iio
    assert iio.imread(strip).shape == (3 * 64, 4 * 64, 3)  # the rewarded step and the two registrations


def test_the_prior_script_finds_the_player_in_env_frames_and_in_decoded_ones(monkeypatch):
    # pinpad_prior.player_found decodes the posterior at t and the one-step prior at t; here a stand-in model
    # "decodes" each state as an env frame: the posterior as frame t, the prior as frame t-1 (a prior that
    # ignores the action), so the posterior finds the player always and the prior exactly where it stood still.
    import types

    import torch
    prior_script = _results_script("pinpad_prior")
    visits = _results_script("pinpad_visits")
    episode = _rewarded_episode()
    env = fresh()
    for x, y in ((0, 0), (15, 13), (4, 4), (9, 2)):  # corners, a pad cell, a floor cell (walls included)
        env.player = (x, y)
        assert visits.player_cells(env.render()[None]) == [y * 16 + x]
    steps = np.arange(len(episode["reward"]))
    frames = torch.tensor(episode["image"] / 255.0)
    rssm = types.SimpleNamespace(img_step=lambda before, action: {"deter": before["deter"]})
    wm = types.SimpleNamespace(rssm=rssm, decode_image=lambda states: frames[states["deter"].long()])
    monkeypatch.setattr(prior_script, "posterior", lambda agent, episode: {
        "deter": torch.tensor(steps), "stoch": torch.zeros(len(steps)), "logit": torch.zeros(len(steps))})
    monkeypatch.setattr(prior_script, "episode_batch", lambda agent, episode: {
        "action": torch.tensor(episode["action"])[None]})
    found = prior_script.player_found(types.SimpleNamespace(wm=wm), [episode], stride=1)
    cells = visits.player_cells(episode["image"])
    moved = cells[1:] != cells[:-1]
    assert 0 < moved.mean() < 1
    assert found["player drawn in its cell: posterior"] == 1.0
    assert found["player drawn in its cell: one-step prior"] == pytest.approx(1 - moved.mean())
    assert found["player drawn in its cell: one-step prior, where it moved"] == 0.0
    assert found["player drawn in its cell: one-step prior at the cell before, where it moved"] == 1.0
    assert found["posterior decoded: squared error per frame at the player's cell"] == 0.0
    # a decoded frame without the player: its cell's whole error (white for black: 4·4 pixels · 3 channels)
    env.player = (9, 2)
    frame = env.render()[None]
    erased = frame / 255.0
    erased[:, 8:12, 36:40] = 1.0
    at_player, elsewhere = prior_script.player_cell_error(erased, frame)
    assert at_player == [48.0] and elsewhere == [0.0]
    at_player, elsewhere = prior_script.player_cell_error(np.roll(erased, 4, axis=2), frame)
    assert at_player == [48.0] and elsewhere[0] > 0


def test_the_warm_start_script_puts_a_saved_world_model_into_a_directors_checkpoint(tmp_path):
    # docs/results/pinpad_warm_start.py: the world model trained alone by pinpad_prior.py (a Dreamer agent's)
    # goes into a Director run's checkpoint, weights and optimiser, and the agent loads it; a world model of
    # other sizes is refused.
    import torch

    from director import config as cfg
    from director.bench import prepare
    prior_script, warm = _results_script("pinpad_prior"), _results_script("pinpad_warm_start")
    alone, _ = prior_script.world_model_agent(["pinpad", "debug"], {}, seed=1)
    batch = prepare(cfg.build(["pinpad", "debug"], {"task": "pinpad_three", "agent": "dreamer", "seed": 1}))[1]
    alone.update(batch)
    prior_script.save(alone, tmp_path / "wm.pt", updates=1)
    config = cfg.build(["pinpad", "debug"], {"task": "pinpad_three", "agent": "director", "seed": 2})
    director = prepare(config)[0]
    state = warm.warm_start({"agent": director.state_dict(), "updates": 0}, torch.load(tmp_path / "wm.pt"))
    director.load_state_dict(state["agent"])
    for key, value in alone.wm.state_dict().items():
        assert torch.equal(director.wm.state_dict()[key], value), key
    assert director.wm.opt.state_dict()["steps"] == 1
    other = prepare(cfg.build(["pinpad", "small"], {"task": "pinpad_three", "agent": "director"}))[0]
    with pytest.raises(SystemExit, match=r"wm\.\S+: the run has \[\d+.*\], the saved world model \["):
        warm.warm_start({"agent": other.state_dict(), "updates": 0}, torch.load(tmp_path / "wm.pt"))


def test_the_prior_script_tells_the_countdown_floor_and_whether_the_prior_draws_it(monkeypatch):
    # pinpad_prior.green_floor reads the light-green floor of the countdown after a +10 from a frame, whatever
    # pad the player stands on (pad 2 is tinted green too); countdown_foreseen counts the one-step prior's
    # samples that draw it at the rewarded steps. Stand-in models "decode" each state as an env frame.
    import types

    import torch
    prior_script = _results_script("pinpad_prior")
    episode = _rewarded_episode()
    green = prior_script.green_floor(episode["image"] / 255.0)
    assert list(np.nonzero(green)[0]) == list(range(18, 28))  # the +10 at step 18, the teleport at 28
    env = fresh()
    env.player = (7, 10)  # on pad 2
    assert not prior_script.green_floor(env.render()[None] / 255.0)[0]
    frames = torch.tensor(episode["image"] / 255.0)
    steps = torch.arange(len(frames), dtype=torch.float32)
    monkeypatch.setattr(prior_script, "posterior", lambda agent, episode: {
        "deter": steps[:, None], "stoch": torch.zeros(len(steps), 1), "logit": torch.zeros(len(steps), 1)})
    monkeypatch.setattr(prior_script, "episode_batch", lambda agent, episode: {
        "action": torch.tensor(episode["action"])[None]})
    for ahead, share in ((1, 1.0), (0, 0.0)):  # a prior that foresees frame t, and one that repeats frame t-1
        rssm = types.SimpleNamespace(img_step=lambda before, action, ahead=ahead: {
            "deter": before["deter"] + ahead, "stoch": before["stoch"]})
        wm = types.SimpleNamespace(
            rssm=rssm, decode_image=lambda states: frames[states["deter"][:, 0].long()],
            predict=lambda states, head: torch.tensor(episode["reward"])[states["deter"][:, 0].long()])
        found = prior_script.countdown_foreseen(types.SimpleNamespace(wm=wm), [episode], samples=4)
        name = "one-step prior before a reward"
        assert found[f"{name}: share of samples drawing the green floor"] == share
        on_drawn, on_others = (found[f"{name}: mean reward head {k}"] for k in ("on those", "on the others"))
        if ahead:
            assert on_drawn == 10.0 and np.isnan(on_others)
        else:
            assert np.isnan(on_drawn) and on_others == 0.0


def test_the_results_script_says_where_the_player_stayed_and_how_often_it_took_each_action():
    visits = _results_script("pinpad_visits")
    episode = _rewarded_episode()  # 31 steps: the first with no action (read as no-op), 13 more no-ops,
    said = visits.where_and_how(episode["image"], episode["action"])  # 5 down, 5 up, 7 right
    assert said.endswith("actions no-op 45%, down 16%, up 16%, right 23%, left 0%"), said
    x, y = visits.player_xy(episode["image"][:2])
    assert (x.tolist(), y.tolist()) == ([4, 4], [4, 4])  # the start, and after the no-op
