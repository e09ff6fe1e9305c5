"""The command lines in experiments/ refuse bad input before any long work (a compile, a rollout, a
training), with one clear message. Every test here is cheap: it calls the checks directly, or runs
a CLI with the expensive step replaced by a function that fails the test if it is reached."""

from __future__ import annotations

import dataclasses
import json
import os
import re
import subprocess
import sys
import types
from pathlib import Path
from types import SimpleNamespace

import mujoco
import numpy as np
import pytest

from mpchgg_jax.cli import eval_sweep as eval_sweep_cli
from mpchgg_jax.cli import evaluate as evaluate_cli
from mpchgg_jax.cli import render as render_cli
from mpchgg_jax.cli import report as report_cli
from mpchgg_jax.cli import rollout as rollout_cli
from mpchgg_jax.cli import run_command
from mpchgg_jax.cli import sweep as sweep_cli
from mpchgg_jax.cli import train as train_cli
from mpchgg_jax.eval import report as R
from mpchgg_jax.eval import study as study_lib
from mpchgg_jax.sweeps import learner as sw

EXPERIMENTS = Path(__file__).resolve().parents[2] / "experiments"

TASK = "Point:DynamicSquareObstacles"


def _refused(capsys, command: str, argv: list[str]) -> str:
    """``mpchgg <command> <argv>`` as a user runs it: it must end with exit status 2 and one
    ``error:`` line on stderr, which is returned."""
    capsys.readouterr()
    code = run_command(command, list(argv))
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2, (code, err)
    assert err and err[-1].startswith("error: "), err
    return err[-1]


def _never(what):
    def fail(*a, **k):
        raise AssertionError(f"{what} was reached: the bad input should have been refused before it")
    return fail


@pytest.fixture
def afile(tmp_path):
    path = tmp_path / "afile"
    path.write_text("not a folder")
    return path


# 2. evaluate.py: --out is checked before any rollout; non-finite actions are flagged ---------------

@pytest.mark.parametrize("sub, words", [("", "is a file"), ("eval", "cannot write there")])
def test_evaluate_checks_out_before_any_rollout(afile, monkeypatch, sub, words):
    monkeypatch.setattr(evaluate_cli, "evaluate", _never("the evaluation"))
    out = afile / sub if sub else afile
    with pytest.raises(SystemExit, match=words) as e:
        evaluate_cli.main(["--methods", "mpc", "--tasks", TASK, "--episodes", "2", "--runs", "1",
                           "--predictor", "true", "--out", str(out)])
    assert str(out) in str(e.value)


@pytest.mark.parametrize("where", [
    # a folder of the kernel's that takes no new file, root included (EACCES; EROFS where /sys is
    # mounted read-only, as in most containers)
    pytest.param("/sys", marks=pytest.mark.skipif(not os.path.isdir("/sys"), reason="no /sys here")),
    pytest.param("locked", marks=pytest.mark.skipif(os.geteuid() == 0, reason="root writes into any folder")),
])
def test_evaluate_refuses_an_unwritable_out(tmp_path, monkeypatch, where):
    monkeypatch.setattr(evaluate_cli, "evaluate", _never("the evaluation"))
    out = Path(where)
    if where == "locked":
        out = tmp_path / "locked"
        out.mkdir(mode=0o500)
    with pytest.raises(SystemExit) as e:
        evaluate_cli.main(["--methods", "mpc", "--tasks", TASK, "--out", str(out)])
    # one line naming the folder and the reason: SystemExit with a message (exit status 1)
    assert isinstance(e.value.code, str), e.value.code
    assert re.fullmatch(rf"error: --out {re.escape(str(out))}: cannot write there "
                        r"\((Permission denied|Read-only file system)\)", e.value.code), e.value.code


def _summary(nonfinite):
    return {"success@0": 0.0, "success@1": 0.0, "success@2": 0.0, "collision_events": 0.0,
            "collision_steps": 0.0, "collision_free": 1.0, "time_to_goal": float("nan"), "mpc_infeasible": 0.0,
            "mpc_fallback": 0.0, "mpc_decelerate": 0.0, "nonfinite_actions": nonfinite, "episodes": 2.0,
            "steps": 60.0}


