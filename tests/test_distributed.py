"""Training on several processes (director/distributed.py, docs/distributed.md): two CPU ranks over gloo.

The ranks are separate processes that join one world through the environment variables torchrun sets;
a test that kills one rank starts them itself, so no launcher stops the other before it can report.
"""

import contextlib
import multiprocessing
import os
import pathlib
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
import torch
from test_crash import assert_same  # equal to the bit

from director import bench, distributed
from director import config as cfg
from director.checkpoint import CheckpointDir, CheckpointError, CheckpointMismatch
from director.envs import make_env
from director.lock import LogdirLocked
from director.run.build import make_agent
from director.run.state import RunState, for_rank, restore
from director.spaces import ActionSpace

TINY = {"rssm.deter": 32, "batch_size": 2, "replay.chunk": 6, "worker_report_horizon": 2, "env.length": 12,
        "device": "cpu", "threads": 1}
UPDATES = 3  # per phase of the agent test


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def rank_env(rank: int, size: int, port: int) -> dict[str, str]:
    """The variables torchrun sets for rank `rank` of `size` on one machine."""
    return {"RANK": str(rank), "WORLD_SIZE": str(size), "LOCAL_RANK": str(rank), "LOCAL_WORLD_SIZE": str(size),
            "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port)}


def _as_rank(rank, size, port, timeout, device, target, args):
    os.environ.update(rank_env(rank, size, port))
    torch.set_num_threads(1)
    where = distributed.launched()
    distributed.start(where, distributed.rank_device(torch.device(device), where), "auto", timeout)
    try:
        target(rank, *args)
    finally:
        distributed.stop()


def launch(target, *args, size=2, timeout=30.0, deadline=120.0, device="cpu") -> list[int]:
    """Runs `target(rank, *args)` on every rank of a world of `size` processes; returns their exit codes."""
    context = multiprocessing.get_context("spawn")
    port = free_port()
    processes = [context.Process(target=_as_rank, args=(rank, size, port, timeout, device, target, args))
                 for rank in range(size)]
    for process in processes:
        process.start()
    end = time.monotonic() + deadline
    for process in processes:
        process.join(max(0.0, end - time.monotonic()))
    for process in processes:
        if process.is_alive():
            process.kill()
            process.join()
    return [process.exitcode for process in processes]


def tiny_agent(device="cpu", precision="32"):
    config = cfg.build(["pinpad", "debug"], {**TINY, "device": device, "precision": precision})
    env = make_env(config.task, length=config.env.length)
    obs_space, act_space = env.observation_space, ActionSpace(env.action_space)
    env.close()
    device = distributed.rank_device(torch.device(device), distributed.world())
    return make_agent(config, obs_space, act_space, device), obs_space, act_space, config


def batch(obs_space, act_space, config, seed):
    rng = np.random.default_rng(seed)
    return bench.synthetic_batch(obs_space, act_space, config.batch_size, config.replay.chunk, rng)


# --------------------------------------------------------------------------- the agent on two ranks

def _updates(rank, out, device="cpu", precision="32"):
    torch.manual_seed(0)
    agent, obs_space, act_space, config = tiny_agent(device, precision)
    distributed.share_module(agent.nets)
    same = batch(obs_space, act_space, config, 0)
    for _ in range(UPDATES):
        agent.update(same)
    torch.save(distributed.to_cpu(agent.state_dict()), out / f"same_{rank}.pt")
    own = batch(obs_space, act_space, config, 1 + rank)  # each rank its own batches from here on
    for _ in range(UPDATES):
        agent.update(own)
    torch.save(distributed.to_cpu(agent.state_dict()), out / f"own_{rank}.pt")


def test_two_ranks_hold_the_same_state_and_equal_batches_give_one_process_result(tmp_path):
    assert launch(_updates, tmp_path) == [0, 0]
    same = [torch.load(tmp_path / f"same_{r}.pt", weights_only=True) for r in range(2)]
    own = [torch.load(tmp_path / f"own_{r}.pt", weights_only=True) for r in range(2)]
    # After updates on different batches: parameters, Adam moments, normaliser and adaptive-scale
    # statistics, slow critics and counters are the same to the bit on both ranks.
    assert_same(own[0], own[1])
    assert_same(same[0], same[1])

    torch.manual_seed(0)  # one process on the same batch: the mean of two equal gradients is that gradient
    agent, obs_space, act_space, config = tiny_agent()
    for _ in range(UPDATES):
        agent.update(batch(obs_space, act_space, config, 0))
    assert_same(agent.state_dict(), same[0])

    for _ in range(UPDATES):  # alone on rank 0's batches it ends elsewhere: the ranks did average
        agent.update(batch(obs_space, act_space, config, 1))
    alone = agent.state_dict()
    assert not torch.equal(alone["modules"]["wm.heads.reward.layers.0.linear.weight"],
                           own[0]["modules"]["wm.heads.reward.layers.0.linear.weight"])
    modules = own[0]["modules"]
    assert modules["worker.advnorm.step"] == 2 * UPDATES and modules["manager.advnorm.sqs"] > 0
    adam = own[0]["optimizers"]["wm"]["adam"]["state"][0]
    assert float(adam["step"]) == 2 * UPDATES and adam["exp_avg_sq"].abs().sum() > 0


CUDA = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")


@pytest.mark.parametrize("device, precision", [("cpu", "bf16"), pytest.param("cuda", "32", marks=CUDA),
                                               pytest.param("cuda", "bf16", marks=CUDA)])
def test_two_ranks_hold_the_same_state_in_bf16_and_on_cuda(tmp_path, device, precision):
    """On CUDA with one GPU both ranks share it (gloo carries the CUDA tensors); with a GPU per rank, NCCL.
    benchmarks/gpu.sh runs the CUDA cases."""
    assert launch(_updates, tmp_path, device, precision, device=device) == [0, 0]
    for phase in ("same", "own"):
        states = [torch.load(tmp_path / f"{phase}_{r}.pt", weights_only=True) for r in range(2)]
        assert_same(states[0], states[1])


# --------------------------------------------------------------------------- collectives that cannot finish

def _silent_partner(rank, out):
    if rank == 1:  # never joins the collective, then leaves
        time.sleep(4)
        return
    start = time.monotonic()
    try:
        distributed.any_flags(1)
    except distributed.PeerLost as error:
        (out / "error.txt").write_text(f"{time.monotonic() - start:.3f}\n{error}")


def _killed_partner(rank, out):
    distributed.any_flags(0)  # both ranks are up
    if rank == 1:
        os.kill(os.getpid(), signal.SIGKILL)
    time.sleep(0.5)
    start = time.monotonic()
    try:
        distributed.mean(torch.ones(3))
    except distributed.PeerLost as error:
        (out / "error.txt").write_text(f"{time.monotonic() - start:.3f}\n{error}")


def test_a_collective_that_a_rank_never_joins_times_out_with_a_clear_error(tmp_path):
    assert launch(_silent_partner, tmp_path, timeout=2.0) == [0, 0]
    seconds, message = (tmp_path / "error.txt").read_text().split("\n", 1)
    assert 1.5 < float(seconds) < 6.0
    assert "lost contact with the other ranks while agreeing on the next step" in message
    assert "did not arrive within dist.timeout (2 s)" in message


def test_a_killed_rank_fails_the_others_collective_at_once(tmp_path):
    assert launch(_killed_partner, tmp_path, timeout=60.0) == [0, -signal.SIGKILL]
    seconds, message = (tmp_path / "error.txt").read_text().split("\n", 1)
    assert float(seconds) < 10.0  # far below the timeout: the closed connection tells
    assert "lost contact with the other ranks while averaging statistics" in message


def _agreement(rank, out):
    def locked():
        (out / f"ran_{rank}").touch()
        raise LogdirLocked("the logdir X is in use by process 1")

    found = []
    for attempt in (lambda: distributed.from_lead(locked),
                    lambda: distributed.check_same({"seed": rank, "task": "t"}, "config")):
        try:
            attempt()
        except (LogdirLocked, distributed.ConfigMismatch) as error:
            found.append(f"{type(error).__name__}: {error}")
    (out / f"errors_{rank}.txt").write_text("\n".join(found))


def test_what_the_lead_meets_and_a_rank_with_another_config_stop_every_rank_alike(tmp_path):
    assert launch(_agreement, tmp_path) == [0, 0]
    assert (tmp_path / "ran_0").exists() and not (tmp_path / "ran_1").exists()
    for rank in range(2):
        locked, mismatch = (tmp_path / f"errors_{rank}.txt").read_text().splitlines()
        assert locked == "LogdirLocked: the logdir X is in use by process 1"  # raised by the lead, sent to all
        assert mismatch.startswith("ConfigMismatch") and "differs from rank 0's in seed" in mismatch


# --------------------------------------------------------------------------- a world of one

# A fresh interpreter per rank: what the run imports after joining decides whether the group can be freed.
LEAVE_THE_GROUP = """
import gc, weakref, torch, torch.distributed as dist
from director import distributed
from director.optim import Optimizer
distributed.start(distributed.launched(), torch.device("cpu"), "auto", 30.0)
group = weakref.ref(dist.distributed_c10d.GroupMember.WORLD)
Optimizer("net", torch.nn.Linear(3, 3), 1e-3)  # the first optimiser of the process imports torch._dynamo
distributed.stop()
gc.collect()
print("group freed" if group() is None else "group still alive")
"""


def test_stop_frees_the_process_group_so_its_threads_end_before_the_interpreter():
    # A group that outlives stop() is freed during the interpreter's shutdown, where a gloo thread still
    # releasing a collective's tensors needs the GIL and aborts the process (exit status -6).
    port = free_port()
    ranks = [subprocess.Popen([sys.executable, "-c", LEAVE_THE_GROUP], stdout=subprocess.PIPE, text=True,
                              env=dict(os.environ, **rank_env(rank, 2, port))) for rank in range(2)]
    outputs = [rank.communicate(timeout=120)[0] for rank in ranks]
    assert [rank.returncode for rank in ranks] == [0, 0]
    assert [out.strip() for out in outputs] == ["group freed", "group freed"]


def test_a_single_process_is_a_world_of_one_whose_functions_leave_everything_as_it_is(monkeypatch):
    for name in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "LOCAL_WORLD_SIZE"):
        monkeypatch.delenv(name, raising=False)
    assert distributed.launched() == distributed.World() and not distributed.active()
    x, y = torch.randn(3), torch.randn(2, 2)
    assert distributed.mean(x, y) == (x, y)  # the same objects, untouched
    assert distributed.any_flags(0, 3) == [0, 3] and distributed.all_true(True) and not distributed.all_true(False)
    assert distributed.gather("a") == ["a"] and distributed.from_lead(lambda: 7) == 7
    with pytest.raises(KeyError):
        distributed.raise_if_any(KeyError("own"), "what")
    assert distributed.rank_seed(5, 0) == 5 and distributed.rank_seed(5, 1) not in (5, distributed.rank_seed(6, 1))
    assert distributed.rank_device(torch.device("cpu"), distributed.World(0, 2, 0, 2)) == torch.device("cpu")


