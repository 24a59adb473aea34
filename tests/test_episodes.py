"""Episode statistics and videos (director/run/episodes.py), and the task metrics the envs provide."""

import numpy as np
import pytest

from director.envs import episode_metrics
from director.envs.crafter import CrafterScore, crafter_score
from director.run.episodes import EpisodeStats, VideoRecorder, side_by_side


def _step(reward, first=False, last=False, **logs):
    transition = {"reward": np.float32(reward), "is_first": first, "is_last": last}
    transition.update({k: np.float32(v) for k, v in logs.items()})
    return transition


def test_episode_stats_values_on_a_hand_made_episode():
    stats = EpisodeStats(sum_keys="^log_gem$", mean_keys="^log_(gem|speed)$", max_keys="^log_speed$")
    rewards = [0.0, 1.0, 0.0, 0.05, 2.0]
    gems = [0, 0, 3, 1, 0]
    speed = [0.5, 1.5, 1.0, 2.0, 0.0]
    out = None
    for t, (r, g, s) in enumerate(zip(rewards, gems, speed)):
        # a second env's episode interleaved must not leak into env 0's statistics
        assert stats.add(_step(7.0, first=t == 0, log_gem=9, log_speed=9, log_zero=0), worker=1) is None
        out = stats.add(_step(r, first=t == 0, last=t == 4, log_gem=g, log_speed=s, log_zero=0), worker=0)
        if t < 4:
            assert out is None
    assert out["episode/length"] == 4                               # steps - 1
    assert out["episode/score"] == pytest.approx(3.05)
    assert out["episode/reward_rate"] == pytest.approx(2 / 5)       # rewards >= min + 0.1: 1.0 and 2.0
    assert out["logs/sum_gem"] == pytest.approx(4.0)
    assert out["logs/mean_gem"] == pytest.approx(0.8)
    assert out["logs/mean_speed"] == pytest.approx(1.0)
    assert out["logs/max_speed"] == pytest.approx(2.0)
    assert "logs/sum_zero" not in out and "logs/max_gem" not in out  # always zero / not matched


def test_a_log_value_counts_every_episode_from_its_first_nonzero_one_on_and_over_a_resume():
    stats = EpisodeStats("^$", "^$", "^log_achievement_.*")
    unlocked = [0, 1, 0, 0, 1]  # per episode; the first never unlocks it

    def episode(stats, value):
        out = {}
        for t in range(3):
            out = stats.add(_step(0.0, first=t == 0, last=t == 2, log_achievement_wood=value * (t == 1)), worker=0)
        return out.get("logs/max_achievement_wood")

    logged = [episode(stats, value) for value in unlocked[:3]]
    restored = EpisodeStats("^$", "^$", "^log_achievement_.*")
    restored.load_state_dict(stats.state_dict())
    logged += [episode(restored, value) for value in unlocked[3:]]
    assert logged == [None, 1.0, 0.0, 0.0, 1.0]  # the mean of the logged ones is the unlock rate since the first
    assert EpisodeStats("^$", "^$", "^$").state_dict() == {}


def test_task_metrics_come_from_the_env_registry():
    assert episode_metrics("pinpad_three") == []
    (score,) = episode_metrics("crafter_reward")
    assert isinstance(score, CrafterScore)


def test_crafter_score_over_all_episodes_so_far_and_its_state():
    stats = EpisodeStats("^$", "^$", "^$", [CrafterScore()])
    episodes = [{"wood": [0, 1, 2], "stone": [0, 0, 0]}, {"wood": [0, 0, 0], "stone": [0, 0, 1]}]
    scores = []
    for logs in episodes:
        for t in range(3):
            values = {f"log_achievement_collect_{name}": v[t] for name, v in logs.items()}
            out = stats.add(_step(0.0, first=t == 0, last=t == 2, **values), worker=0)
        scores.append(out["episode/crafter_score"])
    # success rates after two episodes: wood 1/2, stone 1/2
    assert scores[0] == pytest.approx(crafter_score({"collect_wood": 1.0, "collect_stone": 0.0}))
    assert scores[1] == pytest.approx(crafter_score({"collect_wood": 0.5, "collect_stone": 0.5}))
    state = stats.state_dict()
    assert state == {"achievements": {"achievement_collect_wood": 1, "achievement_collect_stone": 1},
                     "episodes_with_achievements": 2}
    restored = EpisodeStats("^$", "^$", "^$", [CrafterScore()])
    restored.load_state_dict(state)
    assert restored.state_dict() == state
    # Without achievement logs (another task) there is no score.
    assert "episode/crafter_score" not in EpisodeStats("^$", "^$", "^$", [CrafterScore()]).add(
        _step(1.0, first=True, last=True), worker=0)


def frame_obs(t, first=False, last=False, n=2):
    return {"image": np.full((n, 4, 4, 3), t, np.uint8), "is_first": np.array([first] * n),
            "is_last": np.array([last] * n)}


def test_video_of_env_0s_next_episode_with_the_policy_images_beside_the_frames():
    recorder = VideoRecorder(("image",))
    goal = {"action": np.zeros((2, 5)), "log_goal": np.full((2, 4, 4, 3), 0.5, np.float32)}
    assert not recorder.recording(frame_obs(0, first=True))  # not wanted yet
    assert recorder.add(frame_obs(0, first=True), goal) == {}
    recorder.wanted = True
    assert not recorder.recording(frame_obs(1))  # waits for the next episode start
    videos = {}
    for t, (first, last) in enumerate([(True, False), (False, False), (False, True)]):
        obs = frame_obs(10 + t, first, last)
        assert recorder.recording(obs)
        videos = recorder.add(obs, goal)
        assert bool(videos) == last
    assert set(videos) == {"episode/policy_image", "episode/policy_image_with_goal"}
    np.testing.assert_array_equal(videos["episode/policy_image"][:, 0, 0, 0], [10, 11, 12])
    assert videos["episode/policy_image_with_goal"].shape == (3, 4, 8, 3)
    assert (videos["episode/policy_image_with_goal"][:, :, 4:] == 127).all()
    assert not recorder.recording(frame_obs(20, first=True))  # one episode per request


