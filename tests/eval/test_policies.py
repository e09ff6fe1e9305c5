"""HGG / MPC / MPC-HGG policies (paper Algorithm 2, docs/design.md §7) on the point env with a tiny trained planner."""

import json
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpchgg_jax.envs.point import make_point_env
from mpchgg_jax.eval import policies as P
from mpchgg_jax.rl import checkpoint as ckpt
from mpchgg_jax.rl.config import DDPGConfig, ReplayConfig, TrainConfig
from mpchgg_jax.rl.train import make_train, train

pytestmark = pytest.mark.heavy  # closed-loop episode runners

TASK = "Point:DynamicSquareObstacles"
E, T = 4, 60  # episodes, 100 Hz steps (0.6 s) of the shared MPC-HGG run


@pytest.fixture(scope="module")
def planner_dir(tmp_path_factory):
    """A planner trained for a few cycles on the point env at 25 Hz, exported policy-only."""
    env = make_point_env("DynamicSquareObstacles")
    cfg = TrainConfig(ddpg=DDPGConfig(hidden=(32, 32)), replay=ReplayConfig(size=2000, min_cycles=2),
                      num_envs=4, batch_size=64, utd=1.0, num_cycles=3, warmup_steps=200, eval_every=3,
                      eval_episodes=4, checkpoint_every=0)
    trainer = make_train(env, cfg)
    state, _ = train(trainer, jax.random.PRNGKey(0), progress=False)
    out = tmp_path_factory.mktemp("planner") / "best_policy"
    ckpt.export_policy(out, state.agent.policy, trainer, {"task": TASK, "env": env.spec.name})
    return out


@pytest.fixture(scope="module")
def planner(planner_dir):
    env = P.make_eval_env(TASK, "mpc_hgg")
    return P.load_planner(planner_dir, TASK, env.observation_size)[0]


@pytest.fixture(scope="module")
def family(planner):
    """MPC and MPC-HGG with both predictors: one compiled runner, the method chosen by MPCMode."""
    env = P.make_eval_env(TASK, "mpc_hgg")
    policy = P.make_mpc_family(env.spec, planner=planner)
    return env, policy, P.make_episode_runner(env, policy, E, T)


@pytest.fixture(scope="module")
def mpc_hgg_run(family):
    env, policy, run = family
    return env, policy, jax.device_get(run(jax.random.key(3), P.mpc_mode("mpc_hgg", "true")))


def test_family_equals_the_single_method_policy(family, planner):
    env, _, run = family
    key = jax.random.key(5)
    mixed = jax.device_get(run(key, P.mpc_mode("mpc", "constant_velocity")))
    single = P.make_policy("mpc", env.spec, predictor="constant_velocity")
    alone = jax.device_get(P.make_episode_runner(env, single, E, T)(key))
    np.testing.assert_allclose(mixed.action, alone.action, atol=1e-5)
    np.testing.assert_array_equal(mixed.feasible, alone.feasible)
    np.testing.assert_allclose(mixed.predicted, alone.predicted, atol=1e-6)
    np.testing.assert_array_equal(mixed.rl_action, 0)
    np.testing.assert_allclose(mixed.subgoal, np.broadcast_to(mixed.goal[:, None], mixed.subgoal.shape))


