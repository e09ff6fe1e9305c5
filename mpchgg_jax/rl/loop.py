"""The host loop around the compiled training cycle of :mod:`mpchgg_jax.rl.train`: logs
(metrics.jsonl / .csv, TensorBoard, Weights & Biases), checkpoints, the best and final policy
exports, resume, and the divergence check.

``train(trainer, key, run_dir=...)`` runs a :class:`~mpchgg_jax.rl.train.Trainer`'s cycles and
test evaluations on the schedule of its config; the names here are also reachable from
:mod:`mpchgg_jax.rl.train`.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import shutil
import time
import warnings
from collections.abc import Callable
from fractions import Fraction
from pathlib import Path
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np

from mpchgg_jax.rl.config import config_to_dict

if TYPE_CHECKING:  # annotations only: rl.train re-exports this module's names
    from mpchgg_jax.rl.train import EpisodeStarts, Trainer, TrainState


class TrainingDiverged(FloatingPointError):
    """A non-finite loss: the run stops, the last good checkpoint is left as it was."""


_COLUMNS = ("cycle", "env_steps", "updates", "wall_s", "env_steps_per_s", "updates_per_s", "train_success",
            "train_final_distance", "train_collision_rate", "train_episode_return", "critic_loss", "actor_loss",
            "q_mean", "target_mean", "eval_success", "eval_final_distance", "eval_collision_rate",
            "eval_episode_return", "eval_collision_free_success")


def read_metrics(path: str | Path) -> list[dict]:
    """The rows of a metrics.jsonl. A torn last line (the writing process was killed mid-line) is
    dropped with a warning; a damaged line before the last raises ValueError naming it."""
    path = Path(path)
    lines = path.read_text().split("\n")
    rows = []
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError as e:
            if i == len(lines) - 1:  # no newline after it: the write was cut short
                warnings.warn(f"{path}: dropped its torn last line ({len(line)} characters; the process "
                              "writing it was interrupted)", stacklevel=2)
                continue
            raise ValueError(f"{path}: line {i + 1} is not a JSON row ({e})") from e
    return rows


TAGS = {"cycle": "train/cycle", "updates": "train/updates", "wall_s": "train/wall_s",
        "env_steps_per_s": "train/env_steps_per_s", "updates_per_s": "train/updates_per_s",
        "train_success": "train/success", "train_final_distance": "train/final_distance",
        "train_collision_rate": "train/collision_rate", "train_episode_return": "train/episode_return",
        "critic_loss": "losses/critic", "actor_loss": "losses/actor", "q_mean": "losses/q_mean",
        "target_mean": "losses/target_mean", "goal_distance": "hgg/goal_distance"}
"""TensorBoard / Weights & Biases tag of each metrics column (the columns of metrics.jsonl keep
their names). Columns not listed go by prefix: ``eval_<x>`` → ``eval/<x>``, ``goal_<x>`` (the goal
hook's, HGG's) → ``hgg/<x>``, ``mpc_<x>`` → ``mpc/<x>``; any other → ``train/<name>``. The step of
every scalar is the run's env steps so far (``env_steps``)."""

_TAG_PREFIXES = (("eval_", "eval/"), ("goal_", "hgg/"), ("mpc_", "mpc/"))


def tag_of(column: str) -> str:
    """The TensorBoard / Weights & Biases tag of a metrics column (see :data:`TAGS`)."""
    if column in TAGS:
        return TAGS[column]
    for prefix, namespace in _TAG_PREFIXES:
        if column.startswith(prefix):
            return namespace + column[len(prefix):]
    return "train/" + column


def tagged_scalars(row: dict) -> dict[str, float]:
    """The scalars of a metrics row under their tags (:func:`tag_of`), ``env_steps`` left out (it
    is their step)."""
    return {tag_of(k): v for k, v in row.items()
            if k != "env_steps" and isinstance(v, (int, float)) and not isinstance(v, bool)}