def test_a_video_whose_episode_is_dropped_unfinished_records_the_next_episode_instead():
    recorder = VideoRecorder(("image",))
    recorder.wanted = True
    for t, first in ((0, True), (1, False), (5, True), (6, False), (7, False)):  # t=5: env 0 restarted
        assert recorder.recording(frame_obs(t, first=first))
        videos = recorder.add(frame_obs(t, first=first, last=t == 7), {"action": np.zeros((2, 5))})
    np.testing.assert_array_equal(videos["episode/policy_image"][:, 0, 0, 0], [5, 6, 7])
    assert not recorder.recording(frame_obs(8, first=True))


def test_a_video_due_or_half_recorded_at_a_stop_is_due_again_after_the_resume():
    due, half, done = (VideoRecorder(("image",)) for _ in range(3))
    due.wanted = True
    half.wanted = True
    half.recording(frame_obs(0, first=True))  # recording, not finished
    half.add(frame_obs(0, first=True), {"action": np.zeros((2, 5))})
    assert half.frames is not None and not half.wanted
    for source in (due, half):
        resumed = VideoRecorder(("image",))
        resumed.load_state_dict(source.state_dict())
        assert not resumed.recording(frame_obs(1))  # mid-episode: waits for a start
        assert resumed.recording(frame_obs(2, first=True))
    resumed = VideoRecorder(("image",))
    resumed.load_state_dict(done.state_dict())
    assert not resumed.recording(frame_obs(2, first=True))  # nothing was due


def test_side_by_side_repeats_a_grey_image_over_the_frame_channels():
    frame = np.zeros((2, 3, 3), np.uint8)
    out = side_by_side(frame, np.ones((2, 3, 1), np.float32))
    assert out.shape == (2, 6, 3) and (out[:, 3:] == 255).all() and (out[:, :3] == 0).all()


def test_episode_lengths_stop_a_prefill_whose_episodes_are_mostly_shorter_than_the_chunk():
    from director.config import ConfigError
    from director.run.episodes import EpisodeLengths, ShortEpisodes

    def play(lengths_check, lengths):
        for worker, length in enumerate(lengths):
            for t in range(length):
                lengths_check.add({"is_first": t == 0, "is_last": t == length - 1}, worker % 2)
            lengths_check.check()

    check = EpisodeLengths(chunk=64, task="gym:CartPole-v1", sample=8)
    play(check, [70, 80, 20, 90])
    assert check.lengths == [70, 80, 20, 90]  # fewer than 8 episodes: no verdict yet
    with pytest.raises(ShortEpisodes, match=r"5 of the first 8 episodes of gym:CartPole-v1 are shorter than replay"
                                            r".chunk=64 steps \(median \d+\).*--replay.chunk 12 keeps at least 90%"):
        play(check, [12, 15, 30, 40])
    assert issubclass(ShortEpisodes, ConfigError)  # the CLI prints it as one line with exit status 2
    fine = EpisodeLengths(chunk=16, task="t", sample=8)
    play(fine, [12, 15, 30, 40, 70, 80, 20, 90])  # 2 of 8 shorter: no error


def test_episode_lengths_judge_episodes_in_the_order_they_started_not_ended():
    from director.run.episodes import EpisodeLengths

    # 16 envs start together; the odd ones play one short episode (20 transitions) first, every other episode
    # is long (100). The 8 short ones end first, yet only 8 of the 24 episodes of the first 120 steps are short.
    check = EpisodeLengths(chunk=64, task="t", sample=8)
    lengths = {env: ([20] if env % 2 else []) + [100] * 3 for env in range(16)}
    step = {env: 0 for env in range(16)}
    for _ in range(120):
        for env in range(16):
            length = lengths[env][0]
            check.add({"is_first": step[env] == 0, "is_last": step[env] == length - 1}, env)
            step[env] += 1
            if step[env] == length:
                lengths[env].pop(0)
                step[env] = 0
        check.check()  # raised "8 of the first 8 episodes ... are shorter" after step 20, judged as they ended
    assert len(check.lengths) == 24 and sum(length < 64 for length in check.lengths) == 8
    assert check.lengths[:8] == [64, 20] * 4  # envs 0-7: long ones judged once they ran a chunk


def test_episode_lengths_leave_out_an_episode_cut_short_by_a_reset():
    from director.run.episodes import EpisodeLengths

    check = EpisodeLengths(chunk=4, task="t", sample=2)
    for t in range(3):  # cut after 3 transitions: its length is not known
        check.add({"is_first": t == 0, "is_last": False}, 0)
    for t in range(6):
        check.add({"is_first": t == 0, "is_last": t == 5}, 0)
        check.check()
    assert check.lengths == [4]  # the second episode, judged once it ran a chunk


def test_a_log_keys_value_that_is_no_regex_is_a_config_error_naming_the_key():
    from director.config import ConfigError

    with pytest.raises(ConfigError, match=r"train.log_keys_max='\^log_\(' is not a regular expression"):
        EpisodeStats("^$", "^$", "^log_(")
