"""What a trained Pin Pad agent's networks make of its own replay (a diagnosis for docs/results.md).

    python docs/results/pinpad_probe.py LOGDIR [--checkpoint FILE] [--episodes 4] [--out strip.png]

Loads the agent of LOGDIR (its newest checkpoint) and two groups of replay episodes: the first ones
(begun by the random prefill: with `--episodes` above their number, only those) and the latest ones (written
by the agent). For each group it encodes
`--episodes` episodes with the world model (posterior states) and prints:

- the reward head's mean prediction where a reward was given, and where it was not, split by the pad the
  player stands on (does the model tie the +10 to the sequence or to a pad?);
- the task-reward critic's value (Dreamer's critic, Director's manager critic) by the pad the player stands
  on (does the agent value a pad for itself?) and by the progress through the sequence that the status bar
  shows (k = the history ends with pads 1..k: does the critic know that k = n - 1 is one pad from +10?);
- whether imagination can produce the +10: at each rewarded step t, the reward head on the one-step prior
  from the posterior s_{t-1} with the action taken (the share of 256 prior samples above 5, i.e. the
  reward the critic could learn from), and on the prior imagined open loop from s_{t-d} with the
  recorded actions, d = 1, 4, 16;
- for Dreamer, the probability of its policy's most likely action by pad (how nearly deterministic it is);
- for Director, the goal autoencoder's reconstruction error of those states (the exploration reward of
  eq. 6; high = states the autoencoder has not learned) and how many of the 8x8 codes its encoder uses;
- with `--out`, a PNG: rows of frames, their decoded posterior, and the decoded goal-autoencoder
  reconstruction, for evenly spaced steps of one episode of each group.
"""

from __future__ import annotations

import argparse
import pathlib

import numpy as np
import torch

import director
from director import nets
from director.envs.pinpad import LAYOUTS

try:  # the same folder's script: which pad the player stands on, read from the frames
    from pinpad_visits import pad_under_player, prefill_episodes, sequence_progress
except ImportError:  # run from elsewhere
    import sys
    sys.path.insert(0, str(pathlib.Path(__file__).parent))
    from pinpad_visits import pad_under_player, prefill_episodes, sequence_progress


def episode_length(path: pathlib.Path) -> int:
    """The length in a replay file's name, `<timestamp>-<uuid>-<length>.npz`."""
    return int(path.stem.rsplit("-", 1)[1])


def load_episodes(logdir: pathlib.Path, first: bool, count: int, fill: int = 0,
                  envs: int = 1) -> list[dict[str, np.ndarray]]:
    """The first `count` replay episodes (`first`), at most those the random prefill of `fill` steps on `envs`
    envs began (the later ones are the agent's), or the latest `count`."""
    files = sorted((logdir / "replay").glob("*.npz"))
    if first:
        count = min(count, prefill_episodes([episode_length(f) for f in files], fill, envs))
    chosen = files[:count] if first else files[-count:]
    return [dict(np.load(f)) for f in chosen]


