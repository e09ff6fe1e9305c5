"""Nothing lost, nothing silently wrong: a rerun never takes another run's results for its own, never
replaces a folder of other results unasked, and an interrupted evaluation keeps what it finished.

Every test drives the command lines in experiments/ as a user would (a subprocess), or the public
library API."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import tarfile
import time
from pathlib import Path

import pytest

from mpchgg_jax.eval import report as R
from mpchgg_jax.rl.config import DDPGConfig, ReplayConfig, TrainConfig
from mpchgg_jax.sweeps import learner as sw

EXPERIMENTS = Path(__file__).resolve().parents[2] / "experiments"
TASK = "Point:DynamicSquareObstacles"
OTHER_TASK = "Point:DynamicMixedObstacles"
SWEEP_TINY = ["--num-envs", "8", "--batch-size", "64", "--utd", "1", "--num-cycles", "2",
              "--warmup-steps", "0", "--eval-every", "2", "--eval-episodes", "8",
              "--replay.size", "2000", "--ddpg.hidden", "8", "8", "--seeds", "1", "--no-plots"]
# evaluate.py's smallest protocol: the MPC baseline (no planner), 2 episodes of a 0.1 s clock
EVAL_TINY = ["--methods", "mpc", "--predictor", "true", "--episodes", "2", "--runs", "1", "--clock-s", "0.1"]


def _cli(script: str, *argv: str, timeout: float = 600, cwd=None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(EXPERIMENTS / script), *argv], capture_output=True, text=True,
                          timeout=timeout, cwd=cwd)


def _ok(done: subprocess.CompletedProcess) -> subprocess.CompletedProcess:
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    return done


def _error_line(done: subprocess.CompletedProcess) -> str:
    """The one 'error:' line of a refused command (non-zero status, no traceback)."""
    assert done.returncode != 0, done.stdout[-2000:]
    assert "Traceback" not in done.stderr, done.stderr[-3000:]
    lines = [line for line in done.stderr.splitlines() if line.startswith("error:")]
    assert len(lines) == 1, done.stderr[-3000:]
    return lines[0]


def _tree(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


# Sweeps: a group's resume key covers the task and the physics -------------------------------------

def test_sweep_group_ids_differ_by_task_and_physics():
    """The same settings on another task, another physics or another task spec are other groups;
    the same task and physics are the same group (a restart skips it)."""
    base = TrainConfig(num_envs=8, batch_size=64, num_cycles=2, eval_every=2, replay=ReplayConfig(size=2000),
                       ddpg=DDPGConfig(hidden=(8, 8)))
    settings = [{"ddpg.gamma": 0.9}]
    (group,) = sw.plan(base, settings)

    def gid(task, physics="mjx", overrides=None):
        return group.fingerprint([0], settings, env=sw.EnvFactory(task, physics).identity(overrides or {}))

    ids = {gid("Point"), gid(TASK), gid("DynamicSquareObstacles"), gid("DynamicSquareObstacles", "native"),
           gid("Push"), gid(TASK, overrides={"episode_steps": 7})}
    assert len(ids) == 6
    assert gid("Push") == gid("Push")
    assert gid("Point", "mjx") == gid("Point", "native")  # the point env has one physics
    assert sw.EnvFactory("Push", "native").identity()["spec"]["name"] == "Push"


@pytest.mark.slow  # the group-id test covers the key in the default tier; this is the CLI end to end
def test_sweep_rerun_with_another_task_computes_its_own_groups(tmp_path):
    """A second sweep into the same --out with another --task must not take the first task's
    finished groups for its own."""
    out = str(tmp_path / "sweep")
    _ok(_cli("sweep.py", "--grid", "ddpg.gamma=0.9", "--task", "Point", "--out", out, *SWEEP_TINY))
    first = json.loads((tmp_path / "sweep" / "results.json").read_text())
    assert first["task"] == "Point"
    again = _ok(_cli("sweep.py", "--grid", "ddpg.gamma=0.9", "--task", TASK, "--out", out, *SWEEP_TINY))
    assert "finished earlier" not in again.stdout, again.stdout
    records = [json.loads(p.read_text()) for p in (tmp_path / "sweep" / "groups").glob("*.json")]
    assert sorted(r["task"] for r in records) == sorted(["Point", TASK])
    # the same task again: its group is skipped
    third = _ok(_cli("sweep.py", "--grid", "ddpg.gamma=0.9", "--task", TASK, "--out", out, *SWEEP_TINY))
    assert "finished earlier, skipped" in third.stdout


# Report merge: two entries of one key are an error naming both sources ------------------------------

def _summary(s0):
    return {"success@0": s0, "success@1": s0, "success@2": s0, "collision_events": 0.0, "collision_steps": 0.0,
            "collision_free": 1.0, "time_to_goal": 1.0, "mpc_infeasible": 0.0, "nonfinite_actions": 0.0,
            "episodes": 10.0, "steps": 240.0}


def _results(s0, variant="eta=-4", method="mpc_hgg"):
    return R.make_results([R.make_entry("DynamicSquareObstacles", method, "true", [_summary(s0)], variant=variant)],
                          meta={"clock_s": 2.4})


def test_merge_refuses_two_entries_of_one_key_naming_both_sources():
    with pytest.raises(ValueError) as e:
        R.merge_results([_results(0.5), _results(0.9)], sources=["runs/a/results.json", "runs/b/results.json"])
    msg = str(e.value)
    assert "runs/a/results.json" in msg and "runs/b/results.json" in msg
    assert "DynamicSquareObstacles" in msg and "mpc_hgg" in msg and "eta=-4" in msg
    with pytest.raises(ValueError, match="result 0.*result 1"):
        R.merge_results([_results(0.5), _results(0.9)])
    # other variants or methods are other rows
    merged = R.merge_results([_results(0.5), _results(0.9, variant="eta=-1"), _results(0.7, method="hgg")])
    assert sorted(e["mean"]["success@0"] for e in merged["entries"]) == [0.5, 0.7, 0.9]


@pytest.mark.heavy
def test_report_cli_refuses_a_duplicate_entry_and_writes_nothing(tmp_path):
    for name, s0 in (("a", 0.5), ("b", 0.9)):
        (tmp_path / name).mkdir()
        (tmp_path / name / "results.json").write_text(json.dumps(_results(s0)))
    done = _cli("report.py", str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(tmp_path / "rep"),
                "--no-figures", timeout=300)
    line = _error_line(done)
    assert str(tmp_path / "a" / "results.json") in line and str(tmp_path / "b" / "results.json") in line
    assert "duplicate" in line
    assert not (tmp_path / "rep" / "results.json").exists()


# evaluate.py: an existing --out is not replaced unasked; each task is saved as it finishes -----------

@pytest.mark.heavy
def test_evaluate_refuses_to_replace_another_evaluation(tmp_path):
    """--out holding results.json (and figures) of another evaluation: refused with one error line
    before any rollout, every file left as it was."""
    out = tmp_path / "eval"
    R.write_report(out, _results(0.5), figures=True)
    (out / "episode_DynamicSquareObstacles.png").write_bytes(b"a picture")
    before = _tree(out)
    done = _cli("evaluate.py", *EVAL_TINY, "--tasks", TASK, "--out", str(out), timeout=300)
    line = _error_line(done)
    assert str(out) in line and "--overwrite" in line
    assert _tree(out) == before


def test_evaluate_main_refuses_an_out_of_other_results_before_any_rollout(tmp_path, monkeypatch, capsys):
    """The same refusal through ``mpchgg evaluate`` in this process (no subprocess): a rollout or a
    write would fail the test."""
    from mpchgg_jax import cli
    from mpchgg_jax.eval import policies as P

    def never(*a, **k):
        raise AssertionError("an episode runner was built: the folder should have been refused before")

    monkeypatch.setattr(P, "make_episode_runner", never)
    monkeypatch.setattr(R, "write_report", never)
    out = tmp_path / "eval"
    out.mkdir()
    (out / "results.json").write_text(json.dumps(_results(0.5)))
    before = _tree(out)
    with pytest.raises(SystemExit) as e:
        cli.main(["evaluate", *EVAL_TINY, "--tasks", TASK, "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and len(err) == 1 and err[0].startswith("error:") and "--overwrite" in err[0]
    assert _tree(out) == before


def _nan_as_none(runs: list[dict]) -> list[dict]:
    """Run summaries as results.json writes them (strict JSON: NaN as null)."""
    return [{k: None if v is None or v != v else v for k, v in r.items()} for r in runs]


def _wait_for(path: Path, proc: subprocess.Popen, timeout: float) -> bool:
    """True once ``path`` exists while ``proc`` still runs; False if ``proc`` ends first."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if path.exists():
            return proc.poll() is None
        if proc.poll() is not None:
            return False
        time.sleep(0.2)
    raise AssertionError(f"{path} did not appear within {timeout} s")


