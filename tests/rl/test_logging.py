"""What a run logs, as people read it: namespaced TensorBoard tags against env steps, the same
scalars in a Weights & Biases offline run, and "—" (never "nan") where a figure does not apply."""

import glob
import json
import math
import struct

import jax
import pytest
import tyro

from mpchgg_jax.envs.point import make_point_env
from mpchgg_jax.eval import report as R
from mpchgg_jax.rl import checkpoint as ckpt
from mpchgg_jax.rl.config import DDPGConfig, LogConfig, ReplayConfig, TrainConfig
from mpchgg_jax.rl.train import make_train, read_metrics, train

T, B, CYCLES = 10, 4, 2
ENV = make_point_env("Point", episode_steps=T)
CFG = TrainConfig(num_envs=B, batch_size=32, utd=1.0, num_cycles=CYCLES, warmup_steps=0, eval_every=1,
                  eval_episodes=4, checkpoint_every=0, replay=ReplayConfig(size=400),
                  ddpg=DDPGConfig(hidden=(16, 16)))
# metrics column → tag, written out (the table the tags must follow)
EXPECTED = {"cycle": "train/cycle", "updates": "train/updates", "wall_s": "train/wall_s",
            "env_steps_per_s": "train/env_steps_per_s", "updates_per_s": "train/updates_per_s",
            "train_success": "train/success", "train_final_distance": "train/final_distance",
            "train_collision_rate": "train/collision_rate", "train_episode_return": "train/episode_return",
            "critic_loss": "losses/critic", "actor_loss": "losses/actor", "q_mean": "losses/q_mean",
            "target_mean": "losses/target_mean", "eval_success": "eval/success",
            "eval_final_distance": "eval/final_distance", "eval_collision_rate": "eval/collision_rate",
            "eval_episode_return": "eval/episode_return", "eval_collision_free_success": "eval/collision_free_success"}


def _tfrecords(path):
    """The payloads of a TFRecord file (u64 length, u32 crc, data, u32 crc)."""
    data = open(path, "rb").read()
    pos = 0
    while pos < len(data):
        (n,) = struct.unpack("<Q", data[pos:pos + 8])
        yield data[pos + 12:pos + 12 + n]
        pos += 12 + n + 4


def _tb_scalars(tb_dir) -> dict:
    """{tag: {step: value}} of the TensorBoard event files in ``tb_dir``."""
    from tensorboardX.proto import event_pb2

    out = {}
    files = sorted(glob.glob(f"{tb_dir}/events.out.tfevents.*"))
    assert files, f"no event file in {tb_dir}"
    for f in files:
        for payload in _tfrecords(f):
            ev = event_pb2.Event.FromString(payload)
            for v in ev.summary.value:
                out.setdefault(v.tag, {})[ev.step] = v.simple_value
    return out


def _wandb_history(run_file) -> list[dict]:
    """The history rows of a W&B offline run file (.wandb: LevelDB-log records of wandb's protobuf
    Record), each {key: value} with its "_step"."""
    from wandb.proto import wandb_internal_pb2 as pb

    data = open(run_file, "rb").read()
    assert data[:4] == b":W&B"
    pos, buf, rows = 7, b"", []
    while pos + 7 <= len(data):
        left = 32768 - pos % 32768
        if left < 7:  # a block's tail too short for a record header is padding
            pos += left
            continue
        _, n, kind = struct.unpack("<IHB", data[pos:pos + 7])
        if kind == 0 and n == 0:
            pos += left
            continue
        buf += data[pos + 7:pos + 7 + n]
        pos += 7 + n
        if kind in (1, 4):  # a full record, or the last piece of one
            rec = pb.Record()
            rec.ParseFromString(buf)
            buf = b""
            if rec.WhichOneof("record_type") == "history":
                rows.append({i.key or "/".join(i.nested_key): json.loads(i.value_json) for i in rec.history.item})
    return rows


@pytest.mark.heavy  # a short training run: ~10–40 s with its compile
def test_tensorboard_tags_are_namespaced_and_written_against_env_steps(tmp_path):
    _, rows = train(make_train(ENV, CFG), jax.random.PRNGKey(0), run_dir=tmp_path, progress=False)
    scalars = _tb_scalars(tmp_path / "tb")
    steps = [c * B * T for c in range(1, CYCLES + 1)]  # env steps after each cycle
    assert all("/" in tag and tag.split("/")[0] in ("train", "eval", "losses", "hgg", "mpc") for tag in scalars), \
        sorted(scalars)
    for column, tag in EXPECTED.items():
        assert tag in scalars, (column, tag, sorted(scalars))
        assert sorted(scalars[tag]) == steps, (tag, scalars[tag])
        for row in rows:
            assert math.isclose(scalars[tag][row["env_steps"]], row[column], rel_tol=1e-6, abs_tol=1e-6), (tag, row)
    assert [r["cycle"] for r in rows] == [1, 2] and [scalars["train/cycle"][s] for s in steps] == [1, 2]
    # metrics.jsonl keeps its column names
    assert set(EXPECTED) | {"env_steps"} <= set(read_metrics(tmp_path / "metrics.jsonl")[0])
    assert (tmp_path / "metrics.csv").read_text().splitlines()[0].split(",")[:3] == ["cycle", "env_steps", "updates"]


