"""Learner and training configurations (docs/design.md §4): frozen, keyword-only, validated dataclasses.

Every field carries a docstring with its unit; ``tyro`` turns them into ``--help``. Configs are
never mutated; derived values are properties or are computed by :func:`mpchgg_jax.rl.train.make_train`
where they depend on the environment (episode length T) and the number of envs B.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import math
from typing import Annotated, Literal

import tyro

from mpchgg_jax._checks import as_int, integers


def _finite(name: str, value: float) -> None:
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value!r}")


@dataclasses.dataclass(frozen=True, kw_only=True)
class DDPGConfig:
    """DDPG with the paper's multi-objective sparse reward (docs/design.md §3–4)."""

    hidden: tuple[int, ...] = (256, 256, 256)
    """Hidden layer widths of actor and critic (ReLU)."""
    actor_lr: float = 1e-3
    """Adam learning rate of the actor."""
    critic_lr: float = 1e-3
    """Adam learning rate of the critic."""
    gamma: float = 0.98
    """Discount factor per control step, in (0, 1)."""
    polyak: float = 0.95
    """Target-network Polyak factor applied once per ``polyak_span`` updates (the original's 0.95)."""
    polyak_span: int = 20
    """Updates over which ``polyak`` applies; per update the factor is polyak**(1/polyak_span)."""
    action_l2: float = 1.0
    """Weight of the actor's action penalty mean(a²) (actions in units of the max action)."""
    eta: float = -4.0
    """Collision reward η <= −1 (docs/design.md §3); η = −1 reproduces the original's effective reward."""
    clip_obs: float = 200.0
    """Raw observations and goals are clipped to ± this before normalising."""
    norm_clip: float = 5.0
    """Normalised inputs are clipped to ± this."""
    norm_eps: float = 0.01
    """Lower bound on the normaliser's standard deviation."""
    random_eps: float = 0.3
    """Exploration: probability of a uniformly random action."""
    noise_std: float = 0.2
    """Exploration: std of the Gaussian added to the actor's action (units of the max action)."""

    def __post_init__(self):
        integers(self, "polyak_span")
        try:
            hidden = tuple(as_int(h) for h in self.hidden)
        except TypeError:
            raise ValueError(f"hidden widths must be integers, got {self.hidden!r}") from None
        object.__setattr__(self, "hidden", hidden)
        if not self.hidden or min(self.hidden) < 1:
            raise ValueError(f"hidden widths must be >= 1, got {self.hidden!r}")
        for f in ("actor_lr", "critic_lr", "gamma", "polyak", "action_l2", "eta", "clip_obs",
                  "norm_clip", "norm_eps", "random_eps", "noise_std"):
            _finite(f, getattr(self, f))
        if not 0.0 < self.gamma < 1.0:
            raise ValueError(f"gamma must lie in (0, 1), got {self.gamma!r}")
        if not 0.0 <= self.polyak < 1.0:
            raise ValueError(f"polyak must lie in [0, 1), got {self.polyak!r}")
        if self.polyak_span < 1:
            raise ValueError(f"polyak_span must be >= 1, got {self.polyak_span!r}")
        if self.eta > -1.0:
            raise ValueError(f"eta (collision reward) must be <= -1, got {self.eta!r}")
        if self.actor_lr <= 0 or self.critic_lr <= 0:
            raise ValueError(f"learning rates must be > 0, got actor_lr={self.actor_lr!r}, "
                             f"critic_lr={self.critic_lr!r}")
        if self.action_l2 < 0:
            raise ValueError(f"action_l2 must be >= 0, got {self.action_l2!r}")
        if not 0.0 <= self.random_eps <= 1.0:
            raise ValueError(f"random_eps must lie in [0, 1], got {self.random_eps!r}")
        if self.noise_std < 0:
            raise ValueError(f"noise_std must be >= 0, got {self.noise_std!r}")
        if self.clip_obs <= 0 or self.norm_clip <= 0 or self.norm_eps <= 0:
            raise ValueError(f"clip_obs, norm_clip, norm_eps must be > 0, got {self.clip_obs!r}, "
                             f"{self.norm_clip!r}, {self.norm_eps!r}")

    @property
    def polyak_per_update(self) -> float:
        """Target factor per gradient update: polyak**(1/polyak_span)."""
        return self.polyak ** (1.0 / self.polyak_span)

    @property
    def q_min(self) -> float:
        """Lower bound of the target Q, η/(1−γ) (an episode of collisions forever)."""
        return self.eta / (1.0 - self.gamma)


