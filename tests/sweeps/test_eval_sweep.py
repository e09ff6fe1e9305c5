"""Evaluation sweeps over a fixed planner: spec errors before any compile, which keys are vmapped,
a vmapped group equal to each setting compiled alone, the CLI (table, JSON, a failing group)."""

import json

import jax
import numpy as np
import pytest

from mpchgg_jax.cli import eval_sweep as eval_cli
from mpchgg_jax.eval import policies as P
from mpchgg_jax.sweeps import evaluation as es

TASK = "Point:DynamicSquareObstacles"


@pytest.fixture(scope="module")
def env():
    return P.make_eval_env(TASK, "mpc", clock_s=0.4)


@pytest.fixture(scope="module")
def base(env):
    return P.default_actor_config(env.spec, env.spec.control_dt)


def _refused(capsys, command: str, argv: list[str]) -> str:
    """``mpchgg <command> <argv>`` as a user runs it: exit status 2 and one ``error:`` line, returned."""
    from mpchgg_jax.cli import run_command

    capsys.readouterr()
    code = run_command(command, list(argv))
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and err and err[-1].startswith("error: "), (code, err)
    return err[-1]


@pytest.mark.parametrize("entry, words", [
    ("mpc.w_slak=1", ["mpc.w_slak", "w_slak"]),
    ("mpc.horizon=2.5", ["mpc.horizon", "2.5"]),
    ("mpc.w_slack=abc", ["mpc.w_slack", "abc"]),
    ("mpc.shapes=cube", ["mpc.shapes"]),
    ("actor.control_dt=0.02", ["actor.control_dt"]),
    ("method=hgg", ["method", "hgg"]),
    ("weights=1", ["weights"]),
])
def test_bad_keys_and_types_name_the_key(entry, words):
    with pytest.raises(es.SweepSpecError) as e:
        es.parse_grid([entry])
    assert all(w in str(e.value) for w in words), str(e.value)


@pytest.mark.parametrize("grid, word", [(["mpc.w_slack=100,0"], "w_slack"), (["actor.plan_index=0,9"], "plan_index"),
                                        (["mpc.margin_scale=-1"], "margin_scale")])
def test_invalid_settings_are_caught_before_compiling(env, base, grid, word):
    with pytest.raises(es.SweepSpecError, match=word):
        es.plan(base, es.grid_settings(es.parse_grid(grid)), env)


def test_array_keys_share_a_compile_and_shape_keys_do_not(env, base):
    grid = es.parse_grid(["mpc.w_slack=100,1000", "mpc.cube_radius=0.09,0.11", "mpc.horizon=4,8",
                          "mpc.inner_iterations=2", "actor.lead=0.02,0.035", "mpc.dt=0.01", "method=mpc",
                          "predictor=true,constant_velocity"])
    logs = []
    groups = es.plan(base, es.grid_settings(grid), env, log=logs.append)
    assert len(groups) == 2 and [len(g.settings) for g in groups] == [16, 16]
    assert set(groups[0].vmapped) == {"mpc.w_slack", "mpc.cube_radius", "actor.lead", "method", "predictor"}
    assert {g.actor.mpc.horizon for g in groups} == {4, 8} and groups[0].actor.mpc.inner_iterations == 2
    # mpc.dt is probed and found static (the actor turns it into a Python number), with its reason
    # logged; its one value goes into every group's config.
    assert all("mpc.dt" not in g.vmapped and g.static["mpc.dt"] == 0.01 for g in groups)
    assert all(g.actor.mpc.dt == pytest.approx(0.01) for g in groups)
    assert [m.split(":")[0] for m in logs if "static" in m] == ["mpc.dt"], logs
    settings = es.grid_settings(grid)
    vals, mode = groups[0].arrays()
    for k in ("mpc.w_slack", "mpc.cube_radius", "actor.lead"):  # each setting's value, in the group's order
        np.testing.assert_allclose(vals[k], [settings[i][k] for i in groups[0].settings], rtol=1e-6)
    np.testing.assert_array_equal(mode.constant_velocity,
                                  [settings[i]["predictor"] == "constant_velocity" for i in groups[0].settings])
    assert all(len(g.settings) == 1 for g in es.plan(base, es.grid_settings(grid), env, vmap=False))