def test_grouped_runner_plays_each_group_as_its_own_run(family):
    """num_groups: G (key, mode) groups in one batch start as each group's own run, in its mode.

    Only the start is compared tightly: the batch size changes float rounding in the solver (XLA's
    vectorised loops), and the closed loop amplifies it over the episode (seen: 1e-6 at step 1,
    0.1–0.7 by step 20), as any chaotic rollout would."""
    env, policy, run = family
    keys = jnp.stack([jax.random.key(7), jax.random.key(8)])
    modes = [P.mpc_mode("mpc", "constant_velocity"), P.mpc_mode("mpc_hgg", "true")]
    grouped = P.make_episode_runner(env, policy, E, T, num_groups=2)
    rec = jax.device_get(grouped(keys, jax.tree.map(lambda *x: jnp.stack(x), *modes)))
    assert rec.action.shape == (2, E, T, 4) and rec.goal.shape == (2, E, 3)
    for g in range(2):
        alone = jax.device_get(run(keys[g], modes[g]))
        np.testing.assert_array_equal(rec.goal[g], alone.goal)
        np.testing.assert_array_equal(rec.grip[g, :, 0], alone.grip[:, 0])
        np.testing.assert_array_equal(rec.obstacle_pos[g], alone.obstacle_pos)  # obstacle motion is open-loop
        np.testing.assert_allclose(rec.action[g, :, 0], alone.action[:, 0], atol=1e-4)
        np.testing.assert_allclose(rec.predicted[g, :, 0], alone.predicted[:, 0], atol=1e-5)
        np.testing.assert_allclose(rec.subgoal[g, :, 0], alone.subgoal[:, 0], atol=1e-4)
    np.testing.assert_array_equal(rec.rl_action[0], 0)  # group 0 is MPC alone: no planner
    assert np.abs(rec.rl_action[1]).max() > 0
    with pytest.raises(ValueError, match="num_groups"):
        P.make_episode_runner(env, policy, E, T, num_groups=0)


def test_same_clock_envs():
    for method, steps, dt, mode in (("hgg", 60, 0.04, "delta"), ("mpc", 240, 0.01, "position"),
                                    ("mpc_hgg", 240, 0.01, "position")):
        env = P.make_eval_env(TASK, method)
        assert env.spec.episode_steps == steps and env.spec.control_dt == pytest.approx(dt)
        assert env.action_mode == mode
    assert P.method_env_overrides("mpc", make_point_env("DynamicSquareObstacles").spec, clock_s=1.2)["episode_steps"] == 120


def test_mpc_hgg_finite_and_fallback_rules(mpc_hgg_run):
    env, policy, r = mpc_hgg_run
    cfg = policy.actor_config
    cap = cfg.since_cap
    assert np.all(np.isfinite(r.action)) and not r.nonfinite.any()
    assert np.all(np.isfinite(r.plan)) and np.all(np.isfinite(r.subgoal))
    # The default actor holds the grasp whatever finger command the planner gives.
    assert (r.rl_action[..., 3] > 0.2).any()
    np.testing.assert_array_equal(r.action[..., 3], 0.0)
    # Exactly one rule per step: a fresh plan, a step of the last feasible plan, or decelerate.
    np.testing.assert_array_equal(r.feasible.astype(int) + r.fallback + r.decelerate, 1)
    # The fallback counter resets on every feasible solve and counts up otherwise (capped); a stored
    # plan lasts plan_steps control steps (N·Ts of plan, Ts = 2Δt by default).
    assert cfg.mpc.dt == pytest.approx(2 * cfg.control_dt) and cfg.plan_steps == 2 * cfg.mpc.horizon - 1
    prev = np.concatenate([np.full((E, 1), cap), r.since_feasible[:, :-1]], axis=1)
    np.testing.assert_array_equal(r.since_feasible, np.where(r.feasible, 0, np.minimum(prev + 1, cap)))
    has_plan = np.maximum.accumulate(r.feasible, axis=1)
    allowed = ~r.feasible & has_plan & (r.since_feasible < cfg.plan_steps)
    # Algorithm 2 replays whenever a stored step is left; the default checked fallback replays a
    # subset of those steps (the others go to the no-plan rule, which the one-rule sum above counts).
    assert cfg.fallback_check and not (r.fallback & ~allowed).any()
    assert r.feasible.any() and r.fallback.any()


