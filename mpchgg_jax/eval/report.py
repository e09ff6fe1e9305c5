"""Results of the evaluation protocol as JSON, a markdown table next to the paper's numbers, and figures.

A result is one *entry* per (task, method, predictor, planner variant) with the per-run summaries
of :func:`mpchgg_jax.eval.scoring.summarise_record` and their mean ± std over runs::

    entry = make_entry("DynamicSquareObstacles", "mpc", "true", [summary_run0, summary_run1])
    results = make_results([entry, ...], tolerances=(0, 1, 2), meta={...})
    write_report(folder, results, episodes={"DynamicSquareObstacles": (spec, record)})

The library never parses argv; ``write_report`` is the one function here that writes files (the
experiments call it with the folder they were given).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from mpchgg_jax.eval.scoring import PAPER_RESULTS, aggregate_runs

RESULTS_FORMAT = "mpchgg_jax.results/1"
METHOD_NAMES = {"hgg": "HGG", "mpc": "MPC", "mpc_hgg": "MPC-HGG"}
PREDICTOR_NAMES = {"true": "true motion", "constant_velocity": "const. velocity", None: "—"}
PAPER_CLAIM_LATENCY_MS = 3.0
"""The paper's step latency claim, '< 3 ms per timestep' (§V)."""


def make_entry(task: str, method: str, predictor: str | None, runs: list[dict], *, variant: str = "",
               extra: dict | None = None) -> dict:
    """One table row: per-run summaries, their mean/std and the paper's success rates (N = 0, 1, 2)."""
    agg = aggregate_runs(runs)
    paper = PAPER_RESULTS.get(task, {}).get(method)
    return {"task": task, "method": method, "predictor": None if method == "hgg" else predictor,
            "variant": variant, "runs": [dict(r) for r in runs], "mean": agg["mean"], "std": agg["std"],
            "paper": list(paper) if paper is not None else None, **(extra or {})}


def make_results(entries: list[dict], tolerances=(0, 1, 2), meta: dict | None = None) -> dict:
    return {"format": RESULTS_FORMAT, "tolerances": [int(n) for n in tolerances], "meta": dict(meta or {}),
            "entries": list(entries)}


def merge_results(results: list[dict], sources: list[str] | None = None) -> dict:
    """Concatenate the entries of several results (same tolerances).

    Two entries of the same (task, method, predictor, planner variant) raise ValueError naming the
    entry and both of its sources (``sources[i]`` names ``results[i]``, e.g. its file; default
    'result i'): the table has one row per key, and which one to keep is the caller's choice.
    """
    if not results:
        raise ValueError("merge_results needs at least one result")
    if sources is None:
        sources = [f"result {i}" for i in range(len(results))]
    if len(sources) != len(results):
        raise ValueError(f"merge_results: {len(sources)} sources for {len(results)} results")
    tol = results[0]["tolerances"]
    rows: dict[tuple, dict] = {}
    where: dict[tuple, str] = {}
    for r, source in zip(results, sources):
        if r["tolerances"] != tol:
            raise ValueError(f"cannot merge results with tolerances {r['tolerances']} and {tol}")
        for e in r["entries"]:
            key = (e["task"], e["method"], e["predictor"], e.get("variant", ""))
            if key in rows:
                task, method, predictor, variant = key
                raise ValueError(f"duplicate entry task={task!r} method={method!r} predictor={predictor!r} "
                                 f"variant={variant!r}: in {where[key]} and in {source}")
            rows[key] = e
            where[key] = source
    meta = {}
    for r in results:
        meta.update(r.get("meta", {}))
    return make_results(list(rows.values()), tol, meta)


def _clean(x: Any) -> Any:
    """NaN/inf → None so that the JSON is strict."""
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(float(x)) else None
    if isinstance(x, np.integer):
        return int(x)
    return x


def _num(x) -> float:
    return float("nan") if x is None else float(x)


def load_results(path: str | Path) -> dict:
    """A results.json written by :func:`write_report`; ValueError naming the file when it is not one."""
    try:
        r = json.loads(Path(path).read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path} is not valid JSON ({e})") from None
    if not isinstance(r, dict):
        raise ValueError(f"{path} is not a {RESULTS_FORMAT} file (it holds a JSON {type(r).__name__}, "
                         "not an object)")
    if r.get("format") != RESULTS_FORMAT:
        raise ValueError(f"{path} is not a {RESULTS_FORMAT} file (format {r.get('format')!r})")
    if not isinstance(r.get("entries"), list) or not all(
            isinstance(e, dict) and isinstance(e.get("mean"), dict) and isinstance(e.get("std"), dict)
            for e in r["entries"]):
        raise ValueError(f"{path}: 'entries' must be a list of entries with 'mean' and 'std' objects")
    for e in r["entries"]:
        for part in ("mean", "std"):
            e[part] = {k: _num(v) for k, v in e[part].items()}
    return r


