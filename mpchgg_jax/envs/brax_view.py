"""A Brax / MuJoCo Playground view of every task, so their training code runs on these envs.

:class:`BraxView` wraps an env of :func:`mpchgg_jax.make_env` (or the point env) in the
interface of Brax's ``brax.envs.Env`` and Playground's ``MjxEnv``: ``reset(rng) -> State``,
``step(state, action) -> State``, ``observation_size``, ``action_size``, ``backend``. Its
:class:`State` has Brax's fields ``(pipeline_state, obs, reward, done, metrics, info)``:

- ``pipeline_state``: the wrapped env's own state (physics data, step count, obstacles, goal).
- ``obs``: chosen by ``obs_mode``:
  ``"flat"``: one vector, the observation then the desired goal, ``(obs_dim + 3,)`` f32;
  ``observation_size`` is that int. ``"goal_dict"``: ``{"observation", "achieved_goal",
  "desired_goal"}`` (the goal-conditioned layout HER code reads). ``"playground_dict"``:
  ``{"state": <the flat vector>}``, Playground's dict layout, which Brax PPO's dict-observation
  networks read through their ``"state"`` key. For the two dict modes ``observation_size`` is a
  dict of shape tuples, as Playground reports it.
- ``reward``: () f32, the task's reward (unchanged). ``done``: () f32, 1.0 when the episode ended.
  The tasks have no terminal states: an episode ends only at its time limit, so every ``done`` is
  also a truncation, and ``info["truncation"]`` is 1.0 there (Brax's SAC drops those transitions
  from its critic loss, PPO does not bootstrap through them).
- ``metrics``: () f32 per step, ``is_success``, ``collision``, ``object_lost``, ``distance`` (m,
  object to goal). Brax sums them over an episode (``eval/episode_collision`` is the number of
  colliding steps).
- ``info``: ``truncation`` () f32, ``nonfinite_action`` () bool.

Auto-reset. Brax's ``AutoResetWrapper`` (what its ``train`` functions apply unless told otherwise)
returns a finished lane to the episode's cached first state, so every later episode of that lane
would have the same goal and the same obstacle motion. :class:`ResamplingAutoReset` instead
resets a finished lane from a fresh key: it carries ``info["reset_key"]``, splits it every step,
and starts the next episode from one half, so each episode draws a new goal, start and obstacle
phases. It also keeps what Brax's ``EpisodeWrapper`` provides (``info["steps"]``,
``info["truncation"]``, ``info["episode_done"]``, ``info["episode_metrics"]`` with
``sum_reward`` and ``length``) and the finished episode's last observation,
``info["terminal_obs"]`` (same structure as ``obs``; equal to ``obs`` on steps that did not end an
episode). Pass :func:`wrap_for_training` as ``wrap_env_fn`` to Brax's trainers::

    from brax.training.agents.sac import train as sac
    from mpchgg_jax.envs import BraxView, wrap_for_training
    env = BraxView(mpchgg_jax.make_env("Push"))
    make_policy, params, metrics = sac.train(env, num_timesteps=..., episode_length=env.episode_length,
                                             wrap_env_fn=wrap_for_training, ...)

Installing Brax: ``pip install ".[brax]"`` (brax 0.14.2 installs beside this package's jax,
mujoco and mujoco-mjx pins). Brax 0.14.2's trainers call ``jax.device_put_replicated``, which
jax 0.10 removed; call :func:`ensure_jax_compat_for_brax` once before training to define it (it
does nothing where jax still has it).

Everything here is unbatched and pure (vmap outside); nothing imports Brax.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from mpchgg_jax.envs.reward import goal_distance

OBS_MODES = ("flat", "goal_dict", "playground_dict")


@struct.dataclass
class State:
    """Brax's env state layout (``brax.envs.State``, Playground's ``State`` with ``data`` here
    named ``pipeline_state``)."""

    pipeline_state: Any  # the wrapped env's state
    obs: Any  # (obs_dim + 3,) f32, or a dict of f32 arrays (see ``obs_mode``)
    reward: jax.Array  # () f32
    done: jax.Array  # () f32: 1.0 when this step ended the episode
    metrics: dict = struct.field(default_factory=dict)  # name -> () f32
    info: dict = struct.field(default_factory=dict)  # name -> fixed-shape array (or dict of them)


def _f32(x) -> jax.Array:
    return jnp.asarray(x, jnp.float32)


class BraxView:
    """An env in Brax's / Playground's env interface (unbatched; vmap outside).

    Args:
      env: an env of :func:`mpchgg_jax.make_env` or the point env (``reset(key)``,
        ``step(state, action)``, a goal observation with ``observation``, ``achieved_goal``,
        ``desired_goal``).
      obs_mode: ``"flat"`` (default), ``"goal_dict"`` or ``"playground_dict"`` (see the module
        docstring).
    """

    def __init__(self, env, *, obs_mode: str = "flat"):
        if obs_mode not in OBS_MODES:
            raise ValueError(f"obs_mode must be one of {OBS_MODES}, got {obs_mode!r}")
        self.env = env
        self.obs_mode = obs_mode

    # Sizes, as Brax and Playground report them ----------------------------------------------
    @property
    def observation_size(self):
        """An int for ``"flat"``; for the dict modes a dict of shape tuples."""
        goal = self.env.goal_size
        flat = self.env.observation_size + goal
        if self.obs_mode == "flat":
            return flat
        if self.obs_mode == "goal_dict":
            return {"observation": (self.env.observation_size,), "achieved_goal": (goal,),
                    "desired_goal": (goal,)}
        return {"state": (flat,)}

    @property
    def action_size(self) -> int:
        return self.env.action_size

    @property
    def backend(self) -> str:
        """The physics that steps the env: ``"mjx"``, ``"native"`` (C MuJoCo), or ``"kinematic"``
        (the point env)."""
        return getattr(self.env, "physics_name", "kinematic")

    @property
    def episode_length(self) -> int:
        """Control steps per episode (pass it as Brax's ``episode_length``)."""
        return self.env.spec.episode_steps

    @property
    def dt(self) -> float:
        """Seconds per control step."""
        return self.env.spec.control_dt

    @property
    def unwrapped(self) -> BraxView:
        return self

    # API -----------------------------------------------------------------------------------
    def _obs(self, goal_obs):
        if self.obs_mode == "goal_dict":
            return {"observation": goal_obs.observation, "achieved_goal": goal_obs.achieved_goal,
                    "desired_goal": goal_obs.desired_goal}
        flat = jnp.concatenate([goal_obs.observation, goal_obs.desired_goal])
        return flat if self.obs_mode == "flat" else {"state": flat}

    def _view(self, inner) -> State:
        o, i = inner.obs, inner.info
        metrics = {"is_success": _f32(i.is_success), "collision": _f32(i.collision),
                   "object_lost": _f32(i.object_lost),
                   "distance": _f32(goal_distance(o.achieved_goal, o.desired_goal))}
        ended = inner.done | inner.truncated
        info = {"truncation": _f32(inner.truncated & ended), "nonfinite_action": i.nonfinite_action}
        return State(pipeline_state=inner, obs=self._obs(o), reward=_f32(inner.reward), done=_f32(ended),
                     metrics=metrics, info=info)

    def reset(self, rng: jax.Array) -> State:
        """A new episode: a goal, a start and obstacle phases drawn from ``rng``."""
        return self._view(self.env.reset(rng))

    def step(self, state: State, action: jax.Array) -> State:
        """One control step; ``action`` (action_size,) in [-1, 1] (delta mode)."""
        stepped = self._view(self.env.step(state.pipeline_state, action))
        # Keep the keys that outer wrappers put in info (Brax's mutate the dict in place).
        return stepped.replace(info={**state.info, **stepped.info})


def _select(pred: jax.Array, on_true, on_false):
    """``on_true`` where ``pred`` (a () bool), else ``on_false``, leaf by leaf (any dtypes, keys
    included)."""
    return jax.lax.cond(pred, lambda: on_true, lambda: on_false)


class _Wrapper:
    """A wrapper of a view: attributes it does not define are the wrapped env's (``self.env``)."""

    def __getattr__(self, name):
        if name.startswith("__"):
            raise AttributeError(name)
        return getattr(self.env, name)

    @property
    def unwrapped(self):
        return self.env.unwrapped


class ResamplingAutoReset(_Wrapper):
    """Episodes of ``episode_length`` steps, each restarted from a fresh key (unbatched).

    Args:
      env: a :class:`BraxView` (or anything with its interface).
      episode_length: control steps per episode; default the env's own ``episode_length``.
        An episode also ends when the wrapped env reports ``done``.
      action_repeat: env steps per call of ``step`` (rewards summed, as Brax's EpisodeWrapper).
    """

    def __init__(self, env, episode_length: int | None = None, action_repeat: int = 1):
        episode_length = env.episode_length if episode_length is None else episode_length
        if int(episode_length) != episode_length or episode_length < 1:
            raise ValueError(f"episode_length must be a positive integer, got {episode_length!r}")
        if int(action_repeat) != action_repeat or action_repeat < 1:
            raise ValueError(f"action_repeat must be a positive integer, got {action_repeat!r}")
        self.env = env
        self.episode_length = int(episode_length)
        self.action_repeat = int(action_repeat)

    def _start(self, state: State, reset_key: jax.Array) -> State:
        zero = jnp.zeros((), jnp.float32)
        episode_metrics = {"sum_reward": zero, "length": zero, **{k: zero for k in state.metrics}}
        info = {**state.info, "steps": zero, "truncation": zero, "episode_done": zero,
                "episode_metrics": episode_metrics, "terminal_obs": state.obs, "reset_key": reset_key}
        return state.replace(info=info)

    def reset(self, rng: jax.Array) -> State:
        key_reset, key_env = jax.random.split(rng)
        return self._start(self.env.reset(key_env), key_reset)

    def step(self, state: State, action: jax.Array) -> State:
        info = state.info
        key_reset, key_fresh = jax.random.split(info["reset_key"])
        # A lane whose previous step ended an episode starts its counters again (its state was
        # already reset then).
        prev_done = info["episode_done"]
        keep = 1.0 - prev_done
        state = state.replace(done=jnp.zeros_like(state.done))

        stepped, ended, reward = state, jnp.zeros((), bool), jnp.zeros((), jnp.float32)
        for _ in range(self.action_repeat):  # a few steps at most: unrolled
            stepped = self.env.step(stepped, action)
            ended, reward = ended | (stepped.done > 0), reward + stepped.reward
        steps = info["steps"] * keep + self.action_repeat
        timed_out = steps >= self.episode_length
        done = ended | timed_out
        # Every end is a time limit (the tasks have no terminal states), so it is a truncation
        # unless the wrapped env said otherwise.
        truncation = jnp.where(timed_out, 1.0, stepped.info["truncation"]) * done

        episode = {k: v * keep for k, v in info["episode_metrics"].items()}
        episode["sum_reward"] = episode["sum_reward"] + reward
        episode["length"] = episode["length"] + self.action_repeat
        for k, v in stepped.metrics.items():
            if k != "reward" and k in episode:
                episode[k] = episode[k] + v

        fresh = self.env.reset(key_fresh)
        pipeline_state, obs = _select(done, (fresh.pipeline_state, fresh.obs), (stepped.pipeline_state, stepped.obs))
        new_info = {**stepped.info, "steps": steps, "truncation": _f32(truncation),
                    "episode_done": _f32(done), "episode_metrics": episode,
                    "terminal_obs": stepped.obs, "reset_key": key_reset}
        # The step's reward, done and metrics belong to the episode that just ended; the physics
        # and the observation come from the next one.
        return stepped.replace(pipeline_state=pipeline_state, obs=obs, reward=reward,
                               done=_f32(done), info=new_info)


class VmapView(_Wrapper):
    """A batch of envs: ``reset(rngs (B, ...))`` and ``step(states, actions (B, A))`` (Brax's
    VmapWrapper, without importing Brax)."""

    def __init__(self, env, batch_size: int | None = None):
        self.env = env
        self.batch_size = batch_size

    def reset(self, rng: jax.Array) -> State:
        if self.batch_size is not None:
            rng = jax.random.split(rng, self.batch_size)
        return jax.vmap(self.env.reset)(rng)

    def step(self, state: State, action: jax.Array) -> State:
        return jax.vmap(self.env.step)(state, action)


def wrap_for_training(env, episode_length: int | None = None, action_repeat: int = 1,
                      randomization_fn=None) -> VmapView:
    """Brax's training wrapping (vmap, episodes, auto-reset) with goals and obstacles resampled
    at every reset; pass it as ``wrap_env_fn`` to Brax's ``ppo.train`` / ``sac.train``.

    ``randomization_fn`` (domain randomisation of a Brax system) is not supported: it must be None.
    """
    if randomization_fn is not None:
        raise ValueError(f"randomization_fn is not supported by these envs, got {randomization_fn!r}")
    return VmapView(ResamplingAutoReset(env, episode_length, action_repeat))


def ensure_jax_compat_for_brax() -> bool:
    """Define ``jax.device_put_replicated`` (removed in jax 0.10, still called by brax 0.14.2's
    trainers) where it is missing; True if it was defined here.

    The replacement stacks one copy per device and shards it over a one-axis mesh named ``"i"``,
    the axis name Brax's trainers give ``pmap``, so its arrays and the trainers' pmapped ones agree.
    """
    try:
        jax.device_put_replicated  # noqa: B018  (whether this JAX still has it)
        return False
    except AttributeError:
        pass

    def device_put_replicated(x, devices):
        mesh = jax.sharding.Mesh(np.asarray(devices), ("i",))
        sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("i"))
        return jax.tree_util.tree_map(lambda a: jax.device_put(jnp.stack([jnp.asarray(a)] * len(devices)), sharding), x)

    jax.device_put_replicated = device_put_replicated
    return True


__all__ = ["BraxView", "State", "ResamplingAutoReset", "VmapView", "wrap_for_training", "OBS_MODES",
           "ensure_jax_compat_for_brax"]
