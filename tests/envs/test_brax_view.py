"""The Brax / Playground view of the tasks: its interface (default tier, no Brax needed) and
Brax's own trainers running on it (heavy tier, needs ``pip install ".[brax]"``)."""

from __future__ import annotations

import importlib.util

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mpchgg_jax as M
from mpchgg_jax.envs import BraxState, BraxView, ResamplingAutoReset, VmapView, wrap_for_training
from mpchgg_jax.envs.point import make_point_env
from mpchgg_jax.envs.reward import compute_reward


def _push(**kw):
    return M.make_env("Push", physics="native", **kw)


def _actions(key, n, batch=None):
    shape = (n, 4) if batch is None else (n, batch, 4)
    return jax.random.uniform(key, shape, minval=-1.0, maxval=1.0)


@pytest.mark.parametrize("make", [_push, lambda **kw: make_point_env("DynamicSquareObstacles", **kw)],
                         ids=["Push-native", "Point:DynamicSquareObstacles"])
def test_view_matches_the_env_step_by_step(make):
    """Jitted: the flat obs is concat(observation, desired goal) of the wrapped env's own state,
    the reward is the env's (and the task's reward formula), done is a float32 that is 1.0 exactly
    at the time limit, with the truncation flag set there."""
    env = make(episode_steps=6)
    view = BraxView(env)

    @jax.jit
    def rollout(key, actions):  # the view and the bare env side by side, from the same key
        def one(carry, a):
            s, r = carry
            s, r = view.step(s, a), env.step(r, a)
            return (s, r), (s, r)
        first = (view.reset(key), env.reset(key))
        return first, jax.lax.scan(one, first, actions)[1]

    (state0, _), (states, raws) = rollout(jax.random.PRNGKey(3), _actions(jax.random.PRNGKey(4), 8))
    assert isinstance(state0, BraxState)
    assert view.observation_size == env.observation_size + 3 == state0.obs.shape[0]
    assert view.action_size == 4
    assert states.obs.dtype == jnp.float32 and states.obs.shape == (8, view.observation_size)
    np.testing.assert_array_equal(states.obs, jnp.concatenate([raws.obs.observation, raws.obs.desired_goal], -1))
    np.testing.assert_array_equal(states.obs[:, -3:], states.pipeline_state.obs.desired_goal)
    assert states.reward.dtype == jnp.float32 and states.reward.shape == (8,)
    np.testing.assert_array_equal(states.reward, raws.reward)
    expected = compute_reward(raws.obs.achieved_goal, raws.obs.desired_goal, raws.info.collision, env.eta,
                              env.spec.distance_threshold)
    np.testing.assert_array_equal(states.reward, expected)
    assert states.done.dtype == jnp.float32 and states.done.shape == (8,)
    at_limit = (np.arange(1, 9) >= 6).astype(np.float32)
    np.testing.assert_array_equal(states.done, at_limit)
    np.testing.assert_array_equal(states.info["truncation"], at_limit)
    assert set(states.metrics) == {"is_success", "collision", "object_lost", "distance"}
    assert all(v.dtype == jnp.float32 and v.shape == (8,) for v in states.metrics.values())
    np.testing.assert_array_equal(states.metrics["collision"], raws.info.collision.astype(np.float32))
    np.testing.assert_array_equal(states.metrics["is_success"], raws.info.is_success.astype(np.float32))
    np.testing.assert_allclose(states.metrics["distance"],
                               np.linalg.norm(raws.obs.achieved_goal - raws.obs.desired_goal, axis=-1), rtol=1e-6)