class RunLog:
    """metrics.jsonl, metrics.csv (rows keyed by cycle) and TensorBoard events (tags of
    :func:`tag_of`, against env steps) in a run folder; with ``wandb`` set, the same scalars in a
    Weights & Biases run of project ``wandb_project`` (its files under WANDB_DIR, else the run folder)."""

    def __init__(self, run_dir: Path, resume_cycle: int | None = None, *, resume_env_steps: int | None = None,
                 wandb: bool = False, wandb_project: str = "mpchgg_jax", wandb_config: dict | None = None):
        from mpchgg_jax.rl.checkpoint import write_atomic

        self.dir = Path(run_dir)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.jsonl = self.dir / "metrics.jsonl"
        self.csv = self.dir / "metrics.csv"
        self.wandb = None
        if wandb:
            self.wandb = _start_wandb(self.dir, wandb_project, wandb_config, resume_cycle is not None)
        rows = []
        if resume_cycle is not None and self.jsonl.exists():
            # Rows past the checkpoint were lost with the killed process' state: drop them.
            rows = [r for r in read_metrics(self.jsonl) if r["cycle"] <= resume_cycle]
        # Rewritten whole and atomically: a kill now leaves the old logs.
        write_atomic(self.jsonl, "".join(json.dumps(r) + "\n" for r in rows))
        text = io.StringIO(newline="")
        w = csv.DictWriter(text, fieldnames=_COLUMNS, restval="", extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
        write_atomic(self.csv, text.getvalue())
        from tensorboardX import SummaryWriter
        # On resume, TensorBoard drops the events written after the checkpoint (steps past its env steps).
        purge = None if resume_cycle is None else int(resume_env_steps or 0) + 1
        self.tb = SummaryWriter(str(self.dir / "tb"), purge_step=purge)

    def write(self, row: dict) -> None:
        with self.jsonl.open("a") as f:
            f.write(json.dumps(row) + "\n")
        with self.csv.open("a", newline="") as f:
            csv.DictWriter(f, fieldnames=_COLUMNS, restval="", extrasaction="ignore").writerow(row)
        step = int(row["env_steps"])
        scalars = tagged_scalars(row)
        for tag, v in scalars.items():
            self.tb.add_scalar(tag, v, step)
        if self.wandb is not None:
            self.wandb.log(scalars, step=step)

    def close(self) -> None:
        self.tb.close()
        if self.wandb is not None:
            self.wandb.finish()
            self.wandb = None


def _start_wandb(run_dir: Path, project: str, config: dict | None, resume: bool):
    """A Weights & Biases run for ``run_dir`` (its id kept in run_dir/wandb_id, so that a resumed
    run continues it); WANDB_MODE (e.g. offline) and WANDB_DIR are wandb's own."""
    import os
    import secrets

    try:
        import wandb
    except ImportError:
        raise ValueError("Weights & Biases logging (--wandb) needs the wandb package: pip install wandb") from None
    from mpchgg_jax.rl.checkpoint import write_atomic

    id_file = run_dir / "wandb_id"
    run_id = id_file.read_text().strip() if resume and id_file.exists() else None
    if run_id is None:
        run_id = secrets.token_hex(8)
        write_atomic(id_file, run_id)
    return wandb.init(project=project, name=run_dir.name, id=run_id, resume="allow", config=config,
                      dir=os.environ.get("WANDB_DIR") or str(run_dir))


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


def _read_json(path: Path) -> dict | None:
    try:
        out = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return out if isinstance(out, dict) else None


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
    start_cycle = int(state.cycle)
    log = None
    if run_dir is not None and main:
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
        log = RunLog(run_dir, resume_cycle=start_cycle if resume else None, resume_env_steps=int(state.env_steps),
                     wandb=cfg.log.wandb, wandb_project=cfg.log.wandb_project, wandb_config=config)

    rows: list[dict] = []
    bar = None
    if progress and main:
        from tqdm.auto import tqdm
        bar = tqdm(total=cfg.num_cycles, initial=start_cycle, unit="cycle", dynamic_ncols=True)
    last = stop_after if stop_after is not None else cfg.num_cycles
    t_run = time.perf_counter()
    if compile_ahead is None:
        compile_ahead = jax.default_backend() != "cpu"
    try:
        if compile_ahead and start_cycle < min(last, cfg.num_cycles):
            _compile_in_parallel(trainer, state)
        for c in range(start_cycle, min(last, cfg.num_cycles)):
            t0 = time.perf_counter()
            starts = trainer.default_starts(state)
            if goal_fn is not None:
                starts = goal_fn(state, starts)
            state, m, _ = trainer.cycle(state, starts)
            jax.block_until_ready(m)
            dt = time.perf_counter() - t0
            cycle_no = c + 1
            if not bool(m.finite):
                where = f"; last good checkpoint in {store.directory}" if store is not None else ""
                raise TrainingDiverged(f"non-finite loss in cycle {cycle_no} (critic {float(m.critic_loss)}, "
                                       f"actor {float(m.actor_loss)}){where}")
            row = {"cycle": cycle_no, "env_steps": int(state.env_steps), "updates": int(state.agent.updates),
                   "wall_s": time.perf_counter() - t_run, "env_steps_per_s": trainer.steps_per_cycle / dt,
                   "updates_per_s": trainer.updates_per_cycle / dt}
            row.update({("train_" + k if not k.startswith(("critic", "actor", "q_", "target")) else k): v
                        for k, v in _scalars("", m).items()})
            row.update({f"goal_{k}": float(v) for k, v in m.goal_info.items() if jnp.ndim(v) == 0})
            if cycle_no % cfg.eval_every == 0 or cycle_no == cfg.num_cycles:
                e = trainer.evaluate(state)
                row.update(_scalars("eval_", e))
                # Best = highest test success; ties go to the higher collision-free success, then to
                # the later checkpoint (measured: on Mixed the first checkpoint at 1.0 (352k steps) gave
                # MPC-HGG 0.93, a later one at 1.0 (616k) 0.99). Compared as exact counts (the
                # fractions are k/N in float32, exact to round back for N < 2**23).
                n = cfg.eval_episodes
                score = (round(row["eval_success"] * n), round(row["eval_collision_free_success"] * n), n)
                if _is_better_or_equal(score, tuple(int(x) for x in jax.device_get(state.best_score))):
                    state = state.replace(best_score=_like(state.best_score, score))
                    if run_dir is not None and main:
                        ckpt.export_policy(run_dir / "best_policy", state.agent.policy, trainer,
                                           {**meta, "cycle": cycle_no, "eval_success": row["eval_success"]})
            rows.append(row)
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
        if run_dir is not None and main and int(state.cycle) == cfg.num_cycles:
            ckpt.export_policy(run_dir / "final_policy", state.agent.policy, trainer,
                               {**meta, "cycle": int(state.cycle)})
    finally:
        if bar is not None:
            bar.close()
        if log is not None:
            log.close()
        if store is not None:
            store.close()
    return state, rows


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