@pytest.mark.heavy
def test_traced_settings_reach_the_actor_as_the_concrete_config_does(env, base):
    """One MPC-family step from E reset states: vmapped over (radius, slack weight, lead) = each config built alone."""
    values = {"mpc.cube_radius": np.asarray([0.05, 0.15], np.float32), "mpc.w_slack": np.asarray([300.0, 30.0], np.float32),
              "actor.lead": np.asarray([0.035, 0.0], np.float32)}
    states = jax.vmap(env.reset)(jax.random.split(jax.random.key(1), 8))

    def step(actor, vals=None):
        actor = actor if vals is None else es.with_values(actor, vals)
        policy = P.make_mpc_family(env.spec, control_dt=env.spec.control_dt, actor_config=actor)
        mode = P.mpc_mode("mpc", "true")
        action, _, info = jax.vmap(lambda s: policy.step(policy.init(mode), s))(states)
        return action, info.feasible, info.plan, info.max_slack

    batched = jax.jit(jax.vmap(lambda v: step(base, v)))(values)
    for n in (1,):  # the non-default values (each reference is a compile of its own)
        alone = es._configs(base, {k: float(v[n]) for k, v in values.items()})
        assert alone.mpc.cube_radius == pytest.approx(float(values["mpc.cube_radius"][n]))
        ref = jax.jit(lambda: step(alone))()
        np.testing.assert_array_equal(ref[1], batched[1][n])
        for a, b in zip(ref[0:1] + ref[2:], batched[0:1] + batched[2:]):
            np.testing.assert_allclose(a, b[n], rtol=1e-4, atol=1e-5)
    assert not np.allclose(batched[3][0], batched[3][1])  # the settings do change the solves


@pytest.mark.slow
def test_vmapped_group_matches_the_settings_compiled_alone(env, base):
    """Whole episodes. The closed loop is chaotic at float rounding (a feasibility test on max ξ ≤ 1e-3
    flips, the runs part), so the per-setting summaries are compared, not the steps."""
    settings = es.grid_settings(es.parse_grid(["method=mpc", "mpc.cube_radius=0.05,0.15", "mpc.w_slack=300"]))
    key = jax.random.key(2)
    (group,) = es.plan(base, settings, env)
    batched = es.summarise_group(es.make_group_eval(env, None, group, 32)(key))
    for n, lone_group in enumerate(es.plan(base, settings, env, vmap=False)):
        (lone,) = es.summarise_group(es.make_group_eval(env, None, lone_group, 32)(key))
        for k, tol in (("mpc_infeasible", 0.05), ("final_distance", 0.02), ("collision_events", 0.3)):
            assert abs(lone[k] - batched[n][k]) <= tol, (n, k, lone[k], batched[n][k])
    assert batched[0]["mpc_infeasible"] != batched[1]["mpc_infeasible"]