@dataclasses.dataclass(frozen=True, kw_only=True)
class ReplayConfig:
    """The on-device episode buffer and HER relabelling."""

    size: int = 500_000
    """Minimum capacity, transitions (the original: 10k episodes × 50 steps)."""
    min_cycles: int = 20
    """The buffer holds at least this many cycles of B episodes (so it scales with num_envs)."""
    her_ratio: float = 0.8
    """Fraction of sampled transitions whose goal is relabelled with a 'future' achieved goal."""
    priority: Literal["uniform", "energy"] = "uniform"
    """Episode sampling: 'uniform' (HER) or 'energy' (energy-based prioritisation, EBP)."""
    energy_clip: float = 0.5
    """EBP: clip of each transition's energy increase, J/kg."""

    def __post_init__(self):
        integers(self, "size", "min_cycles")
        if self.priority not in ("uniform", "energy"):
            raise ValueError(f"priority must be 'uniform' or 'energy', got {self.priority!r}")
        _finite("energy_clip", self.energy_clip)
        if self.energy_clip <= 0:
            raise ValueError(f"energy_clip must be > 0, got {self.energy_clip!r}")
        if self.size < 1:
            raise ValueError(f"replay size must be >= 1 transition, got {self.size!r}")
        if self.min_cycles < 1:
            raise ValueError(f"min_cycles must be >= 1, got {self.min_cycles!r}")
        if not 0.0 <= self.her_ratio <= 1.0:
            raise ValueError(f"her_ratio must lie in [0, 1], got {self.her_ratio!r}")

    def capacity_episodes(self, num_envs: int, episode_steps: int) -> int:
        """Episodes held: max(size / T, min_cycles · B), rounded up to a multiple of B."""
        episodes = max(-(-self.size // episode_steps), self.min_cycles * num_envs)
        return -(-episodes // num_envs) * num_envs


@dataclasses.dataclass(frozen=True, kw_only=True)
class LogConfig:
    """Where a run's scalars go besides metrics.jsonl/csv and TensorBoard (tb/); how a run is
    shown, never what it computes: a resumed run may change these."""

    wandb: bool = False
    """Also log the scalars to Weights & Biases (same names as TensorBoard's, against env steps);
    needs the wandb package (pip install wandb). WANDB_MODE=offline keeps the run on disk (for a
    later 'wandb sync'); its files go to WANDB_DIR, else into the run folder."""
    wandb_project: str = "mpchgg_jax"
    """The Weights & Biases project of the run."""

    def __post_init__(self):
        if not isinstance(self.wandb_project, str) or not self.wandb_project.strip():
            raise ValueError(f"wandb_project must be a non-empty name, got {self.wandb_project!r}")
        if self.wandb and importlib.util.find_spec("wandb") is None:
            raise ValueError("Weights & Biases logging (wandb=True, --wandb) needs the wandb package: "
                             "pip install wandb")


@dataclasses.dataclass(frozen=True, kw_only=True)
class TrainConfig:
    """One training run: B parallel envs, cycles of one episode each, then gradient updates."""

    ddpg: DDPGConfig = DDPGConfig()
    """Learner settings."""
    replay: ReplayConfig = ReplayConfig()
    """Replay buffer and HER settings."""
    num_envs: int = 16
    """B: parallel environments; one cycle collects one episode on each."""
    batch_size: int = 256
    """Transitions per gradient update."""
    utd: float = 8.0
    """Update-to-data ratio: replayed samples per collected env step (the original ≈ 102);
    updates per cycle = round(utd · B · T / batch_size), at least 1."""
    num_cycles: int = 100
    """Training cycles in the run."""
    warmup_steps: int = 10_000
    """Env steps at the start taken with uniformly random actions (updates still run)."""
    eval_every: int = 10
    """Evaluate the deterministic policy every this many cycles (and after the last)."""
    eval_episodes: int = 100
    """Test episodes per evaluation (N, run in parallel)."""
    checkpoint_every: int = 50
    """Save a full checkpoint every this many cycles (0: only at the end)."""
    update_unroll: int = 1
    """Gradient updates unrolled per iteration of the update loop (lax.scan unroll): more compile
    time, less loop overhead (1.0–1.5× on the shared 2-core CPU at 5: measure before relying on it)."""
    obs_noise_std: float = 0.0
    """Sim-to-real measure: std of Gaussian noise on the observed object position during training
    (the observation layout of docs/design.md §2: entries 3:6 and, consistently, 6:9), m. 0 disables it."""
    log: Annotated[LogConfig, tyro.conf.arg(name="")] = LogConfig()
    """Logging settings (flags without a prefix: --wandb, --wandb-project)."""

    def __post_init__(self):
        integers(self, "num_envs", "batch_size", "num_cycles", "warmup_steps", "eval_every", "eval_episodes",
                 "checkpoint_every", "update_unroll")
        if self.num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {self.num_envs!r}")
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {self.batch_size!r}")
        # A lower bound on the capacity (T is the env's); make_train checks the exact one.
        min_capacity = max(self.replay.size, self.replay.min_cycles * self.num_envs)
        if self.batch_size > min_capacity:
            raise ValueError(f"batch_size {self.batch_size!r} exceeds the replay buffer (replay.size="
                             f"{self.replay.size} transitions, min_cycles·num_envs={min_capacity} episodes)")
        _finite("utd", self.utd)
        if self.utd <= 0:
            raise ValueError(f"utd must be > 0, got {self.utd!r}")
        if self.num_cycles < 1:
            raise ValueError(f"num_cycles must be >= 1, got {self.num_cycles!r}")
        if self.warmup_steps < 0:
            raise ValueError(f"warmup_steps must be >= 0, got {self.warmup_steps!r}")
        if self.eval_every < 1 or self.eval_episodes < 1:
            raise ValueError(f"eval_every and eval_episodes must be >= 1, got {self.eval_every!r}, "
                             f"{self.eval_episodes!r}")
        if self.checkpoint_every < 0:
            raise ValueError(f"checkpoint_every must be >= 0, got {self.checkpoint_every!r}")
        if self.update_unroll < 1:
            raise ValueError(f"update_unroll must be >= 1, got {self.update_unroll!r}")
        _finite("obs_noise_std", self.obs_noise_std)
        if self.obs_noise_std < 0:
            raise ValueError(f"obs_noise_std must be >= 0, got {self.obs_noise_std!r}")

    def updates_per_cycle(self, episode_steps: int) -> int:
        """Gradient updates per cycle for episodes of ``episode_steps`` control steps."""
        return max(1, round(self.utd * self.num_envs * episode_steps / self.batch_size))

    def replace(self, **overrides) -> TrainConfig:
        return dataclasses.replace(self, **overrides)


def config_to_dict(cfg) -> dict:
    """A JSON-ready dict of a (nested) config dataclass."""
    return dataclasses.asdict(cfg)


def dataclass_from_dict(cls, d: dict):
    """Inverse of ``dataclasses.asdict`` for a (nested) config dataclass ``cls``: nested dataclasses
    rebuilt, lists back to tuples, strings back to paths. A missing field keeps its default; an
    unknown one is a TypeError naming it."""
    import typing
    from pathlib import Path
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - names)
    if unknown:
        raise TypeError(f"{cls.__name__} has no fields {unknown}")
    kwargs = {}
    for name, v in d.items():
        hint = hints[name]
        if dataclasses.is_dataclass(hint):
            v = dataclass_from_dict(hint, v)
        elif hint is Path:
            v = Path(v)
        elif typing.get_origin(hint) is tuple:
            v = tuple(v)
        kwargs[name] = v
    return cls(**kwargs)


def config_from_dict(d: dict) -> TrainConfig:
    """Inverse of :func:`config_to_dict` for :class:`TrainConfig`."""
    return dataclass_from_dict(TrainConfig, d)
