"""MPC-HGG's stall escape (mpchgg_jax.mpc.stall), ablated: each planner evaluated with each rule
(``off`` is Algorithm 2's, the reference of every row), 200 × 3 episodes by default, the true
obstacle motion, N = 0 … 2. One evaluation folder per (planner, rule) under --out, so an
interrupted run resumes where it stopped.

    python benchmarks/stall_escape.py --planner DynamicMixedObstacles=mpchgg_jax/planners/DynamicMixedObstacles \\
        --planner DynamicMixedObstacles=runs/DynamicMixedObstacles-s1 --escapes off,detour,goal \\
        --out runs/stall --json stall.json

Each row: success at N = 0 (mean ± std over runs), collision-free episodes, stalled episodes and
stalled failures (mpchgg_jax.eval.scoring.stall_summary), the episodes and steps the escape acted
in, and the success ratio to the same planner's ``off`` row.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--planner", action="append", required=True, metavar="TASK=PATH",
                    help="a task and its planner (a policy export or a run folder); repeat for more")
    ap.add_argument("--escapes", default="off,detour,goal", help="comma-separated ActorConfig.stall_escape rules")
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--physics", default="auto", choices=("auto", "mjx", "native"))
    ap.add_argument("--window", type=float, default=None, help="ActorConfig.stall_window_s (default 0.5 s)")
    ap.add_argument("--out", type=Path, required=True, help="folder of the evaluations (resumable)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()

    from mpchgg_jax import runtime
    runtime.configure()
    import jax

    from mpchgg_jax.eval.protocol import EvalConfig, evaluate

    escapes = [e for e in args.escapes.split(",") if e]
    if "off" not in escapes:
        escapes.insert(0, "off")
    rows = []
    for spec in args.planner:
        task, _, path = spec.partition("=")
        if not path:
            ap.error(f"--planner wants TASK=PATH, got {spec!r}")
        label = Path(path).name if Path(path).name not in ("best_policy", "final_policy") else Path(path).parent.name
        for esc in escapes:
            out = args.out / f"{task}-{label}-{esc}"
            cfg = EvalConfig(methods=("mpc_hgg",), tasks=(task,), predictor=("true",), episodes=args.episodes,
                             runs=args.runs, seed=args.seed, checkpoint=path, variant=f"{label}/{esc}",
                             stall_escape=esc, stall_window_s=args.window, physics=args.physics, out=out,
                             figures=False)
            t0 = time.perf_counter()
            results, _ = evaluate(cfg, log=print)
            e = next(x for x in results["entries"] if x["method"] == "mpc_hgg")
            m, s = e["mean"], e["std"]
            rows.append({"task": task, "planner": label, "path": path, "escape": esc,
                         "success@0": m["success@0"], "success@0_std": s["success@0"],
                         "success@2": m["success@2"], "collision_free": m["collision_free"],
                         "stalled": m.get("stalled"), "stalled_failures": m.get("stalled_failures"),
                         "escaped": m.get("escaped"), "escape_steps": m.get("mpc_escaping"),
                         "time_to_goal": m.get("time_to_goal"), "wall_s": time.perf_counter() - t0,
                         "compile_s": e.get("compile_s"), "run_s": e.get("run_s")})
    for r in rows:
        ref = next(x for x in rows if x["task"] == r["task"] and x["planner"] == r["planner"] and x["escape"] == "off")
        r["success_ratio_to_off"] = r["success@0"] / ref["success@0"] if ref["success@0"] else float("nan")
    head = (f"{'task':24s} {'planner':22s} {'escape':7s} {'success@0':>15s} {'ratio':>6s} {'coll-free':>9s} "
            f"{'stalled':>7s} {'stall-fail':>10s} {'escaped':>7s}")
    print(head)
    for r in rows:
        print(f"{r['task']:24s} {r['planner']:22s} {r['escape']:7s} {r['success@0']:.3f} ± {r['success@0_std']:.3f}   "
              f"{r['success_ratio_to_off']:6.3f} {r['collision_free']:9.3f} {r['stalled']:7.3f} "
              f"{r['stalled_failures']:10.3f} {r['escaped']:7.3f}")
    if args.json is not None:
        import subprocess

        import mujoco
        git = lambda *a: subprocess.run(["git", *a], cwd=Path(__file__).parent, capture_output=True,
                                        text=True).stdout.strip()
        rev = git("rev-parse", "--short", "HEAD")
        if rev and git("status", "--porcelain", "--untracked-files=no"):
            rev += "+changes"  # run from a tree with uncommitted changes: the commit alone is not the code
        meta = {"commit": rev or None, "date": time.strftime("%Y-%m-%d"), "device": str(jax.devices()[0].device_kind), "backend": jax.default_backend(), "jax": jax.__version__,
                "mujoco": mujoco.__version__, "episodes": args.episodes, "runs": args.runs, "seed": args.seed,
                "physics": args.physics, "window_s": args.window}
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