def test_mpc_hgg_subgoal_rule(mpc_hgg_run, planner):
    env, policy, r = mpc_hgg_run
    cfg = policy.actor_config
    grip, goal = r.grip[:, :-1], r.goal[:, None]
    far = np.linalg.norm(goal - grip, axis=-1) > cfg.goal_reach
    expect = grip + cfg.subgoal_scale * np.clip(r.rl_action[..., :3], -1, 1)
    np.testing.assert_allclose(r.subgoal[far], expect[far], atol=1e-5)
    # The planner is queried at every 100 Hz step on the current observation.
    assert np.abs(np.diff(r.rl_action, axis=1)).max() > 0
    assert np.all(np.abs(r.rl_action) <= 1.0)


def test_true_motion_prediction_matches_env(mpc_hgg_run):
    _, policy, r = mpc_hgg_run
    # The k = 1 prediction at step t is where the obstacles are Ts later (s = Ts/Δt steps).
    s = round(policy.actor_config.mpc.dt / policy.control_dt)
    np.testing.assert_allclose(r.predicted[:, :T + 1 - s, 0], r.obstacle_pos[:, s:], atol=1e-5)


def test_no_feasible_plan_decelerates():
    """MPC-only with the constant-velocity predictor and a keep-out radius of 1 m (covers the table)."""
    env = P.make_eval_env(TASK, "mpc")
    spec = env.spec
    cfg = P.default_actor_config(spec, 0.01, cube_radius=1.0)
    policy = P.make_policy("mpc", spec, predictor="constant_velocity", actor_config=cfg, no_plan="decelerate")
    r = jax.device_get(P.make_episode_runner(env, policy, 2, 10)(jax.random.key(0)))
    assert not r.feasible.any() and r.decelerate.all()
    np.testing.assert_allclose(r.action[..., :3], r.grip[:, :-1], atol=1e-5)
    assert np.all(np.isfinite(r.action))
    # MPC-only tracks the final goal; the prediction extrapolates the observed velocity.
    np.testing.assert_allclose(r.subgoal, np.broadcast_to(r.goal[:, None], r.subgoal.shape))
    assert r.predicted.shape == (2, 10, policy.horizon, spec.num_obstacles, 3)
    np.testing.assert_array_equal(r.rl_action, 0)


def test_soft_no_plan_rule_moves_out():
    """The 'soft' option plays the slack-minimising plan where Algorithm 2 would stand still."""
    env = P.make_eval_env(TASK, "mpc")
    cfg = P.default_actor_config(env.spec, 0.01, cube_radius=1.0)
    policy = P.make_policy("mpc", env.spec, actor_config=cfg, no_plan="soft")
    assert P.make_policy("mpc", env.spec).actor_config.no_plan == "soft"  # the default
    r = jax.device_get(P.make_episode_runner(env, policy, 2, 10)(jax.random.key(0)))
    assert r.decelerate.all() and np.all(np.isfinite(r.action))
    lo, hi = np.asarray(cfg.mpc.workspace_low), np.asarray(cfg.mpc.workspace_high)
    assert np.all(r.action[..., :3] >= lo - 1e-6) and np.all(r.action[..., :3] <= hi + 1e-6)
    # It moves out of the keep-out: the slack its plans need falls, and the grip ends farther from
    # the obstacles, by more than their own motion could give (≤ 0.9 m/s · 0.1 s = 0.09 m).
    # Measured: slack 0.95 -> 0.89 / 0.77 (lowest 0.73 / 0.69); clearance 0.21 / 0.20 m -> 0.39 /
    # 0.47 m. Algorithm 2's rule (stand still) on these episodes: slack 0.95 -> 0.96 / 0.94,
    # clearance -> 0.20 / 0.23 m.
    clearance = np.linalg.norm(r.grip[:, :, None, :2] - r.obstacle_pos[..., :2], axis=-1).min(-1)  # (E, T+1), m
    assert np.all(r.max_slack[:, -1] < r.max_slack[:, 0] - 0.05)
    assert np.all(r.max_slack[:, 1:].min(1) < r.max_slack[:, 0] - 0.15)
    assert np.all(clearance[:, -1] > clearance[:, 0] + 0.15)
    with pytest.raises(ValueError, match="no_plan"):
        P.make_policy("mpc", env.spec, no_plan="stop")


