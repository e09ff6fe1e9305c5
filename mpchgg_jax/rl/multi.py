"""Several runs of one trainer in one compiled program: the cycle and the test evaluation vmapped
over a leading run axis (seeds, and the learner settings a sweep may vary per run, such as η).

Why: on one GPU, runs as separate processes time-share the card (six planner trainings at once on
an H100 took about 50 s a cycle, against 4.5 s for one alone); vmapped, they are one program whose
kernels carry R times the work. Each run keeps its own folder, written exactly as
:func:`mpchgg_jax.rl.loop.train` writes a one-run folder (logs, checkpoints, best and final policy),
so any one of them can be read, evaluated or resumed on its own.

    trainer = make_train(env, cfg, goal_hook=hook)
    states, rows = train_many(trainer, [jax.random.PRNGKey(s) for s in (0, 1, 2)],
                              run_dirs=[out / f"run-s{s}" for s in (0, 1, 2)])

Every run must be at the same cycle (a fresh start, or checkpoints of one multi-run call). The
native C physics does not vmap: the env must be MJX or the point env.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np

from mpchgg_jax.rl.loop import _cycle_row, _keep_best, _progress_bar, _start_run

if TYPE_CHECKING:
    from mpchgg_jax.rl.train import Trainer, TrainState


def stack(states: list) -> object:
    """The pytrees ``states`` stacked along a new leading run axis."""
    return jax.tree.map(lambda *xs: jnp.stack(xs), *states)


def index(tree, i: int):
    """Run ``i`` of a stacked pytree."""
    return jax.tree.map(lambda x: x[i], tree)


def train_many(trainer: Trainer, keys: list[jax.Array], *, run_dirs: list[str | Path | None],
               hypers: list | None = None, resume: bool = False, overwrite: bool = False,
               progress: bool = True, stop_after: int | None = None, metas: list[dict] | None = None,
               settings: list[dict | None] | None = None) -> tuple[TrainState, list[list[dict]]]:
    """Run R runs of ``trainer`` together for ``cfg.num_cycles`` cycles (one compiled cycle and one
    compiled test evaluation for all of them), each with its logs, checkpoints and policies in its
    own ``run_dirs[i]`` (None: in memory).

    Args: ``keys`` the runs' PRNG keys (ignored on ``resume``); ``hypers`` each run's
    :class:`~mpchgg_jax.rl.ddpg.DDPGHyper` (default: the config's); ``metas`` / ``settings`` per run,
    as :func:`mpchgg_jax.rl.loop.train` takes them; the other arguments as there, for every run.

    Returns: the final stacked state (leading axis R) and each run's logged rows.
    Raises: ValueError for runs of different lengths, a folder holding another run, or runs
    resumed at different cycles; TrainingDiverged naming the run whose loss became non-finite.
    """
    n = len(keys)
    if n < 1 or len(run_dirs) != n or any(len(x) != n for x in (hypers, metas, settings) if x is not None):
        raise ValueError(f"train_many: {n} keys need as many run_dirs (and hypers, metas, settings), "
                         f"got {len(run_dirs)}")
    metas = [dict(m or {}) for m in (metas or [{}] * n)]
    for m in metas:
        m.setdefault("env", _env_name(trainer))
    run_dirs = [Path(d) if d is not None else None for d in run_dirs]
    if len({d for d in run_dirs if d is not None}) < sum(d is not None for d in run_dirs):
        raise ValueError("train_many: two runs share a run folder")
    if resume:
        _check_same_cycle(trainer, run_dirs)
    opened, states = [], []
    try:
        for i in range(n):
            state = None
            if not resume:
                state = trainer.init(keys[i]) if hypers is None else trainer.init(keys[i], hypers[i])
            store, state, log = _start_run(trainer, keys[i], run_dirs[i], state, resume=resume, overwrite=overwrite,
                                           settings=(settings or [None] * n)[i], meta=metas[i], main=True)
            opened.append((store, log))
            states.append(state)
        state = stack(states)
        del states
        return _loop(trainer, state, int(jax.device_get(state.cycle)[0]), opened, run_dirs, metas, progress,
                     stop_after)
    finally:
        for store, log in opened:
            for part in (log, store):
                if part is not None:
                    part.close()


def _loop(trainer: Trainer, state, start_cycle: int, opened: list, run_dirs: list, metas: list, progress: bool,
          stop_after: int | None):
    from mpchgg_jax.rl import checkpoint as ckpt

    cfg = trainer.cfg
    n = len(opened)
    cycle = jax.jit(jax.vmap(trainer.cycle), donate_argnums=0)
    evaluate = jax.jit(jax.vmap(trainer.evaluate))
    starts_of = jax.jit(jax.vmap(trainer.default_starts))
    rows: list[list[dict]] = [[] for _ in range(n)]
    last = min(stop_after if stop_after is not None else cfg.num_cycles, cfg.num_cycles)
    bar = _progress_bar(cfg.num_cycles, start_cycle) if progress else None
    t_run = time.perf_counter()
    try:
        for cycle_no in range(start_cycle + 1, last + 1):
            t0 = time.perf_counter()
            state, m, _ = cycle(state, starts_of(state))
            m, env_steps, updates = jax.device_get((m, state.env_steps, state.agent.updates))
            dt = time.perf_counter() - t0
            new = []
            for i, (store, _) in enumerate(opened):
                try:
                    new.append(_cycle_row(trainer, index(m, i), cycle_no, env_steps=int(index(env_steps, i)),
                                          updates=int(updates[i]), dt=dt, t_run=t_run, store=store))
                except FloatingPointError as e:
                    raise type(e)(f"run {i} ({run_dirs[i] or 'in memory'}): {e}") from None
            if cycle_no % cfg.eval_every == 0 or cycle_no == cfg.num_cycles:
                e = jax.device_get(evaluate(state))
                best = np.array(jax.device_get(state.best_score))
                for i, row in enumerate(new):
                    score = _keep_best(trainer, index(e, i), best[i], row, cycle_no, run_dirs[i], metas[i],
                                       lambda i=i: index(state.agent.policy, i))
                    if score is not None:
                        best[i] = score
                state = state.replace(best_score=jnp.asarray(best, jnp.int32))
            save = (cfg.checkpoint_every > 0 and cycle_no % cfg.checkpoint_every == 0) or cycle_no == cfg.num_cycles
            for i, ((store, log), row) in enumerate(zip(opened, new, strict=True)):
                rows[i].append(row)
                if log is not None:
                    log.write(row)
                if store is not None and save:
                    store.save(index(state, i))
            if bar is not None:
                bar.set_postfix({"sps": f"{n * trainer.steps_per_cycle / dt:.0f}",
                                 "succ": "/".join(f"{r['train_success']:.2f}" for r in new)})
                bar.update(1)
        if int(jax.device_get(state.cycle)[0]) == cfg.num_cycles:
            for i, d in enumerate(run_dirs):
                if d is not None:
                    ckpt.export_policy(d / "final_policy", index(state.agent.policy, i), trainer,
                                       {**metas[i], "cycle": cfg.num_cycles})
    finally:
        if bar is not None:
            bar.close()
    return state, rows


def _check_same_cycle(trainer: Trainer, run_dirs: list[Path | None]) -> None:
    """ValueError, before any folder is touched, unless every run's latest checkpoint is at one cycle."""
    from mpchgg_jax.rl import checkpoint as ckpt

    if any(d is None for d in run_dirs):
        raise ValueError("resume needs every run's folder")
    latest = {}
    for d in run_dirs:
        probe = ckpt.CheckpointStore(d / "checkpoints", trainer)
        try:
            latest[d] = max(probe.steps(), default=None)
        finally:
            probe.close()
    if len(set(latest.values())) > 1:
        at = ", ".join(f"{d.name}: {c}" for d, c in latest.items())
        raise ValueError(f"the runs' latest checkpoints are at different cycles ({at}); bring them to one cycle "
                         "by resuming each alone first")


def _env_name(trainer: Trainer) -> str:
    from mpchgg_jax.rl import checkpoint as ckpt
    return ckpt.env_name(trainer.env)
