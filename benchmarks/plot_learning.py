"""Learning curves from run logs: test success against env steps and against wall-clock.

    python benchmarks/plot_learning.py runs/Push-s0/metrics.jsonl [more.jsonl ...] --labels a b --out curve.png
"""

from __future__ import annotations

import argparse
import json
import pathlib

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def read(path: pathlib.Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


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
    for path, label in zip(args.logs, labels):
        rows = [r for r in read(path) if args.metric in r]
        if not rows:
            raise SystemExit(f"{path}: no rows with {args.metric!r}")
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
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
