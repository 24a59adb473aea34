"""Whether a world model's prior foresees Pin Pad's +10, for a world model trained alone (docs/results.md).

    director train --configs pinpad small --task pinpad_three --agent random --steps 112000 --logdir runs/pp3_random
    python docs/results/pinpad_prior.py runs/pp3_random --out prior_adaptive.jsonl
    python docs/results/pinpad_prior.py runs/pp3_random --out prior_fixed.jsonl --set wmkl.impl=fixed wmkl.scale=1.0

Builds a Dreamer agent with the presets `--configs` (float32, one thread) and trains only its world model,
`--updates` updates on batches sampled from the logdir's replay episodes as `director train` samples them,
all but the last `--held` episodes, which are kept for evaluation. At the first update and every `--every`
updates it prints, and appends to `--out` as a JSON line:

- the training metrics averaged over the updates since the last line: the KL, the KL scale (`wmkl`), the image
  and reward losses, the prior's and the posterior's entropy;
- on the held-out episodes: the reward head on the posterior at the rewarded steps, on 256 samples of the
  one-step prior and on the open-loop prior before them (`pinpad_probe.imagined_reward`), and the KL from the
  posterior to the one-step prior at the rewarded steps and at all other steps, and by what the step shows
  (`step_events`: the +10, a pad registered in the status bar, the history cleared, nothing of these);
- how often the decoded posterior and the decoded one-step prior draw the player in its cell, where the
  player moved how often the prior draws it in the cell it left, and how much of the decoded posterior's
  squared error lies in the player's cell (`player_found`).
- at the rewarded steps, how many of the one-step prior's samples draw the green floor that the +10 turns
  on, and the reward head on those and on the others (`countdown_foreseen`).

`--set key=value` changes the config (e.g. the KL scale) as `director train` would. `--save` writes the
trained world model with its optimiser state and update count, at every line and at the end; `--load`
continues from such a file (its lines count on from the loaded updates, with batches drawn afresh) and
`--updates 0` only evaluates it. `--action-shift 1` gives the one-step prior of the KL figures the previous
step's action instead of the one taken (for a random agent an unrelated action: the KL then shows how much the
prior draws from the action), and `--strip` writes a PNG: for the first rewarded steps and pad registrations
of the held-out episodes, frames t-1 and t, the posterior at t and a sample of the one-step prior at t,
decoded.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import time

import numpy as np
import torch

from director import checkpoint
from director import config as cfg
from director.bench import prepare
from director.dists import kl_onehot
from director.envs.pinpad import CELL, FLOOR, GREEN_FLOOR, HEIGHT, LAYOUTS, WIDTH, build_tiles
from director.replay import Replay

try:  # the same folder's scripts
    from pinpad_probe import episode_batch, imagined_reward, one_step_prior, posterior
    from pinpad_visits import history_in_status_bar, player_cells
except ImportError:  # run from elsewhere
    import sys
    sys.path.insert(0, str(pathlib.Path(__file__).parent))
    from pinpad_probe import episode_batch, imagined_reward, one_step_prior, posterior
    from pinpad_visits import history_in_status_bar, player_cells

TRAIN_METRICS = ("kl", "wmkl_scale_mean", "image_loss_mean", "reward_loss_mean", "model_loss_mean",
                 "prior_ent", "post_ent")


def world_model_agent(configs: list[str], overrides: dict, seed: int):
    """(agent, config): a Dreamer agent of `configs` for Pin Pad Three, in float32 on one thread, built (and
    torch seeded) as `director bench` builds it."""
    values = {"task": "pinpad_three", "agent": "dreamer", "seed": seed, "precision": "32", "threads": 1}
    config = cfg.build(configs, {**values, **overrides})
    agent, *_ = prepare(config)
    return agent, config


@torch.no_grad()
def one_step_kl(agent, episode: dict[str, np.ndarray], post: dict[str, torch.Tensor], shift: int = 0) -> np.ndarray:
    """KL(posterior_t || one-step prior_t) for t = 1 .. T-1, the prior stepped from posterior s_{t-1}.

    `action[t]` is the action that led to observation t, so the prior of step t takes `action[t]`; with
    `shift` = k it takes `action[t - k]` instead (a check that the prior uses the action).
    """
    action = torch.roll(episode_batch(agent, episode)["action"][0], shift, 0)
    before = {k: post[k][:-1] for k in ("deter", "stoch", "logit")}
    prior = agent.wm.rssm.img_step(before, action[1:])
    return kl_onehot(post["logit"][1:], prior["logit"]).float().numpy()


EVENTS = ("rewarded", "pad registered", "history cleared", "other")


def step_events(episode: dict[str, np.ndarray], num_pads: int) -> np.ndarray:
    """What happens at each step t = 1 .. T-1, read from the frames and rewards (one of EVENTS):
    the +10; a pad added to the history shown in the status bar; the history cleared (the teleport
    at the end of the countdown after a +10); or none of these."""
    history = history_in_status_bar(episode["image"], num_pads)
    events = []
    for t in range(1, len(history)):
        if episode["reward"][t] > 0:
            events.append("rewarded")
        elif history[t] == history[t - 1]:
            events.append("other")
        else:
            events.append("history cleared" if not history[t] else "pad registered")
    return np.array(events)


def world_cells(pixels: np.ndarray) -> np.ndarray:
    """[N, 224, ...]: the world's pixels [N, 64, 64, ...] (the status bar dropped) grouped by cell (y · 16 + x),
    each cell's CELL × CELL pixels flattened into one axis."""
    cells = pixels[:, :HEIGHT * CELL].reshape(len(pixels), HEIGHT, CELL, WIDTH, CELL, *pixels.shape[3:])
    cells = np.moveaxis(cells, 3, 2)  # [N, y, x, CELL, CELL, ...]
    return cells.reshape(len(pixels), HEIGHT * WIDTH, CELL * CELL, *pixels.shape[3:])


