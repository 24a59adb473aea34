"""`director viz`: seed aggregation, run grouping, goal strips and the written files."""

import json
import pathlib

import imageio.v3 as iio
import numpy as np
import pytest
from matplotlib.figure import Figure

from director import cli
from director import config as cfg
from director.aggregate import binned_iqm_ci, iqm, iqm_interval
from director.goal_strips import episode_goal_strip, goal_strip
from director.logger import write_mp4
from director.viz import Run, draw_band, draw_groups, group_labels, group_runs, methods, normalized, plot_curves


def test_binned_iqm_and_bootstrap_interval_against_hand_computation():
    a = (np.array([0.0, 5, 15, 25]), np.array([1.0, 3, 10, 7]))
    b = (np.array([2.0, 28]), np.array([5.0, 9]))
    c = (np.array([1.0, 30]), np.array([100.0, 9]))
    d = (np.array([3.0]), np.array([-100.0]))
    centres, middle, low, high, n = binned_iqm_ci([a, b, c, d], bins=3)  # edges 0, 10, 20, 30
    np.testing.assert_allclose(centres, [5, 15, 25])
    assert list(n) == [4, 1, 3]
    # Bin 0: run means 2, 5, 100, -100 -> the IQM cuts one from each end: mean(2, 5) = 3.5.
    assert middle[0] == pytest.approx(3.5)
    assert middle[1] == 10 and np.isnan(low[1]) and np.isnan(high[1])  # one run: no interval
    assert middle[2] == pytest.approx(np.mean([7, 9, 9]))  # 3 values: nothing cut
    assert -100 <= low[0] < 3.5 < high[0] <= 100 and low[2] <= middle[2] <= high[2]
    assert iqm(np.arange(8.0)) == pytest.approx(3.5) and iqm(np.array([1.0, 2.0, 3.0, 1e9])) == pytest.approx(2.5)
    again = binned_iqm_ci([a, b, c, d], bins=3)
    np.testing.assert_array_equal(again[2], low)  # the bootstrap is seeded


def test_the_iqm_over_tasks_pools_their_runs_and_resamples_within_each_task():
    rng = np.random.default_rng(0)
    # Pooled: 0, 1, 10 -> no cut at n = 3, mean 11/3. Stratified replicates keep task b's one run, so they are
    # {0, 0, 10}, {0, 1, 10} or {1, 1, 10}: the interval runs from 10/3 to 4 (each end drawn a quarter of the
    # time); resampling the pooled runs would also draw replicates without 10.
    middle, low, high = iqm_interval([np.array([0.0, 1.0]), np.array([10.0])], rng)
    assert middle == pytest.approx(11 / 3) and low == pytest.approx(10 / 3) and high == pytest.approx(4)
    middle, low, high = iqm_interval([np.array([2.0]), np.array([4.0])], rng)
    assert middle == 3 and np.isnan(low) and np.isnan(high)  # one run per task: nothing to resample
    a, b = (np.array([0.0, 10]), np.array([1.0, 2])), (np.array([0.0]), np.array([5.0]))
    _, middle, _, _, n = binned_iqm_ci([a, b], bins=2, tasks=["x", "y"])  # bin 1: task y has no value
    assert middle[0] == pytest.approx(3) and np.isnan(middle[1]) and list(n) == [2, 1]


def test_binned_iqm_marks_empty_bins():
    _, middle, low, _, n = binned_iqm_ci([(np.array([0.0, 100]), np.array([1.0, 2]))] * 2, bins=4)
    assert list(n) == [2, 0, 0, 2] and np.isnan(middle[1]) and np.isnan(low[2])
    assert middle[0] == 1 and middle[3] == 2 and low[0] == 1  # identical runs: a zero-width interval


def test_labels_put_the_task_first_and_name_runs_without_a_config(tmp_path):
    runs = [Run(tmp_path / "x", {"task": "pinpad_three", "agent": "dreamer", "batch_size": 8}, []),
            Run(tmp_path / "y", {"task": "pinpad_five", "agent": "director", "batch_size": 8}, []),
            Run(tmp_path / "z", None, [])]
    assert group_labels([[r] for r in runs]) == ["task=pinpad_three, agent=dreamer", "task=pinpad_five, agent=director",
                                                 "z"]


def run(name, seed=0, agent="dreamer", config=True):
    flat = {"agent": agent, "seed": seed, "logdir": f"runs/{name}", "rssm.deter": 64}
    return Run(pathlib.Path(name), flat if config else None, [])