def test_default_actor_and_the_papers_settings():
    """The evaluation defaults depart from Algorithm 2 in six documented settings; all can be put back,
    in one step by PAPER_ACTOR / PAPER_MPC."""
    spec = make_point_env("DynamicSquareObstacles").spec
    cfg = P.default_actor_config(spec)
    assert cfg.no_plan == "soft" and cfg.mpc.dt == pytest.approx(0.02) and cfg.mpc.horizon == 8
    assert cfg.finger == "closed" and P.actor_summary(cfg)["finger"] == "closed"
    assert cfg.fallback_check and P.actor_summary(cfg)["fallback_check"] is True
    assert cfg.command == "paper" and cfg.lead == pytest.approx(0.035)
    assert cfg.restarts == ("escape", "brake") and P.actor_summary(cfg)["restarts"] == ["escape", "brake"]
    assert cfg.stall_escape == "detour" and P.actor_summary(cfg)["stall_escape"] == "detour"
    written = P.default_actor_config(spec, actor_overrides=P.PAPER_ACTOR, **P.PAPER_MPC)
    assert (written.no_plan, written.finger, written.fallback_check, written.restarts, written.stall_escape) == (
        "decelerate", "planner", False, (), "off") and written.mpc.dt == pytest.approx(0.01)
    paper = P.default_actor_config(spec, actor_overrides={"no_plan": "decelerate", "finger": "planner",
                                                          "fallback_check": False, "restarts": ()}, dt=0.01)
    assert paper.no_plan == "decelerate" and paper.mpc.dt == pytest.approx(0.01) and paper.plan_steps == 8
    assert paper.finger == "planner" and not paper.fallback_check and paper.restarts == ()
    assert P.actor_summary(paper)["lookahead_s"] == pytest.approx(0.08)
    with pytest.raises(ValueError, match="command"):
        P.default_actor_config(spec, actor_overrides={"command": "mocap"})


def test_hgg_policy_is_the_planner(planner):
    env = P.make_eval_env(TASK, "hgg")
    hgg = P.make_policy("hgg", env.spec, planner=planner)
    s = env.reset(jax.random.key(1))
    a, _, info = jax.jit(hgg.step)(hgg.init(), s)
    np.testing.assert_allclose(a, jnp.clip(planner(s.obs.observation, s.obs.desired_goal), -1, 1), atol=1e-6)
    assert hgg.action_mode == "delta" and bool(info.feasible)


def test_bad_arguments():
    spec = make_point_env("DynamicSquareObstacles").spec
    with pytest.raises(ValueError, match="needs a planner"):
        P.make_policy("mpc_hgg", spec)
    with pytest.raises(ValueError, match="method"):
        P.make_policy("ppo", spec)
    with pytest.raises(ValueError, match="predictor"):
        P.make_policy("mpc", spec, predictor="oracle")
    env = P.make_eval_env(TASK, "hgg")
    with pytest.raises(ValueError, match="position"):
        P.make_episode_runner(env, P.make_policy("mpc", spec), 2)
    with pytest.raises(ValueError, match="method must be one of"):
        P.make_eval_env(TASK, "ppo")
    mpc_env = P.make_eval_env(TASK, "mpc")
    with pytest.raises(ValueError, match="num_steps"):
        P.make_episode_runner(mpc_env, P.make_policy("mpc", spec), 2, num_steps=0)
    # A legacy uint32 PRNGKey is taken as the typed key with the same data (as env.reset does).
    run = P.make_episode_runner(mpc_env, P.make_policy("mpc", spec), 2, num_steps=3)
    np.testing.assert_array_equal(run(jax.random.PRNGKey(3)).grip, run(jax.random.key(3)).grip)
    # A planner of the wrong output size (3 numbers: the finger command would read z) is refused.
    short = P.make_policy("mpc_hgg", spec, planner=lambda obs, goal: jnp.zeros((3,)))
    with pytest.raises(ValueError, match=r"shape \(4,\).*got shape \(3,\)"):
        short.step(short.init(), mpc_env.reset(jax.random.key(0)))


