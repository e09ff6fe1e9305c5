"""The host loop around the compiled training cycle of :mod:`mpchgg_jax.rl.train`: logs
(metrics.jsonl / .csv, TensorBoard, Weights & Biases; written by :mod:`mpchgg_jax.rl.logs`),
checkpoints, the best and final policy exports, resume, and the divergence check.

``train(trainer, key, run_dir=...)`` runs a :class:`~mpchgg_jax.rl.train.Trainer`'s cycles and
test evaluations on the schedule of its config; the names here are also reachable from
:mod:`mpchgg_jax.rl.train`.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import time
from collections.abc import Callable
from fractions import Fraction
from pathlib import Path
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np

from mpchgg_jax.rl.config import config_to_dict
from mpchgg_jax.rl.logs import (  # noqa: F401  (re-exported: the logs' names were this module's)
    _COLUMNS,
    _TAG_PREFIXES,
    TAGS,
    RunLog,
    _start_wandb,
    read_metrics,
    tag_of,
    tagged_scalars,
)
from mpchgg_jax.rl.logs import read_json_object as _read_json

if TYPE_CHECKING:  # annotations only: rl.train re-exports this module's names
    from mpchgg_jax.rl.train import EpisodeStarts, Trainer, TrainState


class TrainingDiverged(FloatingPointError):
    """A non-finite loss: the run stops, the last good checkpoint is left as it was."""


RUN_FILES = ("config.json", "metrics.jsonl", "metrics.csv", "tb", "checkpoints", "best_policy", "final_policy",
             "wandb_id", "wandb")
"""What :func:`train` writes into a run folder."""


def run_files(run_dir: str | Path) -> list[str]:
    """The names of :data:`RUN_FILES` present in ``run_dir`` (an empty checkpoints/ aside): an earlier
    run's, which a new run there would replace."""
    run_dir = Path(run_dir)
    found = []
    for name in RUN_FILES:
        p = run_dir / name
        if p.is_dir() and name == "checkpoints" and not any(p.iterdir()):
            continue
        if p.exists() or p.is_symlink():
            found.append(name)
    return found


def remove_run_files(run_dir: str | Path) -> list[str]:
    """Delete the :data:`RUN_FILES` of an earlier run in ``run_dir`` (nothing else there); returns
    the names removed."""
    run_dir = Path(run_dir)
    gone = []
    for name in RUN_FILES:
        p = run_dir / name
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        elif p.exists() or p.is_symlink():
            p.unlink()
        else:
            continue
        gone.append(name)
    return gone


def _is_better_or_equal(score: tuple[int, int, int], best: tuple[int, int, int]) -> bool:
    """Whether the evaluation ``(successes, collision-free successes, episodes)`` ranks at or above
    ``best``: test success first, ties to the higher collision-free success. The rank is the exact
    rational s/N + c/(2N²) (the tie-break below one episode's share of the success, so it never
    reorders success itself); exact, so that an equal later evaluation ties."""
    if best[0] < 0:
        return True
    rank = lambda k, j, n: Fraction(2 * n * k + j, 2 * n * n)
    return rank(*score) >= rank(*best)


def _scalars(prefix: str, metrics) -> dict:
    return {f"{prefix}{f.name}": float(getattr(metrics, f.name)) for f in dataclasses.fields(metrics)
            if f.name not in ("finite", "goal_info")}