def test_runs_group_by_config_except_seed_and_logdir():
    runs = [run("a0", 0), run("b", 0, agent="random"), run("a1", 1), run("x", config=False), run("a2", 2)]
    groups = group_runs(runs)
    assert [[r.name for r in g] for g in groups] == [["a0", "a1", "a2"], ["b"], ["x"]]
    assert group_labels(groups[:2]) == ["agent=dreamer (3 seeds)", "agent=random"]
    assert group_labels([groups[0]]) == ["a0 + a1 (3 seeds)"]


def test_runs_that_differ_only_in_how_they_ran_are_one_group_and_precision_is_another():
    ran = [run("t1"), run("t2", 1), run("bf", 2), run("d", 3)]
    ran[1].config.update({"threads": 2, "env.parallel": "none", "train.steps": 95000, "logger.progress": False})
    ran[2].config.update({"precision": "bf16"})
    ran[3].config.update({"rssm.deter": 128, "train.save_seconds": 60})
    groups = group_runs(ran)
    assert [[r.name for r in g] for g in groups] == [["t1", "t2"], ["bf"], ["d"]]
    assert group_labels(groups) == ["precision=None, rssm.deter=64 (2 seeds)", "precision=bf16, rssm.deter=64",
                                    "precision=None, rssm.deter=128"]


def test_methods_that_differ_only_in_a_fifth_key_stay_apart_and_are_named_by_every_key():
    # A baseline and five one-key ablations (keys a-e) on two tasks: six methods, not five.
    base = {"agent": "director", "a": 0, "b": 0, "c": 0, "d": 0, "e": 0}
    variants = [dict(base)] + [{**base, key: 1} for key in "abcde"]
    runs = [Run(pathlib.Path(f"{task}_{i}"), {**config, "task": task}, [])
            for task in ("x", "y") for i, config in enumerate(variants)]
    found = methods(runs)
    assert [[r.name for r in members] for _, members in found] == [[f"x_{i}", f"y_{i}"] for i in range(6)]
    labels = [label for label, _ in found]
    assert len(set(labels)) == 6
    assert labels[0] == "a=0, b=0, c=0, d=0, e=0" and labels[5] == "a=0, b=0, c=0, d=0, e=1"
    assert labels[1] == "a=1, b=0, c=0, d=0, +1 more"  # a short label where it tells the method apart
    assert group_labels([[r] for r in runs[:6]])[0] == "a=0, b=0, c=0, d=0, e=0"


def synthetic_goal_video(steps=5, size=16, samples=2, offset=0):
    """[T, 3·size, samples·size, 3]: start 40 + 20j, goal 120 + 20j, rollout at t 50 + 30t + offset."""
    frames = np.zeros((steps, 3 * size, samples * size, 3), np.uint8)
    for j in range(samples):
        cols = slice(j * size, (j + 1) * size)
        frames[:, :size, cols] = 40 + 20 * j
        frames[:, size:2 * size, cols] = 120 + 20 * j
        for t in range(steps):
            frames[t, 2 * size:, cols] = 50 + 30 * t + offset
    return frames


def test_goal_strip_of_an_odd_frame_size_cuts_the_video_padding_off():
    frames = synthetic_goal_video(size=15, samples=1)  # 45 x 15: written to mp4 as 46 x 16
    padded = np.pad(frames, ((0, 0), (0, 1), (0, 1), (0, 0)))
    np.testing.assert_array_equal(goal_strip(padded, height=15, width=15), goal_strip(frames, height=15, width=15))
    with pytest.raises(ValueError, match="expected 3 rows of 15 pixels"):
        goal_strip(np.pad(frames, ((0, 0), (0, 3), (0, 0), (0, 0))), height=15, width=15)


def test_goal_strip_lays_out_start_goal_and_rollout_per_sample():
    strip = goal_strip(synthetic_goal_video(), height=16, width=16, rollout_frames=2)
    assert strip.shape == (32, 64, 3)  # 2 samples x [start | goal | rollout t=2 | rollout t=4]
    tiles = strip[::16, ::16, 0]
    np.testing.assert_array_equal(tiles, [[40, 120, 110, 170], [60, 140, 110, 170]])
    assert goal_strip(synthetic_goal_video(steps=2), 16, 16, rollout_frames=4).shape == (32, 64, 3)
    with pytest.raises(ValueError, match="expected 3 rows of 20 pixels"):
        goal_strip(synthetic_goal_video(), height=20, width=16)


