"""Time the MPC: one solve at batch 1 beside CasADi + IPOPT on the same problems, the whole
Algorithm-2 actor step at batch 1 (next to the paper's < 3 ms per step), and solve throughput,
forward and forward + backward, against batch size.

    mpchgg bench                                         # DynamicSquareObstacles, batches 1..4096
    mpchgg bench --task DynamicLiftedObstacles --batches 1 256 --json lifted.json
    mpchgg bench --cpu-core 1                            # batch-1 latency on one pinned core

Prints a table (each row with its reference and the ratio to it) and, with --json, writes the rows
with the machine's and the settings' description. Compiles are timed apart from the runs.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import tyro

from mpchgg_jax.mpc.latency import LatencyConfig, format_table, measure


@dataclasses.dataclass(frozen=True, kw_only=True)
class Args(LatencyConfig):
    cpu_core: int | None = None
    """Pin this process to one CPU core before JAX starts (batch-1 latency without cross-core
    wake-ups; mpchgg_jax.runtime.pin_to_cpu_core)."""
    json: Path | None = None
    """Also write the rows here (JSON)."""


def main(argv: list[str] | None = None) -> dict:
    args = tyro.cli(Args, args=argv, description=__doc__)
    if args.cpu_core is not None:
        from mpchgg_jax.runtime import pin_to_cpu_core

        pin_to_cpu_core(args.cpu_core)
    if args.json is not None:
        from mpchgg_jax.cli._checks import output_folder

        output_folder(args.json.parent, "--json's folder")
    fields = {f.name for f in dataclasses.fields(LatencyConfig)}
    result = measure(LatencyConfig(**{k: v for k, v in dataclasses.asdict(args).items() if k in fields}))
    print(format_table(result))
    if args.json is not None:
        from mpchgg_jax.rl.checkpoint import write_atomic

        write_atomic(args.json, json.dumps(result, indent=1, default=str))
        print(f"wrote {args.json}")
    return result


def run(argv: list[str] | None = None) -> int:
    """The command line on ``argv`` (default: ``sys.argv[1:]``); returns its exit status."""
    main(argv)
    return 0