def train(trainer: Trainer, key: jax.Array, *, run_dir: str | Path | None = None, resume: bool = False,
          goal_fn: Callable[[TrainState, EpisodeStarts], EpisodeStarts] | None = None,
          progress: bool = True, stop_after: int | None = None, meta: dict | None = None,
          state: TrainState | None = None, compile_ahead: bool | None = None, overwrite: bool = False,
          settings: dict | None = None) -> tuple[TrainState, list[dict]]:
    """Run ``cfg.num_cycles`` cycles with evaluations, logs, checkpoints and the best policy kept.

    Args:
      trainer: from :func:`make_train`.
      key: PRNG key of the run (ignored when resuming: the checkpoint holds the RNG state).
      run_dir: run folder (config.json, metrics.*, tb/, checkpoints/, best_policy/, final_policy/;
        with ``cfg.log.wandb`` a Weights & Biases run too); None keeps everything in memory.
      resume: continue from the latest checkpoint in ``run_dir`` (bit-identical to an
        uninterrupted run on the same machine). The checkpoint must have been made with the same
        settings but the schedule ones (:data:`mpchgg_jax.rl.checkpoint.RESUMABLE`, such as
        ``num_cycles``); config.json's ``resumes`` records each resumption, the first cycle it ran
        and the schedule settings it changed (old, new).
      goal_fn: optional hook ``fn(state, starts) -> starts`` run before every cycle (HGG).
      progress: show a tqdm bar.
      stop_after: stop after this cycle (as a kill would; for tests).
      meta: extra JSON written into the policy exports (e.g. the task name).
      state: start from this state instead of ``trainer.init(key)``.
      compile_ahead: before the first cycle, compile the cycle and the test evaluation at once, in
        two threads (otherwise the evaluation compiles at the first test, after the cycle's
        compile). None: on with an accelerator, whose host has cores to spare; off on the CPU,
        where both compiles share the cores the run uses.
      overwrite: a new run (not ``resume``) in a ``run_dir`` holding an earlier run's files deletes
        them first; without it, that is a ValueError naming them.
      settings: the caller's own settings (JSON-ready), part of the checkpoints' fingerprint, so
        that a resume with other ones is refused (e.g. `mpchgg train`'s task and seed).
    Returns:
      The final state and the logged rows.
    Raises:
      TrainingDiverged: a loss became non-finite (the message names the cycle).
    """
    from mpchgg_jax.rl import checkpoint as ckpt
    from mpchgg_jax.runtime import distributed as dist

    cfg = trainer.cfg
    # Several processes (mpchgg_jax.runtime.distributed): all of them run the cycles and write the
    # checkpoints together; process 0 alone writes config.json, the logs and the policies.
    main = dist.is_main_process()
    run_dir = Path(run_dir) if run_dir is not None else None
    meta = dict(meta or {})
    meta.setdefault("env", ckpt.env_name(trainer.env))
    if resume and run_dir is None:
        raise ValueError("resume needs a run_dir")
    store, state, log = _start_run(trainer, key, run_dir, state, resume=resume, overwrite=overwrite,
                                   settings=settings, meta=meta, main=main)
    start_cycle = int(state.cycle)
    rows: list[dict] = []
    bar = _progress_bar(cfg.num_cycles, start_cycle) if progress and main else None
    last = min(stop_after if stop_after is not None else cfg.num_cycles, cfg.num_cycles)
    t_run = time.perf_counter()
    if compile_ahead is None:
        compile_ahead = jax.default_backend() != "cpu"
    try:
        if compile_ahead and start_cycle < last:
            _compile_in_parallel(trainer, state)
        for cycle_no in range(start_cycle + 1, last + 1):
            state, row = _run_cycle(trainer, state, cycle_no, goal_fn=goal_fn, t_run=t_run, store=store)
            if cycle_no % cfg.eval_every == 0 or cycle_no == cfg.num_cycles:
                state = _test_and_keep_best(trainer, state, row, cycle_no, run_dir if main else None, meta)
            rows.append(row)
            _record(trainer, state, row, cycle_no, log=log, bar=bar, store=store)
        if run_dir is not None and main and int(state.cycle) == cfg.num_cycles:
            ckpt.export_policy(run_dir / "final_policy", state.agent.policy, trainer,
                               {**meta, "cycle": int(state.cycle)})
    finally:
        for part in (bar, log, store):
            if part is not None:
                part.close()
    return state, rows


def _start_run(trainer: Trainer, key: jax.Array, run_dir: Path | None, state: TrainState | None, *, resume: bool,
               overwrite: bool, settings: dict | None, meta: dict, main: bool):
    """The checkpoint store (None without ``run_dir``), the state the run starts from and its logs
    (None but on process 0 of a run with a folder), after the folder is checked: a new run there
    refuses, or with ``overwrite`` deletes, an earlier run's files."""
    from mpchgg_jax.rl import checkpoint as ckpt
    from mpchgg_jax.runtime import distributed as dist

    if run_dir is not None and not resume and run_files(run_dir):
        if overwrite:
            if main:
                remove_run_files(run_dir)
        else:
            earlier = run_files(run_dir)
            probe = ckpt.CheckpointStore(run_dir / "checkpoints", trainer) if "checkpoints" in earlier else None
            steps = probe.steps() if probe is not None else []
            if probe is not None:
                probe.close()
            held = f"checkpoints (cycles {steps})" if steps else "an earlier run's files"
            raise ValueError(f"{run_dir} already holds {held}: {', '.join(earlier)}; resume it, start the new "
                             "run in another folder, or pass overwrite=True to replace it")
    if run_dir is not None:
        dist.barrier("train:folder-checked")  # no process finds the files another one writes next
    store = ckpt.CheckpointStore(run_dir / "checkpoints", trainer, settings=settings) if run_dir is not None else None
    if resume:
        state = store.restore_latest()
    if state is None:
        state = trainer.init(key)
    log = None
    if run_dir is not None and main:
        log = _open_log(trainer, run_dir, int(state.cycle), int(state.env_steps), resume=resume, meta=meta)
    return store, state, log