@pytest.mark.heavy
def test_cli_table_json_failing_group_and_spec_error(tmp_path, monkeypatch, capsys):
    assert "mpc.w_slak" in _refused(capsys, "eval-sweep", ["--grid", "mpc.w_slak=1", "--task", TASK, "--out",
                                                           str(tmp_path / "bad")])
    assert not (tmp_path / "bad").exists()

    real = es.make_group_eval

    def flaky(env, planner, group, *a, **k):
        if group.actor.mpc.horizon == 4:
            raise RuntimeError("injected group failure")
        return real(env, planner, group, *a, **k)

    monkeypatch.setattr(es, "make_group_eval", flaky)
    res = eval_cli.main(["--task", TASK, "--random-planner", "--grid", "mpc.w_slack=100,1000", "mpc.horizon=4,8",
                         "--episodes", "4", "--clock-s", "0.3", "--latency-steps", "5", "--out", str(tmp_path)])
    rows = res["rows"]
    assert [r["overrides"]["mpc.horizon"] for r in rows] == [4, 8, 4, 8]
    assert "injected" in rows[0]["error"] and "injected" in rows[2]["error"]
    for r in (rows[1], rows[3]):
        assert r["runs"] == 1 and r["mean"]["success@0"] <= r["mean"]["success@1"] <= r["mean"]["success@2"]
        assert np.isfinite(r["mean"]["mpc_infeasible"]) and r["latency"]["step_ms"] > 0
    good = [g for g in res["groups"] if "error" not in g]
    assert len(good) == 1 and set(good[0]["vmapped"]) >= {"mpc.w_slack", "method"}
    # The file holds what the call returned; the table shows the returned numbers, row by row.
    np.testing.assert_equal(json.loads((tmp_path / "results.json").read_text()), json.loads(json.dumps(res)))
    table = (tmp_path / "table.md").read_text()
    assert "success N=0" in table and "step ms" in table
    lines = {line.split(" | ")[0].strip("| "): line for line in table.splitlines()[2:]}
    assert sorted(lines) == ["0", "1", "2", "3"]
    first = 1 + len(rows[0]["overrides"])  # the cells after the setting's number and its values
    for r in rows:
        cells = [c.strip() for c in lines[str(r["setting"])].strip("|").split("|")]
        if r.get("error"):
            assert cells[first:first + 3] == ["failed"] * 3, cells
        else:
            m = r["mean"]
            assert cells[first:first + 5] == [f"{m['success@0']:.3f}", f"{m['success@1']:.3f}",
                                              f"{m['success@2']:.3f}", f"{m['collision_events']:.2f}",
                                              f"{m['mpc_infeasible']:.3f}"], cells
            assert cells[first + 5] == f"{r['latency']['step_ms']:.2f}"


@pytest.mark.heavy
def test_cli_resumes_an_interrupted_sweep(tmp_path, monkeypatch, capsys):
    """Interrupted in its second group, the sweep keeps the first in partial.json; run again with the
    same arguments it runs only the second; other arguments are refused unless --no-resume."""
    argv = ["--task", TASK, "--random-planner", "--grid", "mpc.horizon=4,8", "--episodes", "2",
            "--clock-s", "0.1", "--latency-steps", "0", "--out", str(tmp_path)]
    real = es.make_group_eval
    built = []

    def interrupted(env, planner, group, *a, **k):
        built.append(group.actor.mpc.horizon)
        if len(built) == 2:
            raise KeyboardInterrupt
        return real(env, planner, group, *a, **k)

    monkeypatch.setattr(es, "make_group_eval", interrupted)
    with pytest.raises(KeyboardInterrupt):
        eval_cli.main(argv)
    saved = json.loads((tmp_path / "partial.json").read_text())
    assert len(saved["timing"]) == 1 and not (tmp_path / "results.json").exists()
    assert "another sweep" in _refused(capsys, "eval-sweep", argv[:-2] + ["--episodes", "3", "--out", str(tmp_path)])
    built.clear()
    monkeypatch.setattr(es, "make_group_eval", lambda *a, **k: (built.append(a[2].actor.mpc.horizon), real(*a, **k))[1])
    res = eval_cli.main(argv)
    assert built == [8]  # only the group that had not run
    assert [r["overrides"]["mpc.horizon"] for r in res["rows"]] == [4, 8] and all(r["runs"] == 1 for r in res["rows"])
    assert [g["group"] for g in res["groups"]] == [0, 1]
    assert not (tmp_path / "partial.json").exists() and (tmp_path / "results.json").is_file()