def test_observation_size_as_brax_and_playground_report_it():
    """Flat: an int equal to jax.eval_shape's last axis; dict modes: the dict of shapes that
    jax.eval_shape gives (Playground's convention), with the same numbers as the flat vector."""
    env = make_point_env("DynamicSquareObstacles")
    key = jax.random.PRNGKey(0)
    flat = BraxView(env)
    assert isinstance(flat.observation_size, int)
    assert flat.observation_size == jax.eval_shape(flat.reset, key).obs.shape[-1] == 25 + 9 * 2 + 3
    for mode in ("goal_dict", "playground_dict"):
        view = BraxView(env, obs_mode=mode)
        abstract = jax.eval_shape(view.reset, key).obs
        assert view.observation_size == jax.tree_util.tree_map(lambda x: x.shape, abstract)
    views = [flat, BraxView(env, obs_mode="goal_dict"), BraxView(env, obs_mode="playground_dict")]
    vector, goal, play = jax.jit(lambda k: [v.reset(k).obs for v in views])(key)
    assert set(goal) == {"observation", "achieved_goal", "desired_goal"}
    np.testing.assert_array_equal(goal["achieved_goal"], goal["observation"][3:6])  # the object position
    np.testing.assert_array_equal(play["state"], vector)
    np.testing.assert_array_equal(play["state"], jnp.concatenate([goal["observation"], goal["desired_goal"]]))


def test_bad_arguments_are_refused():
    env = make_point_env()
    with pytest.raises(ValueError, match="'pixels'"):
        BraxView(env, obs_mode="pixels")
    with pytest.raises(ValueError, match="episode_length.*0"):
        ResamplingAutoReset(BraxView(env), episode_length=0)
    with pytest.raises(ValueError, match="randomization_fn"):
        wrap_for_training(BraxView(env), episode_length=50, randomization_fn=lambda sys: sys)


def _runner(env, batch, steps):
    """jit(seed -> every state of wrap_for_training(env): reset, then ``steps`` random actions),
    stacked along a leading time axis (reset first)."""
    wrapped = wrap_for_training(env)

    @jax.jit
    def run(seed):
        key_reset, key_actions = jax.random.split(jax.random.PRNGKey(seed))
        first = wrapped.reset(jax.random.split(key_reset, batch))
        def one(s, a):
            s = wrapped.step(s, a)
            return s, s
        rest = jax.lax.scan(one, first, _actions(key_actions, steps, batch))[1]
        return jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a[None], b]), first, rest)
    return run


def _at(states, t):
    return jax.tree_util.tree_map(lambda x: x[t], states)  # states: numpy (jax.device_get)


@pytest.mark.heavy
def test_auto_reset_draws_new_goals_and_obstacle_phases():
    """Each episode of each lane starts from a fresh key: goals and obstacle phases differ across
    episodes and lanes (Brax's cached-first-state reset would repeat them), while the finished
    episode's last observation stays in info["terminal_obs"] and Brax's episode bookkeeping
    (steps, truncation, episode_done, episode_metrics) counts each episode."""
    length, batch, episodes = 4, 3, 3
    view = BraxView(make_point_env("DynamicSquareObstacles", episode_steps=length))
    run = _runner(view, batch, length * episodes)
    stacked = jax.device_get(run(0))
    states = [_at(stacked, t) for t in range(length * episodes + 1)]
    goals, phases = [states[0].obs[:, -3:]], [states[0].pipeline_state.obstacles.phase]
    for t, s in enumerate(states[1:], start=1):
        ended = t % length == 0
        np.testing.assert_array_equal(s.done, np.full(batch, float(ended), np.float32))
        np.testing.assert_array_equal(s.info["truncation"], s.done)
        np.testing.assert_array_equal(s.info["episode_done"], s.done)
        np.testing.assert_array_equal(s.info["steps"], np.full(batch, (t - 1) % length + 1, np.float32))
        np.testing.assert_array_equal(s.info["episode_metrics"]["length"], s.info["steps"])
        if ended:
            # The last observation of the finished episode: its goal, at its last step.
            prev = states[t - 1]
            np.testing.assert_array_equal(s.info["terminal_obs"][:, -3:], prev.obs[:, -3:])
            np.testing.assert_array_equal(s.pipeline_state.step, np.zeros(batch))
            rewards = sum(np.asarray(states[k].reward) for k in range(t - length + 1, t + 1))
            np.testing.assert_allclose(s.info["episode_metrics"]["sum_reward"], rewards, rtol=1e-6)
            goals.append(s.obs[:, -3:])
            phases.append(s.pipeline_state.obstacles.phase)
        else:
            np.testing.assert_array_equal(s.info["terminal_obs"], s.obs)
            np.testing.assert_array_equal(s.obs[:, -3:], states[t - 1].obs[:, -3:])  # same episode, same goal
    goals = np.asarray(goals).reshape(-1, 3)
    phases = np.asarray(phases).reshape(len(goals), -1)
    assert len(goals) == batch * (episodes + 1)
    assert len(np.unique(goals.round(6), axis=0)) == len(goals), goals
    assert len(np.unique(phases.round(6), axis=0)) == len(phases), phases