def test_nonfinite_actions_are_warned_in_the_line_and_the_table():
    assert "WARNING" in evaluate_cli.nonfinite_warning({"nonfinite_actions": 120.0})
    assert "120" in evaluate_cli.nonfinite_warning({"nonfinite_actions": 120.0})
    assert evaluate_cli.nonfinite_warning({"nonfinite_actions": 0.0}) == ""
    entries = [R.make_entry("DynamicSquareObstacles", "hgg", None, [_summary(120.0)], variant="eta=-4"),
               R.make_entry("DynamicSquareObstacles", "mpc", "true", [_summary(0.0)])]
    table = R.markdown_table(R.make_results(entries))
    hgg = next(line for line in table.splitlines() if "| HGG" in line)
    mpc = next(line for line in table.splitlines() if "| MPC |" in line)
    assert "⚠" in hgg and "⚠" not in mpc
    note = table.splitlines()[-1]
    assert "Non-finite actions" in note and "HGG" in note and "120" in note and "MPC " not in note
    assert "Non-finite" not in R.markdown_table(R.make_results(entries[1:]))


# 3. reproduce.py: every planner's train and evaluation settings are checked before the first training

@pytest.mark.parametrize("flags, words", [
    (["--etas", "-4", "-0.5"], "-0.5"),  # the second planner's η
    (["--episodes", "0"], "episodes and runs"),
    (["--runs", "0"], "episodes and runs"),
    (["--tolerances", "-1"], "tolerances"),
    (["--clock-s", "0"], "clock_s"),
    (["--train-args=--num-envs 0"], "num_envs"),
    (["--train-args=--no-such-flag 1"], "no-such-flag"),
])
def test_reproduce_checks_everything_before_training(tmp_path, monkeypatch, capsys, flags, words):
    monkeypatch.setattr(study_lib, "train_task", _never("training"))
    monkeypatch.setattr(study_lib, "start_precompile", _never("the background compile"))
    line = _refused(capsys, "reproduce", ["--tasks", TASK, "--preset", "cpu", "--predictor", "true",
                                          "--out", str(tmp_path / "study"), *flags])
    assert words in line
    assert not (tmp_path / "study").exists()


def _saved_planner(study: Path, args, eta: float, finished: bool) -> Path:
    """A planner folder as train.py leaves it: args.json (and final_policy/ when it finished)."""
    name, config = study_lib.train_config(args, TASK, eta)
    run = study / "train" / name
    run.mkdir(parents=True)
    (run / "args.json").write_text(json.dumps(dataclasses.asdict(config), default=str))
    if finished:
        (run / "final_policy").mkdir()
        (run / "final_policy" / "policy.json").write_text("{}")
    return run


