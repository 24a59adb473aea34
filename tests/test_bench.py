"""Tests for director/bench.py: the synthetic batch, the FLOP accounting and the command's JSON."""

import functools
import json

import gymnasium as gym
import numpy as np
import pytest
import torch
from scripts import load_script
from torch import nn

from director import bench, cli, hardware
from director import config as cfg
from director.envs import make_env
from director.hardware import resolve_precision
from director.optim import Optimizer
from director.replay import Replay
from director.run.build import make_agent
from director.run.driver import Driver
from director.spaces import ActionSpace


@pytest.fixture
def keep_threads():
    """`director bench` sets torch's thread count; give the rest of the suite its own back."""
    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)


def test_synthetic_batch_has_the_replay_layout_of_real_pinpad_data():
    chunk, batch_size = 12, 4
    driver = Driver([functools.partial(make_env, "pinpad_three", length=30)], parallel=False)
    replay = Replay(None, capacity=1000, chunk=chunk)
    driver.on_step(replay.add)
    rng = np.random.default_rng(0)
    driver(lambda obs, state: (driver.act_space.sample(1, rng), state), episodes=2)
    real = replay.sample(batch_size)

    fake = bench.synthetic_batch(driver.obs_space, driver.act_space, batch_size, chunk, rng)
    driver.close()
    layout = {k: (v.shape, v.dtype) for k, v in real.items()}
    assert {k: (v.shape, v.dtype) for k, v in fake.items()} == layout
    replay.add_episode({k: v[0] for k, v in fake.items()})  # raises if the layout differs from the env's
    assert replay.episodes == 3
    np.testing.assert_array_equal(fake["is_first"][:, 0], True)
    assert not fake["is_first"][:, 1:].any() and not fake["is_last"].any() and not fake["is_terminal"].any()
    np.testing.assert_array_equal(fake["action"].sum(-1), 1.0)  # one-hot rows
    assert set(np.unique(fake["action"])) == {0.0, 1.0}
    assert fake["image"].min() < 10 and fake["image"].max() > 245  # spread over the uint8 range

    obs = bench.policy_observations(fake, 4)
    assert {k: v.shape[1:] for k, v in obs.items()} == {k: v.shape[2:] for k, v in fake.items()}
    assert all(v.shape[0] == 4 for v in obs.values()) and obs["is_first"].all()


def test_synthetic_batch_respects_vector_bounds_and_continuous_actions():
    space = gym.spaces.Dict({"pos": gym.spaces.Box(-0.5, 0.5, (3,), np.float64),
                             "log_x": gym.spaces.Box(0, 1, (), np.float32)})
    act = ActionSpace(gym.spaces.Box(-1, 1, (2,), np.float32))
    batch = bench.synthetic_batch(space, act, 5, 7, np.random.default_rng(1))
    assert "log_x" not in batch
    assert batch["pos"].shape == (5, 7, 3) and batch["pos"].dtype == np.float32  # stored as the replay does
    assert batch["pos"].min() >= -0.5 and batch["pos"].max() <= 0.5
    assert batch["action"].shape == (5, 7, 2) and np.abs(batch["action"]).max() <= 1.0
    assert len(np.unique(batch["action"])) > 10  # continuous, not one-hot
    with pytest.raises(ValueError, match="accepts Box spaces"):
        discrete = gym.spaces.Dict({"d": gym.spaces.Discrete(3)})
        bench.synthetic_batch(discrete, act, 1, 2, np.random.default_rng())


class TwoNetAgent:
    """Two linear nets with their own optimisers and a matmul outside any network; FLOPs known by hand."""

    def __init__(self):
        self.nets = nn.ModuleDict({"first": nn.Linear(3, 5, bias=False),
                                   "second": nn.Sequential(nn.Linear(5, 2, bias=False))})
        self.opts = {name: Optimizer(name, net, 1e-3) for name, net in self.nets.items()}

    def optimizers(self):
        return self.opts

    def update(self, batch):
        x = torch.as_tensor(batch["x"])                          # [7, 3], needs no gradient
        hidden = self.nets["first"](x)                           # fwd 2·7·3·5 = 210
        self.opts["first"].step(hidden.square().mean())          # weight grad 210 (no input grad)
        out = self.nets["second"](hidden.detach())               # fwd 2·7·5·2 = 140
        self.opts["second"].step(out.square().mean())            # weight grad 140
        return {"extra": x @ torch.ones(3, 4)}                   # 2·7·3·4 = 168, outside networks