@pytest.mark.heavy
def test_auto_reset_on_native_physics_resamples_and_is_deterministic():
    """Push on C MuJoCo under jit(vmap): new goals after the time limit, the object back at its
    start, and the same seed giving the same run."""
    view = BraxView(_push(episode_steps=3))
    run = _runner(view, 2, 6)
    stacked, again = jax.device_get((run(5), run(5)))
    np.testing.assert_array_equal(stacked.obs, again.obs)
    np.testing.assert_array_equal(stacked.reward, again.reward)
    a = [_at(stacked, t) for t in range(7)]
    goals = np.asarray([a[0].obs[:, -3:], a[3].obs[:, -3:], a[6].obs[:, -3:]]).reshape(-1, 3)
    assert len(np.unique(goals.round(6), axis=0)) == 6, goals
    assert float(a[3].done.min()) == 1.0 and float(a[2].done.max()) == 0.0
    # A reset episode starts where the env's reset puts it, not where the last one ended.
    np.testing.assert_array_equal(a[3].pipeline_state.step, [0, 0])
    np.testing.assert_allclose(a[3].obs[:, 0:3], a[0].obs[:, 0:3], atol=1e-6)  # grip at its start


def test_vmap_view_of_a_single_key():
    """VmapView(batch_size=B) splits one key into B envs, as Brax's VmapWrapper does."""
    view = VmapView(BraxView(make_point_env()), batch_size=5)
    state = jax.jit(view.reset)(jax.random.PRNGKey(1))
    assert state.obs.shape == (5, view.observation_size) and state.done.shape == (5,)
    assert len(np.unique(np.asarray(state.obs[:, -3:]).round(6), axis=0)) == 5


# Brax's own trainers ------------------------------------------------------------------------------
HAVE_BRAX = importlib.util.find_spec("brax") is not None
needs_brax = pytest.mark.skipif(not HAVE_BRAX, reason='brax is not installed (pip install ".[brax]")')


@pytest.fixture
def brax_compat():
    """Brax 0.14.2's trainers on jax >= 0.10 (see ensure_jax_compat_for_brax); undone after."""
    from mpchgg_jax.envs import ensure_jax_compat_for_brax
    defined = ensure_jax_compat_for_brax()
    yield
    if defined:
        del jax.device_put_replicated


@needs_brax
def test_view_has_every_member_of_brax_env_interface():
    from brax.envs.base import Env
    view = BraxView(make_point_env())
    missing = [name for name in Env.__abstractmethods__ | {"unwrapped"} if not hasattr(view, name)]
    assert not missing
    assert isinstance(view.backend, str) and isinstance(view.observation_size, int)


@pytest.mark.heavy
@needs_brax
def test_brax_own_auto_reset_repeats_the_first_goal_and_ours_does_not():
    """The reason for ResamplingAutoReset: Brax's training wrap returns each lane to its cached
    first state (the same goal every episode); wrap_for_training draws a new one."""
    from brax.envs import training
    view = BraxView(make_point_env("Point", episode_steps=3))
    goals = {}
    for name, wrap in (("brax", training.wrap), ("ours", wrap_for_training)):
        wrapped = wrap(view, episode_length=3)

        @jax.jit
        def run(key, wrapped=wrapped):
            first = wrapped.reset(jax.random.split(key, 2))
            def one(s, _):
                s = wrapped.step(s, jnp.zeros((2, 4)))
                return s, s.obs[:, -3:]
            return first.obs[:, -3:], jax.lax.scan(one, first, None, length=9)[1]

        first, seq = run(jax.random.PRNGKey(0))
        goals[name] = np.concatenate([np.asarray(first)[None], np.asarray(seq)[2::3]])  # at each episode's start
    brax_goals, our_goals = goals["brax"], goals["ours"]
    np.testing.assert_array_equal(brax_goals, np.broadcast_to(brax_goals[0], brax_goals.shape))
    assert len(np.unique(our_goals.reshape(-1, 3).round(6), axis=0)) == our_goals.size // 3