def test_the_launchers_variables_describe_the_world(monkeypatch):
    monkeypatch.setenv("WORLD_SIZE", "4")
    monkeypatch.setenv("RANK", "3")
    monkeypatch.setenv("LOCAL_RANK", "1")
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "2")
    assert distributed.launched() == distributed.World(3, 4, 1, 2)
    monkeypatch.delenv("MASTER_ADDR", raising=False)
    with pytest.raises(cfg.ConfigError, match="cannot join the 4 processes of the run.*MASTER_ADDR"):
        distributed.start(distributed.launched(), torch.device("cpu"))
    assert not distributed.active()
    monkeypatch.setenv("RANK", "4")
    with pytest.raises(cfg.ConfigError, match="do not fit WORLD_SIZE 4"):
        distributed.launched()
    monkeypatch.setenv("RANK", "x")
    with pytest.raises(cfg.ConfigError, match="RANK='x' is not an integer"):
        distributed.launched()


def test_the_backend_is_gloo_on_the_cpu_and_nccl_only_with_a_gpu_per_rank(monkeypatch):
    two_local = distributed.World(1, 2, 1, 2)
    assert distributed.backend(torch.device("cpu"), "auto", two_local) == "gloo"
    with pytest.raises(cfg.ConfigError, match="nccl needs CUDA devices"):
        distributed.backend(torch.device("cpu"), "nccl", two_local)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    ranks = [distributed.World(rank, 2, rank, 2) for rank in (0, 1)]
    assert [distributed.backend(torch.device("cuda"), "auto", w) for w in ranks] == ["cpu:gloo,cuda:nccl"] * 2
    assert distributed.backend(torch.device("cuda"), "gloo", two_local) == "gloo"
    assert [distributed.rank_device(torch.device("cuda"), w).index for w in ranks] == [0, 1]
    for index in (0, 1):  # cuda:N puts both ranks on GPU N: every rank chooses gloo, whichever its local rank
        assert [distributed.backend(torch.device("cuda", index), "auto", w) for w in ranks] == ["gloo"] * 2
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)  # two ranks on one GPU: gloo carries its tensors
    assert distributed.backend(torch.device("cuda", 0), "auto", two_local) == "gloo"
    with pytest.raises(cfg.ConfigError, match="one GPU per rank"):
        distributed.backend(torch.device("cuda", 0), "nccl", two_local)