def fake_run(root, name, seed, agent, scores, goal_video=False, **overrides):
    logdir = root / name
    logdir.mkdir()
    cfg.build(["pinpad", "debug"], {"agent": agent, "seed": seed, "logdir": str(logdir), **overrides}).save(
        logdir / "config.yaml")
    lines = [json.dumps({"step": 100 * (i + 1), "episode/score": s, "fps": 1.0})
             for i, s in enumerate(scores)]
    (logdir / "metrics.jsonl").write_text("\n".join(lines) + "\n")
    if goal_video:
        name = logdir / "videos" / "report_task_impl_manager_image_{:012d}.mp4"
        write_mp4(str(name).format(100), synthetic_goal_video(offset=-40))
        write_mp4(str(name).format(200), synthetic_goal_video())
    return logdir


def test_viz_writes_curves_and_the_latest_goal_strip(tmp_path, capsys):
    runs = [fake_run(tmp_path, "d0", 0, "dreamer", [1, 2, 3], goal_video=True),
            fake_run(tmp_path, "d1", 1, "dreamer", [3, 4, 5]),
            fake_run(tmp_path, "r0", 0, "random", [0, 0, 1])]
    out = tmp_path / "plots" / "score.png"
    assert cli.main(["viz", "--logdir", *map(str, runs), "--out", str(out), "--rollout-frames", "2"]) == 0
    printed = capsys.readouterr().out
    assert iio.imread(out).ndim == 3
    svg = out.with_suffix(".svg").read_text()
    assert "agent=dreamer (2 seeds)" in svg and "agent=random" in svg and "episode/score" in svg
    strip = iio.imread(runs[0] / "viz" / "goals_report_task_impl_manager_image.png")
    assert strip.shape == (32, 64, 3)
    # from the newer video (rollout 110 and 170, not 70 and 130); MP4 is lossy, so within a few levels
    np.testing.assert_allclose(strip[8::16, 8::16, 0], [[40, 120, 110, 170], [60, 140, 110, 170]], atol=6)
    assert f"{runs[1]} has no goal report videos" in printed


def test_viz_names_the_metrics_a_run_has_when_the_metric_is_missing(tmp_path, capsys):
    logdir = fake_run(tmp_path, "d0", 0, "dreamer", [1, 2])
    assert cli.main(["viz", "--logdir", str(logdir), "--metric", "episode/scor"]) == 2
    assert "no values of 'episode/scor'; its metrics include: episode/score, fps" in capsys.readouterr().out
    assert not (logdir / "viz").exists()


def test_episode_goal_strip_takes_the_last_step_of_each_goal_period():
    frames = np.zeros((30, 4, 8, 3), np.uint8)
    for t in range(30):
        frames[t] = t
    strip = episode_goal_strip(frames, every=8, segments=5)
    # Periods end at t = 7, 15, 23 (31 is past the video): 3 tiles of width 8 + 2.
    assert strip.shape == (4, 3 * 10, 3)
    assert [int(strip[0, 10 * i, 0]) for i in range(3)] == [7, 15, 23]
    assert (strip[:, 8:10] == 255).all()


MALFORMED = [b'[1, 2]', b'3', b'"text"', b'null', b'{"episode/score": 9}', b'{"step": "300"}',
             b'{"step": true, "episode/score": 9}', b'{"step": NaN, "episode/score": 9}',
             b'{"step": 350, "episode/score": "high"}', b'{"step": 360, "episode/score": false}',
             b'\xff\xfe{"step": 400}', b'{"step": 500, "episode/sc']


def test_viz_skips_lines_that_are_not_metric_records(tmp_path, capsys):
    logdir = fake_run(tmp_path, "d0", 0, "dreamer", [1, 2])
    with open(logdir / "metrics.jsonl", "ab") as file:
        file.write(b"\n".join(MALFORMED) + b"\n" + b'{"step": 600, "episode/score": 5}\n')
    assert cli.main(["viz", "--logdir", str(logdir)]) == 0
    assert "skipped 10 line(s) that are not metric records" in capsys.readouterr().out
    from director.viz import load_run
    steps, values = load_run(logdir).curve("episode/score")
    np.testing.assert_array_equal(steps, [100, 200, 600])
    np.testing.assert_array_equal(values, [1, 2, 5])
    assert (logdir / "viz" / "episode_score.png").exists()


def test_resume_drops_lines_that_are_not_metric_records(tmp_path):
    from director.logger import JSONLOutput
    path = tmp_path / "metrics.jsonl"
    path.write_bytes(b'{"step": 1}\n' + b"\n".join(MALFORMED) + b'\n{"step": 2}\n{"step": 3}\n')
    assert JSONLOutput(tmp_path).truncate_after(350) == len(MALFORMED) - 1  # step 350 is a record
    assert path.read_bytes() == b'{"step": 1}\n{"step": 350, "episode/score": "high"}\n{"step": 2}\n' \
        b'{"step": 3}\n'