@pytest.mark.heavy
def test_evaluate_keeps_finished_tasks_through_a_kill_and_resumes(tmp_path):
    """Two tasks; kill -9 once the first is saved (the second still compiling): a rerun reads the
    first back and runs only the second; other settings are refused, --overwrite starts afresh."""
    out = tmp_path / "eval"
    argv = [*EVAL_TINY, "--tasks", TASK, OTHER_TASK, "--no-figures", "--out", str(out)]
    first_file = out / "tasks" / (TASK.replace(":", "-") + ".json")
    with open(tmp_path / "log", "w") as log:
        proc = subprocess.Popen([sys.executable, str(EXPERIMENTS / "evaluate.py"), *argv], stdout=log,
                                stderr=subprocess.STDOUT)
        try:
            saved_while_running = _wait_for(first_file, proc, timeout=600)
        finally:
            if proc.poll() is None:
                os.kill(proc.pid, signal.SIGKILL)
            proc.wait()
    assert saved_while_running, "the first task's results were not saved before the evaluation ended:\n" + \
        (tmp_path / "log").read_text()[-3000:]
    assert not (out / "results.json").exists()
    saved = json.loads(first_file.read_text())
    assert [e["task"] for e in saved["entries"]] == [TASK]

    resumed = _ok(_cli("evaluate.py", *argv))
    assert f"{TASK:28s} finished earlier" in resumed.stdout
    assert f"{OTHER_TASK:28s} finished earlier" not in resumed.stdout
    results = json.loads((out / "results.json").read_text())
    assert [e["task"] for e in results["entries"]] == [TASK, OTHER_TASK]
    assert _nan_as_none(results["entries"][0]["runs"]) == _nan_as_none(saved["entries"][0]["runs"])
    kept = _tree(out)

    line = _error_line(_cli("evaluate.py", *argv, "--seed", "1"))
    assert "seed: 0 there, 1 here" in line and "--overwrite" in line
    assert _tree(out) == kept

    _ok(_cli("evaluate.py", *argv, "--seed", "1", "--overwrite"))
    assert json.loads((out / "results.json").read_text())["meta"]["seed"] == 1