def _open_log(trainer: Trainer, run_dir: Path, start_cycle: int, env_steps: int, *, resume: bool,
              meta: dict) -> RunLog:
    """Write the run's config.json (on a resume, with this resumption added to its ``resumes``) and
    open its logs, cut back to the checkpoint the run starts from."""
    from mpchgg_jax.rl import checkpoint as ckpt

    cfg = trainer.cfg
    run_dir.mkdir(parents=True, exist_ok=True)
    config = {"train": config_to_dict(cfg), "meta": meta, "episode_steps": trainer.episode_steps,
              "updates_per_cycle": trainer.updates_per_cycle, "utd": trainer.utd,
              "capacity_episodes": trainer.capacity_episodes, "resumes": []}
    if resume:
        before = _read_json(run_dir / "config.json")
        changed = None  # unknown without the earlier config.json
        if before is not None:
            config["resumes"] = list(before.get("resumes") or [])
            was = before.get("train") or {}
            changed = {k: {"old": was.get(k), "new": getattr(cfg, k)} for k in ckpt.RESUMABLE
                       if was.get(k) != getattr(cfg, k)}
        config["resumes"].append({"first_cycle": start_cycle + 1, "changed": changed})
    ckpt.write_atomic(run_dir / "config.json", json.dumps(config, indent=2))
    return RunLog(run_dir, resume_cycle=start_cycle if resume else None, resume_env_steps=env_steps,
                  wandb=cfg.log.wandb, wandb_project=cfg.log.wandb_project, wandb_config=config)


def _progress_bar(total: int, initial: int):
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=initial, unit="cycle", dynamic_ncols=True)


def _run_cycle(trainer: Trainer, state: TrainState, cycle_no: int, *, goal_fn, t_run: float, store):
    """Run training cycle ``cycle_no``; returns the new state and its metrics row (without the test
    evaluation's). Raises TrainingDiverged on a non-finite loss."""
    t0 = time.perf_counter()
    starts = trainer.default_starts(state)
    if goal_fn is not None:
        starts = goal_fn(state, starts)
    state, m, _ = trainer.cycle(state, starts)
    jax.block_until_ready(m)
    row = _cycle_row(trainer, m, cycle_no, env_steps=int(state.env_steps), updates=int(state.agent.updates),
                     dt=time.perf_counter() - t0, t_run=t_run, store=store)
    return state, row


def _cycle_row(trainer: Trainer, m, cycle_no: int, *, env_steps: int, updates: int, dt: float, t_run: float,
               store) -> dict:
    """The metrics row of a cycle from its CycleMetrics ``m`` (host values) and counts, ``dt`` the
    cycle's seconds. Raises TrainingDiverged on a non-finite loss."""
    if not bool(m.finite):
        where = f"; last good checkpoint in {store.directory}" if store is not None else ""
        raise TrainingDiverged(f"non-finite loss in cycle {cycle_no} (critic {float(m.critic_loss)}, "
                               f"actor {float(m.actor_loss)}){where}")
    row = {"cycle": cycle_no, "env_steps": env_steps, "updates": updates,
           "wall_s": time.perf_counter() - t_run, "env_steps_per_s": trainer.steps_per_cycle / dt,
           "updates_per_s": trainer.updates_per_cycle / dt}
    row.update({("train_" + k if not k.startswith(("critic", "actor", "q_", "target")) else k): v
                for k, v in _scalars("", m).items()})
    row.update({f"goal_{k}": float(v) for k, v in m.goal_info.items() if jnp.ndim(v) == 0})
    return row


