"""Report writer: table next to the paper, strict JSON, figures, and the evaluate CLI on a tiny run."""

import json
import math

import pytest

from mpchgg_jax.cli import evaluate as evaluate
from mpchgg_jax.cli import report as report_cli
from mpchgg_jax.eval import report as R
from mpchgg_jax.eval import scoring as E

TASK = "Point:DynamicSquareObstacles"


def _summary(s0, ttg=1.0, infeasible=0.1):
    return {"success@0": s0, "success@1": min(1.0, s0 + 0.1), "success@2": min(1.0, s0 + 0.2),
            "collision_events": 0.5, "collision_steps": 3.0, "collision_free": s0, "time_to_goal": ttg,
            "mpc_infeasible": infeasible, "mpc_fallback": 0.05, "mpc_decelerate": 0.0, "nonfinite_actions": 0.0,
            "episodes": 10.0, "steps": 240.0}


@pytest.fixture(scope="module")
def cli_run(tmp_path_factory):
    """evaluate.py on the point env: MPC-only, 2 episodes × 2 runs, a 0.3 s clock (30 steps at 100 Hz)."""
    out = tmp_path_factory.mktemp("eval")
    results = evaluate.main(["--methods", "mpc", "--tasks", TASK, "--episodes", "2", "--runs", "2",
                             "--predictor", "true", "--clock-s", "0.3", "--tolerances", "0", "2", "4",
                             "--command", "paper", "--stage-dt", "0.02", "--out", str(out)])
    return out, results


@pytest.mark.heavy
def test_cli_writes_table_json_and_figures(cli_run):
    out, results = cli_run
    names = {p.name for p in out.iterdir()}
    assert {"results.json", "results.md", "success_Point-DynamicSquareObstacles.png",
            "episode_Point-DynamicSquareObstacles.png"} <= names
    data = json.loads((out / "results.json").read_text(), parse_constant=lambda c: pytest.fail(f"non-strict {c}"))
    assert data["tolerances"] == [0, 2, 4]
    (entry,) = data["entries"]
    assert entry["method"] == "mpc" and entry["predictor"] == "true" and len(entry["runs"]) == 2
    assert entry["steps"] == 30 and entry["runs"][0]["steps"] == 30
    assert 0.0 <= entry["mean"]["mpc_infeasible"] <= 1.0
    assert entry["actor"]["command"] == "paper" and entry["actor"]["stage_dt"] == pytest.approx(0.02)
    assert data["meta"]["mpc_overrides"] == {"dt": 0.02}
    assert {"events_feasible", "events_fallback", "events_no_plan"} <= set(entry["mean"])
    md = (out / "results.md").read_text()
    assert "success N=4" in md and "2 × 2" in md and "MPC infeasible" in md and "N=8×20 ms" in md
    assert data["meta"]["device"] and data["meta"]["jax"]
    assert R.load_results(out / "results.json")["entries"][0]["task"] == TASK
    assert results["entries"][0]["mean"]["success@0"] == pytest.approx(entry["mean"]["success@0"])
    # both runs went in one batched call of 2 × 2 episodes
    assert entry["group_calls"] == 1 and entry["episodes_per_call"] == 4


@pytest.mark.heavy
def test_cli_splits_runs_into_calls_of_max_batch(tmp_path):
    """--max-batch 2 with 3 runs of 2 episodes: one run per call, three calls, three run entries."""
    results = evaluate.main(["--methods", "mpc", "--tasks", TASK, "--episodes", "2", "--runs", "3",
                             "--predictor", "true", "--clock-s", "0.1", "--max-batch", "2", "--no-figures",
                             "--out", str(tmp_path)])
    (entry,) = results["entries"]
    assert entry["group_calls"] == 3 and entry["episodes_per_call"] == 2 and len(entry["runs"]) == 3
    with pytest.raises(ValueError, match="max_batch"):
        evaluate.Args(max_batch=0)


def test_table_next_to_the_paper_and_mean_std(tmp_path):
    runs = [_summary(0.9), _summary(1.0, ttg=float("nan"))]
    e = R.make_entry("DynamicSquareObstacles", "mpc_hgg", "true", runs, variant="eta=-4")
    assert e["mean"]["success@0"] == pytest.approx(0.95) and e["std"]["success@0"] == pytest.approx(0.05)
    assert e["mean"]["time_to_goal"] == pytest.approx(1.0)  # NaN runs left out
    hgg = R.make_entry("DynamicSquareObstacles", "hgg", "true", [_summary(0.5, infeasible=float("nan"))])
    assert hgg["predictor"] is None and math.isnan(hgg["mean"]["mpc_infeasible"])
    results = R.make_results([hgg, e], (0, 1, 2), {"clock_s": 2.4})
    table = R.markdown_table(results)
    row = next(line for line in table.splitlines() if "MPC-HGG" in line)
    assert "0.95 ± 0.05" in row and "1.00 / 1.00 / 1.00" in row and "-0.05" in row and "eta=-4" in row
    hrow = next(line for line in table.splitlines() if "| HGG |" in line)
    assert "0.75 / 0.82 / 0.85" in hrow and "-0.25" in hrow
    paths = R.write_report(tmp_path, results)
    assert (tmp_path / "success_DynamicSquareObstacles_eta-4.png").exists()
    assert json.loads(paths["json"].read_text())["entries"][0]["mean"]["mpc_infeasible"] is None
    merged = R.merge_results([results, R.make_results([R.make_entry("DynamicSquareObstacles", "mpc", "true",
                                                                    [_summary(0.7)])])])
    assert len(merged["entries"]) == 3
    # MPC alone has no planner: the study files it beside the first η's, but the table says so
    mpc = R.make_entry("DynamicSquareObstacles", "mpc", "true", [_summary(0.5)], variant="eta=-4")
    mrow = next(line for line in R.markdown_table(R.make_results([mpc, e])).splitlines() if "| MPC |" in line)
    assert mrow.split(" | ")[3] == "—" and "eta=-4" not in mrow
    assert R.paper_differences(R.make_results([mpc]))[0].startswith("DynamicSquareObstacles MPC N=0:")


