"""Merge evaluation results into one report: the table next to the paper's numbers, bar charts per task,
and every success rate that differs from the paper's by more than a threshold.

    mpchgg report runs/eval-square/results.json runs/eval-rect/results.json --out runs/report
    mpchgg report 'runs/final/*/results.json' --out runs/report

Each input is a ``results.json`` written by ``mpchgg evaluate`` (or a folder holding one; shell
patterns are expanded). Two entries of the same (task, method, predictor, planner variant) stop the
merge with an error naming both files. Episode pictures (``episode_*.png``) next to the inputs are
copied into the report.
Writes ``--out``/results.json, results.md (the table, then the differences) and the figures.
"""

from __future__ import annotations

import dataclasses
import glob
import sys
from pathlib import Path

import tyro


@dataclasses.dataclass
class Args:
    results: tyro.conf.Positional[tuple[str, ...]]
    """results.json files of mpchgg evaluate runs, or folders holding one (patterns allowed)."""
    out: Path = Path("runs/report")
    """Report folder."""
    threshold: float = 0.1
    """List the success rates that differ from the paper's by more than this."""
    figures: bool = True
    """Draw the bar charts and copy the episode pictures."""


def _inputs(specs) -> list[Path]:
    paths: list[Path] = []
    for spec in specs:
        matches = sorted(glob.glob(spec)) or [spec]
        for m in matches:
            p = Path(m)
            p = p / "results.json" if p.is_dir() else p
            if not p.is_file():
                raise SystemExit(f"no results file at {p} (write one with mpchgg evaluate --out ...)")
            if p not in paths:
                paths.append(p)
    if not paths:
        raise SystemExit("give at least one results.json")
    return paths


def main(argv: list[str] | None = None) -> dict:
    args = tyro.cli(Args, args=argv, description=__doc__)
    if not args.threshold >= 0:
        raise SystemExit(f"--threshold must be >= 0, got {args.threshold}")
    from mpchgg_jax.eval import report as R

    paths = _inputs(args.results)
    try:
        # ValueError: wrong format, other tolerances, or an entry in two files
        merged = R.merge_results([R.load_results(p) for p in paths], sources=[str(p) for p in paths])
    except ValueError as e:
        raise SystemExit(f"error: cannot merge {', '.join(map(str, paths))}: {e}") from e
    merged["meta"]["merged_from"] = [str(p) for p in paths]
    diffs = R.paper_differences(merged, args.threshold)
    notes = "\n".join([f"## Success rates differing from the paper's by more than {args.threshold:g} "
                       "(true-motion predictor)", "", *([f"- {d}" for d in diffs] or ["- none"]), "",
                       "Merged from: " + ", ".join(f"`{p}`" for p in paths)])
    pictures = [f for p in paths for f in sorted(p.parent.glob("episode_*.png"))] if args.figures else []
    out = R.write_report(args.out, merged, None, extra_figures=pictures, notes=notes, figures=args.figures)
    print(R.markdown_table(merged))
    print(notes)
    print(f"report: {out['markdown']}")
    return merged


def run(argv: list[str] | None = None) -> int:
    """The command line on ``argv`` (default: ``sys.argv[1:]``); returns its exit status."""
    main(sys.argv[1:] if argv is None else argv)
    return 0