def test_reproduce_refuses_a_planner_or_evaluation_made_with_other_settings(tmp_path, monkeypatch, capsys):
    """A study folder's planners are skipped or resumed: one trained with another seed, or an
    evaluation of another protocol, stops the study before any work, naming the difference; the
    same settings pass, and an interrupted planner may be resumed with more cycles."""
    monkeypatch.setattr(study_lib, "train_task", _never("training"))
    monkeypatch.setattr(study_lib, "start_precompile", _never("the background compile"))
    study = tmp_path / "study"
    base = ["--tasks", TASK, "--preset", "cpu", "--predictor", "true", "--etas", "-4", "--out", str(study)]
    _saved_planner(study, study_lib.StudyConfig(tasks=(TASK,), preset="cpu", etas=(-4.0,), out=study), -4.0, True)
    assert "seed: 0 there, 3 here" in _refused(capsys, "reproduce", base + ["--seed", "3"])
    # a finished planner is not extended silently
    assert "num_cycles" in _refused(capsys, "reproduce", base + ["--train-args=--num-cycles 7"])
    args = study_lib.StudyConfig(tasks=(TASK,), preset="cpu", etas=(-4.0,), predictor=("true",), out=study)
    study_lib.check_settings(args, [TASK])  # the same settings: nothing to say
    # an interrupted planner (no final_policy) resumes with a longer schedule
    other = tmp_path / "other"
    _saved_planner(other, study_lib.StudyConfig(tasks=(TASK,), preset="cpu", etas=(-4.0,), out=other), -4.0, False)
    study_lib.check_settings(dataclasses.replace(args, out=other, train_args="--num-cycles 7"), [TASK])
    # an evaluation of another protocol
    eval_dir = study_lib._eval_dir(args, TASK, -4.0)
    eval_dir.mkdir(parents=True)
    meta = {"episodes": 50, "runs": args.runs, "seed": 0, "clock_s": args.clock_s, "physics": args.physics,
            "methods": list(args.methods), "predictors": ["true"]}
    (eval_dir / "results.json").write_text(json.dumps({"meta": meta, "tolerances": list(args.tolerances)}))
    with pytest.raises(study_lib.StudyError, match=r"episodes: 50 there, 200 here"):
        study_lib.check_settings(args, [TASK])
    (eval_dir / "results.json").write_text(json.dumps({"meta": meta | {"episodes": 200},
                                                       "tolerances": list(args.tolerances)}))
    study_lib.check_settings(args, [TASK])
    (eval_dir / "results.json").write_text("{")
    with pytest.raises(study_lib.StudyError, match="cannot read"):
        study_lib.check_settings(args, [TASK])


def test_reproduce_precompile_does_not_swallow_a_settings_error(tmp_path, capsys):
    args = study_lib.StudyConfig(tasks=(TASK,), preset="cpu", episodes=0, precompile="on", out=tmp_path)
    with pytest.raises(ValueError, match=r"episodes and runs must be >= 1, got 0, 3"):
        study_lib.start_precompile(args, TASK, -4.0, first=True)


@pytest.mark.parametrize("task", sorted(study_lib.GPU_FAST_CYCLES))
def test_reproduce_gpu_fast_sets_cycles_per_task_and_train_args_win(tmp_path, task):
    """--preset gpu-fast trains each paper task for its own number of cycles; --train-args still
    overrides it, and other presets keep their own schedule."""
    def cycles(**kw):
        args = study_lib.StudyConfig(tasks=(task,), out=tmp_path, **kw)
        return study_lib.train_config(args, task, -4.0)[1].train.num_cycles

    assert cycles(preset="gpu-fast") == study_lib.GPU_FAST_CYCLES[task]
    assert cycles(preset="gpu-fast", train_args="--num-cycles 3") == 3
    assert cycles(preset="paper") == train_cli.PRESETS["paper"][1].train.num_cycles


# 4., 5. render.py: size, camera, checkpoint and task up front; the GL hint only for GL errors -------

@pytest.mark.parametrize("size", [dict(width=0), dict(width=-5), dict(height=0)])
def test_render_refuses_a_bad_size(size):
    with pytest.raises(ValueError, match="width and height"):
        render_cli.Args(**size)


def _model():
    return mujoco.MjModel.from_xml_string(
        "<mujoco><worldbody><camera name='top' pos='0 0 1'/><body name='goal' mocap='true'>"
        "<geom size='.01' contype='0' conaffinity='0'/></body><geom size='.1'/></worldbody></mujoco>")


def test_render_refuses_an_unknown_camera():
    render_cli.check_camera(_model(), "top")
    with pytest.raises(render_cli.RenderError, match="'front'.*valid: top"):
        render_cli.check_camera(_model(), "front")


def _video(monkeypatch, renderer, tmp_path, width=1280, height=720):
    monkeypatch.setattr(mujoco, "Renderer", renderer)
    model = _model()
    env = types.SimpleNamespace(mj_model=model, spec=types.SimpleNamespace(obstacles=()))
    traj = types.SimpleNamespace(qpos=np.zeros((1, 2, model.nq)), desired_goal=np.zeros((1, 3)),
                                 obstacle_pos=np.zeros((1, 2, 0, 3)))
    render_cli.write_video(env, traj, tmp_path / "v.gif", "top", width, height, fps=25.0)