def test_checkpoint_errors(planner_dir, tmp_path):
    with pytest.raises(FileNotFoundError, match="mpchgg train"):
        P.load_planner(tmp_path / "nothing", TASK, 43)
    with pytest.raises(ValueError, match=r"Point:DynamicSquareObstacles.*Point:DynamicMixedObstacles"):
        P.load_planner(planner_dir, "Point:DynamicMixedObstacles", 43)
    # A run folder with best_policy/ resolves to it.
    run = tmp_path / "run"
    shutil.copytree(planner_dir, run / "best_policy")
    assert P.resolve_policy_dir(run, TASK) == run / "best_policy"
    # Same task name but another observation size: both sizes named.
    info = json.loads((run / "best_policy" / "policy.json").read_text())
    info["meta"]["task"] = "Point:DynamicLiftedObstacles"
    (run / "best_policy" / "policy.json").write_text(json.dumps(info))
    with pytest.raises(ValueError, match=r"size 43.*size 52"):
        P.load_planner(run, "Point:DynamicLiftedObstacles", 52)
    # Braces other than {task} are the path's own; a mangled policy.json names its file.
    braces = tmp_path / "run{seed}"
    shutil.copytree(planner_dir, braces)
    assert P.resolve_policy_dir(braces, TASK) == braces
    (braces / "policy.json").write_text("{not json")
    with pytest.raises(ckpt.CheckpointError, match=r"run\{seed\}.*policy.json"):
        P.load_planner(braces, TASK, 43)


@pytest.mark.slow
def test_mpc_hgg_on_the_native_env():
    """The real task (native C MuJoCo), a random planner: finite actions and one rule per step."""
    task = "DynamicSquareObstacles"
    env = P.make_eval_env(task, "mpc_hgg", physics="native")
    planner = P.random_planner(jax.random.key(0), env.observation_size)
    policy = P.make_policy("mpc_hgg", env.spec, planner=planner)
    r = jax.device_get(P.make_episode_runner(env, policy, 2, 40)(jax.random.key(0)))
    assert np.all(np.isfinite(r.action)) and not r.nonfinite.any()
    np.testing.assert_array_equal(r.feasible.astype(int) + r.fallback + r.decelerate, 1)


def test_planner_weights_are_an_argument_of_the_runner(planner):
    """A loaded planner's weights are data: runners for two checkpoints of one architecture lower to
    the same program (so one compile, or the persistent cache, serves both), a runner evaluates other
    weights through ``params=`` without recompiling, and the result is the planner's own."""
    assert isinstance(planner, P.ParametricPlanner)
    env = P.make_eval_env(TASK, "hgg")
    other = P.ParametricPlanner(params=jax.tree.map(lambda x: x * 0.5 + 0.01, planner.params), apply=planner.apply)
    run_a = P.make_episode_runner(env, P.make_policy("hgg", env.spec, planner=planner), E, 20)
    run_b = P.make_episode_runner(env, P.make_policy("hgg", env.spec, planner=other), E, 20)
    key = jax.random.key(11)
    assert run_a.lower(key).as_text() == run_b.lower(key).as_text()
    rec_b = jax.device_get(run_b(key))
    rec_ab = jax.device_get(run_a(key, params=other.params))
    np.testing.assert_allclose(rec_ab.action, rec_b.action, atol=1e-6)
    assert run_a._fn._cache_size() == 1  # the second weights reused the first compile
    # the same numbers as the planner called directly (its weights closed over as constants)
    const = P.make_episode_runner(env, P.make_policy("hgg", env.spec, planner=lambda o, g: other(o, g)), E, 20)
    np.testing.assert_allclose(jax.device_get(const(key)).action, rec_b.action, atol=1e-5)
    assert not np.allclose(jax.device_get(run_a(key)).action, rec_b.action)  # and the weights matter
    # the AOT path (as evaluate.py uses it) takes the same arguments
    compiled = run_a.lower(key).compile()
    np.testing.assert_allclose(jax.device_get(compiled(key, None, other.params)).action, rec_b.action, atol=1e-6)


