"""Environment wrappers."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from mpchgg_jax.envs.env import Env, State


class AutoReset:
    """Evaluation wrapper: when an episode ends, start a new one in the same step.

    The new episode draws a fresh goal and fresh obstacle parameters from the state's key (not a
    cached first state), and the finished episode's last observation and achieved goal stay in
    ``state.extras``: ``terminal_observation`` (obs_dim,), ``terminal_achieved_goal`` (3,),
    ``terminal_desired_goal`` (3,), ``episode_done`` () bool (this step ended an episode),
    ``episode_success`` () bool (the terminal state reached the goal).
    """

    def __init__(self, env: Env):
        self.env = env

    def __getattr__(self, name):
        return getattr(self.env, name)

    def _extras(self, state: State, done: jax.Array, success: jax.Array) -> dict:
        return {"terminal_observation": state.obs.observation,
                "terminal_achieved_goal": state.obs.achieved_goal,
                "terminal_desired_goal": state.obs.desired_goal,
                "episode_done": done, "episode_success": success}

    def reset(self, key: jax.Array, goal: jax.Array | None = None) -> State:
        state = self.env.reset(key, goal)
        false = jnp.zeros((), bool)
        return state.replace(extras=self._extras(state, false, false))

    def step(self, state: State, action: jax.Array) -> State:
        inner = state.replace(extras={})
        stepped = self.env.step(inner, action)
        fresh = self.env.reset(stepped.key)
        done = stepped.done
        extras = self._extras(stepped, done, stepped.info.is_success)
        # Keep the step's reward/done/info (they belong to the finished episode's last step);
        # physics, observation, counters and obstacles come from the new episode.
        merged = jax.lax.cond(done, lambda: fresh, lambda: stepped)
        merged = merged.replace(reward=stepped.reward, done=stepped.done, truncated=stepped.truncated,
                                info=stepped.info)
        return merged.replace(extras=extras)
