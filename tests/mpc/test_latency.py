"""mpchgg bench's library side (mpchgg_jax.mpc.latency): settings checked up front; each row
carries the figures its reference needs, computed as the formulas say."""

import pytest

from mpchgg_jax.mpc.latency import PAPER_STEP_MS, LatencyConfig, format_table, measure


@pytest.mark.parametrize("kw, words", [(dict(batches=(0,)), "batches"), (dict(repeats=0), "repeats"),
                                       (dict(linear_solver="lu"), "linear_solver")])
def test_bad_settings_are_refused(kw, words):
    with pytest.raises(ValueError, match=words):
        LatencyConfig(**kw)


@pytest.mark.slow  # about 2.5 min of compiles on the CI box (every actor variant)
def test_rows_and_their_references():
    result = measure(LatencyConfig(batches=(3,), repeats=2, problems=2, ipopt=False))
    rows = {(r["what"], r["batch"]): r for r in result["rows"]}
    assert {("solve", 1), ("actor_step", 1), ("forward", 3), ("forward+backward", 3)} <= set(rows)
    step = rows["actor_step", 1]
    assert step["ratio_vs_paper"] == pytest.approx(PAPER_STEP_MS / step["ms_median"])
    fwd = rows["forward", 3]
    assert fwd["solves_per_s"] == pytest.approx(3 / (fwd["ms_median"] * 1e-3))
    assert rows["forward+backward", 3]["backward_over_forward"] == pytest.approx(
        rows["forward+backward", 3]["ms_median"] / fwd["ms_median"])
    for r in result["rows"]:
        assert 0 < r["ms_p10"] <= r["ms_median"] <= r["ms_p99"] and r["compile_s"] > 0
        assert "speedup_vs_ipopt" not in r  # no reference solver asked for
    table = format_table(result).splitlines()
    assert len(table) == 2 + len(result["rows"]) and "paper < 3.0 ms" in table[3]