NOT_APPLICABLE = "—"
"""How the tables and the console summary show a figure that does not apply (None, NaN or inf:
e.g. MPC infeasibility for HGG alone, the time to goal of runs that never reached it)."""


def figure(x, digits: int = 2, suffix: str = "") -> str:
    """``x`` with ``digits`` decimals (and ``suffix``), or :data:`NOT_APPLICABLE` where it is None
    or not finite: never 'nan'."""
    try:
        v = float(x)
    except (TypeError, ValueError):
        return NOT_APPLICABLE
    return f"{v:.{digits}f}{suffix}" if math.isfinite(v) else NOT_APPLICABLE


def _pm(mean: float, std: float, digits: int = 2) -> str:
    if figure(mean) == NOT_APPLICABLE:
        return NOT_APPLICABLE
    if figure(std) == NOT_APPLICABLE:  # one run, or runs that disagree on whether it applies
        return figure(mean, digits)
    return f"{mean:.{digits}f} ± {std:.{digits}f}"


def summary_line(task: str, method: str, predictor: str | None, mean: dict, tolerances=(0, 1, 2)) -> str:
    """The console line of one evaluated entry: success at each tolerance N, collision events per
    episode, MPC infeasible steps, time to goal; :data:`NOT_APPLICABLE` for a figure that does not
    apply (HGG has no MPC infeasibility; runs that never reached the goal have no time to goal)."""
    return (f"{task:28s} {method:8s} {(predictor if method != 'hgg' else None) or '-':17s} "
            + " ".join(f"N={n}:{figure(mean.get(f'success@{n}'), 3)}" for n in tolerances)
            + f"  events/ep {figure(mean.get('collision_events'))}  infeasible {figure(mean.get('mpc_infeasible'), 3)}"
            + f"  ttg {figure(mean.get('time_to_goal'), 2, 's')}  stalled {figure(mean.get('stalled'), 3)}")


def _sort_key(e: dict):
    from mpchgg_jax.envs.tasks import PAPER_TASKS
    t = PAPER_TASKS.index(e["task"]) if e["task"] in PAPER_TASKS else len(PAPER_TASKS)
    m = list(METHOD_NAMES).index(e["method"]) if e["method"] in METHOD_NAMES else 9
    p = {None: 0, "true": 0, "constant_velocity": 1}.get(e["predictor"], 2)
    return (t, e["task"], e.get("variant", ""), m, p)


def _planner_label(e: dict) -> str:
    """The planner column of an entry: its variant, except for MPC alone, which has no planner (the
    study evaluates it once, beside the first η's planner, and keeps that variant in the JSON)."""
    return "—" if e["method"] == "mpc" else (e.get("variant") or "—")


def actor_label(actor: dict | None) -> str:
    """Short label of an entry's MPC actor settings (``policies.actor_summary``), e.g. 'servo, soft, N=8×20 ms'."""
    if not actor:
        return "—"
    its = f", {actor['iterations']} it" if actor.get("iterations") else ""
    fingers = f", fingers {actor['finger']}" if actor.get("finger") else ""
    fingers += ", checked fallback" if actor.get("fallback_check") else ""
    fingers += f", restarts {'+'.join(actor['restarts'])}" if actor.get("restarts") else ""
    return (f"{actor['command']}, {actor['no_plan']}{fingers}, "
            f"N={actor['horizon']}×{1000 * actor['stage_dt']:.0f} ms{its}, "
            f"r={actor['cube_radius']:.3g}")


