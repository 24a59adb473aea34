"""Updates/s and env steps/s of `director train` on 1 and more processes (torchrun) on this machine.

    python benchmarks/scaling.py [--ranks 1 2] [--steps 800] [--device cpu] [--json FILE] [config args ...]

Each world size trains a fresh run in a temporary logdir for `--steps` env steps (summed over all ranks),
by default with the debug preset on Pin Pad Three and one env per rank (`--configs ...` and any other
`--key value` are passed on to `director train` and replace those DEFAULTS). The figures come from the
run's metrics.jsonl: the log intervals after the first two of training give env steps/s (their `fps`),
updates/s (the updates in them over their duration) and replayed rows/s (updates/s x batch_size x ranks:
each rank samples its own batch).
Updates per env step are the same at every world size (`train.train_every` counts the steps of all ranks),
so a world size that scales raises all three figures together. docs/distributed.md explains the setup.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys
import tempfile
import time

import yaml

ROOT = pathlib.Path(__file__).resolve().parents[1]
# `director train` arguments unless given: debug sizes, one env per rank, logs often enough to measure.
DEFAULTS = {"configs": ["pinpad", "debug"], "task": "pinpad_three", "env.amount": "1", "train.log_every": "64",
            "train.save_every": "100000", "train.video_every": "0", "train.eval_fill": "0"}


def train_arguments(extra: list[str]) -> list[str]:
    """`extra` with the DEFAULTS it does not give (a key may be given once to `director train`)."""
    given = {arg[2:] for arg in extra if arg.startswith("--")}
    defaults = []
    for key, value in DEFAULTS.items():
        if key not in given:
            defaults += [f"--{key}", *(value if isinstance(value, list) else [value])]
    return defaults + extra


def command(ranks: int, logdir: pathlib.Path, steps: int, device: str, extra: list[str]) -> list[str]:
    run = ["-m", "director", "train", *train_arguments(extra), "--device", device, "--logdir", str(logdir),
           "--steps", str(steps)]
    if ranks == 1:
        return [sys.executable, *run]
    return [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", str(ranks), *run]


def rates(records: list[dict], batch_size: int, ranks: int) -> dict[str, float]:
    """Env steps/s, updates/s and replayed rows/s over the log intervals that start at the second log record
    with updates or later: left out are the interval in which training began (part prefill) and the first
    whole one of training (the first updates' warm-up)."""
    training = [r for r in records if r.get("train/updates")]
    steps = updates = seconds = 0.0
    for before, after in zip(training[1:], training[2:]):
        if not after.get("fps"):
            continue
        span = (after["step"] - before["step"]) / after["fps"]
        steps += after["step"] - before["step"]
        updates += after["train/updates"] - before["train/updates"]
        seconds += span
    if not seconds:
        raise RuntimeError("no log interval of training to measure: raise --steps")
    return {"env_steps_per_s": steps / seconds, "updates_per_s": updates / seconds,
            "rows_per_s": updates / seconds * batch_size * ranks, "seconds_measured": seconds}


def measure(ranks: int, steps: int, device: str, extra: list[str]) -> dict[str, float]:
    with tempfile.TemporaryDirectory(prefix=f"scaling{ranks}_") as folder:
        logdir = pathlib.Path(folder) / "run"
        env = dict(os.environ, PYTHONPATH=f"{ROOT}{os.pathsep}{os.environ.get('PYTHONPATH', '')}")
        start = time.monotonic()
        result = subprocess.run(command(ranks, logdir, steps, device, extra), capture_output=True, text=True,
                                env=env, cwd=folder)
        if result.returncode:
            raise RuntimeError(f"the run on {ranks} process(es) failed:\n{result.stdout[-2000:]}"
                               f"{result.stderr[-4000:]}")
        records = [json.loads(line) for line in (logdir / "metrics.jsonl").read_text().splitlines()]
        batch_size = yaml.safe_load((logdir / "config.yaml").read_text())["batch_size"]
        return {"ranks": ranks, **rates(records, batch_size, ranks), "wall_s": time.monotonic() - start}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--ranks", type=int, nargs="+", default=[1, 2], help="world sizes to measure")
    parser.add_argument("--steps", type=int, default=800, help="env steps of each run, all ranks together")
    parser.add_argument("--device", default="cpu", help="cpu or cuda (each rank its own GPU when it has one)")
    parser.add_argument("--json", type=pathlib.Path, help="also write the figures to this file")
    args, extra = parser.parse_known_args(argv)
    rows = [measure(ranks, args.steps, args.device, extra) for ranks in args.ranks]
    print(f"{'ranks':>5} {'env steps/s':>12} {'updates/s':>10} {'rows/s':>8} {'measured s':>10} {'wall s':>7}")
    for row in rows:
        print(f"{row['ranks']:>5} {row['env_steps_per_s']:>12.1f} {row['updates_per_s']:>10.3f} "
              f"{row['rows_per_s']:>8.1f} {row['seconds_measured']:>10.1f} {row['wall_s']:>7.1f}")
    if args.json:
        args.json.write_text(json.dumps({"device": args.device, "args": train_arguments(extra), "rows": rows},
                                        indent=2))


if __name__ == "__main__":
    main()
