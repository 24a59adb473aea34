"""`director eval`: run a trained agent for N episodes with mode actions and report its return.

    director eval --logdir X [--checkpoint FILE] [--episodes N] [--video] [--task T]
                  [--greedy-manager] [--device D] [--seed S] [--out DIR] [--threads N]

Loads `X/config.yaml` (or the config inside the checkpoint) and the newest
usable checkpoint of `X/checkpoints/` (or FILE) onto the requested device,
whatever device it was trained on: like training, it falls back past a
checkpoint that is unreadable, incomplete, of other sizes or non-finite, and
renames that one aside. It builds fresh envs in this process and runs the
agent with `policy(obs, state, mode='eval')`. The Director manager still
samples its goals, as in the reference, unless `--greedy-manager`
(config `greedy_manager: true`).

Writes `DIR/summary.json` (default DIR = `X/eval`; returns, lengths, mean,
std, checkpoint, step) and with `--video` one MP4 per episode,
`DIR/episode_<i>.mp4`: the env frame, with the images the policy shows next
to it (Director: the decoded goal), removing the episode videos of an earlier
evaluation in DIR. Writing inside X takes X's lock (director/lock.py),
so that fails at once while a trainer runs there; with DIR outside X the run
is only read (nothing renamed aside) and training may go on.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import pathlib
import re
import sys
from typing import Any

import numpy as np
import torch

from director import checkpoint as ckpt
from director import config as cfg
from director.agent import RandomAgent
from director.lock import LogdirLock, LogdirLocked
from director.run.build import make_agent, make_driver, resolve_device
from director.run.episodes import policy_images, side_by_side


class EpisodeCollector:
    """Gathers whole episodes from what the policy sees: returns, lengths and (optionally) frames.

    Env i contributes its first `quotas[i]` episodes that start after collection began, so
    short episodes are not over-represented when envs run in parallel. `add(obs, outputs)` takes
    the policy's inputs `obs` ([N, ...], with reward, is_first, is_last) and outputs (with `video_key`,
    its `log_<name>` images [N, H, W, C] in [0, 1] go next to the frames).
    """

    def __init__(self, quotas: list[int], video_key: str | None = None):
        self.quotas = list(quotas)
        self.video_key = video_key
        self.current: dict[int, dict[str, Any]] = {}
        self.episodes: list[dict[str, Any]] = []  # in order of completion

    @property
    def done(self) -> bool:
        return not any(self.quotas)

    def add(self, obs: dict[str, np.ndarray], outputs: dict[str, np.ndarray]) -> None:
        for i in range(len(obs["is_first"])):
            if obs["is_first"][i] and self.quotas[i] > 0:
                self.current[i] = {"rewards": [], "frames": []}
            episode = self.current.get(i)
            if episode is None:
                continue
            episode["rewards"].append(float(obs["reward"][i]))
            if self.video_key is not None:
                frame = obs[self.video_key][i]
                for image in policy_images(outputs).values():
                    frame = side_by_side(frame, image[i])
                episode["frames"].append(frame)
            if obs["is_last"][i]:
                del self.current[i]
                self.quotas[i] -= 1
                rewards = np.asarray(episode["rewards"])
                # Same definitions as the training episode metrics (director/run/episodes.py).
                self.episodes.append({"return": float(rewards.sum()), "length": len(rewards) - 1,
                                      "frames": episode["frames"]})


def split_quota(episodes: int, envs: int) -> list[int]:
    """Episodes per env: as even as possible, the first envs take the remainder.

    No episode to play (or a negative count) would make the collector wait for ever, and a mean over
    nothing: ValueError.
    """
    if isinstance(episodes, bool) or not isinstance(episodes, (int, np.integer)) or episodes < 1:
        raise ValueError(f"episodes must be an integer >= 1, got {episodes!r}")
    return [episodes // envs + (i < episodes % envs) for i in range(envs)]


def run_config(logdir: pathlib.Path, checkpoint: pathlib.Path | None) -> cfg.Config:
    """The run's config: `logdir/config.yaml`, else the config inside the checkpoint (FILE or the newest)."""
    config_path = logdir / "config.yaml"
    if config_path.exists():
        return cfg.Config.load(config_path)
    if checkpoint is None:
        found = ckpt.CheckpointDir(logdir / "checkpoints").load_latest(set_aside=False)
        if found is None:
            raise _no_checkpoint(logdir)
        checkpoint, state = found
    else:
        state = ckpt.load(checkpoint)
    if "config" not in state:
        raise cfg.ConfigError(f"{config_path} does not exist and {checkpoint} holds no config")
    return cfg.defaults().update(state["config"], source=f"the config inside {checkpoint}")


