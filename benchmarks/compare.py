"""Train-step speed of two git revisions, measured in one run, turn by turn.

    python benchmarks/compare.py e793082 HEAD --configs bench_medium --precision 32 --threads 1
    python benchmarks/compare.py main WORKTREE --configs pinpad small --rounds 6 --steps 2
    python benchmarks/compare.py HEAD:precision=32 HEAD:precision=bf16 --configs pinpad small

Each revision is exported (`git archive`) into a scratch folder and imported from there by a worker
process of its own; `WORKTREE` means the files as they are now, uncommitted changes included. Both
workers build the same agent from the same config on the same synthetic batch and warm up; then the
workers take turns, `--steps` train steps each per round, for `--rounds` rounds, so that a change of the
machine's load hits both alike. Only one worker computes at a time. `REV:key=value,key=value` adds config
overrides for that side only (two settings of one revision, say).

Presets and `--key value` overrides are config values as for `director bench` (give `--precision`
explicitly when a revision predates `precision: auto`). Options of this script:

    --rounds R    rounds of turns (default 5)
    --steps K     train steps per turn (default 2)
    --warmup W    untimed train steps per worker before the first round (default 3: the first
                  updates of a process also pay for the heap's growth)
    --keep DIR    export into DIR and keep it (default: a temporary folder, removed afterwards)

Prints each revision's mean and median s/step, the ratio of the medians, and the ratio round by round.
"""

from __future__ import annotations

import json
import os
import pathlib
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parent.parent
OPTIONS = {"rounds": 5, "steps": 2, "warmup": 3, "keep": ""}


# ---------------------------------------------------------------------------
# The worker: runs inside the exported revision (its `director` comes first on PYTHONPATH).

def build_agent(presets: list[str], overrides: dict):
    """(agent, batch) with whichever API the revision has."""
    from director import config as cfg
    config = cfg.build(presets, overrides)
    try:
        from director.bench import prepare
    except ImportError:  # revisions before bench.prepare
        import numpy as np

        from director.agent import make_agent
        from director.bench import synthetic_batch
        from director.envs import make_env
        from director.run.driver import ActionSpace
        from director.run.train import env_options, setup_torch
        setup_torch(config)
        env = make_env(config.task, **env_options(config))
        obs_space, act_space = env.observation_space, ActionSpace(env.action_space)
        env.close()
        agent = make_agent(config, obs_space, act_space)
        batch = synthetic_batch(obs_space, act_space, config.batch_size, config.replay.chunk,
                                np.random.default_rng(config.seed))
        return agent, batch
    agent, batch, _, _ = prepare(config)
    return agent, batch


def worker() -> None:
    request = json.loads(sys.stdin.readline())
    import torch
    agent, batch = build_agent(request["presets"], request["overrides"])
    update = agent.update if hasattr(agent, "update") else agent.train  # `train(batch)` before the Agent protocol
    for _ in range(request["warmup"]):
        update(batch)
    _reply({"ready": True, "threads": torch.get_num_threads(),
            "precision": getattr(agent, "precision", "?")})
    for line in sys.stdin:
        steps = json.loads(line)["steps"]
        durations, cpu = [], time.process_time()
        for _ in range(steps):
            start = time.perf_counter()
            update(batch)
            durations.append(time.perf_counter() - start)
        _reply({"durations": durations, "cpu": time.process_time() - cpu})


def _reply(message: dict) -> None:
    sys.stdout.write(json.dumps(message) + "\n")
    sys.stdout.flush()


# ---------------------------------------------------------------------------
# The parent.

def export(revision: str, folder: pathlib.Path) -> str:
    """Writes `revision`'s files (or the working tree's, for WORKTREE) into `folder`; returns its name."""
    folder.mkdir(parents=True, exist_ok=True)
    if revision == "WORKTREE":
        shutil.copytree(ROOT / "director", folder / "director", dirs_exist_ok=True,
                        ignore=shutil.ignore_patterns("__pycache__"))
        status = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT,
                                capture_output=True, text=True, check=True).stdout.strip()
        head = _git("rev-parse", "--short", "HEAD")
        return f"WORKTREE (HEAD {head}{', modified' if status else ''})"
    commit = _git("rev-parse", "--short", revision)
    archive = subprocess.run(["git", "archive", commit, "director"], cwd=ROOT, capture_output=True, check=True)
    subprocess.run(["tar", "-x", "-C", str(folder)], input=archive.stdout, check=True)
    return commit


def split_side(spec: str) -> tuple[str, dict[str, str]]:
    """'REV' or 'REV:key=value,key=value' -> (REV, {key: value}); the values are parsed like `--key value`."""
    revision, _, extra = spec.partition(":")
    overrides = {}
    for item in filter(None, extra.split(",")):
        key, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"compare.py: '{item}' in '{spec}' is not key=value")
        overrides[key] = value
    return revision, overrides


def _git(*args: str) -> str:
    return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, check=True).stdout.strip()