def test_flop_phases_and_forward_split_match_hand_counts():
    flops = bench.count_train_flops(TwoNetAgent(), {"x": np.ones((7, 3), np.float32)})
    assert flops["total"] == 420 + 280 + 168
    assert flops["phases"] == {"first": 420, "second": 280, "after last update": 168}
    assert flops["forward"] == {"first": 210, "second": 140}  # the nested Linear is counted once, in `second`
    assert flops["backward_and_outside"] == 210 + 140 + 168


def test_flop_count_of_a_debug_train_step_scales_linearly_with_batch(keep_threads):
    torch.set_num_threads(1)
    totals = {}
    for batch_size in (2, 4):
        overrides = {"agent": "dreamer", "batch_size": batch_size, "replay.chunk": 6}
        config = cfg.build(["pinpad", "debug"], overrides)
        env = make_env(config.task)
        act = ActionSpace(env.action_space)
        agent = make_agent(config, env.observation_space, act, torch.device("cpu"))
        batch = bench.synthetic_batch(env.observation_space, act, batch_size, 6, np.random.default_rng(0))
        flops = bench.count_train_flops(agent, batch)
        assert flops["total"] > 0
        assert sum(flops["phases"].values()) == flops["total"]
        assert set(flops["phases"]) == {"wm", "ac.critics.extr", "ac"}
        networks = {"wm.encoder", "wm.rssm", "wm.decoder", "wm.heads", "ac.actor", "ac.critics"}
        assert networks <= set(flops["forward"])
        totals[batch_size] = flops["total"]
    assert totals[4] / totals[2] == pytest.approx(2.0, rel=0.02)