# --------------------------------------------------------------------------- checkpoints of several ranks

class Part:
    def __init__(self, value=None):
        self.value = value

    def state_dict(self):
        return self.value

    def load_state_dict(self, state):
        self.value = state


def test_each_rank_loads_its_own_parts_and_another_world_size_is_refused(tmp_path):
    saved = {"step": 8, "replay": "rank 0's", "world": {"size": 2, "ranks": [{"replay": "rank 1's"}]}}
    state = RunState()
    state.add(step=Part())
    state.add(replay=Part(), local=True)
    state.load_state_dict(for_rank(saved, distributed.World(1, 2, 1, 2), tmp_path))
    assert state.parts["step"].value == 8 and state.parts["replay"].value == "rank 1's"
    assert for_rank(saved, distributed.World(0, 2, 0, 2), tmp_path)["replay"] == "rank 0's"
    with pytest.raises(CheckpointMismatch, match="written by a run on 2 processes, and this one has 1"):
        for_rank(saved, distributed.World(), tmp_path)
    with pytest.raises(CheckpointMismatch, match="run on 1 process, and this one has 2.*without torchrun"):
        for_rank({"step": 8}, distributed.World(0, 2, 0, 2), tmp_path)

    checkpoints = CheckpointDir(tmp_path / "checkpoints")
    checkpoints.save(4, {"step": 4})
    checkpoints.save(8, saved)
    with pytest.raises(CheckpointMismatch):  # at once: the older checkpoint is not tried, nothing renamed
        checkpoints.load_latest(use=lambda found: state.load_state_dict(for_rank(found, distributed.World(),
                                                                                 tmp_path)))
    assert [p.name for p in checkpoints.paths()] == ["ckpt_000000000004.pt", "ckpt_000000000008.pt"]