def load_weights(agent, logdir: pathlib.Path, checkpoint: pathlib.Path | None, device: torch.device,
                 set_aside: bool) -> tuple[pathlib.Path, dict[str, Any]]:
    """Loads FILE, or the newest usable checkpoint of the run, into `agent`; returns (path, state).

    Without FILE an unusable checkpoint falls back to the one before it, as in training (renamed
    aside when `set_aside`); FILE itself must be usable.
    """
    def use(state):
        ckpt.load_into(agent, state["agent"], "agent")

    if checkpoint is not None:
        state = ckpt.load(checkpoint, map_location=device)
        ckpt.check_usable(checkpoint, state, use)
        return checkpoint, state
    found = ckpt.CheckpointDir(logdir / "checkpoints").load_latest(device, use=use, set_aside=set_aside)
    if found is None:
        raise _no_checkpoint(logdir)
    return found


class NoCheckpoint(ckpt.CheckpointError):
    """The run has no checkpoint (yet)."""


def _no_checkpoint(logdir: pathlib.Path) -> NoCheckpoint:
    return NoCheckpoint(f"no checkpoint in {logdir / 'checkpoints'}; train the run first "
                        f"(director train --logdir {logdir}) or name a checkpoint file (`--checkpoint FILE`, "
                        "or `checkpoint=` of director.load)")


def seed_sampling(agent, seed: int) -> None:
    """Seeds what the policy samples from: torch's generator (the latent states, Director's goals) and the
    random agent's own, whose state a checkpoint would otherwise carry over."""
    torch.manual_seed(seed)
    if isinstance(agent, RandomAgent):
        agent.rng = np.random.default_rng(seed)  # not `reseed`, which mixes in the agent's own seed


def run_episodes(agent, driver, episodes: int, video_key: str | None, seed: int | None = None, report=None
                 ) -> list[dict[str, Any]]:
    """Runs `episodes` episodes with mode actions; returns them in order of completion.

    A `seed` seeds the policy's sampling first (`seed_sampling`), so that one seed plays the same episodes
    in `director eval` and `TrainedAgent.evaluate`. `report(text)`, when given, gets a line per finished
    episode.
    """
    if seed is not None:
        seed_sampling(agent, seed)
    collector = EpisodeCollector(split_quota(episodes, len(driver)), video_key)

    def act(obs, state):
        outputs, state = agent.policy(obs, state, "eval", video=video_key is not None)
        done = len(collector.episodes)
        collector.add(obs, outputs)
        for index, episode in enumerate(collector.episodes[done:], done + 1):
            if report is not None:
                report(f"[eval] episode {index}/{episodes}: return {episode['return']:.4g}, "
                       f"length {episode['length']}")
        return outputs["action"], state

    driver.reset()
    while not collector.done:
        driver.step(act)
    return collector.episodes


def parse_args(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="director eval", description="Evaluate a trained agent.")
    parser.add_argument("--logdir", required=True, type=pathlib.Path, help="the run's folder")
    parser.add_argument("--checkpoint", type=pathlib.Path, default=None,
                        help="checkpoint file (default: the newest in LOGDIR/checkpoints)")
    parser.add_argument("--episodes", type=int, default=10, help="episodes to run (default 10)")
    parser.add_argument("--video", action="store_true",
                        help="write one MP4 per episode to the --out folder (default LOGDIR/eval/)")
    parser.add_argument("--task", default=None, help="evaluate on another task with the same spaces")
    parser.add_argument("--greedy-manager", action="store_true",
                        help="Director: the manager takes its mode goal (config greedy_manager: true)")
    parser.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:N (default auto)")
    parser.add_argument("--out", type=pathlib.Path, default=None,
                        help="folder for summary.json and videos (default LOGDIR/eval); a folder outside "
                             "LOGDIR does not need the logdir's lock, e.g. while training continues")
    parser.add_argument("--seed", type=int, default=None,
                        help="seed of the eval envs and of sampling (default: the run's seed + 1)")
    parser.add_argument("--threads", type=int, default=0,
                        help="torch threads, e.g. 1 beside a training run (default 0: torch's default)")
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error(f"--episodes must be >= 1, got {args.episodes}")
    if args.threads < 0:
        parser.error(f"--threads must be >= 0, got {args.threads}")
    return args


