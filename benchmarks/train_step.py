"""Train-step and policy-step throughput, FLOPs and the matmul peak: the same code as `director bench`.

    python benchmarks/train_step.py --configs pinpad small --agent dreamer --threads 1
    python benchmarks/train_step.py --configs bench_medium --precision bf16 --steps 5 --json medium.json
    python benchmarks/train_step.py --help            # every option (see director/bench.py)

Figures and the exact commands used for them are in docs/benchmarks.md.
"""

from __future__ import annotations

import sys

from director.bench import main

if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
