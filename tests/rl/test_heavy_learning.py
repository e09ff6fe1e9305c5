"""Heavy tier: a learning check on real MuJoCo physics. ``experiments/train.py cpu`` (the README's
small CPU job: DDPG + HER, 32 envs, batch 1024, UTD 32) on Push with native C MuJoCo, run end to
end as a command line for a fixed number of cycles; its test success must climb from chance to a
stated bound."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.heavy

TRAIN = Path(__file__).resolve().parents[2] / "experiments" / "train.py"
CYCLES = 100  # 160k env steps, about 4 min on 2 cores
START_AT_MOST = 0.1  # test success after the first 10 cycles
FINAL_AT_LEAST = 0.4  # test success after CYCLES cycles


def test_push_on_native_physics_learns_from_chance_to_the_bound(tmp_path):
    """Seed 0, test success over 50 episodes every 10 cycles, must go from ≤ 0.1 at cycle 10 to
    ≥ 0.4 at cycle 100.

    Measured (this command with evaluations every 5 cycles, which do not change the training: an
    evaluation draws from a key of its own): 0.0 at cycles 5 and 10, ≤ 0.14 up to cycle 65, then
    0.20, 0.24, 0.30, 0.48, 0.58, 0.56 at cycles 70–95 and 0.56 at 100, 0.76 at 105. The preset's
    own note gives 0.78 at 160k steps (cycle 100) from a run elsewhere, so the curve shifts between
    machines (float rounding): the bound 0.4 leaves 8 episodes of margin on the slower of the two,
    and 0.5 would leave 3, inside the sampling error of 50 episodes (±0.07 at 0.5). A learner,
    replay, HER or reward that is broken stays near 0 and fails."""
    cmd = [sys.executable, str(TRAIN), "cpu", "--task", "Push", "--physics", "native", "--seed", "0",
           "--num-cycles", str(CYCLES), "--eval-every", "10", "--eval-episodes", "50", "--checkpoint-every", "0",
           "--out", str(tmp_path), "--run-name", "push", "--no-progress"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=840, env=dict(os.environ))
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = [json.loads(line) for line in (tmp_path / "push" / "metrics.jsonl").read_text().splitlines()]
    evals = {r["cycle"]: r["eval_success"] for r in rows if "eval_success" in r}
    assert sorted(evals) == list(range(10, CYCLES + 1, 10)), sorted(evals)
    assert evals[10] <= START_AT_MOST, evals
    assert evals[CYCLES] >= FINAL_AT_LEAST, evals
