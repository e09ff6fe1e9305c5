"""Learning curves from run logs: test success against env steps and against wall-clock, and a
table per log (printed): the first env steps (and wall-clock) at which the metric reached 0.5 and
0.9, its best and final values, and, for HGG runs, the range of the selected goals' distance to
their targets over the second half of the run.

    python benchmarks/plot_learning.py runs/Push-s0/metrics.jsonl [more.jsonl ...] --labels a b --out curve.png
"""

from __future__ import annotations

import argparse
import json
import pathlib

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt


def read(path: pathlib.Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _first(rows: list[dict], metric: str, level: float) -> str:
    r = next((r for r in rows if r[metric] >= level - 1e-6), None)  # 45/50 is logged as 0.8999999…
    return "never" if r is None else f"{r['env_steps'] / 1e3:.0f}k ({r['wall_s']:.0f} s)"


def summary_row(label: str, all_rows: list[dict], metric: str) -> str:
    """One markdown row: first ≥ 0.5, first ≥ 0.9, best, final of ``metric``; HGG goal distance."""
    rows = [r for r in all_rows if metric in r]
    best = max(rows, key=lambda r: (r[metric], -r["env_steps"]))  # the earliest of equal bests
    last = rows[-1]
    late = [r["goal_distance"] for r in all_rows[len(all_rows) // 2:] if "goal_distance" in r]
    goal = f"{min(late):.3f}–{max(late):.3f}" if late else "—"
    return (f"| {label} | {_first(rows, metric, 0.5)} | {_first(rows, metric, 0.9)} | "
            f"{best[metric]:.2f} ({best['env_steps'] / 1e3:.0f}k) | {last[metric]:.2f} ({last['env_steps'] / 1e3:.0f}k) | {goal} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("logs", nargs="+", type=pathlib.Path, help="metrics.jsonl files")
    ap.add_argument("--labels", nargs="*", default=None)
    ap.add_argument("--metric", default="eval_success", help="column to plot (default: eval_success)")
    ap.add_argument("--title", default="")
    ap.add_argument("--out", type=pathlib.Path, required=True)
    args = ap.parse_args()
    labels = args.labels or [p.parent.name or p.stem for p in args.logs]
    if len(labels) != len(args.logs):
        raise SystemExit(f"{len(labels)} labels for {len(args.logs)} logs")
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(9, 3.4), sharey=True)
    table = [f"| log | first {args.metric} ≥ 0.5 | first ≥ 0.9 | best | final | HGG goal distance, 2nd half (m) |",
             "|---|---|---|---|---|---|"]
    for path, label in zip(args.logs, labels):
        all_rows = read(path)
        rows = [r for r in all_rows if args.metric in r]
        if not rows:
            raise SystemExit(f"{path}: no rows with {args.metric!r}")
        table.append(summary_row(label, all_rows, args.metric))
        y = [r[args.metric] for r in rows]
        ax1.plot([r["env_steps"] / 1e6 for r in rows], y, "o-", ms=3, label=label)
        ax2.plot([r["wall_s"] for r in rows], y, "o-", ms=3, label=label)
    ax1.set_xlabel("env steps (millions)")
    ax2.set_xlabel("wall-clock (s, compile included)")
    ax1.set_ylabel(args.metric.replace("_", " "))
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3)
        ax.set_ylim(-0.02, 1.02)
    ax1.legend(fontsize=8)
    fig.suptitle(args.title, fontsize=10)
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=130)
    print("\n".join(table))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
