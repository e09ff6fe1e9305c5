"""Put a trained planner into the package: ``mpchgg_jax/planners/<task>/`` with its provenance.

    python tools/ship_planner.py --run runs/DynamicSquareObstacles-s0 --dtype float16 \
        --eval runs/ship_eval/DynamicSquareObstacles-float16/results.json \
        --compare runs/ship_eval/DynamicSquareObstacles-float32/results.json \
        --command "mpchgg train cpu --task DynamicSquareObstacles ..." --machine "2-core CPU, 1 core pinned"

``--run`` is a training run folder (its best_policy/, or ``--policy``, is shipped in ``--dtype``); ``--eval`` the
``mpchgg evaluate --methods mpc_hgg`` results of that export, ``--compare`` those of the other
dtype (recorded beside it). Afterwards add the task to ``mpchgg_jax.planners.SHIPPED``.
"""

from __future__ import annotations

import argparse
import datetime
import json
import platform
import shutil
import tempfile
from pathlib import Path

from mpchgg_jax.planners import ROOT
from mpchgg_jax.rl import checkpoint as ckpt


def _rows(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines() if line.strip()]


def _mpc_hgg(results_path: Path) -> dict:
    results = json.loads(results_path.read_text())
    (entry,) = [e for e in results["entries"] if e["method"] == "mpc_hgg" and e["predictor"] == "true"]
    m, s = entry["mean"], entry["std"]
    out = {"predictor": "true", "episodes": int(m["episodes"]), "runs": len(entry["runs"])}
    for n in results["tolerances"]:
        out[f"success@{n}"], out[f"success@{n}_std"] = round(m[f"success@{n}"], 4), round(s[f"success@{n}"], 4)
    out |= {"collision_events": round(m["collision_events"], 4), "mpc_infeasible": round(m["mpc_infeasible"], 5),
            "compile_s": round(entry["compile_s"], 1), "run_s": round(entry["group_run_s"], 1),
            "device": results["meta"]["device"], "physics": results["meta"]["fingerprint"]["tasks"][entry["task"]]["physics"]}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", type=Path, required=True)
    ap.add_argument("--policy", type=Path, help="the export to ship (default: the run's best_policy/)")
    ap.add_argument("--dtype", choices=ckpt.POLICY_DTYPES, default="float16")
    ap.add_argument("--eval", type=Path, required=True)
    ap.add_argument("--compare", type=Path)
    ap.add_argument("--command", required=True, help="the training command as run")
    ap.add_argument("--machine", required=True, help="the training machine, in words")
    ap.add_argument("--commit", required=True, help="the commit the planner was trained at")
    args = ap.parse_args()

    source = args.policy or args.run / "best_policy"
    best = ckpt.load_policy(source)
    meta = best.info["meta"]
    task, cycle = meta["task"], int(meta["cycle"])
    rows = _rows(args.run)
    at = next(r for r in rows if r["cycle"] == cycle)
    evals = [(r["cycle"], r["env_steps"], round(r["eval_success"], 4)) for r in rows if "eval_success" in r]
    target = ROOT / task
    with tempfile.TemporaryDirectory() as tmp:
        ckpt.convert_policy(source, Path(tmp) / task, args.dtype)
        if target.exists():
            shutil.rmtree(target)
        shutil.copytree(Path(tmp) / task, target)
    record = {
        "task": task, "command": args.command, "seed": int(meta["seed"]), "algo": meta.get("algo"),
        "eta": best.config.eta, "cycle": cycle, "env_steps": int(at["env_steps"]),
        "train_wall_s": round(at["wall_s"], 1),
        "train_wall_s_is": "seconds from the run's start (compiles included) to the end of the shipped cycle's "
                           "evaluation, on one core shared with other jobs",
        "run_cycles": rows[-1]["cycle"], "run_env_steps": int(rows[-1]["env_steps"]),
        "run_wall_s": round(rows[-1]["wall_s"], 1),
        "test_success": round(float(meta["eval_success"]), 4),
        "test_episodes": json.loads((args.run / "args.json").read_text())["train"]["eval_episodes"],
        "evaluations": [{"cycle": c, "env_steps": s, "test_success": v} for c, s, v in evals],
        "machine": args.machine, "python": platform.python_version(),
        "date": datetime.date.today().isoformat(), "commit": args.commit,
        "dtype": args.dtype, "export_bytes": sum((target / f).stat().st_size for f in ("policy.json", "policy.msgpack")),
        "mpc_hgg": _mpc_hgg(args.eval),
    }
    if args.compare is not None:
        other = "float32" if args.dtype == "float16" else "float16"
        record[f"mpc_hgg_{other}"] = _mpc_hgg(args.compare)
    (target / "provenance.json").write_text(json.dumps(record, indent=2) + "\n")
    print(json.dumps(record, indent=2))


if __name__ == "__main__":
    main()