def _test_and_keep_best(trainer: Trainer, state: TrainState, row: dict, cycle_no: int, export_dir: Path | None,
                        meta: dict) -> TrainState:
    """Run the test evaluation into ``row``; where it ranks at or above the best so far, record its
    score in the state and (with ``export_dir``, process 0's run folder) export the policy as
    best_policy/."""
    score = _keep_best(trainer, trainer.evaluate(state), state.best_score, row, cycle_no, export_dir, meta,
                       lambda: state.agent.policy)
    return state if score is None else state.replace(best_score=_like(state.best_score, score))


def _keep_best(trainer: Trainer, e, best_score, row: dict, cycle_no: int, export_dir: Path | None, meta: dict,
               policy: Callable) -> tuple[int, int, int] | None:
    """The test evaluation ``e`` into ``row``; where it ranks at or above ``best_score``, export
    ``policy()`` as best_policy/ (with ``export_dir``) and return the new best score, else None."""
    from mpchgg_jax.rl import checkpoint as ckpt

    row.update(_scalars("eval_", e))
    # Best = highest test success; ties go to the higher collision-free success, then to
    # the later checkpoint (measured: on Mixed the first checkpoint at 1.0 (352k steps) gave
    # MPC-HGG 0.93, a later one at 1.0 (616k) 0.99). Compared as exact counts (the
    # fractions are k/N in float32, exact to round back for N < 2**23).
    n = trainer.cfg.eval_episodes
    score = (round(row["eval_success"] * n), round(row["eval_collision_free_success"] * n), n)
    if not _is_better_or_equal(score, tuple(int(x) for x in jax.device_get(best_score))):
        return None
    if export_dir is not None:
        ckpt.export_policy(export_dir / "best_policy", policy(), trainer,
                           {**meta, "cycle": cycle_no, "eval_success": row["eval_success"]})
    return score


def _record(trainer: Trainer, state: TrainState, row: dict, cycle_no: int, *, log, bar, store) -> None:
    """Log the row of cycle ``cycle_no``, show it on the progress bar, and checkpoint the state when
    the schedule says so (every ``checkpoint_every`` cycles, and after the last)."""
    cfg = trainer.cfg
    if log is not None:
        log.write(row)
    if bar is not None:
        post = {"sps": f"{row['env_steps_per_s']:.0f}", "succ": f"{row['train_success']:.2f}"}
        if "eval_success" in row:
            post["test"] = f"{row['eval_success']:.2f}"
        bar.set_postfix(post)
        bar.update(1)
    save_now = cfg.checkpoint_every > 0 and cycle_no % cfg.checkpoint_every == 0
    if store is not None and (save_now or cycle_no == cfg.num_cycles):
        store.save(state)


def _like(old: jax.Array, value) -> jax.Array:
    """``value`` as an int32 array placed as ``old`` is: a process-spanning ``old`` (several
    processes) gets a global array of the same sharding, so that the next cycle neither recompiles
    nor mixes one process' array into a global computation."""
    if old.is_fully_addressable:
        return jnp.asarray(value, jnp.int32)
    return jax.device_put(np.asarray(value, np.int32), old.sharding)


def _compile_in_parallel(trainer: Trainer, state: TrainState) -> None:
    """Compile ``trainer.cycle`` and ``trainer.evaluate`` for ``state`` in two threads; the jitted
    calls then find the executables (the same lowering). A failure here is left to the real call
    to raise, with its ordinary traceback."""
    import threading

    starts = trainer.default_starts(state)  # a goal hook may change the values, not the shapes
    jobs = [lambda: trainer.cycle.lower(state, starts).compile(), lambda: trainer.evaluate.lower(state).compile()]

    def run(job):
        try:
            job()
        except Exception:  # noqa: BLE001  (the call in the loop reports it)
            pass

    threads = [threading.Thread(target=run, args=(j,), daemon=True) for j in jobs]
    for t in threads:
        t.start()
    for t in threads:
        t.join()


def summarise(rows: list[dict]) -> str:
    """One line per evaluation: cycle, env steps, wall-clock, test success."""
    lines = []
    for r in rows:
        if "eval_success" in r:
            lines.append(f"cycle {r['cycle']:5d}  steps {r['env_steps']:9d}  wall {r['wall_s']:7.1f}s  "
                         f"test success {r['eval_success']:.3f}  train success {r['train_success']:.3f}")
    return "\n".join(lines)


def finite_tree(tree) -> bool:
    """Whether every floating leaf of ``tree`` is finite."""
    leaves = [np.asarray(x) for x in jax.tree.leaves(tree)]
    return all(bool(np.all(np.isfinite(x))) for x in leaves if np.issubdtype(x.dtype, np.floating))

