"""Tests for director/replay.py (docs/algorithm.md §9.1)."""

import io
import pathlib
import warnings

import numpy as np
import pytest

from director import checkpoint
from director.replay import Replay

IMAGE = (4, 4, 3)
ACTIONS = 3


def make_episode(length: int, tag: int) -> dict[str, np.ndarray]:
    """An episode whose steps are identifiable: reward[t] = tag * 1000 + t, image filled with tag."""
    steps = np.arange(length)
    is_first = steps == 0
    is_last = steps == length - 1
    action = np.zeros((length, ACTIONS), np.float32)
    action[1:, 0] = 1.0
    return {
        "image": np.full((length, *IMAGE), tag % 256, np.uint8),
        "vector": np.stack([steps, np.full(length, tag)], -1).astype(np.float32),
        "reward": (tag * 1000 + steps).astype(np.float32),
        "is_first": is_first, "is_last": is_last, "is_terminal": is_last.copy(),
        "action": action,
    }


def transitions(episode: dict[str, np.ndarray]):
    length = len(episode["reward"])
    for t in range(length):
        step = {key: value[t] for key, value in episode.items()}
        step["log_goal"] = np.float32(7.0)
        yield step


def decode(batch):
    """(tag, start) of every sampled chunk, recovered from the reward values."""
    reward = batch["reward"][:, 0].astype(np.int64)
    return reward // 1000, reward % 1000


def test_chunk_shapes_dtypes_and_is_first_layout():
    replay = Replay(None, capacity=10_000, chunk=8, seed=1)
    episode = make_episode(20, tag=1)
    episode["is_first"][::3] = True  # stored flags must not leak into the chunk's is_first
    replay.add_episode(episode)
    batch = replay.sample(5)
    assert batch["image"].shape == (5, 8, *IMAGE) and batch["image"].dtype == np.uint8
    assert batch["action"].shape == (5, 8, ACTIONS) and batch["action"].dtype == np.float32
    assert batch["reward"].shape == (5, 8) and batch["is_terminal"].dtype == bool
    expected_first = np.zeros((5, 8), bool)
    expected_first[:, 0] = True
    np.testing.assert_array_equal(batch["is_first"], expected_first)
    # Every chunk is a contiguous slice [i, i + 8) of the episode, for all keys alike.
    _, start = decode(batch)
    for row, i in enumerate(start):
        np.testing.assert_array_equal(batch["reward"][row], 1000 + np.arange(i, i + 8))
        np.testing.assert_array_equal(batch["vector"][row, :, 0], np.arange(i, i + 8))
        np.testing.assert_array_equal(batch["is_last"][row], np.arange(i, i + 8) == 19)
        assert 0 <= i <= 20 - 8


def test_short_episodes_are_dropped_and_counted():
    replay = Replay(None, capacity=10_000, chunk=8)
    replay.add_episode(make_episode(7, tag=1))
    for step in transitions(make_episode(5, tag=2)):
        replay.add(step)
    assert replay.episodes == 0 and len(replay) == 0
    assert replay.stats()["dropped_short"] == 2
    replay.add_episode(make_episode(8, tag=3))
    assert replay.episodes == 1 and replay.steps == 8
    assert set(decode(replay.sample(20))[0]) == {3}


