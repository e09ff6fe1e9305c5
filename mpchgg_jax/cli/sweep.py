"""Hyperparameter sweeps: every setting × seed of a shape group trained as one jit(vmap(run)).

    mpchgg sweep --grid ddpg.gamma=0.95,0.98 ddpg.eta=-1,-4 --seeds 3
    mpchgg sweep --random ddpg.actor_lr=log:1e-4:1e-2 ddpg.gamma=uniform:0.9:0.99 \\
        --num-samples 8 --seeds 2 --out sweeps/lr
    mpchgg sweep --grid ddpg.hidden=32x32,64x64 ddpg.critic_lr=1e-3,3e-4   # 2 groups

Keys are dotted TrainConfig fields (``ddpg.gamma``, ``replay.her_ratio``, ``num_envs``) or
``env.<TaskSpec field>`` (e.g. ``env.episode_steps``). The vmapped ones (mpchgg_jax.sweeps.learner.VMAPPED)
share a compile; every other combination is its own compiled group. Unknown keys and values of
the wrong type stop the sweep before anything compiles.

The output folder holds groups/<id>.json (written as each group finishes: a restarted sweep skips
them; the id keys on every setting, the seeds, the task, its physics and its task spec, so a rerun
with other ones computes its own groups), results.json (every trial and the per-setting summary), table.md and the plots
final_success.png (mean ± std per setting) and curves.png (test success per setting over cycles).
A group that raises is recorded as failed and the sweep goes on; a diverged run is marked as such.

Backends: ``--backend local`` (default, needs nothing) runs the groups one after another in this
process; ``--backend ray`` runs each group (or each chunk of ``--settings-per-trial`` settings) as
a Ray Tune trial, spread over a local Ray instance or an existing cluster (``--ray-address``);
install it with ``pip install -e ".[sweep]"``. Both keep the same groups/ files, so a sweep
started on one backend can be finished on the other::

    mpchgg sweep --backend ray --grid ddpg.hidden=32x32,64x64 ddpg.gamma=0.95,0.98
    mpchgg sweep --backend ray --ray-address auto --ray-gpus-per-trial 1 \\
        --task Push --grid ddpg.critic_lr=1e-3,3e-4 --seeds 4 --settings-per-trial 1
"""

from __future__ import annotations

import tyro

from mpchgg_jax.cli._checks import failed_groups_status
from mpchgg_jax.sweeps import learner as sw  # noqa: F401  (the machinery, for callers of this module)
from mpchgg_jax.sweeps.runner import SweepConfig, run_sweep, settings_of  # noqa: F401  (settings_of: tests)

Args = SweepConfig  # the command line's settings are the sweep's


def main(argv=None) -> dict:
    """The sweep; returns the results (failed groups included: see :func:`exit_status`)."""
    args = tyro.cli(Args, args=argv, description=__doc__)
    from mpchgg_jax.runtime.compile_cache import enable as enable_compile_cache
    enable_compile_cache()
    return run_sweep(args, log=lambda line: print(line, flush=True))


def exit_status(results: dict) -> int:
    """1 when a group failed (see :func:`mpchgg_jax.cli._checks.failed_groups_status`), else 0."""
    failed = results.get("failed_groups") or []
    return failed_groups_status(failed, len(results["groups"]) + len(failed),
                                "; errors in results.json, and a rerun with the same --out retries only them")


def run(argv: list[str] | None = None) -> int:
    """The command line on ``argv`` (default: ``sys.argv[1:]``); returns its exit status."""
    return exit_status(main(argv))