# reproduce.py end to end on one task and one η; its bookkeeping --------------------------------------

STUDY = ["--tasks", TASK, "--etas", "-4", "--preset", "cpu", "--episodes", "2", "--runs", "1", "--clock-s", "0.3",
         "--predictor", "true",
         "--train-args=--num-cycles 2 --eval-every 2 --warmup-steps 100 --num-envs 2 --ddpg.hidden 16 16"]
PLANNER = f"{TASK.replace(':', '-')}-eta-4"


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    """One reproduce.py study (train → evaluate → report) and its output."""
    out = tmp_path_factory.mktemp("study")
    done = _ok(_cli("reproduce.py", *STUDY, "--out", str(out)))
    return out, done


@pytest.mark.heavy
def test_reproduce_one_task_one_eta_end_to_end(study):
    out, done = study
    report = json.loads((out / "report" / "results.json").read_text())
    assert {(e["task"], e["method"], e["variant"]) for e in report["entries"]} == {
        (TASK, "hgg", "eta=-4"), (TASK, "mpc", "eta=-4"), (TASK, "mpc_hgg", "eta=-4")}
    for e in report["entries"]:
        assert len(e["runs"]) == 1 and e["runs"][0]["episodes"] == 2 and 0.0 <= e["mean"]["success@0"] <= 1.0
    wall = json.loads((out / "train" / PLANNER / "wall.json").read_text())
    assert len(wall["segments"]) == 1 and wall["train_s"] == wall["segments"][0]["train_s"] > 0
    assert wall["segments"][0]["finished"] is True
    evaluation = json.loads((out / "eval" / TASK.replace(":", "-") / "eta-4" / "results.json").read_text())
    fp = evaluation["meta"]["fingerprint"]
    assert len(fp["tasks"][TASK]["planner_sha256"]) == 64 and len(fp["tasks"][TASK]["settings_sha256"]) == 64
    md = (out / "report" / "results.md").read_text()
    assert "## Wall-clock per task" in md and f"| {TASK} η=-4 |" in md
    with tarfile.open(out / "reproduce.tar.gz") as tar:
        names = set(tar.getnames())
    assert {"report/results.json", "report/results.md", f"planners/{PLANNER}/best_policy/policy.json"} <= names


