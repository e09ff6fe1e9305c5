"""A training run's logs: metrics.jsonl and metrics.csv (one row per cycle), TensorBoard events
and, optionally, a Weights & Biases run, each scalar under its tag (:data:`TAGS`).

:class:`RunLog` writes them for the host loop (:func:`mpchgg_jax.rl.loop.train`), which also
re-exports these names; :func:`read_metrics` reads a metrics.jsonl back.
"""

from __future__ import annotations

import csv
import io
import json
import warnings
from pathlib import Path

_COLUMNS = ("cycle", "env_steps", "updates", "wall_s", "env_steps_per_s", "updates_per_s", "train_success",
            "train_final_distance", "train_collision_rate", "train_episode_return", "critic_loss", "actor_loss",
            "q_mean", "target_mean", "eval_success", "eval_final_distance", "eval_collision_rate",
            "eval_episode_return", "eval_collision_free_success")


def read_json_object(path: Path) -> dict | None:
    """The JSON object in ``path``, or None where the file is missing, unreadable, not JSON or not an
    object (a run folder's config.json, a policy export's pending policy.json.tmp)."""
    try:
        out = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return out if isinstance(out, dict) else None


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
