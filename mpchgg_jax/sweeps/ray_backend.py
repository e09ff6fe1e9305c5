"""A sweep backend on Ray Tune: each trial is one compiled group (or a chunk of one), trials spread
over a Ray cluster.

Optional: ``pip install -e .[sweep]`` brings ``ray[tune]``; nothing else in the package imports Ray,
and the local backend (``mpchgg sweep --backend local``, the default) needs none of it.

The backend knows nothing about training: it runs ``fn(payload)`` for every payload in a Ray
worker and hands each JSON result back to the driver as the trial finishes::

    run_trials(payloads, fn, on_done=lambda i, result, error: ...)

``fn`` and the payloads are pickled to the workers, so ``fn`` must be importable there (a function
of the installed package, as ``mpchgg_jax.sweeps.learner.execute_trial``). A trial that raises is reported
with ``error`` set and the others go on (Tune marks it ERROR). What is finished is the caller's
business (the sweep CLI keeps one file per group and submits only the missing ones), so a
restarted sweep does not depend on Tune's own experiment state and works the same on a cluster
whose workers share no disk with the driver: results travel back through Ray, not through files.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

_INSTALL_HINT = 'the ray backend needs Ray Tune: pip install -e ".[sweep]" (or pip install "ray[tune]")'


def available() -> bool:
    """Whether ``ray.tune`` can be imported here."""
    try:
        import ray.tune  # noqa: F401  (only whether it is installed)
    except ImportError:
        return False
    return True


def _error_text(error: BaseException | None) -> str:
    """One line 'Type: message' of a trial's error.

    Ray hands back a wrapper (RayTaskError / TuneError) whose text is the remote traceback; the
    worker's own exception is its ``cause`` when Ray could rebuild it, else the traceback's last line.
    """
    if error is None:
        return "trial failed (no error recorded)"
    cause = getattr(error, "cause", None)
    if isinstance(cause, BaseException):
        first = (str(cause).strip().splitlines() or [""])[0]
        return f"{type(cause).__name__}: {first}"
    lines = [ln.strip() for ln in str(error).splitlines() if ln.strip()]
    return lines[-1] if lines else type(error).__name__


def _trainable(config: dict, *, payloads: Sequence[Any], fn: Callable[[Any], dict], gpu_share: bool) -> None:
    from ray import tune
    if gpu_share:
        # Trials sharing a GPU: JAX must not grab 75 % of its memory in each worker. Each Tune
        # trial is a fresh actor process, so this is set before JAX touches a device there.
        os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
    index = int(config["trial"])
    t0 = time.perf_counter()
    result = fn(payloads[index])
    tune.report({"trial": index, "payload": json.dumps(result), "trial_wall_s": time.perf_counter() - t0})


def run_trials(payloads: Sequence[Any], fn: Callable[[Any], dict], *,
               on_done: Callable[[int, dict | None, str | None], None],
               address: str | None = None, num_cpus: int | None = None,
               cpus_per_trial: float = 1.0, gpus_per_trial: float = 0.0,
               storage_path: str | Path | None = None, name: str | None = None,
               ship_code: bool | None = None, max_failures: int = 0,
               log: Callable[[str], None] = print) -> None:
    """Run ``fn(payloads[i])`` as Tune trials; call ``on_done(i, result, error)`` in the driver for each.

    Args:
      payloads: one picklable payload per trial.
      fn: payload -> JSON-serialisable dict, run in a Ray worker (importable there).
      on_done: called once per trial, as it finishes (result, None) or fails (None, 'Type: message').
      address: an existing cluster ('auto', 'ray://host:10001', 'host:6379'); None starts a local
        instance with ``num_cpus`` (all cores if None). An already initialised Ray is used as it is.
      cpus_per_trial, gpus_per_trial: Tune resources of one trial (fractional GPUs share a card).
      storage_path: where Tune keeps its experiment folder (absolute; default ~/ray_results).
      name: the Tune experiment name (default: a timestamp).
      ship_code: upload this package to the cluster's workers (runtime_env py_modules); default
        True for a remote ``address``, False for a local instance (the workers share this Python).
      max_failures: times Tune runs a trial again after it failed (its worker died, its node was
        lost, it raised) before reporting it failed; each run starts the trial afresh.
    """
    if not payloads:
        return
    if max_failures < 0:
        raise ValueError(f"max_failures must be >= 0, got {max_failures!r}")
    try:
        import ray
        from ray import tune
    except ImportError as e:
        raise ImportError(_INSTALL_HINT) from e

    started = _start_ray(address, num_cpus, ship_code)
    resources = ray.cluster_resources()
    log(f"ray: {len(payloads)} trial(s) on a cluster with {resources.get('CPU', 0):g} CPU, "
        f"{resources.get('GPU', 0):g} GPU; {cpus_per_trial:g} CPU + {gpus_per_trial:g} GPU per trial"
        + (f"; a failed trial is retried up to {max_failures} time(s)" if max_failures else ""))

    reported: set[int] = set()

    class _Collect(tune.Callback):
        """Hands each finished trial's result to ``on_done`` at once (a killed driver keeps what finished)."""

        def on_trial_result(self, iteration, trials, trial, result, **info):
            if "payload" in result and int(result["trial"]) not in reported:
                i = int(result["trial"])
                reported.add(i)
                on_done(i, json.loads(result["payload"]), None)

    trainable = tune.with_resources(
        tune.with_parameters(_trainable, payloads=list(payloads), fn=fn, gpu_share=0 < gpus_per_trial < 1),
        {"cpu": cpus_per_trial, "gpu": gpus_per_trial})
    run_config = tune.RunConfig(
        name=name or time.strftime("sweep-%Y%m%d-%H%M%S"),
        storage_path=None if storage_path is None else str(Path(storage_path).absolute()),
        failure_config=tune.FailureConfig(max_failures=max_failures, fail_fast=False),
        callbacks=[_Collect()], verbose=0)
    tuner = tune.Tuner(trainable, param_space={"trial": tune.grid_search(list(range(len(payloads))))},
                       tune_config=tune.TuneConfig(reuse_actors=False), run_config=run_config)
    try:
        _report_the_rest(tuner.fit(), len(payloads), reported, on_done)
    finally:
        if started:
            ray.shutdown()


def _start_ray(address: str | None, num_cpus: int | None, ship_code: bool | None) -> bool:
    """Connect to the cluster at ``address`` (None: start a local instance) unless Ray is initialised
    already; returns whether it was started here (and is to be shut down here)."""
    import ray

    if ray.is_initialized():
        return False
    kw: dict[str, Any] = {"include_dashboard": False, "log_to_driver": True}
    if ship_code is None:
        ship_code = address is not None
    if ship_code:
        import mpchgg_jax
        kw["runtime_env"] = {"py_modules": [str(Path(mpchgg_jax.__file__).parent)]}
    if address is None:
        kw["num_cpus"] = num_cpus
    ray.init(address=address, **kw)
    return True


def _report_the_rest(grid, n: int, reported: set[int], on_done: Callable[[int, dict | None, str | None], None]) -> None:
    """Call ``on_done`` for each of the ``n`` trials not ``reported`` yet: with its result from Tune's
    result ``grid``, its error, or as never run."""
    for result in grid:
        i = int(result.config["trial"])
        if i in reported:
            continue
        if result.error is None and result.metrics and "payload" in result.metrics:
            on_done(i, json.loads(result.metrics["payload"]), None)
        else:
            on_done(i, None, _error_text(result.error))
        reported.add(i)
    for i in range(n):
        if i not in reported:
            on_done(i, None, "trial never ran (cancelled or lost)")