def test_untrained_planner_of_the_training_config_lowers_to_the_checkpoints_program(planner_dir):
    """reproduce.py compiles the evaluation during training with ``random_planner(config=...)``; that
    only pays off if its program is the loaded checkpoint's (same architecture, the config's JSON
    round trip included)."""
    env = P.make_eval_env(TASK, "hgg")
    loaded = P.load_planner(planner_dir, TASK, env.observation_size)[0]
    template = P.random_planner(jax.random.key(3), env.observation_size, config=DDPGConfig(hidden=(32, 32)))
    key = jax.random.key(0)
    text = lambda pl: P.make_episode_runner(env, P.make_policy("hgg", env.spec, planner=pl), E, 5).lower(key).as_text()
    assert text(template) == text(loaded)
    wider = P.random_planner(jax.random.key(3), env.observation_size, config=DDPGConfig(hidden=(32, 64)))
    assert text(wider) != text(loaded)


def test_precompiled_evaluation_runs_the_checkpoint_not_the_template(planner_dir, tmp_path, caplog):
    """evaluate.precompile (reproduce.py's background compile) lowers with an untrained planner; the
    evaluation must then run the checkpoint's weights on those programs, not the template's."""
    import dataclasses

    import tyro

    from mpchgg_jax.cli import evaluate as E

    def args_for(methods):
        return tyro.cli(E.Args, args=["--tasks", TASK, "--methods", *methods, "--predictor", "true",
                                      "--episodes", "3", "--runs", "1", "--clock-s", "0.3",
                                      "--checkpoint", str(planner_dir), "--out", str(tmp_path)])

    env = P.make_eval_env(TASK, "hgg")
    cfg = DDPGConfig(hidden=(32, 32))
    template = P.random_planner(jax.random.key(9), env.observation_size, config=cfg)
    # weights that push every action to the +1 bound: a run on them cannot pass for the checkpoint's
    template = P.ParametricPlanner(params=jax.tree.map(lambda x: jnp.full_like(x, 3.0), template.params),
                                   apply=template.apply)
    # out=None: nothing is saved, so the second evaluation runs again rather than reading the first back
    args = dataclasses.replace(args_for(["mpc_hgg"]), out=None)

    def compiles(fn):  # fn's result and the names of the XLA compiles it ran
        jax.config.update("jax_log_compiles", True)
        try:
            with caplog.at_level("WARNING"):
                caplog.clear()
                out = fn()
        finally:
            jax.config.update("jax_log_compiles", False)
        return out, [r.getMessage().split(" ")[1] for r in caplog.records if r.getMessage().startswith("Compiling ")]

    (plain, plain_eps), plain_compiles = compiles(lambda: E.evaluate(args))
    compiled = E.precompile(args, {TASK: template}, {TASK: cfg})
    assert set(compiled.seconds) == {f"{TASK}/mpc"}
    (pre, pre_eps), pre_compiles = compiles(lambda: E.evaluate(args, compiled=compiled))
    assert not compiled.programs  # the program was taken
    # the episode runner, compiled by the plain evaluation, is not compiled again: the evaluation
    # runs the precompiled one (a count of compiles, not a wall-clock ratio that load can upset)
    assert plain_compiles and not set(pre_compiles) & set(plain_compiles), (plain_compiles, pre_compiles)
    a, b = plain_eps[TASK][1], pre_eps[TASK][1]  # the records behind the episode figure
    np.testing.assert_allclose(b.rl_action, a.rl_action, atol=1e-6)
    assert not np.all(b.rl_action[..., :3] == 1.0)  # not the template's actions
    assert plain["entries"][0]["mean"] == pytest.approx(pre["entries"][0]["mean"], nan_ok=True)