def markdown_table(results: dict) -> str:
    """Mean ± std over runs of success@N, next to the paper's, plus collisions, MPC infeasibility,
    time to goal and stalled episodes (no progress toward the goal for 0.5 s: evaluation.stalled_steps)."""
    tol = results["tolerances"]
    head = (["task", "method", "predictor", "planner"] + [f"success N={n}" for n in tol]
            + ["paper N=0/1/2", "Δ N=0 vs paper", "collision events / ep", "steps in collision / ep",
               "collision-free eps", "MPC infeasible steps", "time to goal (s)", "stalled eps",
               "MPC actor", "episodes × runs"])
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    nonfinite = []  # rows whose policy gave NaN/inf actions: listed under the table
    broken = []  # rows with episodes whose physics broke down (scored as failed): listed too
    for e in sorted(results["entries"], key=_sort_key):
        m, s = e["mean"], e["std"]
        paper = e.get("paper")
        method = METHOD_NAMES.get(e["method"], e["method"])
        predictor = PREDICTOR_NAMES.get(e["predictor"], str(e["predictor"]))
        # The env holds a NaN action in place, so a broken policy would otherwise read as a poor one.
        bad = _num(m.get("nonfinite_actions")) > 0
        if bad:
            nonfinite.append(f"{e['task']} {method} ({predictor}, planner {e.get('variant') or '—'}): "
                             f"{_num(m['nonfinite_actions']):.0f} per run")
        if _num(m.get("nonfinite_physics_episodes")) > 0:
            bad = True
            broken.append(f"{e['task']} {method} ({predictor}, planner {e.get('variant') or '—'}): "
                          f"{_num(m['nonfinite_physics_episodes']):.0f} episodes per run")
        row = [e["task"], method + (" ⚠" if bad else ""), predictor, _planner_label(e)]
        row += [_pm(m.get(f"success@{n}", float("nan")), s.get(f"success@{n}", float("nan"))) for n in tol]
        row.append(" / ".join(figure(v) for v in paper) if paper else "—")
        if paper and "success@0" in m and math.isfinite(m["success@0"]):
            row.append(f"{m['success@0'] - paper[0]:+.2f}")
        else:
            row.append("—")
        row += [_pm(m["collision_events"], s["collision_events"]), _pm(m["collision_steps"], s["collision_steps"], 1),
                _pm(m["collision_free"], s["collision_free"]),
                _pm(m.get("mpc_infeasible", float("nan")), s.get("mpc_infeasible", float("nan")), 3),
                _pm(m["time_to_goal"], s["time_to_goal"]),
                _pm(m.get("stalled", float("nan")), s.get("stalled", float("nan"))), actor_label(e.get("actor")),
                f"{int(m.get('episodes', 0))} × {len(e['runs'])}"]
        lines.append("| " + " | ".join(row) + " |")
    if nonfinite:
        lines += ["", "⚠ **Non-finite actions** (NaN/inf; the env held the gripper in place instead, so these rows "
                  "score a broken policy, e.g. a damaged planner checkpoint): "
                  + "; ".join(nonfinite) + "."]
    if broken:
        lines += ["", "⚠ **Physics breakdowns** (a non-finite state, or C MuJoCo's reset of one; those "
                  "episodes are scored as failed, neither successes nor collision-free): "
                  + "; ".join(broken) + "."]
    return "\n".join(lines)


def success_figures(results: dict, predictor: str = "true", variant: str | None = None) -> dict:
    """task -> bar chart of success against N for each method (``predictor`` for the MPC methods)."""
    from mpchgg_jax.eval.plotting import plot_success_bars
    tol = results["tolerances"]
    by_task: dict[str, dict] = {}
    own: set[str] = set()  # tasks with an entry of this variant
    for e in results["entries"]:
        if e["predictor"] not in (None, predictor):
            continue
        same = variant is None or e.get("variant", "") == variant
        # MPC alone has no planner: its bars belong on every planner variant's chart (its own first).
        if not same and e["method"] != "mpc":
            continue
        rows = by_task.setdefault(e["task"], {})
        if same or e["method"] not in rows:
            rows[e["method"]] = e
        if same:
            own.add(e["task"])
    by_task = {t: rows for t, rows in by_task.items() if t in own}
    figs = {}
    for task, rows in by_task.items():
        ours = {m: ([e["mean"].get(f"success@{n}", float("nan")) for n in tol],
                    [e["std"].get(f"success@{n}", 0.0) for n in tol]) for m, e in rows.items()}
        paper = {m: e["paper"] for m, e in rows.items() if e.get("paper")}
        label = f"{task} ({PREDICTOR_NAMES[predictor]}{', ' + variant if variant else ''})"
        figs[task] = plot_success_bars(task, ours, paper, tol, title=label)
    return figs


def panel_steps(record, episode: int = 0, panels: int = 4) -> list[int]:
    """Evenly spaced steps of one episode up to its first success (or its end)."""
    succ = np.asarray(record.success[episode])
    T = succ.shape[0]
    end = int(np.argmax(succ)) if succ.any() else T - 1
    end = max(end, panels - 1)
    return sorted({int(round(x)) for x in np.linspace(min(2, end), end, panels)})


def episode_figure(spec, record, episode: int = 0, steps=None, title=None):
    """A Fig.-7-like top-down picture of episode ``episode`` of an :class:`EpisodeRecord`."""
    from mpchgg_jax.eval.plotting import plot_mpc_episode
    steps = panel_steps(record, episode) if steps is None else steps
    r = lambda x: np.asarray(x[episode])
    return plot_mpc_episode(spec, r(record.grip), r(record.goal), r(record.obstacle_pos), r(record.subgoal),
                            r(record.plan), r(record.predicted), steps, collision=r(record.collision), title=title)


