"""Cold compiles of one planner's training and evaluation, beside a bare ``mjx.step`` scan compiled
in the same run: for this checkout, or for several (``--repo``, e.g. a worktree of an older commit),
so that a change's effect on compile time is read as a ratio to the same reference.

    python benchmarks/compile_cold.py [--repo PATH ...] [--task DynamicSquareObstacles] [--repeats 1]
        [--json PATH]

For each checkout, in fresh processes on the CPU backend (``JAX_PLATFORMS=cpu``, also on a GPU
machine) with the persistent compile cache off (``MPCHGG_JAX_CACHE=off``), the checkout's own code on
``PYTHONPATH``. The reference is inline source run in that process, not an import of
``cycle_profile.py``'s same scan, so that an older checkout runs it unchanged:

- ``mjx_step_scan``: the reference, ``jit(scan(scan(vmap(mjx.step))))`` of the task's MJX model over
  one training episode (50 control steps x the task's substeps) at B = 16, traced and compiled;
- ``train``: ``experiments/train.py cpu --task T --algo hgg --physics mjx`` with 16 envs, batch 256,
  one cycle and one test evaluation of 16 episodes: the process's wall-clock (imports, env build,
  every compile, the cycle, the test, the policy export) and the cycle's ``wall_s`` in its metrics;
- ``evaluate``: ``experiments/evaluate.py`` of that run's planner, HGG and MPC-HGG (true motion),
  16 episodes x 1 run: the process's wall-clock and the compile seconds its results record per group.

Each checkout's figures are printed beside its reference and as ratios to the first checkout's.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent

_REFERENCE = r"""
import json, sys, time
import jax
from mujoco import mjx
from mpchgg_jax.envs import make_env
env = make_env(sys.argv[1], physics="mjx")
model, sub, steps, b = env.physics.model, env.spec.substeps, 50, 16
data = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(0), b)).data
def scan(d):
    def control(d, _):
        def one(d, _):
            return jax.vmap(lambda x: mjx.step(model, x))(d), None
        return jax.lax.scan(one, d, None, length=sub)[0], None
    return jax.lax.scan(control, d, None, length=steps)[0]
t = time.perf_counter()
jax.jit(scan).lower(data).compile()
print(json.dumps({"mjx_step_scan_s": time.perf_counter() - t}))
"""


def _run(cmd: list[str], repo: Path, env: dict) -> tuple[float, str]:
    t0 = time.perf_counter()
    p = subprocess.run(cmd, cwd=repo, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        sys.exit(f"error: {' '.join(cmd[:3])} failed in {repo}:\n{p.stderr[-3000:]}")
    return wall, p.stdout


def measure(repo: Path, task: str, work: Path) -> dict:
    env = {**os.environ, "MPCHGG_JAX_CACHE": "off", "PYTHONPATH": str(repo), "JAX_PLATFORMS": "cpu"}
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    row: dict = {"repo": str(repo)}
    rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=repo, capture_output=True, text=True)
    row["commit"] = rev.stdout.strip() or None
    _, out = _run([sys.executable, "-c", _REFERENCE, task], repo, env)
    row.update(json.loads(out.strip().splitlines()[-1]))
    runs = work / "train"
    row["train_wall_s"], _ = _run(
        [sys.executable, "experiments/train.py", "cpu", "--task", task, "--algo", "hgg", "--physics", "mjx",
         "--num-envs", "16", "--batch-size", "256", "--num-cycles", "1", "--eval-every", "1",
         "--eval-episodes", "16", "--out", str(runs), "--run-name", "r", "--no-progress"], repo, env)
    first = json.loads((runs / "r" / "metrics.jsonl").read_text().splitlines()[0])
    row["train_first_cycle_wall_s"] = first["wall_s"]
    row["evaluate_wall_s"], _ = _run(
        [sys.executable, "experiments/evaluate.py", "--tasks", task, "--methods", "hgg", "mpc_hgg",
         "--predictor", "true", "--episodes", "16", "--runs", "1", "--checkpoint", str(runs / "r"),
         "--physics", "mjx", "--out", str(work / "eval")], repo, env)
    results = json.loads((work / "eval" / "results.json").read_text())
    compiles = {}
    for e in results["entries"]:
        key = "hgg" if e["method"] == "hgg" else "mpc"  # MPC-HGG's predictors share one program
        compiles[key] = max(compiles.get(key, 0.0), float(e.get("compile_s", 0.0)))
    row["evaluate_compile_s"] = compiles
    row["total_wall_s"] = row["train_wall_s"] + row["evaluate_wall_s"]
    row["total_over_reference"] = row["total_wall_s"] / row["mjx_step_scan_s"]
    return row


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repo", type=Path, action="append", default=None,
                    help="a checkout to measure (repeat for more; default: this one)")
    ap.add_argument("--task", default="DynamicSquareObstacles")
    ap.add_argument("--repeats", type=int, default=1, help="rounds over the checkouts, alternated")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    repos = [r.resolve() for r in (args.repo or [HERE.parent])]
    for r in repos:
        if not (r / "experiments" / "train.py").is_file():
            ap.error(f"{r} is not a checkout of this project (no experiments/train.py)")
    rows = []
    for i in range(args.repeats):
        for r in repos:
            with tempfile.TemporaryDirectory() as tmp:
                row = measure(r, args.task, Path(tmp))
            row["round"] = i
            rows.append(row)
            print(f"{row['commit']}: mjx.step scan {row['mjx_step_scan_s']:.1f} s | train {row['train_wall_s']:.1f} s "
                  f"(first cycle {row['train_first_cycle_wall_s']:.1f} s) | evaluate {row['evaluate_wall_s']:.1f} s "
                  f"(compiles {row['evaluate_compile_s']}) | total / reference {row['total_over_reference']:.1f}",
                  flush=True)
    base = rows[0]
    print("\n| commit | mjx.step scan s | train s | first cycle s | evaluate s | total s | total / scan | total vs first |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['commit']} | {r['mjx_step_scan_s']:.1f} | {r['train_wall_s']:.1f} | "
              f"{r['train_first_cycle_wall_s']:.1f} | {r['evaluate_wall_s']:.1f} | {r['total_wall_s']:.1f} | "
              f"{r['total_over_reference']:.1f} | {r['total_over_reference'] / base['total_over_reference']:.2f} |")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"task": args.task, "machine": platform.node(), "cpus": os.cpu_count(),
                                         "date": time.strftime("%Y-%m-%d"), "rows": rows}, indent=2))


if __name__ == "__main__":
    main()