# --------------------------------------------------------------------------- two-rank runs of director train
# (with wall-clock log and save timers too: the ranks must log and save at the same steps)

RUN = ["train", "--configs", "pinpad", "debug", "--task", "pinpad_three", "--env.amount", "1",
       "--train.train_fill", "24", "--train.eval_fill", "24", "--train.train_every", "8", "--train.log_every", "32",
       "--train.save_every", "32", "--train.video_every", "0", "--train.log_seconds", "1", "--train.save_seconds", "2",
       *[arg for key, value in TINY.items() for arg in (f"--{key}", str(value))]]


def start_ranks(logdir: pathlib.Path, steps: int, out: pathlib.Path, size: int = 2, run=RUN) -> list[subprocess.Popen]:
    """`director train` on each rank of a world of `size`, started as torchrun would, output in `out`."""
    port = free_port()
    processes = []
    for rank in range(size):
        env = dict(os.environ, PYTHONUNBUFFERED="1", **rank_env(rank, size, port))
        with open(out / f"rank{rank}.out", "w") as stdout, open(out / f"rank{rank}.err", "w") as stderr:
            processes.append(subprocess.Popen([sys.executable, "-m", "director", *run, "--logdir", str(logdir),
                                               "--steps", str(steps)], stdout=stdout, stderr=stderr, env=env,
                                              cwd=out))
    return processes