def paper_differences(results: dict, threshold: float = 0.1) -> list[str]:
    """Lines naming every success rate that differs from the paper's by more than ``threshold``."""
    out = []
    for e in sorted(results["entries"], key=_sort_key):
        paper = e.get("paper")
        if not paper or e["predictor"] not in (None, "true"):
            continue
        for n in results["tolerances"]:
            v = e["mean"].get(f"success@{n}", float("nan"))
            if int(n) < len(paper) and math.isfinite(v) and abs(v - paper[int(n)]) > threshold:
                out.append(f"{e['task']} {METHOD_NAMES.get(e['method'], e['method'])}"
                           f"{' (' + _planner_label(e) + ')' if _planner_label(e) != '—' else ''} N={n}: "
                           f"{v:.2f} vs paper {paper[int(n)]:.2f} ({v - paper[int(n)]:+.2f})")
    return out


def pick_episode(record) -> int:
    """An instructive episode: a success that came close to an obstacle (most fallback steps), else 0."""
    succ = np.asarray(record.success).any(axis=1)
    events = np.asarray(record.collision).sum(axis=1)
    busy = np.asarray(record.fallback).sum(axis=1) + np.asarray(~record.feasible).sum(axis=1)
    ok = np.where(succ & (events == 0))[0]
    if ok.size:
        return int(ok[np.argmax(busy[ok])])
    return 0


def _slug(name: str) -> str:
    """A file name of letters, digits and ._- only."""
    out = "".join(c if c.isalnum() or c in "._-" else "-" for c in name.replace("=", ""))
    while "--" in out:
        out = out.replace("--", "-")
    return out


def write_report(folder: str | Path, results: dict, episodes: dict | None = None, dpi: int = 120,
                 extra_figures=(), notes: str = "", figures: bool = True) -> dict:
    """Write results.json, results.md, success_<task>[_cv].png and episode_<task>.png into ``folder``.

    ``episodes``: task -> (spec, EpisodeRecord, title) of an MPC(-HGG) run to draw like Fig. 7.
    ``extra_figures``: image files copied into ``folder`` and linked; ``notes``: markdown appended;
    ``figures=False``: the JSON and the table only.
    Returns {"json", "markdown", "figures": [...]} paths.
    """
    import shutil

    import matplotlib.pyplot as plt
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    draw, figures = figures, []
    predictors = sorted({e["predictor"] for e in results["entries"] if e["predictor"]})
    variants = sorted({e.get("variant", "") for e in results["entries"]})
    for pred in (predictors or ["true"]) if draw else []:
        for var in variants:
            for task, fig in success_figures(results, pred, var).items():
                suffix = ("" if pred == "true" else "_cv") + (f"_{_slug(var)}" if var else "")
                path = folder / _slug(f"success_{task}{suffix}.png")
                fig.savefig(path, dpi=dpi, bbox_inches="tight")
                plt.close(fig)
                figures.append(path)
    for task, (spec, record, title) in ((episodes or {}) if draw else {}).items():
        ep = pick_episode(record)
        fig = episode_figure(spec, record, ep, title=f"{title} (episode {ep})")
        path = folder / _slug(f"episode_{task}.png")
        fig.savefig(path, dpi=dpi, bbox_inches="tight")
        plt.close(fig)
        figures.append(path)
    for src in extra_figures:
        dst = folder / Path(src).name
        if Path(src).resolve() != dst.resolve():
            shutil.copyfile(src, dst)
        figures.append(dst)
    json_path = folder / "results.json"
    from mpchgg_jax.rl.checkpoint import write_atomic
    write_atomic(json_path, json.dumps(_clean(results), indent=1, allow_nan=False))
    md = ["# Evaluation results (docs/design.md §7)", "",
          "Success rate with collision tolerance N (an episode fails once its collision *events* exceed N; "
          "it succeeds at its first step within the goal threshold), mean ± std over runs, next to the paper's "
          "numbers (true-motion predictor in the paper). All methods on the same "
          f"{results['meta'].get('clock_s', 2.4)} s clock: HGG at 25 Hz, MPC and MPC-HGG at 100 Hz.", "",
          markdown_table(results), ""]
    if results.get("meta"):
        md += ["```json", json.dumps(_clean(results["meta"]), indent=1), "```", ""]
    if notes:
        md += [notes, ""]
    md += [f"![{p.stem}]({p.name})" for p in figures]
    md_path = folder / "results.md"
    write_atomic(md_path, "\n".join(md) + "\n")
    return {"json": json_path, "markdown": md_path, "figures": figures}
