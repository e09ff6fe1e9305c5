#!/usr/bin/env bash
# One GPU-machine call: install the carried wheels, then run the named stages in order, each under
# its own time limit, writing small result files under $OUT (the folder a remote job copies back).
#
#   bash benchmarks/gpu_stages.sh mpc_latency:120          # ~95 s on an H100
#   bash benchmarks/gpu_stages.sh reproduce:DynamicSquareObstacles   # gpu-fast (H100): train 109 s + evaluate 10 s
#
# Measured (H100): mpc_parts 42 s; mpc_latency 85 s; mpc_hgg_latency with MJX ran past 100 s (it now
# times Square only and prints each row as it comes). On machines lent for a few minutes at a
# time, run one long stage per call and the next call while the machine is still warm.
#
# Stages: pallas_check[:S] (run it first: the MPC's GPU linear solver, with a fallback for later stages),
#         mpc_routes[:S[:routes]] (the own Cholesky routes' plans against the library route's; routes
#           default unrolled, e.g. mpc_routes:150:unrolled,pallas),
#         mpc_latency[:S[:flags, comma-separated]] (LATENCY_BATCHES=1,4096 in the environment sets the batch
#           sizes), mpc_parts[:S[:flags]] (LINEAR_SOLVERS=library,unrolled
#           and BATCHES=1,4096 in the environment narrow it; ITERATIONS=3x4,3x4x5 adds whole solves at
#           those counts), mpc_hgg_latency[:S], matching[:S], sweep_scaling[:S],
#         train_compile[:S] (the cycle's and the test evaluation's compiles, one after the other vs in two threads),
#         env_throughput[:S[:tasks[:caps]]] (B = 256; caps default,-1: the MJX contact cap against none),
#         reproduce:<task>[:S[:train.py flags, comma-separated]] (HGG planner, gpu-fast preset, eta -4, MJX;
#           archive copied to $OUT; ETAS="-1" in the environment picks the planners' η, SEED=1 the seed),
#         study:<tasks, comma-separated>[:S] (reproduce.py's whole study, both η, resumable across calls
#           through runs/study: unpack study.tar.gz into runs/ and carry runs/study; STUDY=<name>
#           uses runs/<name> and <name>.tar.gz instead, e.g. STUDY=study-s1 SEED=1 for a second seed,
#           whose planners would otherwise count as trained already),
#         planners:<task>[:S[:cycles]] (gpu-fast HGG planners for SEEDS="0 1 2" and ETAS="-1 -4", MJX;
#           each run in /tmp/planner-runs/<task>-eta<η>-s<seed> for a later stage of the call, its
#           best policy and metrics copied to $OUT/planners/<task>-eta<η>-s<seed>.*),
#         seeds:<task>[:S[:cycles]] (the same planners, the SEEDS of each η trained together in one
#           program by mpchgg train --seeds; the same files under $OUT/planners),
#         seeds_throughput:<task>[:S] (benchmarks/seeds_throughput.py, gpu-fast sizes, COUNTS="1 3 6" seeds),
#         stall[:S[:escapes]] (benchmarks/stall_escape.py, MJX, over STALL_PLANNERS="TASK=PATH ..."; the
#           per-evaluation folders under $OUT/stall<TAG>, so a rerun with them carried back resumes),
#         train:<task>:<S>:<train.py flags, comma-separated> (gpu preset, HGG, MJX; metrics to $OUT),
#           e.g. train:DynamicSquareObstacles:200:--num-envs,256,--utd,128,--num-cycles,16
# A stage past its limit is killed and the next one runs; the log says which. Several invocations in
# one call append to the same log; TAG=<word> keeps their train files apart, e.g. to compare
# XLA_FLAGS: MPCHGG_JAX_CACHE=off TAG=a XLA_FLAGS=... bash benchmarks/gpu_stages.sh train:...
set -uo pipefail
OUT=${OUT:-/tmp/gpu_out}
mkdir -p "$OUT"
LOG=${LOG:-$OUT/log.txt}
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target .site .whl/*.whl \
  >>"$LOG" 2>&1 || { echo "wheel install failed" >>"$LOG"; exit 1; }
export PYTHONPATH=$PWD/.site:$PWD
export JAX_DEFAULT_MATMUL_PRECISION=highest
export PYTHONUNBUFFERED=1  # a stage killed at its limit keeps what it printed
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv >>"$LOG" 2>&1
python3 -c "import jax; print('jax', jax.__version__, jax.devices())" >>"$LOG" 2>&1

run_stage() {  # name limit command...
  local name=$1 limit=$2; shift 2
  echo "=== $name (limit ${limit}s) $(date -u +%T)" >>"$LOG"
  local t0=$SECONDS
  timeout "$limit" "$@" >>"$LOG" 2>&1
  echo "=== $name rc=$? wall=$((SECONDS - t0))s" >>"$LOG"
}

keep_planner() {  # run name: its best policy and metrics from /tmp/planner-runs to $OUT/planners
  for f in policy.json policy.msgpack; do
    cp "/tmp/planner-runs/$1/best_policy/$f" "$OUT/planners/$1.$f" 2>>"$LOG"; done
  cp "/tmp/planner-runs/$1/metrics.jsonl" "$OUT/planners/$1.metrics.jsonl" 2>>"$LOG"
}

n=0
for spec in "$@"; do
  IFS=: read -r stage a b <<<"$spec"
  case $stage in
    mpc_parts)
      IFS=: read -r _ limit flags <<<"$spec"
      run_stage "$spec" "${limit:-120}" python3 benchmarks/mpc_parts.py --batches "${BATCHES:-1,256,4096,16384}" \
        --linear-solvers "${LINEAR_SOLVERS:-library,unrolled,pallas}" --iterations "${ITERATIONS:-}" \
        --json "$OUT/mpc_parts_gpu.json" ${flags//,/ } ;;
    pallas_check)
      # The Pallas Newton-system kernel against the library route; if it fails here, every later
      # stage in this call uses the library route ('auto' reads MPCHGG_JAX_LINEAR_SOLVER).
      run_stage "$spec" "${a:-120}" python3 -c "
import jax, jax.numpy as jnp, numpy as np
from mpchgg_jax.mpc.linsolve import spd_solve
r = np.random.default_rng(0)
for n in (16, 24):
    m = r.normal(size=(4096, 2, n, n)); a = jnp.asarray(m @ m.transpose(0, 1, 3, 2) + n * np.eye(n), jnp.float32)
    b = jnp.asarray(r.normal(size=(4096, 2, n)), jnp.float32)
    x1, x2 = spd_solve(a, b, 'library'), spd_solve(a, b, 'pallas')
    err = float(jnp.max(jnp.abs(x1 - x2)) / jnp.max(jnp.abs(x1)))
    print('pallas_check n', n, 'max rel diff', err); assert err < 1e-4
print('PALLAS_OK')"
      grep -q PALLAS_OK "$LOG" || { echo "pallas_check failed: the library route for the rest" >>"$LOG";
        export MPCHGG_JAX_LINEAR_SOLVER=library; } ;;
    mpc_routes)
      # The own Cholesky routes' whole solves against the library route's, on the four paper tasks.
      run_stage "$spec" "${a:-150}" python3 benchmarks/mpc_routes.py --routes "${b:-unrolled}" \
        --json "$OUT/mpc_routes_gpu.json" ;;
    mpc_latency)
      IFS=: read -r _ limit flags <<<"$spec"
      n=$((n + 1))
      run_stage "$spec" "${limit:-150}" python3 benchmarks/mpc_latency.py --no-ipopt \
        --batches "${LATENCY_BATCHES:-1,256,4096,16384,65536}" --repeats 20 --json "$OUT/mpc_latency_gpu_$n.json" ${flags//,/ } ;;
    mpc_hgg_latency)
      run_stage "$spec" "${a:-240}" python3 benchmarks/mpc_hgg_latency.py --physics mjx --tasks DynamicSquareObstacles \
        --json "$OUT/mpc_hgg_latency_gpu.json" ;;
    env_throughput)
      IFS=: read -r _ limit tasks caps <<<"$spec"
      n=$((n + 1))
      run_stage "$spec" "${limit:-150}" python3 benchmarks/env_throughput.py --tasks "${tasks:-DynamicRectObstacles}" \
        --batches 256 --steps 10 --repeats 3 --max-contacts "${caps:-default,-1}" \
        --json "$OUT/env_throughput_gpu_${TAG:-}$n.json" ;;
    train_compile)
      run_stage "$spec" "${a:-300}" python3 benchmarks/train_compile.py --repeats 1 --json "$OUT/train_compile_gpu.json" \
        -- gpu-fast --task DynamicSquareObstacles --algo hgg --physics mjx ;;
    matching)
      run_stage "$spec" "${a:-90}" python3 benchmarks/matching.py --json "$OUT/matching_gpu.json" ;;
    sweep_scaling)
      run_stage "$spec" "${a:-240}" python3 benchmarks/sweep_scaling.py --task Push --sizes 1 4 16 \
        --num-cycles 1 --episode-steps 25 --repeats 2 --sequential-max 4 --parallel-compile \
        --json "$OUT/sweep_scaling_gpu.json" ;;
    reproduce)
      IFS=: read -r _ task limit flags <<<"$spec"
      rep="$task${SEED:+-s$SEED}"
      run_stage "$spec" "${limit:-430}" python3 experiments/reproduce.py --tasks "$task" --preset gpu-fast \
        --physics mjx --etas ${ETAS:--4} --seed "${SEED:-0}" --out "/tmp/rep-$rep" --train-args="${flags//,/ }"
      cp "/tmp/rep-$rep/reproduce.tar.gz" "$OUT/reproduce-$rep.tar.gz" 2>>"$LOG" || {
        # no archive (stopped early): keep the training log and metrics at least
        tar czf "$OUT/partial-$rep.tar.gz" -C "/tmp/rep-$rep" --exclude='*checkpoint*' . 2>>"$LOG"; } ;;
    study)
      # The whole study (reproduce.py, both η by default) across calls: carry runs/study from the last
      # call's study.tar.gz (unpacked into runs/); finished planners and evaluations are skipped.
      # Checkpoints are left out of the archive (~60 MB each), so a planner cut off at the limit
      # starts again in the next call: give each call only the tasks that fit. Measured (H200):
      # Square, Mixed, Rect 321-384 s per call with both η; Lifted ~280 s per η,
      # so split it: ETAS="-4" first (the first η evaluates the MPC baseline too), then ETAS="-4 -1".
      IFS=: read -r _ tasks limit <<<"$spec"
      run_stage "$spec" "${limit:-540}" python3 experiments/reproduce.py --tasks ${tasks//,/ } --preset gpu-fast \
        --physics mjx --etas ${ETAS:--4 -1} --seed "${SEED:-0}" --out "runs/${STUDY:-study}"
      tar czf "$OUT/${STUDY:-study}.tar.gz" --exclude=checkpoints -C runs "${STUDY:-study}" 2>>"$LOG" ;;
    train)
      IFS=: read -r _ task limit flags <<<"$spec"
      n=$((n + 1))
      run_stage "$spec" "${limit:-200}" python3 experiments/train.py gpu --task "$task" --algo hgg --physics mjx \
        --no-progress --out /tmp/train-runs --run-name "t${TAG:-}$n" ${flags//,/ }
      cp /tmp/train-runs/t${TAG:-}$n/metrics.jsonl "$OUT/train-${TAG:-}$n-$task.jsonl" 2>>"$LOG" ;;
    planners)
      # gpu-fast planners of one task for each seed in SEEDS and η in ETAS, one after the other;
      # best_policy/ to $OUT/planners. Not as parallel processes: six planner trainings sharing one
      # H100 took 380 s to their first cycle and about 50 s a cycle, against about 4.5 s a cycle alone.
      IFS=: read -r _ task limit cycles <<<"$spec"
      mkdir -p "$OUT/planners"  # flat: a copied-back folder may be at most two deep
      for eta in ${ETAS:--1}; do for seed in ${SEEDS:-0}; do
        name="$task-eta$eta-s$seed"
        run_stage "planners:$name" "${limit:-200}" python3 -m mpchgg_jax train gpu-fast --task "$task" --algo hgg \
          --physics mjx --no-progress --seed "$seed" --ddpg.eta "$eta" --num-cycles "${cycles:-20}" \
          --out /tmp/planner-runs --run-name "$name" --overwrite
        keep_planner "$name"
      done; done ;;
    seeds)
      # the same planners as 'planners', but the seeds of each η in SEEDS trained together as one
      # program (mpchgg train --seeds): one line of the log per η, its wall-clock for all the seeds
      IFS=: read -r _ task limit cycles <<<"$spec"
      mkdir -p "$OUT/planners"
      for eta in ${ETAS:--1}; do
        base="$task-eta$eta"
        run_stage "seeds:$base" "${limit:-300}" python3 -m mpchgg_jax train gpu-fast --task "$task" --algo hgg \
          --physics mjx --no-progress --seeds ${SEEDS:-0 1 2} --ddpg.eta "$eta" --num-cycles "${cycles:-20}" \
          --out /tmp/planner-runs --run-name "$base" --overwrite
        for seed in ${SEEDS:-0 1 2}; do keep_planner "$base-s$seed"; done
      done ;;
    seeds_throughput)
      # benchmarks/seeds_throughput.py at gpu-fast sizes: COUNTS seeds in one program against one
      IFS=: read -r _ task limit <<<"$spec"
      run_stage "seeds_throughput:$task" "${limit:-300}" python3 benchmarks/seeds_throughput.py --task "$task" \
        --counts ${COUNTS:-1 3 6} --num-envs 256 --batch-size 4096 --utd 256 --cycles 5 \
        --json "$OUT/seeds_throughput_$task.json" ;;
    stall)
      # benchmarks/stall_escape.py over the planners in $STALL_PLANNERS (space-separated TASK=PATH)
      IFS=: read -r _ limit escapes <<<"$spec"
      n=$((n + 1))
      planners=(); for p in ${STALL_PLANNERS:-}; do planners+=(--planner "$p"); done
      run_stage "$spec" "${limit:-500}" python3 benchmarks/stall_escape.py "${planners[@]}" \
        --escapes "${escapes:-off,detour}" --episodes "${EPISODES:-200}" --runs "${RUNS:-3}" --physics mjx \
        --out "$OUT/stall${TAG:-}" --json "$OUT/stall_gpu_${TAG:-}$n.json" ;;
    *) echo "unknown stage $stage" >>"$LOG" ;;
  esac
done
ls -la "$OUT" >>"$LOG"