def evaluate(args: argparse.Namespace) -> dict[str, Any]:
    """Runs the evaluation described by parsed arguments; returns the summary it wrote.

    Writing into the logdir (the default `--out`) takes the logdir's lock, so it fails at once
    while a trainer runs there; an `--out` elsewhere reads the run without the lock.
    """
    device = resolve_device(args.device)  # ConfigError without CUDA, or for a name torch does not know
    logdir = args.logdir
    out = args.out or logdir / "eval"
    writes_logdir = out.resolve().is_relative_to(logdir.resolve())
    lock = LogdirLock(logdir, "eval") if writes_logdir else contextlib.nullcontext()
    try:
        with lock:
            return _evaluate(args, device, out, set_aside=writes_logdir)
    except LogdirLocked as error:
        raise LogdirLocked(f"{error}; or write the evaluation elsewhere with --out DIR") from None


def _evaluate(args: argparse.Namespace, device: torch.device, out: pathlib.Path, set_aside: bool
              ) -> dict[str, Any]:
    logdir = args.logdir
    config = run_config(logdir, args.checkpoint)
    seed = args.seed if args.seed is not None else config.seed + 1
    overrides: dict[str, Any] = {"device": str(device), "seed": seed, "env.parallel": "none"}
    if args.task:
        overrides["task"] = args.task
    if args.greedy_manager:
        overrides["greedy_manager"] = True
    trained_task = config.task
    config = config.update(overrides, source="director eval")
    if args.threads:
        torch.set_num_threads(args.threads)
    driver = make_driver(config, amount=min(args.episodes, config.env.amount))
    try:
        try:
            agent = make_agent(config, driver.obs_space, driver.act_space, device)
            path, state = load_weights(agent, logdir, args.checkpoint, device, set_aside)
        except (cfg.ConfigError, ckpt.CheckpointError) as error:
            missing = isinstance(error, NoCheckpoint) or (args.checkpoint is not None and not args.checkpoint.is_file())
            if config.task == trained_task or missing:
                raise
            # An agent for the other task's spaces: the run's networks do not fit it.
            raise type(error)(f"{error}; the run was trained on {trained_task}, and --task takes a task "
                              f"with the same observation and action spaces") from None
        step = int(state.get("step", 0))
        keys = [k for k in config.train.log_keys_video if k in driver.obs_space.spaces]
        key = keys[0] if args.video and keys else None
        if args.video and key is None:
            print(f"[eval] the env has none of the video keys {config.train.log_keys_video}; no video")
        print(f"[eval] {args.episodes} episodes of {config.task} with {path.name} (step {step:,})", flush=True)
        episodes = run_episodes(agent, driver, args.episodes, key, seed, report=lambda text: print(text, flush=True))
    finally:
        driver.close()
    returns = [e["return"] for e in episodes]
    lengths = [e["length"] for e in episodes]
    videos = []
    if key is not None:
        from director.logger import write_mp4
        for i, episode in enumerate(episodes):
            video = out / f"episode_{i:03d}.mp4"
            write_mp4(video, np.stack(episode["frames"]))
            videos.append(str(video))
    # The folder holds one evaluation: the videos of an earlier one with more episodes (or with --video where
    # this one has none) would pass for this one's.
    stale = [p for p in sorted(out.glob("episode_*.mp4")) if re.fullmatch(r"episode_\d{3,}\.mp4", p.name)
             and str(p) not in videos]
    for path in stale:
        path.unlink(missing_ok=True)
    summary = {
        "agent": config.agent, "task": config.task, "checkpoint": str(path), "step": step,
        "episodes": len(returns), "returns": returns, "lengths": lengths,
        "mean": float(np.mean(returns)), "std": float(np.std(returns)),  # std over episodes, ddof 0
        "mean_length": float(np.mean(lengths)), "greedy_manager": bool(config.greedy_manager),
        "seed": seed, "device": str(device), "videos": videos,
    }
    ckpt.atomic_write_bytes(out / "summary.json", (json.dumps(summary, indent=2) + "\n").encode())
    print(f"[eval] {config.agent} on {config.task}, {path.name} (step {step:,}): "
          f"return {summary['mean']:.4g} ± {summary['std']:.4g} (mean ± std over {len(returns)} episodes), "
          f"length {summary['mean_length']:.4g}")
    print(f"[eval] wrote {out / 'summary.json'}" + (f" and {len(videos)} videos" if videos else "")
          + (f"; removed {len(stale)} videos of an earlier evaluation" if stale else ""))
    return summary


def main(argv: list[str] | None = None) -> int:
    """`director eval`; errors propagate to director.cli, which ends a user's error in one line."""
    evaluate(parse_args(list(sys.argv[1:] if argv is None else argv)))
    return 0