@pytest.mark.heavy
def test_reproduce_rerun_skips_every_step_and_keeps_the_results(study, tmp_path):
    out = tmp_path / "study"
    shutil.copytree(study[0], out)
    before = json.loads((out / "report" / "results.json").read_text())["entries"]
    again = _ok(_cli("reproduce.py", *STUDY, "--out", str(out)))
    assert "trained already, skipping" in again.stdout and "evaluated already, skipping" in again.stdout
    assert json.loads((out / "report" / "results.json").read_text())["entries"] == before


@pytest.mark.heavy
def test_reproduce_reevaluates_a_changed_planner_and_adds_up_resumed_training(study, tmp_path):
    """An evaluation whose planner weights have changed since is run again, not reused; a training
    resumed from its checkpoint adds a segment to wall.json (the total is their sum)."""
    import flax.serialization
    import jax

    from mpchgg_jax.rl.checkpoint import load_policy

    out = tmp_path / "study"
    shutil.copytree(study[0], out)
    run = out / "train" / PLANNER
    eval_file = out / "eval" / TASK.replace(":", "-") / "eta-4" / "results.json"

    # Other weights in the planner's export: the evaluation of the old ones is not reused.
    old = json.loads(eval_file.read_text())["meta"]["fingerprint"]["tasks"][TASK]["planner_sha256"]
    loaded = load_policy(run / "best_policy")
    moved = jax.tree.map(lambda x: x + 0.05, loaded.policy)
    blob = flax.serialization.to_bytes(jax.device_get(moved))
    (run / "best_policy" / "policy.msgpack").write_bytes(blob)
    # ...exported whole: the metadata names the new weights, as a real export's does
    info = json.loads((run / "best_policy" / "policy.json").read_text())
    info["weights_sha256"] = hashlib.sha256(blob).hexdigest()
    (run / "best_policy" / "policy.json").write_text(json.dumps(info, indent=2))
    again = _ok(_cli("reproduce.py", *STUDY, "--out", str(out)))
    assert "evaluating again" in again.stdout and "evaluated already" not in again.stdout
    new = json.loads(eval_file.read_text())["meta"]["fingerprint"]["tasks"][TASK]["planner_sha256"]
    assert new != old

    # As if the training had stopped after its last checkpoint: the rerun resumes it.
    one = json.loads((run / "wall.json").read_text())
    shutil.rmtree(run / "final_policy")
    resumed = _ok(_cli("reproduce.py", *STUDY, "--out", str(out)))
    assert "--resume" in resumed.stdout
    assert "evaluated already, skipping" in resumed.stdout  # the same best_policy as evaluated: reused
    two = json.loads((run / "wall.json").read_text())
    assert len(two["segments"]) == 2 and two["segments"][0] == one["segments"][0]
    assert two["segments"][1]["resumed"] is True
    assert two["train_s"] == pytest.approx(sum(s["train_s"] for s in two["segments"]))
