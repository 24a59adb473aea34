"""docs/results/pinpad_visits.py and pinpad_probe.py: which episodes their summaries are over."""

import numpy as np
from scripts import load_script

from director.envs.pinpad import PinPad


def _episode(player, length):
    """A replay episode of `length` frames with the player standing at cell `player` (x, y)."""
    env = PinPad("three")
    env.reset(seed=0)
    env.player = player
    frame = env.render()
    actions = np.zeros((length, 5), np.float32)
    actions[1:, 0] = 1.0
    return {"image": np.stack([frame] * length), "action": actions, "reward": np.zeros(length, np.float32)}


def _write(folder, episodes):
    folder.mkdir(parents=True)
    for i, episode in enumerate(episodes):
        length = len(episode["reward"])
        np.savez_compressed(folder / f"20240101T0000000000{i:02d}-{i:032x}-{length}.npz", **episode)


def test_the_distinct_pads_are_counted_over_full_length_episodes_only(tmp_path, capsys):
    # Two full-length episodes on pad 1, then one that a stop cut short, off the pads: 1 pad per full episode
    # (not 2 / 3 per episode, counting the cut one).
    _write(tmp_path / "replay", [_episode((2, 2), 6), _episode((2, 2), 6), _episode((7, 6), 3)])
    visits = load_script("docs/results/pinpad_visits.py")
    visits.main([str(tmp_path)])
    out = capsys.readouterr().out
    assert "episodes 3 (2 of full length); distinct pads per full-length episode: mean 1.00, last 10 mean 1.00" in out
    assert visits.full_length_pads([2001, 2001, 300, 2001, 90], [3, 2, 1, 3, 0], n=2) == (8 / 3, 2.5, 3)


def test_the_prefill_episodes_are_those_the_prefill_began():
    visits = load_script("docs/results/pinpad_visits.py")
    assert visits.prefill_episodes([2001] * 8, 8000, 4) == 4   # 2,000 steps per env: each env's first episode
    assert visits.prefill_episodes([2001] * 8, 5000, 4) == 4   # 1,250 per env, as the first Pin Pad runs
    assert visits.prefill_episodes([2001] * 12, 10000, 4) == 8  # 2,500 per env: the second ones begin in it
    assert visits.prefill_episodes([2001] * 8, 8000, 1) == 4   # one env: episodes begun at 0, 2001, 4002, 6003
    assert visits.prefill_episodes([2001] * 8, 0, 4) == 0


def test_the_probe_takes_no_agent_episode_into_the_prefill_group(tmp_path):
    # 8k prefill steps on 4 envs begin the first 4 of these episodes; `--episodes 8` must not add the agent's next 4.
    _write(tmp_path / "replay", [{"reward": np.full(2001, i, np.float32)} for i in range(10)])
    probe = load_script("docs/results/pinpad_probe.py")
    first = probe.load_episodes(tmp_path, True, 8, fill=8000, envs=4)
    assert [int(e["reward"][0]) for e in first] == [0, 1, 2, 3]
    assert [int(e["reward"][0]) for e in probe.load_episodes(tmp_path, True, 2, fill=8000, envs=4)] == [0, 1]
    assert [int(e["reward"][0]) for e in probe.load_episodes(tmp_path, False, 3)] == [7, 8, 9]
