"""Starts a training run from a world model trained alone (`pinpad_prior.py --save`), for docs/results.md.

    director train --configs pinpad small --task pinpad_three --agent director --steps 5000 \
      --train.train_every 16 --threads 1 --logdir runs/pp3_warm
    python docs/results/pinpad_warm_start.py runs/pp3_warm prior_4000.pt
    director train --configs pinpad small --task pinpad_three --agent director --steps 150000 \
      --train.train_every 16 --threads 1 --logdir runs/pp3_warm

The first command only prefills (its budget ends before the first update) and leaves a checkpoint; this
script puts the saved world model's weights and its optimiser state (Adam's moments and step count) into
that checkpoint's agent, in place of the fresh ones; the third continues the run with them. Everything else
in the checkpoint (the other networks, the replay, the counters) stays as it was. This departs from the
paper's schedule, in which the world model learns only from the agent's own replay: the saved one has
also learned from other episodes.
"""

from __future__ import annotations

import argparse
import pathlib

from director import checkpoint
from director.checkpoint import CheckpointDir


def warm_start(state: dict, saved: dict) -> dict:
    """`state` (a training checkpoint) with its agent's world model and world-model optimiser from `saved`."""
    modules = state["agent"]["modules"]
    ours = {key for key in modules if key.startswith("wm.")}
    theirs = {f"wm.{key}" for key in saved["world_model"]}
    if ours != theirs:
        raise SystemExit(f"the saved world model does not fit the run's: {len(ours ^ theirs)} entries differ, "
                         f"e.g. {sorted(ours ^ theirs)[:3]} (were both built with the same presets?)")
    for key, value in saved["world_model"].items():
        if modules[f"wm.{key}"].shape != value.shape:
            raise SystemExit(f"wm.{key}: the run has {list(modules[f'wm.{key}'].shape)}, "
                             f"the saved world model {list(value.shape)}")
        modules[f"wm.{key}"] = value
    state["agent"]["optimizers"]["wm"] = saved["optimizer"]
    return state


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("logdir", type=pathlib.Path, help="a run with a checkpoint and no update yet")
    parser.add_argument("world_model", type=pathlib.Path, help="a file written by pinpad_prior.py --save")
    args = parser.parse_args()
    paths = CheckpointDir(args.logdir / "checkpoints").paths()
    if not paths:
        raise SystemExit(f"{args.logdir} has no checkpoint; run `director train` on it first")
    path = paths[-1]
    state = checkpoint.load(path)
    if state["updates"]:
        raise SystemExit(f"{path} is after {state['updates']} updates; warm-start a run before its first one")
    saved = checkpoint.load(args.world_model)
    checkpoint.save(path, warm_start(state, saved))
    print(f"{path}: the world model of {args.world_model} ({saved['updates']:,} updates alone)")


if __name__ == "__main__":
    main()
