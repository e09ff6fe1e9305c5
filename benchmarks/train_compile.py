"""The training run's two big compiles — the cycle and the learner's test evaluation — one after the
other (what ``train(compile_ahead=False)`` does: the evaluation compiles at the first test) against
both at once in two threads (``compile_ahead=True``, the default with an accelerator), each mode in a
fresh process with the persistent cache off, alternated ``--repeats`` times.

    python benchmarks/train_compile.py [--repeats 2] [--json PATH] -- gpu-fast --task DynamicSquareObstacles
        --algo hgg --physics mjx --num-envs 16 --batch-size 256

Everything after ``--`` is ``experiments/train.py``'s command line (preset and flags). The ratio
``sequential / threads`` is what compiling ahead saves on this machine; on a host whose cores the
two compiles must share (the 2-core CI box) it can be ≤ 1, which is why the default is off there.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent

_CHILD = r"""
import json, sys, threading, time
import jax
from mpchgg_jax.cli import train as T
mode, argv = sys.argv[2], sys.argv[3:]
tr = T.build_trainer(T.parse_args(argv))
state = tr.init(jax.random.PRNGKey(0))
starts = tr.default_starts(state)
jax.block_until_ready((state, starts))
res = {}
def timed(name, f):
    t = time.perf_counter(); f(); res[name] = time.perf_counter() - t
jobs = [("cycle", lambda: tr.cycle.lower(state, starts).compile()), ("evaluate", lambda: tr.evaluate.lower(state).compile())]
t = time.perf_counter()
if mode == "sequential":
    for name, f in jobs:
        timed(name, f)
else:
    ths = [threading.Thread(target=timed, args=j) for j in jobs]
    [x.start() for x in ths]; [x.join() for x in ths]
res["total"] = time.perf_counter() - t
res["device"] = jax.devices()[0].device_kind
print("RESULT" + json.dumps(res))
"""


def _run(mode: str, train_argv: list[str]) -> dict:
    env = dict(os.environ, MPCHGG_JAX_CACHE="off")
    proc = subprocess.run([sys.executable, "-c", _CHILD, str(HERE.parent / "experiments"), mode, *train_argv],
                          capture_output=True, text=True, env=env)
    if proc.returncode != 0:
        raise SystemExit(f"{mode} run failed:\n{proc.stderr[-3000:]}")
    line = [x for x in proc.stdout.splitlines() if x.startswith("RESULT")][-1]
    return json.loads(line[len("RESULT"):])


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=2, help="alternated runs of each mode (>= 1)")
    ap.add_argument("--json", default=None)
    ap.add_argument("train_argv", nargs=argparse.REMAINDER, help="-- then experiments/train.py's arguments")
    args = ap.parse_args()
    train_argv = args.train_argv[1:] if args.train_argv[:1] == ["--"] else args.train_argv
    if args.repeats < 1:
        ap.error(f"--repeats must be >= 1, got {args.repeats}")
    if not train_argv:
        train_argv = ["gpu-fast", "--task", "DynamicSquareObstacles", "--algo", "hgg", "--physics", "mjx",
                      "--num-envs", "16", "--batch-size", "256"]
    rows = []
    print(f"train.py {' '.join(train_argv)}  (cache off, fresh process per run)")
    print(f"{'mode':>10} {'cycle s':>8} {'evaluate s':>10} {'total s':>8}")
    for _ in range(args.repeats):
        for mode in ("sequential", "threads"):
            r = _run(mode, train_argv)
            r["mode"] = mode
            rows.append(r)
            print(f"{mode:>10} {r['cycle']:>8.1f} {r['evaluate']:>10.1f} {r['total']:>8.1f}")
    med = {m: statistics.median(r["total"] for r in rows if r["mode"] == m) for m in ("sequential", "threads")}
    ratio = med["sequential"] / med["threads"]
    print(f"median total: sequential {med['sequential']:.1f} s, threads {med['threads']:.1f} s; "
          f"sequential / threads = {ratio:.2f} on {rows[0]['device']} ({os.cpu_count()} host cores)")
    if args.json:
        Path(args.json).write_text(json.dumps({
            "date": time.strftime("%Y-%m-%d"), "host": platform.node(), "host_cores": os.cpu_count(),
            "device": rows[0]["device"], "train_argv": train_argv, "rows": rows, "median_total_s": med,
            "sequential_over_threads": ratio, "load_average": os.getloadavg()}, indent=1))


if __name__ == "__main__":
    main()