def test_render_gives_the_opengl_hint_only_for_a_context_error(tmp_path, monkeypatch):
    sizes = []

    def no_context(m, height, width):
        sizes.append((m.vis.global_.offwidth, m.vis.global_.offheight))
        raise RuntimeError("gladLoadGL error")

    with pytest.raises(render_cli.RenderError, match="RuntimeError: gladLoadGL error.*apt-get install libosmesa6"):
        _video(monkeypatch, no_context, tmp_path)
    assert sizes == [(1280, 720)]  # the framebuffer was raised to the video's size (on a copy)

    class Renderer:  # the context opens; drawing fails: that error, not the install hint
        def __init__(self, m, height, width):
            pass

        def update_scene(self, d, camera):
            raise ValueError("drawing failed")

        def close(self):
            pass

    with pytest.raises(ValueError, match="drawing failed"):
        _video(monkeypatch, Renderer, tmp_path)


@pytest.mark.parametrize("policy", ["hgg", "mpc_hgg"])
def test_render_method_policy_needs_a_checkpoint(tmp_path, monkeypatch, policy):
    from mpchgg_jax.eval import policies as P
    monkeypatch.setattr(P, "make_eval_env", _never("building the env"))
    monkeypatch.chdir(tmp_path)  # where the old code looked for a planner
    with pytest.raises(render_cli.RenderError, match=f"--policy {policy} needs --checkpoint"):
        render_cli.main(render_cli.Args(policy=policy, out=tmp_path / "r"))
    with pytest.raises(render_cli.RenderError, match="needs --checkpoint"):
        render_cli.method_episode(render_cli.Args(policy=policy), env=None)


@pytest.mark.parametrize("args, words", [
    (dict(task="Nope"), "unknown task 'Nope'"),
    (dict(task=TASK, policy="scripted"), "needs a registered task"),
    (dict(task=TASK, policy="mpc"), "--video none"),
])
def test_render_checks_the_task_before_building_anything(tmp_path, monkeypatch, args, words):
    import mpchgg_jax as M
    from mpchgg_jax.eval import policies as P
    monkeypatch.setattr(P, "make_eval_env", _never("building the env"))
    monkeypatch.setattr(M, "make_env", _never("building the env"))
    with pytest.raises(render_cli.RenderError, match=words):
        render_cli.main(render_cli.Args(out=tmp_path / "r", **args))


def test_render_file_names_have_no_colon():
    stem = render_cli.output_stem(render_cli.Args(task=TASK, policy="mpc", seed=3))
    assert ":" not in stem and stem == "Point-DynamicSquareObstacles_mpc_3"


@pytest.mark.parametrize("cli, words", [(render_cli, "OpenGL"), (rollout_cli, "Roll out the scripted")])
def test_render_and_rollout_help_show_the_module_docstring(capsys, cli, words):
    with pytest.raises(SystemExit) as e:
        cli.parse_args(["--help"])
    assert e.value.code == 0 and words in capsys.readouterr().out


# 6. sweep.py / eval_sweep.py: settings checked before the first group; failed groups exit non-zero --

SWEEP_TINY = ["--seeds", "1", "--num-envs", "2", "--num-cycles", "1", "--eval-every", "1",
              "--batch-size", "16", "--warmup-steps", "0", "--eval-episodes", "2",
              "--replay.size", "1000", "--no-plots"]


@pytest.mark.parametrize("flags, words", [
    (["--task", "Nope", "--grid", "ddpg.gamma=0.9,0.95"], "invalid choice 'Nope'; valid: DynamicSquareObstacles"),
    (["--task", "Point:Nope", "--grid", "ddpg.gamma=0.9"], "invalid choice 'Point:Nope'"),
    (["--grid", "env.episode_steps=5,0"], "episode_steps must be >= 1"),
    (["--task", "Push", "--physics", "gpu", "--grid", "ddpg.gamma=0.9"], None),  # tyro: not a choice
])
def test_sweep_checks_task_physics_and_env_overrides_first(tmp_path, monkeypatch, capsys, flags, words):
    monkeypatch.setattr(sw, "run_group", _never("a group's compile"))
    line = _refused(capsys, "sweep", [*flags, "--out", str(tmp_path / "s"), *SWEEP_TINY])
    assert ("gpu" if words is None else words) in line
    assert not (tmp_path / "s").exists()