def unique_names(names: list[str]) -> list[str]:
    """The two sides' names, told apart by `#1` and `#2` when they are alike (a revision against itself, to see
    the noise: its timings must not be pooled)."""
    return [f"{name} #{i + 1}" for i, name in enumerate(names)] if len(set(names)) < len(names) else names


class Worker:
    def __init__(self, name: str, folder: pathlib.Path, request: dict):
        self.name = name
        self.threads = 1  # torch threads, as the worker reports when it is ready
        env = {**os.environ, "PYTHONPATH": str(folder)}
        self.process = subprocess.Popen([sys.executable, __file__, "--worker"], cwd=folder, env=env,
                                        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        self.send(request)

    def send(self, message: dict) -> None:
        self.process.stdin.write(json.dumps(message) + "\n")
        self.process.stdin.flush()

    def receive(self) -> dict:
        line = self.process.stdout.readline()
        if not line:
            raise RuntimeError(f"the worker of {self.name} stopped (exit status {self.process.wait()})")
        return json.loads(line)

    def close(self) -> None:
        self.process.stdin.close()
        self.process.wait(timeout=60)


def parse(argv: list[str]) -> tuple[list[str], list[str], dict, dict]:
    sys.path.insert(0, str(ROOT))
    from director import config as cfg
    revisions, rest = argv[:2], argv[2:]
    if len(revisions) < 2 or any(r.startswith("--") for r in revisions):
        raise SystemExit("usage: compare.py REV_A REV_B [--configs ...] [--key value ...] (see --help)")
    names, overrides = cfg.parse_overrides(rest)
    options = dict(OPTIONS)
    for key, default in OPTIONS.items():
        if key in overrides:
            options[key] = cfg.coerce(f"--{key}", overrides.pop(key), default)
    return revisions, names or ["pinpad", "small"], overrides, options


def main(argv: list[str]) -> int:
    if any(token in ("-h", "--help") for token in argv):
        print(__doc__.strip())
        return 0
    revisions, presets, overrides, options = parse(argv)
    scratch = pathlib.Path(options["keep"] or tempfile.mkdtemp(prefix="director-compare-"))
    workers: list[Worker] = []
    try:
        sides = [split_side(rev) for rev in revisions]
        names = unique_names([export(rev, scratch / f"rev{i}") + (f" {','.join(f'{k}={v}' for k, v in extra.items())}"
                                                                   if extra else "")
                              for i, (rev, extra) in enumerate(sides)])
        for i, name in enumerate(names):  # built and warmed up one after the other
            request = {"presets": presets, "overrides": {**overrides, **sides[i][1]}, "warmup": options["warmup"]}
            workers.append(Worker(name, scratch / f"rev{i}", request))
            ready = workers[-1].receive()
            workers[-1].threads = ready["threads"]
            print(f"[compare] {name}: ready ({ready['threads']} thread(s), precision {ready['precision']})",
                  flush=True)
        load_before = os.getloadavg()
        times: dict[str, list[float]] = {name: [] for name in names}
        shares: dict[str, list[float]] = {name: [] for name in names}
        ratios = []
        for round_ in range(options["rounds"]):
            medians = []
            order = workers if round_ % 2 == 0 else workers[::-1]  # alternate who goes first
            for w in order:
                w.send({"steps": options["steps"]})
                result = w.receive()
                times[w.name] += result["durations"]
                shares[w.name].append(result["cpu"] / sum(result["durations"]) / w.threads)
            for w in workers:
                medians.append(statistics.median(times[w.name][-options["steps"]:]))
            ratios.append(medians[0] / medians[1])
            print(f"[compare] round {round_ + 1}: " + ", ".join(f"{n} {m:.3f} s/step" for n, m in
                  zip(names, medians)) + f"; {names[0]} / {names[1]} = {ratios[-1]:.2f}", flush=True)
        load_after = os.getloadavg()
    finally:
        for w in workers:
            w.close()
        if not options["keep"]:
            shutil.rmtree(scratch, ignore_errors=True)
    print(f"\npresets {' '.join(presets)}, overrides {overrides}; {options['rounds']} rounds x "
          f"{options['steps']} steps per revision; load avg before {load_before[0]:.2f}, after {load_after[0]:.2f}")
    for name in names:
        values = times[name]
        print(f"  {name:<28} mean {statistics.mean(values):.3f} s/step, median {statistics.median(values):.3f}, "
              f"min {min(values):.3f}, max {max(values):.3f} (n={len(values)}; "
              f"CPU share {statistics.mean(shares[name]):.0%})")
    speedup = statistics.median(times[names[0]]) / statistics.median(times[names[1]])
    print(f"  speed-up of {names[1]} over {names[0]}: {speedup:.2f}x (ratio of medians); "
          f"per round: {' '.join(f'{r:.2f}' for r in ratios)}")
    return 0


if __name__ == "__main__":
    if sys.argv[1:2] == ["--worker"]:
        worker()
    else:
        sys.exit(main(sys.argv[1:]))