@contextlib.contextmanager
def training_ranks(logdir: pathlib.Path, out: pathlib.Path, deadline: float = 240.0):
    """Two ranks of a long run, yielded a second after the first checkpoint; both are gone after the block."""
    processes = start_ranks(logdir, 100000, out)
    try:
        end = time.monotonic() + deadline
        while not list((logdir / "checkpoints").glob("ckpt_*.pt")):
            for rank, process in enumerate(processes):
                assert process.poll() is None, (out / f"rank{rank}.err").read_text()
            assert time.monotonic() < end, "no checkpoint appeared"
            time.sleep(0.1)
        time.sleep(1.0)
        yield processes
    finally:
        for process in processes:
            process.kill()
            process.wait()


def checkpoint_steps(logdir: pathlib.Path) -> list[int]:
    return [int(path.stem.split("_")[1]) for path in sorted((logdir / "checkpoints").glob("ckpt_*.pt"))]


def test_a_killed_rank_stops_the_run_with_a_clear_error_and_torchrun_resumes_it(tmp_path):
    logdir = tmp_path / "run"
    with training_ranks(logdir, tmp_path) as processes:
        processes[1].kill()
        processes[0].wait(timeout=60)  # no hang: the closed connection ends rank 0's next collective
    err = (tmp_path / "rank0.err").read_text()
    assert processes[0].returncode == 2 and "Traceback" not in err, err
    assert "error: lost contact with the other ranks" in err and "the same command continues from it" in err
    last = max(checkpoint_steps(logdir))
    shards = {rank: len(list((logdir / "replay" / f"rank{rank}").glob("*.npz"))) for rank in range(2)}
    assert min(shards.values()) > 0

    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
               "-m", "director", *RUN, "--logdir", str(logdir), "--steps", str(last + 48)]
    result = subprocess.run(command, capture_output=True, text=True, timeout=300,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"))
    assert result.returncode == 0, result.stdout + result.stderr
    assert f"resumed from ckpt_{last:012d}.pt at step {last:,}" in result.stdout
    assert result.stdout.count("resumed from") == 1  # rank 1 prints nothing
    state = torch.load(logdir / "checkpoints" / f"ckpt_{last + 48:012d}.pt", weights_only=True)
    assert state["step"] == last + 48 and state["world"]["size"] == 2
    rank1 = state["world"]["ranks"][0]
    assert set(rank1) == {"random_agent", "replay", "torch_rng", "driver", "episodes", "pending", "cuda_rng",
                          "videos"}
    assert not torch.equal(rank1["torch_rng"], state["torch_rng"])  # each rank its own random streams
    for rank in range(2):  # both shards were kept and grew
        assert len(list((logdir / "replay" / f"rank{rank}").glob("*.npz"))) > shards[rank]

    alone = subprocess.run([sys.executable, "-m", "director", *RUN, "--logdir", str(logdir), "--steps",
                            str(last + 96)], capture_output=True, text=True, timeout=300)
    assert alone.returncode == 2, alone.stdout + alone.stderr
    assert "written by a run on 2 processes, and this one has 1" in alone.stderr


def test_a_stop_signal_to_one_rank_stops_every_rank_at_the_same_step_with_a_checkpoint(tmp_path):
    logdir = tmp_path / "run"
    with training_ranks(logdir, tmp_path) as processes:
        processes[1].send_signal(signal.SIGTERM)
        codes = [process.wait(timeout=120) for process in processes]
    out = (tmp_path / "rank0.out").read_text()
    assert codes == [130, 130], out + (tmp_path / "rank0.err").read_text() + (tmp_path / "rank1.err").read_text()
    line = next(line for line in out.splitlines() if "stopped by SIGTERM (sent to another rank) at step" in line)
    step = int(line.split("at step ")[1].split(";")[0].replace(",", ""))
    assert max(checkpoint_steps(logdir)) == step and f"ckpt_{step:012d}.pt" in line
    state = torch.load(logdir / "checkpoints" / f"ckpt_{step:012d}.pt", weights_only=True)
    assert state["world"]["size"] == 2 and state["step"] == step


RANK_FAILS = """
import os
import gymnasium as gym
import numpy as np


class RankFails(gym.Env):
    \"\"\"Episodes of 10 steps; the env of rank 1 raises at its 60th step.\"\"\"

    observation_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    action_space = gym.spaces.Discrete(2)
    taken = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.zeros(2, np.float32), {}

    def step(self, action):
        self.t += 1
        RankFails.taken += 1
        if os.environ["RANK"] == "1" and RankFails.taken >= 60:
            raise RuntimeError("the env of rank 1 broke")
        return np.zeros(2, np.float32), 0.0, False, self.t >= 10, {}


gym.register("RankFails-v0", entry_point=RankFails)
"""


def test_an_env_that_fails_on_one_rank_stops_every_rank_at_the_same_step_with_a_checkpoint(tmp_path):
    (tmp_path / "rank_fails.py").write_text(RANK_FAILS)
    run = ["train", "--configs", "debug", "--agent", "random", "--task", "gym:rank_fails:RankFails-v0",
           "--env.amount", "1", "--replay.chunk", "6", "--train.train_fill", "24", "--train.eval_fill", "0",
           "--train.save_every", "1000", "--device", "cpu"]
    processes = start_ranks(tmp_path / "run", 100000, tmp_path, run=run)
    codes = [process.wait(timeout=120) for process in processes]
    errors = [(tmp_path / f"rank{rank}.err").read_text() for rank in range(2)]
    assert codes == [2, 2], errors
    line = errors[0].strip().splitlines()[-1]
    assert line.startswith("error: rank 1: env 0 crashed") and "the env of rank 1 broke" in line, errors
    step = int(line.split("stopped at step ")[1].split(" ")[0].replace(",", ""))
    # Before rank 1's 60th env step each rank took 65 transitions (6 resets, 59 steps), counted for both ranks.
    assert step == 2 * 65 and f"ckpt_{step:012d}.pt" in line
    state = torch.load(tmp_path / "run" / "checkpoints" / f"ckpt_{step:012d}.pt", weights_only=True)
    assert state["world"]["size"] == 2 and state["step"] == step


class Unshared(Part):
    """On rank 0, loading removes the checkpoint it came from: rank 1 then looks for it in vain, as on a
    logdir that is not on a file system the ranks share."""

    def __init__(self, path):
        super().__init__()
        self.path = path

    def load_state_dict(self, state):
        super().load_state_dict(state)
        if distributed.world().lead:
            self.path.unlink()


def _restore_from_unshared_logdir(rank, out):
    folder = CheckpointDir(out / "checkpoints")
    if rank == 0:
        folder.save(8, {"step": 8, "world": {"size": 2, "ranks": [{}]}})
    state = RunState()
    state.add(step=Unshared(out / "checkpoints" / "ckpt_000000000008.pt"))
    try:
        restore(state, folder, "cpu")
    except CheckpointError as error:
        (out / f"error_{rank}.txt").write_text(str(error))


def test_a_logdir_that_the_ranks_do_not_share_is_named_as_the_cause(tmp_path):
    assert launch(_restore_from_unshared_logdir, tmp_path) == [0, 0]
    lead, other = ((tmp_path / f"error_{rank}.txt").read_text() for rank in range(2))
    cause = ("ckpt_000000000008.pt, which this rank cannot see: the logdir must be on a file system that every "
             "rank shares")
    assert "cannot all continue from" in lead and f"rank 1: rank 0 continues from {tmp_path}" in lead and cause in lead
    assert other.startswith("rank 0 continues from") and cause in other