def test_aggregate_and_record_summary():
    agg = E.aggregate_runs([{"a": 1.0, "b": float("nan")}, {"a": 3.0, "b": float("nan")}])
    assert agg["mean"]["a"] == 2.0 and agg["std"]["a"] == 1.0 and math.isnan(agg["mean"]["b"])
    with pytest.raises(ValueError):
        E.aggregate_runs([])


def test_cli_errors(tmp_path, capsys):
    with pytest.raises((SystemExit, ValueError), match="mpchgg train"):
        evaluate.main(["--methods", "mpc_hgg", "--tasks", TASK, "--out", str(tmp_path)])
    with pytest.raises((SystemExit, ValueError), match="mpchgg train"):
        evaluate.main(["--methods", "hgg", "--tasks", TASK, "--checkpoint", str(tmp_path / "none"),
                       "--out", str(tmp_path)])
    with pytest.raises((SystemExit, ValueError), match="horizon"):
        evaluate.main(["--methods", "mpc", "--tasks", TASK, "--horizon", "0", "--out", str(tmp_path)])
    with pytest.raises(ValueError, match="unknown task 'NoSuchTask'"):  # the library's own check
        evaluate.expand_tasks(["NoSuchTask"])


@pytest.mark.slow
def test_reproduce_smoke(tmp_path):
    """reproduce.py on the point env: train two tiny planners (their evaluations compiled in the
    background meanwhile), evaluate, report, archive; a rerun skips all."""
    from mpchgg_jax.cli import reproduce as reproduce
    argv = ["--tasks", TASK, "--preset", "cpu", "--episodes", "2", "--runs", "1", "--clock-s", "0.3",
            "--predictor", "true", "--out", str(tmp_path), "--precompile", "on",
            "--train-args=--num-cycles 2 --eval-every 2 --warmup-steps 100 --num-envs 2 --ddpg.hidden 16 16"]
    report = reproduce.main(argv)
    data = json.loads((report / "results.json").read_text())
    assert {(e["method"], e["variant"]) for e in data["entries"]} == {
        ("hgg", "eta=-4"), ("mpc", "eta=-4"), ("mpc_hgg", "eta=-4"), ("hgg", "eta=-1"), ("mpc_hgg", "eta=-1")}
    assert (tmp_path / "reproduce.tar.gz").is_file()
    # every planner's episode picture, told apart by its η
    assert {p.name for p in report.glob("episode_*.png")} == {
        f"episode_{TASK.replace(':', '-')}_eta{eta}.png" for eta in ("-4", "-1")}
    # The rerun skips training and evaluation (their folders stay byte for byte as they were) and
    # writes the report again from them (a report file removed in between comes back, the same).
    def files(folder):
        return {p.relative_to(folder): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}

    done = {d: files(tmp_path / d) for d in ("train", "eval")}
    assert any(p.name == "policy.json" for p in done["train"]) and any(p.name == "results.json" for p in done["eval"])
    table = (report / "results.md").read_bytes()
    (report / "results.md").unlink()
    (report / "results.json").unlink()
    reproduce.main(argv)
    for d, before in done.items():
        assert files(tmp_path / d) == before, f"{d}/ changed on a rerun that should skip it"
    again = json.loads((report / "results.json").read_text())
    assert again["entries"] == data["entries"]
    assert again["meta"]["wall_clock"] == data["meta"]["wall_clock"]  # the first run's times, read back
    assert all(v["train_s"] > 0 and v["eval_s"] > 0 for v in again["meta"]["wall_clock"].values())
    assert (report / "results.md").read_bytes() == table


@pytest.mark.heavy
def test_report_cli_merges_results_and_lists_paper_differences(cli_run, tmp_path):
    out, _ = cli_run
    other = R.make_results([R.make_entry("DynamicSquareObstacles", "mpc_hgg", "true", [_summary(0.5)] * 2)],
                           tolerances=(0, 2, 4), meta={"clock_s": 2.4})
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "results.json").write_text(json.dumps(other))
    merged = report_cli.main([str(out), str(tmp_path / "b" / "results.json"), "--out", str(tmp_path / "rep")])
    assert {(e["task"], e["method"]) for e in merged["entries"]} == {(TASK, "mpc"), ("DynamicSquareObstacles", "mpc_hgg")}
    md = (tmp_path / "rep" / "results.md").read_text()
    assert "DynamicSquareObstacles MPC-HGG N=0: 0.50 vs paper 1.00 (-0.50)" in md  # paper's MPC-HGG: 1.0
    assert (tmp_path / "rep" / "episode_Point-DynamicSquareObstacles.png").is_file()  # copied from the input
    bad = R.make_results([], tolerances=(0, 1, 2))
    (tmp_path / "bad.json").write_text(json.dumps(bad))
    with pytest.raises(SystemExit, match="cannot merge"):  # tolerances differ
        report_cli.main([str(out), str(tmp_path / "bad.json"), "--out", str(tmp_path / "rep2")])
    with pytest.raises(SystemExit, match="no results file"):
        report_cli.main([str(tmp_path / "missing"), "--out", str(tmp_path / "rep3")])