def test_viz_draws_a_panel_per_task_and_the_aggregate_of_normalised_scores(tmp_path, capsys):
    # Two agents on two tasks, two seeds each; pinpad_five's runs also differ in a suite key (env.length),
    # which does not make another method. Normalised, dreamer's runs score 0.5 and 0.7 on both tasks.
    runs = [fake_run(tmp_path, f"{agent[0]}3{seed}", seed, agent, [score] * 3, task="pinpad_three")
            for agent, scores in (("dreamer", (5, 7)), ("random", (1, 1))) for seed, score in enumerate(scores)]
    runs += [fake_run(tmp_path, f"{agent[0]}5{seed}", seed, agent, [score * 2] * 3, task="pinpad_five",
                      **{"env.length": 50}) for agent, scores in (("dreamer", (5, 7)), ("random", (1, 1)))
             for seed, score in enumerate(scores)]
    out = tmp_path / "plots" / "score.png"
    args = ["viz", "--logdir", *map(str, runs), "--out", str(out)]
    assert cli.main(args + ["--normalize", "pinpad_five=0:20", "pinpad_three=0:10"]) == 0
    printed = capsys.readouterr().out
    svg = out.with_suffix(".svg").read_text()
    for text in ("task=pinpad_five", "task=pinpad_three", "aggregate over tasks and seeds", "agent=dreamer (2 seeds)",
                 "agent=dreamer (2 tasks, 4 runs)", "agent=random (2 tasks, 4 runs)", "normalised episode/score"):
        assert text in svg, text
    # The pooled normalised scores 0.5, 0.7, 0.5, 0.7: the IQM cuts one from each end, mean(0.5, 0.7).
    line = next(line for line in printed.splitlines() if "aggregate normalised episode/score of agent=dreamer" in line)
    assert "near step 297: IQM 0.6, 95% interval [0.5, 0.7]" in line  # the last of 50 bins of 0-300
    assert "IQM 0.1, 95% interval [0.1, 0.1]" in printed  # random: 1 of 10 and 2 of 20 on every run

    ranges = tmp_path / "ranges.yaml"  # the same from a file; without a range for a task, nothing is drawn
    ranges.write_text("pinpad_three: [0, 10]\n")
    out.with_suffix(".svg").unlink()
    assert cli.main(args + ["--normalize", str(ranges)]) == 2
    assert f"--normalize gives no LOW:HIGH for pinpad_five, the task of {runs[4]}" in capsys.readouterr().err
    assert not out.with_suffix(".svg").exists()
    ranges.write_text("pinpad_three: [0, 10]\npinpad_five: [0, 20]\n")
    assert cli.main(args + ["--normalize", str(ranges)]) == 0
    assert "IQM 0.6," in capsys.readouterr().out

    assert cli.main(args) == 0  # without ranges: the panels, and how to add the aggregate
    assert "--normalize TASK=LOW:HIGH" in capsys.readouterr().out
    svg = out.with_suffix(".svg").read_text()
    assert "task=pinpad_five" in svg and "aggregate" not in svg


def test_panels_of_single_runs_are_not_titled_as_interquartile_means(tmp_path):
    runs = [fake_run(tmp_path, "a", 0, "dreamer", [1, 2, 3], task="pinpad_three"),
            fake_run(tmp_path, "b", 0, "dreamer", [1, 2, 3], task="pinpad_five")]
    out = tmp_path / "score.png"
    assert cli.main(["viz", "--logdir", *map(str, runs), "--out", str(out)]) == 0
    svg = out.with_suffix(".svg").read_text()
    assert "task=pinpad_five" in svg and "interquartile" not in svg and "confidence" not in svg
    seed = fake_run(tmp_path, "a1", 1, "dreamer", [2, 3, 4], task="pinpad_three")  # now pinpad_three has 2 seeds
    assert cli.main(["viz", "--logdir", *map(str, runs), str(seed), "--out", str(out)]) == 0
    assert "interquartile mean over seeds, 95% bootstrap confidence interval" in out.with_suffix(".svg").read_text()


def test_a_run_named_twice_is_one_run_not_two_seeds(tmp_path, monkeypatch):
    run = fake_run(tmp_path, "d0", 0, "dreamer", [1, 2, 3])
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "score.png"
    assert cli.main(["viz", "--logdir", str(run), "d0", "--out", str(out)]) == 0
    svg = out.with_suffix(".svg").read_text()
    assert "seeds" not in svg and "interquartile" not in svg