class _GoalRecorder:
    """Training-env wrapper of the test: records, host side, the goal of every lane at every step
    of the batch of ``num_envs`` lanes (the evaluation's batch is another size and is not recorded)."""

    def __init__(self, env, num_envs, log):
        self.env, self.num_envs, self.log = env, num_envs, log

    def __getattr__(self, name):
        if name.startswith("__"):
            raise AttributeError(name)
        return getattr(self.env, name)

    def reset(self, rng):
        return self.env.reset(rng)

    def step(self, state, action):
        state = self.env.step(state, action)
        if state.obs.shape[0] == self.num_envs:
            jax.debug.callback(lambda g: self.log.append(np.asarray(g).reshape(-1, 3)), state.obs[..., -3:])
        return state


@pytest.mark.heavy
@needs_brax
@pytest.mark.parametrize("task", ["Push", "DynamicSquareObstacles"])
def test_brax_sac_trains_on_the_view(task, brax_compat):
    """Brax's SAC for 400 env steps (4 lanes, 50-step episodes) on C MuJoCo: it runs, its metrics
    are finite, and the lanes' goals changed at their episode ends."""
    from brax.training.agents.sac import train as sac
    num_envs, log, progress = 4, [], []
    view = BraxView(M.make_env(task, physics="native"))

    def wrap(env, **kw):
        return _GoalRecorder(wrap_for_training(env, **kw), num_envs, log)

    _, _, metrics = sac.train(
        view, num_timesteps=400, episode_length=view.episode_length, wrap_env_fn=wrap, num_envs=num_envs,
        num_eval_envs=2, batch_size=32, min_replay_size=64, max_replay_size=1024, num_evals=1, seed=0,
        progress_fn=lambda step, m: progress.append((step, m)))
    print(task, {k: round(float(v), 4) for k, v in metrics.items()})
    assert progress and progress[-1][0] >= 400
    for key in ("training/critic_loss", "training/actor_loss", "eval/episode_reward", "eval/episode_distance"):
        assert key in metrics and np.isfinite(float(metrics[key])), (key, metrics.get(key))
    assert all(np.isfinite(float(v)) for v in metrics.values()), metrics
    # Rewards are 0, -1 or eta (-4) per step: an episode's sum lies in [-4 * 50, 0].
    assert -200.0 <= float(metrics["eval/episode_reward"]) <= 0.0
    goals = np.concatenate(log)
    assert len(goals) >= 100 * num_envs  # every training step of every lane was recorded
    # 100 steps per lane: each lane ran two 50-step episodes and began a third, each with its own goal.
    assert len(np.unique(goals.round(6), axis=0)) >= 3 * num_envs


@pytest.mark.slow  # SAC on Push and an obstacle task covers the heavy tier; PPO by hand
@needs_brax
def test_brax_ppo_trains_on_the_playground_dict_view(brax_compat):
    """Brax's PPO on Playground's dict observation ({"state": ...}, read by its networks' default
    obs key) of the obstacle task's point env: it runs and its metrics are finite."""
    from brax.training.agents.ppo import train as ppo
    view = BraxView(make_point_env("DynamicSquareObstacles"), obs_mode="playground_dict")
    assert view.observation_size == {"state": (25 + 9 * 2 + 3,)}
    _, _, metrics = ppo.train(
        view, num_timesteps=400, episode_length=view.episode_length, wrap_env_fn=wrap_for_training, num_envs=4,
        num_eval_envs=2, batch_size=4, num_minibatches=1, unroll_length=10, num_updates_per_batch=1, num_evals=1,
        seed=0)
    print({k: round(float(v), 4) for k, v in metrics.items()})
    for key in ("training/v_loss", "training/policy_loss", "eval/episode_reward", "eval/avg_episode_length"):
        assert key in metrics and np.isfinite(float(metrics[key])), (key, metrics.get(key))
    assert float(metrics["eval/avg_episode_length"]) == view.episode_length