def test_sweep_plan_builds_each_groups_task_spec():
    base = sweep_cli.Args().train
    settings = sw.grid_settings(sw.parse_grid(["env.episode_steps=5,0"]))
    sw.plan(base, settings)  # without env_spec the TaskSpec is not consulted (as before)
    with pytest.raises(sw.SweepSpecError, match="env.episode_steps.*episode_steps must be >= 1"):
        sw.plan(base, settings, env_spec=sw.EnvFactory("Point").spec)
    with pytest.raises(sw.SweepSpecError, match="physics"):
        sw.plan(base, settings[:1], env_spec=sw.EnvFactory("Push", "gpu").spec)
    assert sw.EnvFactory("Point:DynamicSquareObstacles").spec({"episode_steps": 7}).episode_steps == 7


@pytest.mark.heavy
def test_sweep_exits_non_zero_when_a_group_failed(tmp_path):
    """The script itself (its __main__), with the group's compile replaced by a failure."""
    code = ("import runpy, sys\n"
            "import mpchgg_jax.sweeps.learner as sw\n"
            "def boom(*a, **k):\n"
            "    raise RuntimeError('injected group failure')\n"
            "sw.run_group = boom\n"
            f"sys.argv = ['sweep.py', '--grid', 'ddpg.gamma=0.9', '--out', {str(tmp_path)!r}, *{SWEEP_TINY!r}]\n"
            f"runpy.run_path({str(EXPERIMENTS / 'sweep.py')!r}, run_name='__main__')\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                          cwd=tmp_path)
    assert done.returncode == 1, done.stderr[-2000:]
    assert "1 of 1 group(s) failed" in done.stderr
    results = json.loads((tmp_path / "results.json").read_text())  # still written
    assert results["trials"][0]["status"] == "failed" and len(results["failed_groups"]) == 1
    assert sweep_cli.exit_status({"groups": [{}], "failed_groups": []}) == 0


@pytest.mark.parametrize("field, words", [
    (dict(tolerances=(0, -1)), "tolerances"),
    (dict(latency_steps=-5), "latency_steps"),
    (dict(clock_s=0.0), "clock_s"),
    (dict(clock_s=float("nan")), "clock_s"),
])
def test_eval_sweep_checks_tolerances_latency_and_clock(field, words):
    with pytest.raises(ValueError, match=words):
        eval_sweep_cli.Args(grid=("mpc.w_slack=100",), **field)


def test_eval_sweep_unknown_task_is_one_line(tmp_path, capsys):
    line = _refused(capsys, "eval-sweep", ["--task", "Nope", "--grid", "mpc.w_slack=100", "--out", str(tmp_path / "e")])
    assert line.startswith("error: --task: invalid choice 'Nope'; valid: ")


def test_eval_sweep_failed_group_gives_a_non_zero_status(tmp_path, monkeypatch, capsys):
    from mpchgg_jax.sweeps import evaluation as es

    def boom(*a, **k):
        raise RuntimeError("injected group failure")

    monkeypatch.setattr(es, "make_group_eval", boom)
    res = eval_sweep_cli.main(["--task", TASK, "--grid", "mpc.w_slack=100,300", "mpc.horizon=4,8", "--no-vmap",
                               "--episodes", "2", "--latency-steps", "0", "--out", str(tmp_path)])
    assert (tmp_path / "results.json").is_file()
    capsys.readouterr()
    assert eval_sweep_cli.exit_status(res) == 1
    assert "4 of 4 group(s) failed" in capsys.readouterr().err
    assert eval_sweep_cli.exit_status({"groups": [{"group": 0}]}) == 0


# Nits --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("flags, words", [
    (["--num-envs", "0"], "num_envs must be >= 1"),
    (["--task", "Point", "--episode-steps", "-5"], "episode_steps must be >= 1"),
])
def test_train_config_errors_are_one_line(flags, words):
    with pytest.raises(SystemExit) as e:
        train_cli.parse_args(flags)
    assert isinstance(e.value.code, str) and e.value.code.startswith("error: ") and words in e.value.code
    assert "\n" not in e.value.code