@pytest.mark.heavy
def test_wandb_offline_run_holds_the_same_scalars_as_tensorboard(tmp_path, monkeypatch):
    pytest.importorskip("wandb")
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_DIR", str(tmp_path / "wb"))
    monkeypatch.setenv("WANDB_SILENT", "true")
    (tmp_path / "wb").mkdir()
    cfg = CFG.replace(log=LogConfig(wandb=True, wandb_project="logging-test"))
    run_dir = tmp_path / "run"
    _, rows = train(make_train(ENV, cfg), jax.random.PRNGKey(1), run_dir=run_dir, progress=False)
    files = glob.glob(str(tmp_path / "wb" / "wandb" / "offline-run-*" / "run-*.wandb"))
    assert len(files) == 1, files
    history = _wandb_history(files[0])
    tb = _tb_scalars(run_dir / "tb")
    assert [h["_step"] for h in history] == [c * B * T for c in range(1, CYCLES + 1)]
    for h, row in zip(history, rows):
        logged = {k: v for k, v in h.items() if not k.startswith("_")}
        assert set(logged) == {tag for tag in tb if row["env_steps"] in tb[tag]}
        for tag, v in logged.items():
            assert math.isclose(v, tb[tag][row["env_steps"]], rel_tol=1e-6, abs_tol=1e-6), tag
        assert logged["losses/critic"] == pytest.approx(row["critic_loss"])
        assert logged["eval/success"] == pytest.approx(row["eval_success"])


def test_logging_settings_are_flags_and_outside_the_resume_fingerprint():
    cfg = tyro.cli(TrainConfig, args=["--wandb", "--wandb-project", "mine", "--num-envs", "4"])
    assert cfg.log == LogConfig(wandb=True, wandb_project="mine") and cfg.num_envs == 4
    assert tyro.cli(TrainConfig, args=[]).log.wandb is False
    # a checkpoint made without W&B resumes with it (and back): the fingerprints agree
    plain, logged = make_train(ENV, CFG), make_train(ENV, CFG.replace(log=LogConfig(wandb=True)))
    assert ckpt.fingerprint(plain) == ckpt.fingerprint(logged)
    # while a learner setting still counts
    assert ckpt.fingerprint(plain) != ckpt.fingerprint(make_train(ENV, CFG.replace(batch_size=16)))
    with pytest.raises(ValueError, match="wandb_project"):
        LogConfig(wandb_project=" ")


def _summary(success, infeasible=0.01, ttg=1.2):
    return {"success@0": success, "success@1": success, "success@2": success, "collision_events": 0.1,
            "collision_steps": 0.5, "collision_free": 0.9, "mpc_infeasible": infeasible, "time_to_goal": ttg,
            "episodes": 10, "nonfinite_actions": 0.0}


def test_summary_shows_a_dash_where_a_figure_does_not_apply():
    hgg = R.make_entry("DynamicSquareObstacles", "hgg", "true",
                       [_summary(0.0, infeasible=float("nan"), ttg=float("nan"))])
    line = R.summary_line("DynamicSquareObstacles", "hgg", None, hgg["mean"])
    assert "nan" not in line.lower() and "infeasible —" in line and "ttg —" in line and "N=0:0.000" in line
    mpc = R.make_entry("DynamicSquareObstacles", "mpc", "true", [_summary(0.9)])
    line = R.summary_line("DynamicSquareObstacles", "mpc", "true", mpc["mean"])
    assert "infeasible 0.010" in line and "ttg 1.20s" in line
    # a std that does not apply (runs that disagree on it) shows the mean alone
    mpc["std"]["time_to_goal"] = float("nan")
    table = R.markdown_table(R.make_results([hgg, mpc]))
    assert "nan" not in table.lower()
    hrow = next(r for r in table.splitlines() if "| HGG |" in r)
    assert hrow.split(" | ")[12] == "—"  # HGG's MPC infeasible steps
    assert " 1.20 |" in next(r for r in table.splitlines() if "| MPC |" in r)
    assert R.figure(None) == R.figure(float("inf")) == "—" and R.figure(0.5, 1) == "0.5"


def test_wandb_without_the_package_is_a_clear_error(monkeypatch):
    monkeypatch.setitem(__import__("sys").modules, "wandb", None)  # as if not installed
    with pytest.raises(ValueError, match="pip install wandb"):
        LogConfig(wandb=True)
    assert LogConfig(wandb=False).wandb is False  # nothing needed without the flag


@pytest.mark.heavy
def test_resume_may_switch_wandb_on(tmp_path, monkeypatch):
    pytest.importorskip("wandb")
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_DIR", str(tmp_path))
    monkeypatch.setenv("WANDB_SILENT", "true")
    cfg = CFG.replace(checkpoint_every=1)
    run_dir = tmp_path / "run"
    train(make_train(ENV, cfg), jax.random.PRNGKey(2), run_dir=run_dir, progress=False, stop_after=1)
    assert not glob.glob(str(tmp_path / "wandb" / "offline-run-*"))  # no W&B run without the flag
    logged = make_train(ENV, cfg.replace(log=LogConfig(wandb=True)))
    _, rows = train(logged, jax.random.PRNGKey(2), run_dir=run_dir, progress=False, resume=True)
    assert [r["cycle"] for r in rows] == [2]
    (run_file,) = glob.glob(str(tmp_path / "wandb" / "offline-run-*" / "run-*.wandb"))
    history = _wandb_history(run_file)
    assert [h["_step"] for h in history] == [2 * B * T]
    assert history[0]["losses/critic"] == pytest.approx(rows[0]["critic_loss"])
    assert sorted(_tb_scalars(run_dir / "tb")["losses/critic"]) == [B * T, 2 * B * T]