def episode_batch(agent, episode: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
    """One episode as the agent's preprocessed batch of one: [1, T, ...]."""
    return agent.preprocess({k: v[None] for k, v in episode.items() if not k.startswith("log_")})


@torch.no_grad()
def posterior(agent, episode: dict[str, np.ndarray], chunk: int = 250) -> dict[str, torch.Tensor]:
    """Posterior states [T, ...] of one episode, observed in chunks that carry the state over."""
    data = episode_batch(agent, episode)
    wm, state, parts = agent.wm, None, []
    embed = wm.encoder(data)
    for start in range(0, embed.shape[1], chunk):
        window = slice(start, start + chunk)
        post, _ = wm.rssm.observe(embed[:, window], data["action"][:, window], data["is_first"][:, window], state)
        state = {k: v[:, -1] for k, v in post.items()}
        parts.append(post)
    return {k: torch.cat([p[k] for p in parts], 1)[0] for k in parts[0]}


@torch.no_grad()
def probe(agent, episodes: list[dict[str, np.ndarray]], pads) -> dict[str, float]:
    out: dict[str, list] = {"reward_pred_rewarded": [], "reward_pred_unrewarded_on_pad": {},
                            "value_on_pad": {}, "value_by_progress": {}, "top_action_on_pad": {},
                            "goal_rec_error": [], "codes": []}
    critic = (agent.manager if hasattr(agent, "manager") else agent.ac).critics["extr"]
    for episode in episodes:
        post = posterior(agent, episode)
        feat = agent.wm.rssm.features(post)
        predicted = agent.wm.heads["reward"](feat).mean.float().numpy()
        reward = episode["reward"]
        on_pad = pad_under_player(episode["image"], pads)
        out["reward_pred_rewarded"] += list(predicted[reward > 0])
        value = critic.net(nets.concat_inputs(post, critic.inputs)).mean.float().numpy()
        progress = sequence_progress(episode["image"], len(pads))
        for k in range(len(pads)):  # k = n (the countdown after a reward) is left out
            out["value_by_progress"].setdefault(k, []).extend(value[progress == k])
        for label in range(len(pads) + 1):
            mask = (reward == 0) & (on_pad == label)
            out["reward_pred_unrewarded_on_pad"].setdefault(label, []).extend(predicted[mask])
            out["value_on_pad"].setdefault(label, []).extend(value[on_pad == label])
            if hasattr(agent, "ac"):  # the flat agent; Director's worker would need a goal too
                top = agent.ac.policy(post).probs.float().max(-1).values.numpy()
                out["top_action_on_pad"].setdefault(label, []).extend(top[on_pad == label])
        if hasattr(agent, "goal_ae"):
            deter = post["deter"].float()
            out["goal_rec_error"] += list(agent.goal_ae.expl_reward(deter).numpy())
            out["codes"].append(agent.goal_ae.encode(deter).mode().argmax(-1).numpy())  # [T, 8]
    summary = {"rewarded steps": len(out["reward_pred_rewarded"]),
               "reward head where rewarded": float(np.mean(out["reward_pred_rewarded"] or [np.nan]))}
    for label, values in out["reward_pred_unrewarded_on_pad"].items():
        name = "off the pads" if label == 0 else f"on pad {label}"
        summary[f"reward head where not rewarded, {name}"] = float(np.mean(values or [np.nan]))
    for label, values in out["value_on_pad"].items():
        name = "off the pads" if label == 0 else f"on pad {label}"
        summary[f"task critic's value, {name}"] = float(np.mean(values or [np.nan]))
    for k, values in out["value_by_progress"].items():
        name = "history ends with no prefix of the sequence" if k == 0 else \
            "history ends with pad 1" if k == 1 else f"history ends with pads 1..{k}"
        summary[f"task critic's value, {name} ({len(values)} steps)"] = float(np.mean(values or [np.nan]))
    for label, values in out["top_action_on_pad"].items():
        name = "off the pads" if label == 0 else f"on pad {label}"
        summary[f"policy's most likely action, probability, {name}"] = float(np.mean(values or [np.nan]))
    if out["goal_rec_error"]:
        codes = np.concatenate(out["codes"])
        summary["goal autoencoder reconstruction error"] = float(np.mean(out["goal_rec_error"]))
        summary["distinct codes (of 8 latents x 8 classes, per latent, mean)"] = float(
            np.mean([len(np.unique(codes[:, i])) for i in range(codes.shape[1])]))
    return summary


@torch.no_grad()
def one_step_prior(agent, post: dict[str, torch.Tensor], action: torch.Tensor, t: int, samples: int) -> dict:
    """`samples` draws of the one-step prior at step t, stepped from the posterior at t-1 with action[t]."""
    before = {k: post[k][t - 1:t].expand(samples, *post[k].shape[1:]) for k in ("deter", "stoch", "logit")}
    return agent.wm.rssm.img_step(before, action[t:t + 1].expand(samples, -1))


@torch.no_grad()
def imagined_reward(agent, episodes: list[dict[str, np.ndarray]], samples: int = 256,
                    depths: tuple[int, ...] = (1, 4, 16)) -> dict[str, float]:
    """The reward head where the env gave +10, on the posterior and on prior states imagined towards it."""
    wm, hits, prior_mean, open_loop = agent.wm, [], [], {d: [] for d in depths}

    def predict(state):
        return wm.predict({k: state[k] for k in ("deter", "stoch")}, "reward").float()

    for episode in episodes:
        post = posterior(agent, episode)
        action = episode_batch(agent, episode)["action"][0]  # action[t] is the one that led to s_t
        for t in np.nonzero(episode["reward"] > 0)[0]:
            reward = predict(one_step_prior(agent, post, action, t, samples))
            hits.append(float((reward > 5).float().mean()))
            prior_mean.append(float(reward.mean()))
            for d in depths:
                if t - d < 0:
                    continue
                state = {k: post[k][t - d:t - d + 1] for k in ("deter", "stoch", "logit")}
                for step in range(t - d + 1, t + 1):
                    state = wm.rssm.img_step(state, action[step:step + 1])
                open_loop[d].append(float(predict(state)))
    summary = {"one-step prior before a reward: share of samples > 5": float(np.mean(hits or [np.nan])),
               "one-step prior before a reward: mean reward head": float(np.mean(prior_mean or [np.nan]))}
    for d, values in open_loop.items():
        summary[f"prior {d} steps open loop before a reward: mean reward head"] = float(np.mean(values or [np.nan]))
    return summary


@torch.no_grad()
def strip(agent, episode: dict[str, np.ndarray], frames: int = 8) -> np.ndarray:
    """[3·64, frames·64, 3] uint8: env frames, decoded posteriors, decoded goal-autoencoder reconstructions."""
    post = posterior(agent, episode)
    picks = np.linspace(0, len(episode["image"]) - 1, frames).astype(int)
    states = {k: v[picks] for k, v in post.items()}
    decoded = agent.wm.decode_image(states).float().numpy()
    rows = [episode["image"][picks].astype(np.float32) / 255, decoded]
    if hasattr(agent, "goal_ae"):
        deter = states["deter"].float()
        goal = agent.goal_ae.decode(agent.goal_ae.encode(deter).mode())
        rows.append(agent.goal_image(goal).float().numpy())
    image = np.concatenate([np.concatenate(list(row), axis=1) for row in rows], axis=0)
    return (np.clip(image, 0, 1) * 255).astype(np.uint8)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("logdir", type=pathlib.Path)
    parser.add_argument("--checkpoint", type=pathlib.Path)
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--task", default=None, help="pinpad task (default: the run's)")
    parser.add_argument("--out", type=pathlib.Path)
    args = parser.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)  # the posterior and prior samples
    trained = director.load(args.logdir, args.checkpoint, device="cpu")
    agent = trained.agent
    task = args.task or trained.config.task
    pads = LAYOUTS[task.split("_", 1)[1]]
    print(f"{args.logdir}: {trained.config.agent} at step {trained.step:,} ({trained.checkpoint.name})")
    groups = {"random prefill (first episodes)": True, "latest episodes": False}
    rows = []
    for name, first in groups.items():
        episodes = load_episodes(args.logdir, first, args.episodes, trained.config.train.train_fill,
                                 trained.config.env.amount)
        print(f"== {name}: {len(episodes)} episodes")
        if not episodes:
            continue
        for key, value in {**probe(agent, episodes, pads), **imagined_reward(agent, episodes)}.items():
            print(f"   {key}: {value:.4g}")
        rows.append(strip(agent, episodes[0]))
    if args.out:
        import imageio.v3 as iio
        args.out.parent.mkdir(parents=True, exist_ok=True)
        iio.imwrite(args.out, np.concatenate(rows, axis=0))
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