def player_cell_error(decoded: np.ndarray, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """([N], [N]): the squared error of decoded images [N, 64, 64, 3] in [0, 1] against env frames (uint8),
    summed over the player's cell and over the rest of the image."""
    error = ((decoded - frames / 255.0) ** 2).sum(axis=-1)
    per_cell = world_cells(error).sum(axis=2)
    at_player = np.take_along_axis(per_cell, player_cells(frames)[:, None], axis=1)[:, 0]
    return at_player, error.sum(axis=(1, 2)) - at_player


def green_floor(images: np.ndarray, layout: str = "three") -> np.ndarray:
    """[N] bool: whether images [N, 64, 64, 3] in [0, 1] show the light-green floor of the countdown after a
    +10: over the layout's empty floor cells, green exceeds red and blue by more than half of its margin
    there (white floor: 0; the countdown's: 32/255)."""
    floor = build_tiles(LAYOUTS[layout]).ravel() == FLOOR
    cells = world_cells(images)[:, floor]  # [N, floor cells, CELL², 3]
    tint = (cells[..., 1] - (cells[..., 0] + cells[..., 2]) / 2).mean(axis=(1, 2))
    return tint > (GREEN_FLOOR[1] - GREEN_FLOOR[0]) / 255 / 2


@torch.no_grad()
def countdown_foreseen(agent, episodes: list[dict[str, np.ndarray]], samples: int = 256) -> dict[str, float]:
    """At the rewarded steps: the share of one-step prior samples (from the posterior at t-1, with the action
    taken) whose decoded frame shows the countdown's green floor, which the +10 turns on, and the reward head's
    mean on those samples and on the others: whether the prior fails to foresee the event or the reward
    head fails to read it from the prior's states."""
    drawn, on_drawn, on_others = [], [], []
    for episode in episodes:
        post = posterior(agent, episode)
        action = episode_batch(agent, episode)["action"][0]
        for t in np.nonzero(episode["reward"] > 0)[0]:
            prior = one_step_prior(agent, post, action, t, samples)
            green = green_floor(agent.wm.decode_image(prior).float().numpy())
            reward = agent.wm.predict({k: prior[k] for k in ("deter", "stoch")}, "reward").float().numpy()
            drawn.append(green.mean())
            on_drawn += list(reward[green])
            on_others += list(reward[~green])
    name = "one-step prior before a reward"
    return {f"{name}: share of samples drawing the green floor": float(np.mean(drawn or [np.nan])),
            f"{name}: mean reward head on those": float(np.mean(on_drawn or [np.nan])),
            f"{name}: mean reward head on the others": float(np.mean(on_others or [np.nan]))}


@torch.no_grad()
def player_found(agent, episodes: list[dict[str, np.ndarray]], stride: int = 5) -> dict[str, float]:
    """How often the decoded posterior at t and the decoded one-step prior at t (one sample, stepped from the
    posterior at t-1 with the action taken) draw the player in its cell, at every `stride`-th step; and at the
    steps where the player moved, how often the prior draws it where it was before (a prior that ignores the
    action); and the decoded posterior's squared error per frame at the player's cell and elsewhere."""
    found = {"posterior": [], "one-step prior": [], "one-step prior, where it moved": [],
             "one-step prior at the cell before, where it moved": []}
    error_at_player, error_elsewhere = [], []
    for episode in episodes:
        post = posterior(agent, episode)
        action = episode_batch(agent, episode)["action"][0]
        steps = np.arange(1, len(episode["reward"]), stride)
        truth = player_cells(episode["image"])
        before = {k: post[k][steps - 1] for k in ("deter", "stoch", "logit")}
        prior = agent.wm.rssm.img_step(before, action[steps])
        decoded = agent.wm.decode_image({k: post[k][steps] for k in ("deter", "stoch")}).numpy()
        drawn_post = player_cells(decoded)
        at_player, elsewhere = player_cell_error(decoded, episode["image"][steps])
        error_at_player += list(at_player)
        error_elsewhere += list(elsewhere)
        drawn_prior = player_cells(agent.wm.decode_image(prior).numpy())
        moved = truth[steps] != truth[steps - 1]
        found["posterior"] += list(drawn_post == truth[steps])
        found["one-step prior"] += list(drawn_prior == truth[steps])
        found["one-step prior, where it moved"] += list((drawn_prior == truth[steps])[moved])
        found["one-step prior at the cell before, where it moved"] += list((drawn_prior == truth[steps - 1])[moved])
    summary = {f"player drawn in its cell: {name}": float(np.mean(hits or [np.nan])) for name, hits in found.items()}
    summary["posterior decoded: squared error per frame at the player's cell"] = float(np.mean(error_at_player))
    summary["posterior decoded: squared error per frame elsewhere"] = float(np.mean(error_elsewhere))
    return summary


@torch.no_grad()
def evaluate(agent, episodes: list[dict[str, np.ndarray]], num_pads: int = 3, shift: int = 0) -> dict[str, float]:
    summary = imagined_reward(agent, episodes)
    rewarded_values, kl_rewarded, kl_elsewhere = [], [], []
    kl_by_event = {event: [] for event in EVENTS}
    for episode in episodes:
        post = posterior(agent, episode)
        value = agent.wm.predict({k: post[k] for k in ("deter", "stoch")}, "reward").float().numpy()
        rewarded_values += list(value[episode["reward"] > 0])
        kl, rewarded = one_step_kl(agent, episode, post, shift), episode["reward"][1:] > 0
        kl_rewarded += list(kl[rewarded])
        kl_elsewhere += list(kl[~rewarded])
        events = step_events(episode, num_pads)
        for event in EVENTS:
            kl_by_event[event] += list(kl[events == event])
    summary["posterior reward head where rewarded"] = float(np.mean(rewarded_values or [np.nan]))
    summary["KL(post||prior) at rewarded steps"] = float(np.mean(kl_rewarded or [np.nan]))
    summary["KL(post||prior) elsewhere"] = float(np.mean(kl_elsewhere or [np.nan]))
    for event, values in kl_by_event.items():
        summary[f"KL(post||prior), {event} ({len(values)} steps)"] = float(np.mean(values or [np.nan]))
    with torch.random.fork_rng():  # the samples drawn above, and the training after, stay as they were
        summary.update(player_found(agent, episodes))
        summary.update(countdown_foreseen(agent, episodes))
    return summary


@torch.no_grad()
def prior_strip(agent, episodes: list[dict[str, np.ndarray]], per_event: int = 3, num_pads: int = 3) -> np.ndarray:
    """uint8 PNG rows, one per step: frame t-1, frame t, the decoded posterior at t and the decoded one-step
    prior (one sample) at t, for the first `per_event` rewarded steps and the first pad registrations."""
    picks = {"rewarded": [], "pad registered": []}
    for episode in episodes:
        events = step_events(episode, num_pads)
        for event, steps in picks.items():
            steps += [(episode, t + 1) for t in np.nonzero(events == event)[0]]
    rows = []
    for episode, t in picks["rewarded"][:per_event] + picks["pad registered"][:per_event]:
        post = posterior(agent, episode)
        action = episode_batch(agent, episode)["action"][0]
        before = {k: post[k][t - 1:t] for k in ("deter", "stoch", "logit")}
        prior = agent.wm.rssm.img_step(before, action[t:t + 1])
        at_t = {k: post[k][t:t + 1] for k in ("deter", "stoch")}
        decoded = [agent.wm.decode_image(states)[0].float().numpy() for states in (at_t, prior)]
        frames = [episode["image"][t - 1] / 255, episode["image"][t] / 255, *decoded]
        rows.append(np.concatenate(frames, axis=1))
    return (np.clip(np.concatenate(rows, axis=0), 0, 1) * 255).astype(np.uint8)


def save(agent, path: pathlib.Path, updates: int) -> None:
    """Writes the world model, its optimiser and the update count behind them (what `--load` reads), atomically:
    a run stopped while saving keeps the previous file."""
    checkpoint.save(path, {"world_model": agent.wm.state_dict(), "optimizer": agent.wm.opt.state_dict(),
                           "updates": updates})


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("logdir", type=pathlib.Path, help="a run whose replay holds the episodes to train on")
    parser.add_argument("--out", type=pathlib.Path, required=True)
    parser.add_argument("--updates", type=int, default=2000)
    parser.add_argument("--every", type=int, default=250)
    parser.add_argument("--held", type=int, default=6, help="the last episodes, kept for evaluation")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--configs", nargs="+", default=["pinpad", "small"])
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE")
    parser.add_argument("--save", type=pathlib.Path,
                        help="write the world model and its optimiser here at every line and at the end")
    parser.add_argument("--load", type=pathlib.Path, help="continue from a file written by --save")
    parser.add_argument("--strip", type=pathlib.Path, help="write a PNG of prior and posterior at the end")
    parser.add_argument("--action-shift", type=int, default=0,
                        help="give the KL's one-step prior the action of this many steps earlier")
    args = parser.parse_args()
    agent, config = world_model_agent(args.configs, dict(item.split("=", 1) for item in args.set), args.seed)
    done = 0  # updates behind the loaded model
    if args.load:
        saved = checkpoint.load(args.load)
        agent.wm.load_state_dict(saved["world_model"])
        agent.wm.opt.load_state_dict(saved["optimizer"])
        done = saved["updates"]
    files = sorted((args.logdir / "replay").glob("*.npz"))
    if len(files) <= args.held:
        raise SystemExit(f"{args.logdir} holds {len(files)} episodes; need more than --held {args.held}")
    replay = Replay(None, 10**9, config.replay.chunk, seed=args.seed + done)  # a continued run: new batches
    for path in files[:-args.held]:
        replay.add_episode(dict(np.load(path)))
    held = [dict(np.load(path)) for path in files[-args.held:]]
    print(f"training on {replay.episodes} episodes ({replay.steps:,} steps), evaluating on {len(held)} "
          f"({int(sum(e['reward'].astype(bool).sum() for e in held))} rewarded steps)", flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    start, window = time.time(), []
    with open(args.out, "w") as log:
        for update in range(0 if args.updates == 0 else 1, args.updates + 1):  # 0: evaluate only
            if update:
                data = agent.preprocess(replay.sample(config.batch_size))
                _, metrics = agent.wm.train_step(data, agent.autocast)
                window.append({k: float(metrics[k]) for k in TRAIN_METRICS})
                if update % args.every and update != 1:
                    continue
            row = {"update": done + update, "seconds": round(time.time() - start, 1)}
            row.update({k: float(np.mean([w[k] for w in window])) for k in TRAIN_METRICS if window})
            row.update(evaluate(agent, held, shift=args.action_shift))
            window = []
            log.write(json.dumps(row) + "\n")
            log.flush()
            print(json.dumps(row), flush=True)
            if args.save and update:  # a stopped run continues from its last line with --load
                save(agent, args.save, done + update)
    if args.save:
        save(agent, args.save, done + args.updates)
    if args.strip:
        import imageio.v3 as iio
        args.strip.parent.mkdir(parents=True, exist_ok=True)
        iio.imwrite(args.strip, prior_strip(agent, held))
        print(f"wrote {args.strip}")


if __name__ == "__main__":
    main()