def test_train_task_is_a_choice_listed_in_the_error(capsys):
    line = _refused(capsys, "train", ["--task", "Nope"])
    assert line.startswith("error: --task: invalid choice 'Nope'; valid: DynamicSquareObstacles,")
    assert "Point:DynamicSquareObstacles" in line


def test_train_out_that_is_a_file_is_refused_before_the_compile(afile, monkeypatch):
    monkeypatch.setattr(train_cli, "build_trainer", _never("building the trainer"))
    with pytest.raises(SystemExit, match="^error: .*cannot write there"):
        train_cli.main(["--task", "Point", "--out", str(afile), "--no-progress"])


def test_train_help_lists_every_setting(capsys):
    with pytest.raises(SystemExit) as e:
        train_cli.parse_args(["--help"])
    out = capsys.readouterr().out
    assert e.value.code == 0
    for words in ("--num-envs", "--ddpg.gamma", "--replay.her-ratio", "--hgg.c", "gpu-fast", "PRESET --help"):
        assert words in out, words


def test_train_interrupt_names_the_last_checkpoint(tmp_path, monkeypatch, capsys):
    from mpchgg_jax.rl import train as training

    trainer = types.SimpleNamespace(episode_steps=10, updates_per_cycle=1, utd=1.0, capacity_episodes=4)
    monkeypatch.setattr(train_cli, "build_trainer", lambda args: trainer)

    def interrupted(trainer, key, *, run_dir, **kw):
        for cycle in (3, 6):
            (run_dir / "checkpoints" / str(cycle)).mkdir(parents=True)
        raise KeyboardInterrupt

    monkeypatch.setattr(training, "train", interrupted)
    with pytest.raises(SystemExit) as e:
        try:
            train_cli.main(["--task", "Point", "--out", str(tmp_path), "--no-progress"])
        except KeyboardInterrupt:  # pytest would take it for the user's and stop the session
            pytest.fail("the KeyboardInterrupt escaped train.py's main")
    assert e.value.code == 130
    assert "interrupted; the last checkpoint is cycle 6; continue with --resume" in capsys.readouterr().err


def test_train_hgg_takes_the_learners_discount(monkeypatch):
    """--ddpg.gamma reaches HGG's value clip and L' unless --hgg.gamma is given."""
    from mpchgg_jax.hgg import hook
    seen = []
    monkeypatch.setattr(hook, "hgg_goal_hook", lambda env, cfg, num_envs, gamma=None: seen.append(
        cfg.resolve(env.spec, gamma).gamma))
    monkeypatch.setattr("mpchgg_jax.rl.train.make_train", lambda env, cfg, goal_hook=None: None)
    for flags, want in ((["--ddpg.gamma", "0.95"], 0.95), (["--ddpg.gamma", "0.95", "--hgg.gamma", "0.9"], 0.9)):
        train_cli.build_trainer(train_cli.parse_args(["--task", "Point:DynamicSquareObstacles", "--algo", "hgg"] + flags))
        assert seen[-1] == want


def test_rollout_checks_the_whole_task_list_first(tmp_path, monkeypatch):
    import mpchgg_jax as M
    monkeypatch.setattr(M, "make_env", _never("the first task's rollout"))
    with pytest.raises(SystemExit, match="unknown task.*'Nope'"):
        rollout_cli.main(rollout_cli.Args(tasks=("DynamicSquareObstacles", "Nope"), out=tmp_path / "ro"))
    assert not (tmp_path / "ro").exists()


def test_evaluate_clock_must_be_positive():
    for clock in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="clock_s"):
            evaluate_cli.Args(clock_s=clock)