def test_normalize_items_are_checked():
    from director.viz import NormalizeError, parse_normalize
    assert parse_normalize(["a=0:10", "b=-1:1.5"]) == {"a": (0.0, 10.0), "b": (-1.0, 1.5)}
    for spec, message in (("a=1:1", "LOW and HIGH that differ"), ("a=0", "two numbers"),
                          ("missing.yaml", "neither TASK=LOW:HIGH nor a YAML file")):
        with pytest.raises(NormalizeError, match=message):
            parse_normalize([spec])


def test_a_normalize_file_must_map_each_task_to_a_list_of_two_numbers(tmp_path):
    from director.viz import NormalizeError, parse_normalize
    good = tmp_path / "good.yaml"
    good.write_text("pinpad_three: [0, 30]\n")
    assert parse_normalize([str(good)]) == {"pinpad_three": (0.0, 30.0)}
    for text, message in (('a: "10"\n', "two numbers"), ("a: 10\n", "two numbers"), ("a: [1, 2, 3]\n", "two numbers"),
                          ("- [0, 1]\n", "maps each task")):
        path = tmp_path / "ranges.yaml"
        path.write_text(text)
        with pytest.raises(NormalizeError, match=message):
            parse_normalize([str(path)])


def test_viz_help_explains_the_aggregates(capsys):
    with pytest.raises(SystemExit) as exit_:
        cli.main(["viz", "--help"])
    assert exit_.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "interquartile mean (IQM, the mean of the middle half) over the seeds" in text
    assert "--normalize TASK=LOW:HIGH|FILE" in text and "stratified bootstrap band" in text


def test_normalised_values_are_value_minus_low_over_high_minus_low(tmp_path):
    one = Run(tmp_path / "a", {"task": "t"}, [{"step": 100, "s": 10.0}, {"step": 200, "s": 25.0}])
    steps, values = normalized([one], "s", {"t": (10.0, 30.0)})[id(one)]
    np.testing.assert_array_equal(steps, [100, 200])
    np.testing.assert_allclose(values, [0, 0.75])  # (10 - 10) / 20 and (25 - 10) / 20


def test_a_seed_band_drops_empty_bins_and_is_a_line_where_one_seed_has_a_value():
    # 4 bins of 0-40 (edges 0, 10, 20, 30, 40): bin 0 holds 1 and 3, bin 1 only a's 2, bin 2 nothing,
    # bin 3 a's mean(4, 6) = 5 and b's 8. Two values, nothing cut: the 95% interval spans them.
    a = (np.array([0.0, 15, 30, 40]), np.array([1.0, 2, 4, 6]))
    b = (np.array([0.0, 40]), np.array([3.0, 8]))
    centres, middle, low, high = draw_band(Figure().add_subplot(), [a, b], 4, "C0", "x")
    np.testing.assert_allclose(centres, [5, 15, 35])
    np.testing.assert_allclose(middle, [2, 2, 6.5])
    np.testing.assert_allclose(low, [1, 2, 5])
    np.testing.assert_allclose(high, [3, 2, 8])
    seeds = [run("a0", 0), run("a1", 1)]  # one group of two seeds, drawn with --bins 4
    axes = Figure().add_subplot()
    draw_groups(axes, seeds, {id(seeds[0]): a, id(seeds[1]): b}, 4, {}, [])
    np.testing.assert_allclose(axes.lines[0].get_xdata(), [5, 15, 35])


def test_the_aggregate_over_tasks_resamples_the_runs_within_each_task(tmp_path, capsys):
    def one(task, seed, score):
        return Run(tmp_path / f"{task}{seed}", {"task": task, "agent": "dreamer", "seed": seed},
                   [{"step": 100, "score": score}])
    runs = [one("x", 0, 10.0), one("x", 1, 11.0), one("y", 0, 30.0)]
    plot_curves(runs, "score", tmp_path / "score.png", bins=1, normalize={"x": (10.0, 20.0), "y": (0.0, 30.0)})
    # Normalised 0 and 0.1 on x, 1 on y: the pooled IQM (3 values, nothing cut) is 1.1 / 3. Every replicate
    # keeps y's one run: {0, 0, 1}, {0, 0.1, 1} or {0.1, 0.1, 1}, so the interval runs from 1/3 to 1.2/3 = 0.4.
    # Resampling the pooled runs would also draw replicates without the 1.
    assert "agent=dreamer (2 tasks, 3 runs) near step 50: IQM 0.367, 95% interval [0.333, 0.4]" in \
        capsys.readouterr().out