def test_add_inserts_only_complete_episodes_per_worker():
    replay = Replay(None, capacity=10_000, chunk=4, seed=0)
    done, unfinished = make_episode(10, tag=1), make_episode(30, tag=2)
    with pytest.raises(RuntimeError, match="no complete episode"):
        replay.sample(1)
    # Interleave two workers; worker 1 never finishes its episode.
    steps_done, steps_unfinished = list(transitions(done)), list(transitions(unfinished))
    for t in range(29):
        replay.add(steps_unfinished[t], worker=1)
        if t < 10:
            replay.add(steps_done[t], worker=0)
    assert replay.episodes == 1 and replay.steps == 10
    tags, _ = decode(replay.sample(200))
    assert set(tags) == {1}
    # A new is_first on worker 1 clears its unfinished buffer: the next episode stands alone.
    for step in transitions(make_episode(6, tag=3)):
        replay.add(step, worker=1)
    assert replay.steps == 16 and sorted(e["reward"][0] // 1000 for e in replay._episodes) == [1, 3]


def test_end_unfinished_keeps_each_workers_steps_as_an_episode_ended_at_its_newest_step(tmp_path):
    replay = Replay(tmp_path, capacity=10_000, chunk=4, seed=0)
    long, short = make_episode(30, tag=1), make_episode(30, tag=2)
    for t, (a, b) in enumerate(zip(transitions(long), transitions(short))):
        if t < 9:
            replay.add(a, worker=0)
        if t < 3:  # shorter than the chunk: dropped and counted
            replay.add(b, worker=1)
    assert replay.episodes == 0
    assert replay.end_unfinished() == 9 and replay.end_unfinished() == 0
    assert replay.episodes == 1 and replay.steps == 9 and replay.stats()["dropped_short"] == 1
    (kept,) = replay._episodes
    np.testing.assert_array_equal(kept["reward"], long["reward"][:9])
    np.testing.assert_array_equal(kept["is_last"], np.arange(9) == 8)  # set at the newest step only
    assert not kept["is_terminal"].any()                                # not a terminal state
    # On disk as any episode, and a worker's next steps start a new buffer.
    reloaded = Replay(tmp_path, capacity=10_000, chunk=4)
    assert reloaded.load() == (1, 9)
    for step in list(transitions(long))[9:]:
        replay.add(step, worker=0)
    assert replay.episodes == 2 and replay.steps == 30
    np.testing.assert_array_equal(replay._episodes[1]["reward"], long["reward"][9:])


def test_unfinished_episodes_saved_at_a_checkpoint_are_ended_by_the_next_load(tmp_path):
    replay = Replay(tmp_path, capacity=10_000, chunk=4, seed=0)
    first, second, short = make_episode(30, tag=1), make_episode(30, tag=2), make_episode(30, tag=3)
    for t, (a, b, c) in enumerate(zip(transitions(first), transitions(second), transitions(short))):
        if t < 9:
            replay.add(a, worker=0)
        if t < 20:
            replay.add(b, worker=1)
        if t < 3:  # shorter than the chunk: not written
            replay.add(c, worker=2)
        if t == 6:
            assert replay.save_unfinished() == 7 + 7  # an earlier checkpoint's copy, replaced below
    assert replay.save_unfinished() == 9 + 20
    assert replay.episodes == 0  # still in progress here
    unfinished = tmp_path / "unfinished"
    assert [p.name.split("-")[0] for p in sorted(unfinished.iterdir())] == ["worker0", "worker1"]
    for step in list(transitions(second))[20:]:  # worker 1's episode ends: its unfinished copy goes
        replay.add(step, worker=1)
    assert [p.name.split("-")[0] for p in unfinished.iterdir()] == ["worker0"]

    # The run dies here; the next load ends worker 0's episode at its newest saved step, as the newest episode.
    reloaded = Replay(tmp_path, capacity=10_000, chunk=4)
    assert reloaded.load() == (2, 39) and reloaded.recovered_steps == 9
    assert not list(unfinished.iterdir())
    older, ended = reloaded._episodes
    np.testing.assert_array_equal(older["reward"], second["reward"])
    np.testing.assert_array_equal(ended["reward"], first["reward"][:9])
    np.testing.assert_array_equal(ended["is_last"], np.arange(9) == 8)
    assert not ended["is_terminal"].any()
    assert Replay(tmp_path, capacity=10_000, chunk=4).load() == (2, 39)  # ended once, not again

    # A stop that ends the episodes itself leaves no unfinished copy behind.
    replay.end_unfinished()
    assert not list(unfinished.iterdir())
    assert Replay(None, capacity=100, chunk=4).save_unfinished() == 0  # no directory: nothing written


def test_a_crash_between_an_episode_file_and_the_removal_of_its_unfinished_copy_keeps_the_episode_once(
        tmp_path, monkeypatch):
    episode = make_episode(12, tag=1)
    replay = Replay(tmp_path, capacity=100, chunk=4)
    steps = list(transitions(episode))
    for step in steps[:7]:
        replay.add(step, worker=3)
    replay.save_unfinished()  # a checkpoint sees 7 steps
    (copy,) = (tmp_path / "unfinished").iterdir()
    # The episode ends and its file is written, but the run dies before the unfinished copy is removed.
    monkeypatch.setattr(replay, "_forget_unfinished", lambda worker: None)
    for step in steps[7:]:
        replay.add(step, worker=3)
    assert copy.exists() and copy.name[len("worker3-"):-len(".npz")] in next(tmp_path.glob("*.npz")).name

    reloaded = Replay(tmp_path, capacity=100, chunk=4)
    assert reloaded.load() == (1, 12) and reloaded.recovered_steps == 0  # not 2 episodes and 19 steps
    np.testing.assert_array_equal(reloaded._episodes[0]["reward"], episode["reward"])
    assert not copy.exists() and len(list(tmp_path.glob("*.npz"))) == 1


def test_an_unfinished_episode_ended_by_a_load_that_died_before_removing_it_is_ended_once(tmp_path, monkeypatch):
    replay = Replay(tmp_path, capacity=100, chunk=4)
    for step in list(transitions(make_episode(12, tag=1)))[:7]:
        replay.add(step, worker=0)
    replay.save_unfinished()
    dying = Replay(tmp_path, capacity=100, chunk=4)
    real_unlink = pathlib.Path.unlink
    monkeypatch.setattr(pathlib.Path, "unlink", lambda path, missing_ok=False: None)
    dying.load()  # writes the ended episode, dies before its unfinished copy goes
    monkeypatch.setattr(pathlib.Path, "unlink", real_unlink)
    assert len(list((tmp_path / "unfinished").iterdir())) == 1
    reloaded = Replay(tmp_path, capacity=100, chunk=4)
    assert reloaded.load() == (1, 7) and len(list(tmp_path.glob("*.npz"))) == 1


def test_an_unfinished_file_of_an_older_version_without_a_uuid_is_still_ended(tmp_path):
    (tmp_path / "unfinished").mkdir()
    np.savez(tmp_path / "unfinished" / "worker0.npz", **make_episode(6, tag=2))
    reader = Replay(tmp_path, capacity=100, chunk=4)
    assert reader.load() == (1, 6) and reader.recovered_steps == 6
    assert not list((tmp_path / "unfinished").iterdir())


def test_a_damaged_unfinished_episode_is_skipped_with_a_warning(tmp_path):
    (tmp_path / "unfinished").mkdir()
    (tmp_path / "unfinished" / "worker0.npz").write_bytes(b"cut short")
    np.savez(tmp_path / "unfinished" / "worker1.npz", reward=np.zeros(6, np.float32))  # no is_last
    Replay(tmp_path, capacity=100, chunk=4).add_episode(make_episode(10, tag=1))
    reader = Replay(tmp_path, capacity=100, chunk=4)
    with pytest.warns(RuntimeWarning, match="unreadable unfinished episode"):
        assert reader.load() == (1, 10)
    assert reader.stats()["corrupt_files"] == 2 and not list((tmp_path / "unfinished").iterdir())


def test_a_saved_unfinished_episode_that_is_short_or_not_finite_is_dropped_and_counted(tmp_path):
    (tmp_path / "unfinished").mkdir()
    short, bad = make_episode(3, tag=1), make_episode(8, tag=2)
    bad["reward"][2] = np.nan
    np.savez(tmp_path / "unfinished" / "worker0.npz", **short)
    np.savez(tmp_path / "unfinished" / "worker1.npz", **bad)
    reader = Replay(tmp_path, capacity=100, chunk=4)
    assert reader.load() == (0, 0) and reader.recovered_steps == 0
    assert (reader.stats()["dropped_short"], reader.stats()["nonfinite_dropped"]) == (1, 1)
    assert not list((tmp_path / "unfinished").iterdir())
    # The short one stays on the disk as an ended episode, like any short file, for a run with a smaller chunk.
    smaller = Replay(tmp_path, capacity=100, chunk=2)
    assert smaller.load() == (1, 3)
    np.testing.assert_array_equal(smaller._episodes[0]["reward"], short["reward"])
    assert smaller._episodes[0]["is_last"][-1]

def test_log_keys_are_not_stored_and_episode_stacked_once():
    replay = Replay(None, capacity=10_000, chunk=4)
    episode = make_episode(6, tag=4)
    for step in transitions(episode):
        replay.add(step)
    stored = replay._episodes[0]
    assert set(stored) == set(episode) and not any(key.startswith("log_") for key in replay.sample(2))
    for key, value in episode.items():
        np.testing.assert_array_equal(stored[key], value)
        assert stored[key].dtype == value.dtype and stored[key].flags.c_contiguous
    assert replay._ongoing == {}


def test_eviction_is_fifo_respects_capacity_and_keeps_one():
    replay = Replay(None, capacity=25, chunk=4)
    for tag, length in enumerate([10, 10, 10, 6], start=1):
        replay.add_episode(make_episode(length, tag))
    # 36 steps > 25: the oldest (tag 1) goes, 26 > 25: tag 2 goes as well -> 16 steps.
    assert [int(e["reward"][0]) // 1000 for e in replay._episodes] == [3, 4]
    assert replay.steps == 16 and replay.stats()["evicted"] == 2
    replay.add_episode(make_episode(40, tag=5))  # alone larger than capacity: kept, all others go
    assert [int(e["reward"][0]) // 1000 for e in replay._episodes] == [5]
    assert replay.stats() == {"replay_steps": 40, "replay_episodes": 1, "dropped_short": 0,
                              "evicted": 4, "corrupt_files": 0, "nonfinite_dropped": 0}


def test_episode_choice_is_uniform_over_episodes_not_lengths():
    replay = Replay(None, capacity=10_000, chunk=4, seed=3)
    replay.add_episode(make_episode(10, tag=1))
    replay.add_episode(make_episode(190, tag=2))
    tags = np.concatenate([decode(replay.sample(100))[0] for _ in range(40)])  # 4000 chunks
    share_short = np.mean(tags == 1)
    # Uniform over episodes: 0.5 (std 0.008). Length-weighted would give 10/200 = 0.05.
    assert abs(share_short - 0.5) < 0.04


def test_end_chunk_is_boosted_to_chunk_plus_one_over_length_plus_one():
    length, chunk, draws = 40, 8, 20_000
    replay = Replay(None, capacity=10_000, chunk=chunk, seed=5)
    replay.add_episode(make_episode(length, tag=1))
    starts = np.concatenate([decode(replay.sample(500))[1] for _ in range(draws // 500)])
    counts = np.bincount(starts, minlength=length - chunk + 1)
    assert len(counts) == length - chunk + 1  # never beyond L - T
    end_share = counts[-1] / draws
    # (T + 1) / (L + 1) = 9 / 41 = 0.2195 (std 0.003); unboosted 1/33 = 0.03.
    assert abs(end_share - (chunk + 1) / (length + 1)) < 0.015
    others = counts[:-1] / draws  # each 1 / (L + 1) = 0.0244 (std 0.0011)
    assert np.all(np.abs(others - 1 / (length + 1)) < 0.006)


def test_each_chunk_starts_anywhere_in_its_own_episode():
    # algorithm.md §9.1: the start is drawn from the chosen episode's own length L, so every start in [0, L − T]
    # occurs for a short and for a long episode alike (the long one's last chunks included).
    replay = Replay(None, capacity=10_000, chunk=4, seed=7)
    replay.add_episode(make_episode(6, tag=1))
    replay.add_episode(make_episode(30, tag=2))
    tags, starts = (np.concatenate(parts) for parts in zip(*[decode(replay.sample(100)) for _ in range(20)]))
    assert set(starts[tags == 1].tolist()) == set(range(6 - 4 + 1))
    assert set(starts[tags == 2].tolist()) == set(range(30 - 4 + 1))


def test_prio_starts_boosts_the_first_chunk():
    length, chunk, draws = 40, 8, 20_000
    replay = Replay(None, capacity=10_000, chunk=chunk, seed=6, prio_starts=1.0, prio_ends=0.0)
    replay.add_episode(make_episode(length, tag=1))
    starts = np.concatenate([decode(replay.sample(500))[1] for _ in range(draws // 500)])
    # Range [-8, 33) has 41 slots; 9 of them clip to 0, none boost the end.
    assert abs(np.mean(starts == 0) - 9 / 41) < 0.015
    assert abs(np.mean(starts == length - chunk) - 1 / 41) < 0.006


def test_disk_round_trip_keeps_newest_up_to_capacity(tmp_path):
    first = Replay(tmp_path, capacity=1000, chunk=4, seed=0)
    episodes = [make_episode(length, tag) for tag, length in enumerate([10, 12, 14, 16], start=1)]
    for episode in episodes[:3]:
        first.add_episode(episode)
    for step in transitions(episodes[3]):
        first.add(step, worker=2)
    first.add_episode(make_episode(3, tag=9))  # short: neither kept nor written
    names = sorted(p.name for p in tmp_path.iterdir())
    assert [int(name.rsplit("-", 1)[1][:-4]) for name in names] == [10, 12, 14, 16]
    assert all(len(name.split("-")[1]) == 32 for name in names)

    again = Replay(tmp_path, capacity=1000, chunk=4)
    assert again.load() == (4, 52)
    for stored, episode in zip(again._episodes, episodes):  # oldest first, as inserted
        assert set(stored) == set(episode)
        for key, value in episode.items():
            assert stored[key].dtype == value.dtype
            np.testing.assert_array_equal(stored[key], value)
    assert sorted(p.name for p in tmp_path.iterdir()) == names  # loading writes nothing

    small = Replay(tmp_path, capacity=31, chunk=4)  # 16 + 14 fit, 16 + 14 + 12 does not
    assert small.load() == (2, 30)
    assert [int(e["reward"][0]) // 1000 for e in small._episodes] == [3, 4]
    tiny = Replay(tmp_path, capacity=5, chunk=4)  # the newest is kept even beyond capacity
    assert tiny.load() == (1, 16)


def test_evicted_episode_files_stay_on_disk(tmp_path):
    replay = Replay(tmp_path, capacity=20, chunk=4)
    for tag in range(1, 5):
        replay.add_episode(make_episode(10, tag))
    assert replay.episodes == 2 and len(list(tmp_path.glob("*.npz"))) == 4


def test_corrupt_and_tmp_files_are_skipped(tmp_path):
    writer = Replay(tmp_path, capacity=1000, chunk=4)
    writer.add_episode(make_episode(10, tag=1))
    writer.add_episode(make_episode(11, tag=2))
    newest = max(tmp_path.glob("*.npz"), key=lambda p: p.name)
    data = newest.read_bytes()
    newest.write_bytes(data[: len(data) // 2])  # truncated
    (tmp_path / "20991231T235959999999-ffff-12.npz").write_bytes(b"not a zip file")
    (tmp_path / f".{newest.name}.abc123.tmp").write_bytes(data)  # an interrupted atomic write
    reader = Replay(tmp_path, capacity=1000, chunk=4)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert reader.load() == (1, 10)
    assert len([w for w in caught if "unreadable episode file" in str(w.message)]) == 1  # warned once
    assert reader.stats()["corrupt_files"] == 2
    assert set(decode(reader.sample(10))[0]) == {1}


def test_mismatching_episode_is_rejected_with_a_clear_error():
    replay = Replay(None, capacity=1000, chunk=4)
    replay.add_episode(make_episode(10, tag=1))
    wrong = make_episode(10, tag=2)
    wrong["image"] = wrong["image"].astype(np.float32)
    with pytest.raises(ValueError, match="image float32"):
        replay.add_episode(wrong)
    with pytest.raises(ValueError, match="leading length"):
        replay.add_episode({"reward": np.zeros(10, np.float32), "is_first": np.zeros(9, bool)})


def test_float64_values_are_stored_as_float32():
    replay = Replay(None, capacity=1000, chunk=2)
    for t in range(3):
        replay.add({"reward": 0.5 * t, "is_first": t == 0, "is_last": t == 2, "is_terminal": False})
    batch = replay.sample(2)
    assert batch["reward"].dtype == np.float32 and batch["is_last"].dtype == bool


def test_state_dict_round_trip_gives_identical_next_samples(tmp_path):
    def filled(seed):
        replay = Replay(None, capacity=1000, chunk=4, seed=seed)
        for tag, length in enumerate([10, 20, 30], start=1):
            replay.add_episode(make_episode(length, tag))
        return replay

    source = filled(seed=11)
    source.sample(7)
    checkpoint.save(tmp_path / "state.pt", {"replay": source.state_dict()})
    state = checkpoint.load(tmp_path / "state.pt")["replay"]
    expected = [source.sample(6) for _ in range(3)]
    restored = filled(seed=99)
    restored.load_state_dict(state)
    for batch in expected:
        got = restored.sample(6)
        for key in batch:
            np.testing.assert_array_equal(got[key], batch[key])
    with pytest.raises(ValueError, match="state_dict"):
        restored.load_state_dict({"wrong": 1})


def test_the_counts_continue_over_a_resume_and_older_states_add_none(tmp_path):
    source = Replay(None, capacity=25, chunk=4)
    for tag in range(1, 4):
        source.add_episode(make_episode(10, tag))  # the third evicts the first
    source.add_episode(make_episode(3, tag=9))     # short
    assert (source.evicted, source.dropped_short) == (1, 1)
    checkpoint.save(tmp_path / "state.pt", {"replay": source.state_dict()})
    restored = Replay(None, capacity=25, chunk=4)
    restored.add_episode(make_episode(2, tag=8))   # this process's own count before the restore
    restored.load_state_dict(checkpoint.load(tmp_path / "state.pt")["replay"])
    assert restored.stats() | {"replay_steps": 0} == {"replay_steps": 0, "replay_episodes": 0, "dropped_short": 2,
                                                      "evicted": 1, "corrupt_files": 0, "nonfinite_dropped": 0}
    older = Replay(None, capacity=25, chunk=4)
    older.load_state_dict({"rng": source.state_dict()["rng"]})
    assert older.stats()["evicted"] == 0


def test_a_fallback_to_an_older_checkpoint_replaces_the_newer_ones_counts():
    # A newer checkpoint whose replay part loaded before a later part failed, then the older one: counted once.
    newer = {"rng": Replay(None, 10, 4).state_dict()["rng"], "counts": {"evicted": 5, "dropped_short": 3}}
    older = {"rng": newer["rng"], "counts": {"evicted": 2}}
    restored = Replay(None, capacity=25, chunk=4)
    restored.add_episode(make_episode(2, tag=8))  # this process's own count
    restored.load_state_dict(newer)
    restored.load_state_dict(older)
    assert (restored.evicted, restored.dropped_short) == (2, 1)


def test_sample_fills_given_output_arrays():
    def filled():
        replay = Replay(None, capacity=1000, chunk=4, seed=2)
        replay.add_episode(make_episode(10, tag=1))
        return replay

    expected = filled().sample(3)
    out = {key: np.zeros_like(value) for key, value in expected.items()}
    result = filled().sample(3, out=out)
    assert all(result[key] is out[key] for key in out)
    for key in expected:
        np.testing.assert_array_equal(out[key], expected[key])


def test_load_refuses_a_non_empty_replay(tmp_path):
    replay = Replay(tmp_path, capacity=1000, chunk=4)
    replay.add_episode(make_episode(10, tag=1))
    with pytest.raises(RuntimeError, match="empty replay"):
        replay.load()
    assert Replay(tmp_path / "missing", capacity=1000, chunk=4).load() == (0, 0)


def test_a_file_whose_name_claims_too_many_steps_is_skipped_with_a_warning(tmp_path):
    writer = Replay(tmp_path, capacity=1000, chunk=4)
    for tag in range(1, 9):
        writer.add_episode(make_episode(10, tag))
    second = sorted(tmp_path.glob("*.npz"), key=lambda p: p.name)[-2]  # right after the newest
    second.rename(second.with_name(second.name.replace("-10.npz", "-99999.npz")))
    reader = Replay(tmp_path, capacity=1000, chunk=4)
    with pytest.warns(RuntimeWarning, match="holds 10 steps but its name says 99999"):
        assert reader.load() == (7, 70)
    assert reader.stats()["corrupt_files"] == 1


def test_a_nonfinite_episode_is_dropped_counted_and_named(tmp_path):
    replay = Replay(tmp_path, capacity=1000, chunk=4)
    replay.add_episode(make_episode(10, tag=1))
    bad = make_episode(10, tag=2)
    bad["vector"][4, 1] = np.inf
    steps = list(transitions(bad))
    with pytest.warns(RuntimeWarning, match=r"the episode of worker 3 \(10 steps\): non-finite values in 'vector'"):
        for step in steps:
            replay.add(step, worker=3)
    assert replay.episodes == 1 and replay.stats()["nonfinite_dropped"] == 1
    assert len(list(tmp_path.glob("*.npz"))) == 1  # nothing written
    assert np.isfinite(replay.sample(20)["vector"]).all()


def test_a_nonfinite_episode_file_is_skipped_on_load(tmp_path):
    writer = Replay(tmp_path, capacity=1000, chunk=4)
    writer.add_episode(make_episode(10, tag=1))
    bad = make_episode(12, tag=2)
    bad["reward"][3] = np.nan
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **bad)
    (tmp_path / "20991231T235959999999-ffff-12.npz").write_bytes(buffer.getvalue())
    reader = Replay(tmp_path, capacity=1000, chunk=4)
    with pytest.warns(RuntimeWarning, match="non-finite values in 'reward'"):
        assert reader.load() == (1, 10)
