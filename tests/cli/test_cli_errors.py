"""One error path for every command line: each bad input ends with exactly one ``error:`` line on
stderr and exit status 2, whichever tool and whichever kind of mistake (a flag the parser refuses, a
setting a config refuses, an unknown task or preset, an output that cannot be written)."""

from __future__ import annotations

import subprocess
import sys

import pytest

from mpchgg_jax import cli

TASK = "Point:DynamicSquareObstacles"

# (argv, a piece of the message); {file} is a plain file, {missing} a path that does not exist
BAD_INPUTS = [
    (["train", "--task", "Nope"], "--task: invalid choice 'Nope'; valid: DynamicSquareObstacles,"),
    (["train", "gpuu"], "unknown preset 'gpuu'; valid: cpu, paper, gpu, gpu-fast"),
    (["train", "--task", "Point", "--num-envs", "0"], "num_envs must be >= 1, got 0"),
    (["train", "--num-envs", "abc"], "--num-envs"),
    (["train", "--resume", "--out", "{missing}", "--run-name", "r"], "nothing to resume"),
    (["evaluate", "--tasks", "Nope"], "invalid choice 'Nope'; valid: all,"),
    (["evaluate", "--actor", "maybe"], "invalid choice 'maybe'"),
    (["evaluate", "--methods", "mpc", "--tasks", TASK, "--out", "{file}"], "is a file, not a folder"),
    (["reproduce", "--preset", "fast"], "valid: paper, cpu, gpu, gpu-fast"),
    (["sweep", "--bogus"], "unrecognized arguments: --bogus"),
    (["sweep", "--grid", "ddpg.gama=0.9"], "ddpg.gama"),
    (["train", "--num-cycles", "5", "--total-env-steps", "100"], "pass one of them"),
    (["render", "--policy", "hgg"], "--policy hgg needs --checkpoint"),
    (["bench", "--batches", "0"], "batches must be >= 1"),
    (["eval-sweep", "--grid", "foo=1"], "unknown evaluation sweep key 'foo'"),
    (["rollout", "--num-envs", "0"], "--num-envs must be >= 1, got 0"),
    (["report", "{missing}/results.json"], "no results file at"),
    (["demo", "--task", "Push"], "--task: invalid choice 'Push'; valid: DynamicSquareObstacles,"),
    (["demo", "--episodes", "0"], "episodes and runs must be >= 1, got 0"),
    (["nothing"], "unknown command 'nothing'; valid: train, evaluate"),
]


def _fill(argv, tmp_path):
    (tmp_path / "a-file").write_text("x")
    return [a.format(file=tmp_path / "a-file", missing=tmp_path / "missing") for a in argv]


def _check(code, stdout, stderr, piece):
    lines = stderr.strip().splitlines()
    assert code == cli.EXIT_USAGE, stderr
    assert len(lines) == 1 and lines[0].startswith("error: "), stderr
    assert piece in lines[0], lines[0]
    for internal in ("__tyro", "SystemExit", "Traceback", "error: error:"):
        assert internal not in lines[0]
    assert "Failed to import" not in stdout


@pytest.mark.heavy
@pytest.mark.parametrize(("argv", "piece"), BAD_INPUTS, ids=[" ".join(a) for a, _ in BAD_INPUTS])
def test_bad_input_gives_one_error_line_and_exit_2(argv, piece, tmp_path):
    done = subprocess.run([sys.executable, "-m", "mpchgg_jax", *_fill(argv, tmp_path)], capture_output=True,
                          text=True, timeout=300, cwd=tmp_path)
    _check(done.returncode, done.stdout, done.stderr, piece)


@pytest.mark.parametrize(("argv", "piece"), [BAD_INPUTS[1], BAD_INPUTS[6], BAD_INPUTS[8], BAD_INPUTS[-1]])
def test_bad_input_in_process(argv, piece, tmp_path, capsys):
    """The same error path through ``mpchgg_jax.cli.main`` in this process (parse-time refusals)."""
    with pytest.raises(SystemExit) as e:
        cli.main(_fill(argv, tmp_path))
    out = capsys.readouterr()
    _check(e.value.code, out.out, out.err, piece)


def test_help_lists_every_command_with_one_line_each(capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["--help"])
    assert e.value.code == 0
    lines = capsys.readouterr().out.splitlines()
    for name in ("train", "evaluate", "reproduce", "sweep", "eval-sweep", "render", "report", "rollout", "demo"):
        assert sum(line.split()[:1] == [name] for line in lines) == 1, name


def test_a_command_help_is_that_tool_s_help(capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["reproduce", "--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: mpchgg reproduce") and "--preset" in out and "--etas" in out


def test_task_names_a_task_in_every_tool():
    """--task (train, render, sweep) is also evaluate's and reproduce's flag (--tasks there)."""
    import tyro

    from mpchgg_jax.cli import evaluate, reproduce
    for module in (evaluate, reproduce):
        assert tyro.cli(module.Args, args=["--task", TASK]).tasks == (TASK,)
        assert tyro.cli(module.Args, args=["--tasks", TASK, "all"]).tasks == (TASK, "all")


@pytest.mark.parametrize(("total", "cycles"), [(10_000, 13), (8_000, 10), (1, 1)])
def test_total_env_steps_sets_the_fewest_cycles_that_reach_it(total, cycles):
    from mpchgg_jax.cli import train
    args = train.parse_args(["cpu", "--task", "Point", "--num-envs", "16", "--episode-steps", "50",
                             "--total-env-steps", str(total)])
    assert args.train.num_cycles == cycles  # ceil(total / (16 envs × 50 steps))
    assert (cycles - 1) * 16 * 50 < total <= cycles * 16 * 50
    assert args.total_env_steps is None  # resolved: the saved settings hold the cycles


def test_total_env_steps_and_num_cycles_together_are_refused(capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["train", "--task", "Point", "--num-cycles", "3", "--total-env-steps", "1000"])
    _check(e.value.code, "", capsys.readouterr().err, "pass one of them")
    with pytest.raises(SystemExit) as e:
        cli.main(["train", "--task", "Point", "--total-env-steps", "0"])
    _check(e.value.code, "", capsys.readouterr().err, "total_env_steps must be an integer >= 1")