def test_peak_tensor_growth_counts_what_is_alive_at_once_not_what_was_allocated():
    mib = 2 ** 20

    def step():
        a = torch.ones(8, mib // 4)  # 8 MiB
        b = a * 2  # 16 MiB alive: the peak
        del a
        c = b + 1  # 16 MiB again
        del b, c
        small = [torch.ones(256) for _ in range(1000)]  # 1,000 KiB in small pieces, freed on return
        return len(small)

    result, growth = bench.peak_tensor_growth(step, torch.device("cpu"))
    assert result == 1000
    assert growth == pytest.approx(16 * mib, abs=64 * 1024)


def test_held_tensor_bytes_counts_weights_then_adam_moments(keep_threads):
    torch.set_num_threads(1)
    config = cfg.build(["pinpad", "debug"], {"agent": "dreamer", "batch_size": 2, "replay.chunk": 6})
    env = make_env(config.task)
    act = ActionSpace(env.action_space)
    agent = make_agent(config, env.observation_space, act, torch.device("cpu"))
    weights = sum(p.numel() * p.element_size() for p in agent.nets.parameters())
    buffers = sum(b.numel() * b.element_size() for b in agent.nets.buffers())
    assert bench.held_tensor_bytes(agent) == weights + buffers
    agent.update(bench.synthetic_batch(env.observation_space, act, 2, 6, np.random.default_rng(0)))
    # two Adam moments and a step counter per optimised tensor (slow critics have none); no gradients
    optimised = [p for opt in agent.optimizers().values() for group in opt.opt.param_groups
                 for p in group["params"]]
    moments = sum(2 * p.numel() * p.element_size() + 4 for p in optimised)
    assert bench.held_tensor_bytes(agent) == weights + buffers + moments


def test_main_writes_the_figures_as_json(tmp_path, capsys, keep_threads):
    path = tmp_path / "bench.json"
    code = bench.main(["--configs", "pinpad", "debug", "--agent", "dreamer", "--steps", "1",
                       "--json", str(path), "--threads", "1",  # the brief's command, plus what keeps it short
                       "--warmup", "1", "--policy-steps", "3", "--peak-seconds", "0.1",
                       "--precision", "auto"])  # the debug preset pins float32
    assert code == 0
    result = json.loads(path.read_text())
    assert {"agent", "task", "presets", "code", "sizes", "params", "machine", "train", "policy", "flops",
            "matmul_peak", "env_steps_per_s_learner_bound"} <= set(result)
    assert result["agent"] == "dreamer" and result["presets"] == ["pinpad", "debug"]
    assert result["sizes"]["batch_size"] == 8 and result["sizes"]["chunk"] == 12
    machine = result["machine"]
    assert machine["threads"] == 1 and machine["torch"] == torch.__version__
    chosen, reason = resolve_precision("auto", torch.device("cpu"))
    assert machine["precision_config"] == "auto" and machine["precision"] == chosen
    assert machine["precision_reason"] == reason
    assert machine["max_rss_gib"] > 0.1  # at least the agent and the batch
    # the step's tensors include the weights and their Adam moments; resident memory includes them
    params = sum(result["params"].values())
    assert 3 * 4 * params / 2 ** 30 < machine["tensor_peak_gib"] < machine["max_rss_gib"]
    train, policy, flops = result["train"], result["policy"], result["flops"]
    assert train["count"] == 1 and train["steps_per_s"] == pytest.approx(1 / train["s_per_step"])
    assert policy["batch"] == 4 and policy["count"] >= 1
    assert policy["env_steps_per_s"] == pytest.approx(4 * policy["calls_per_s"])
    assert flops["train_step"] > 0
    assert flops["achieved_gflops"] == pytest.approx(flops["train_step"] / train["s_per_step"] / 1e9)
    peak = result["matmul_peak"]
    # one peak sample after each timed step but the last, then the end's measurement, in the step's precision
    assert len(peak["step_samples"]) == train["count"]
    assert peak["step_samples"][-1] == peak["bf16_gflops" if chosen == "bf16" else "float32_gflops"]
    assert peak["step_median"] == pytest.approx(float(np.median(peak["step_samples"])))
    assert flops["fraction_of_peak"] == pytest.approx(flops["achieved_gflops"] / peak["step_median"])
    assert sum(flops["phases"].values()) == flops["train_step"]
    assert sum(flops["forward"].values()) + flops["backward_and_outside"] == flops["train_step"]
    native = hardware.native_bf16(torch.device("cpu"))[0]
    assert result["matmul_peak"]["float32_gflops"] > 0 and ("bf16_gflops" in result["matmul_peak"]) == native
    every, envs = result["sizes"]["train_every"], result["sizes"]["envs"]
    bound = every / (train["s_per_step"] + every / envs * policy["s_per_call"])
    assert result["env_steps_per_s_learner_bound"] == pytest.approx(bound)
    assert result["params"]["wm"] > result["params"]["ac"] > 0
    out = capsys.readouterr().out
    assert "train step" in out and "FLOPs/step" in out and str(path) in out


def test_an_agent_without_networks_fails_clearly(capsys, keep_threads):
    assert cli.main(["bench", "--configs", "pinpad", "debug", "--agent", "random", "--threads", "1"]) == 2
    err = capsys.readouterr().err
    assert "'random' agent has no networks to benchmark" in err and "--agent dreamer" in err


def test_options_are_split_from_config_overrides():
    presets, overrides, options = bench.parse_args(
        ["--configs", "pinpad", "small", "--steps", "3", "--rssm.deter", "128", "--json", "out/b.json"])
    assert presets == ["pinpad", "small"] and overrides == {"rssm.deter": "128"}  # the word; the key's type reads it
    assert cfg.build(presets, overrides).rssm.deter == 128
    assert options["steps"] == 3 and options["json"] == "out/b.json" and options["seconds"] == 60.0
    assert bench.parse_args(["--precision", "bf16"])[:2] == (["pinpad", "small"], {"precision": "bf16"})
    with pytest.raises(cfg.ConfigError, match="--steps"):
        bench.parse_args(["--steps", "0"])
    with pytest.raises(cfg.ConfigError, match="--peak-size need"):  # a 0x0 matmul: a peak of 0, then 1/0
        bench.parse_args(["--peak-size", "0"])
    with pytest.raises(cfg.ConfigError, match="--peak-seconds need"):
        bench.parse_args(["--peak-seconds", "-1"])


def test_config_files_apply_after_the_presets_and_before_the_overrides(tmp_path):
    (tmp_path / "a.yaml").write_text("rssm: {deter: 96}\nbatch_size: 5\n")
    (tmp_path / "b.yaml").write_text("batch_size: 6\n")
    presets, overrides, options = bench.parse_args(
        ["--configs", "pinpad", "debug", "--config", str(tmp_path / "a.yaml"), str(tmp_path / "b.yaml"),
         "--rssm.deter", "80"])
    config = bench.build_config(presets, options["config"], overrides)
    assert (config.rssm.deter, config.batch_size, config.rssm.units) == (80, 6, 64)  # the override, b, debug
    assert bench.parse_args(["--config", "one.yaml"])[2]["config"] == ["one.yaml"]


class FakeClocks:
    """Wall and CPU clocks that move only when told (`spend`), for the timing helpers' `time` module."""

    def __init__(self):
        self.wall = self.cpu = 0.0

    def spend(self, wall: float, cpu: float | None = None) -> None:
        self.wall += wall
        self.cpu += wall if cpu is None else cpu

    def perf_counter(self) -> float:
        return self.wall

    def process_time(self) -> float:
        return self.cpu


def test_time_calls_runs_between_outside_the_timing(monkeypatch):
    clocks = FakeClocks()
    monkeypatch.setattr(bench, "time", clocks)
    calls, between = [], []
    durations, cpu = bench.time_calls(lambda: (calls.append(1), clocks.spend(2.0, cpu=1.5)), steps=3,
                                      seconds=60.0, sync=lambda: clocks.spend(0.5, cpu=0.0),
                                      between=lambda: (between.append(1), clocks.spend(100.0)))
    assert len(calls) == 3 and len(between) == 2  # between two calls, not after the last
    assert durations == [2.5, 2.5, 2.5] and cpu == 4.5  # the call and its sync; not the betweens
    # the budget counts the calls only: a between that takes longer than it does not stop the timing
    durations, _ = bench.time_calls(lambda: clocks.spend(1.0), steps=4, seconds=3.5, sync=lambda: None,
                                    between=lambda: clocks.spend(50.0))
    assert durations == [1.0] * 4
    durations, _ = bench.time_calls(lambda: clocks.spend(1.0), steps=10, seconds=2.5, sync=lambda: None)
    assert durations == [1.0] * 3  # stops once the calls took `seconds`


def test_env_speed_builds_each_task_with_the_options_its_maker_takes(monkeypatch):
    # benchmarks/env_speed.py gives every env 64x64 frames and a seed; Pin Pad's maker takes no seed.
    env_speed = load_script("benchmarks/env_speed.py")
    env = env_speed.make("pinpad_five", {}, seed=3)
    obs, _ = env.reset(seed=3)
    assert obs["image"].shape == (64, 64, 3)
    env.close()
    # The rate is the steps taken over the time they took: 0.01 s per step (a fake clock), 1 s of stepping.
    clocks, made = FakeClocks(), []

    def counted(task, options, seed):
        made.append(env_speed_make(task, options, seed))
        step = made[-1].step

        def timed_step(action):
            clocks.spend(0.01)
            return step(action)
        made[-1].step = timed_step
        return made[-1]
    env_speed_make = env_speed.make
    monkeypatch.setattr(env_speed, "make", counted)
    monkeypatch.setattr(env_speed, "time", clocks)
    assert env_speed.measure_single("pinpad_five", {}, seconds=1.0) == pytest.approx(100.0)
    assert clocks.wall == pytest.approx(1.0)  # two rounds of 50 steps


def test_the_learner_bound_counts_every_update_of_a_train_step():
    # 16 env steps over 4 envs: 4 policy calls of 0.01 s, and 2 updates of 1 s: 16 / 2.04 env steps/s.
    assert bench.learner_bound_rate(16, 4, 2, 1.0, 0.01) == pytest.approx(16 / 2.04)
    assert bench.learner_bound_rate(16, 4, 1, 1.0, 0.01) == pytest.approx(16 / 1.04)


def test_compare_tells_a_revision_against_itself_apart():
    compare = load_script("benchmarks/compare.py")
    assert compare.unique_names(["abc1234", "abc1234"]) == ["abc1234 #1", "abc1234 #2"]
    assert compare.unique_names(["abc1234", "abc1234 threads=2"]) == ["abc1234", "abc1234 threads=2"]


def test_peak_resident_memory_is_in_gib_on_either_system(monkeypatch):
    import resource
    import sys
    usage = type("Usage", (), {"ru_maxrss": 3 * 2 ** 20})  # 3 GiB in Linux's kilobytes
    monkeypatch.setattr(resource, "getrusage", lambda who: usage)
    monkeypatch.setattr(sys, "platform", "linux")
    assert bench.peak_resident_gib() == 3
    usage.ru_maxrss = 3 * 2 ** 30  # macOS counts bytes
    monkeypatch.setattr(sys, "platform", "darwin")
    assert bench.peak_resident_gib() == 3