def test_evaluate_restarts_flag():
    assert evaluate_cli.actor_overrides(evaluate_cli.Args(restarts=("none",)))[0]["restarts"] == ()
    assert evaluate_cli.actor_overrides(evaluate_cli.Args(restarts=("zero", "brake")))[0]["restarts"] == ("zero", "brake")
    assert "restarts" not in evaluate_cli.actor_overrides(evaluate_cli.Args())[0]  # the library default
    for bad in (("none", "zero"), ("brake", "brake"), ()):
        with pytest.raises(ValueError, match="restarts"):
            evaluate_cli.Args(restarts=bad)


def test_evaluate_paper_actor_is_algorithm_2_as_written():
    """--actor paper resolves to the ActorConfig class defaults (Algorithm 2 and the original code)
    on the task's own MPC problem (Ts = 0.01 s), not to the library's departures; a flag given
    beside it still wins; the default actor keeps the departures."""
    import mpchgg_jax as M
    from mpchgg_jax import mpc
    from mpchgg_jax.eval import policies as P
    from mpchgg_jax.eval.protocol import _actor_config

    spec = M.get_task("DynamicSquareObstacles")
    env = SimpleNamespace(spec=spec)
    paper = _actor_config(env, *evaluate_cli.actor_overrides(evaluate_cli.Args(actor="paper")))
    written = mpc.ActorConfig(mpc=mpc.MPCConfig.from_task(spec), control_dt=spec.control_dt,
                              servo_inertia=P.servo_inertia(spec.held))
    assert paper == written
    assert (paper.no_plan, paper.finger, paper.fallback_check, paper.restarts, paper.mpc.dt) == (
        "decelerate", "planner", False, (), 0.01)
    soft = _actor_config(env, *evaluate_cli.actor_overrides(evaluate_cli.Args(actor="paper", no_plan="soft")))
    assert soft.no_plan == "soft" and soft.finger == "planner"
    default = _actor_config(env, *evaluate_cli.actor_overrides(evaluate_cli.Args()))
    assert (default.no_plan, default.finger, default.fallback_check, default.mpc.dt) == ("soft", "closed", True, 0.02)
    assert _actor_config(env, *evaluate_cli.actor_overrides(evaluate_cli.Args(fallback=False))).fallback is False


@pytest.mark.parametrize("text, words", [("[1, 2]", "JSON list"), ('"x"', "JSON str"), ("{bad", "not valid JSON"),
                                         ('{"format": "mpchgg_jax.results/1", "entries": 3}', "entries")])
def test_load_results_names_the_file(tmp_path, text, words):
    path = tmp_path / "results.json"
    path.write_text(text)
    with pytest.raises(ValueError, match=words) as e:
        R.load_results(path)
    assert str(path) in str(e.value)
    with pytest.raises(SystemExit, match=words):
        report_cli.main([str(path), "--out", str(tmp_path / "rep")])


def test_reproduce_paper_actor_adds_an_evaluation_of_algorithm_2(tmp_path):
    """--paper-actor: each planner is evaluated a second time with the paper's actor, into its own
    folder and under its own planner label; HGG alone has no actor and runs once."""
    args = study_lib.StudyConfig(tasks=(TASK,), preset="cpu", etas=(-4.0, -1.0), paper_actor=True, out=tmp_path)
    run = tmp_path / "train" / "p"
    default = study_lib.eval_config(args, TASK, -4.0, run, first=True)
    paper = study_lib.eval_config(args, TASK, -4.0, run, first=True, actor="paper")
    assert default.actor == "default" and default.methods == ("hgg", "mpc", "mpc_hgg")
    assert paper.actor == "paper" and paper.methods == ("mpc", "mpc_hgg")
    assert paper.variant == "eta=-4 paper-actor" and default.variant == "eta=-4"
    assert paper.out != default.out and paper.out.parent == default.out.parent
    later = study_lib.eval_config(args, TASK, -1.0, run, first=False, actor="paper")
    assert later.methods == ("mpc_hgg",)  # MPC alone only beside the first η
    study_lib.check_settings(args, [TASK])  # both actors' settings are valid
    assert study_lib.eval_config(dataclasses.replace(args, methods=("hgg",)), TASK, -4.0, run, True, "paper") is None
