#!/usr/bin/env bash
# The GPU runs behind BENCHMARKS.md, each under its own time limit, logs under $OUT/logs.
#   bash bench/gpu_evidence.sh tests     graph-vs-eager tests, sync proof with the step graph (~6-8 min fresh)
#   bash bench/gpu_evidence.sh min       tests + env and train throughput with graphs, Crawler at 4096 (limits: 790 s)
#   bash bench/gpu_evidence.sh full      tests, sync proofs, commit, env sweeps with and without the step graph, train
#   bash bench/gpu_evidence.sh update    train throughput with each matmul precision (and bf16 autocast) and row
#                                        layout, the env step's device time by kernel against the raw physics, then
#                                        where the PPO update's time goes (minibatch steps by stage and precision)
#   bash bench/gpu_evidence.sh core      the train variants, the tests, then the profiles (what a 10-min call cuts short
#                                        is the profiles)
#   bash bench/gpu_evidence.sh compile   train throughput with the update's networks compiled (--ppo.compile) and
#                                        eager, rows packed, TF32 and bf16
#   bash bench/gpu_evidence.sh codesign  Crawler RAE on the GPU, then BodyGen vs GeCode at 4096 worlds (10 min)
#   bash bench/gpu_evidence.sh split     train throughput of BodyGen and of GeCode (with ENC=), rollout vs update
#   bash bench/gpu_evidence.sh stream    train throughput with the critic steps on the actor's stream and on a side
#                                        one (--ppo.critic-stream), graphed and eager updates
# codesign reads I= (interactions per run, 3e6), T= (seconds per run, 170), R= (RAE seconds, 200; 0 skips it),
# ENC= (encoder used when the RAE is skipped or cut off), G= (extra train flags, e.g. "--step-graph") and RT= (tasks
# whose RAE is trained after the runs, e.g. "walker-hard").
set -u
mode=${1:?usage: bash bench/gpu_evidence.sh tests|min|full|update|core|compile|codesign|split|stream}
OUT=${OUT:-bench/results/gpu_evidence}
mkdir -p "$OUT/logs"
: > "$OUT/logs/summary.txt"  # this invocation's runs only
ran=()
run() {  # run NAME SECONDS CMD...: log to $OUT/logs/NAME.log, go on after a failure, record rc and wall time
  local name=$1 limit=$2 start=$SECONDS
  shift 2
  ran+=("$name")
  timeout "$limit" "$@" > "$OUT/logs/$name.log" 2>&1
  echo "$name rc=$? $((SECONDS - start))s" | tee -a "$OUT/logs/summary.txt"
}
tests() { run tests 450 python3 -m pytest -q tests/test_cuda_graphs.py -k matches_eager; }
env_sweep() {  # env_sweep NAME SECONDS TASKS WORLDS [FLAGS]
  run "$1" "$2" python3 bench/env_throughput.py --tasks $3 --num-worlds $4 --steps 100 --warmup 60 --cpu-seconds 2 \
    --out "$OUT/$1" ${5:-}
}
sync_crawler() { run sync_graph 90 python3 bench/sync_check.py --tasks crawler --num-worlds 4096 --warmup 20 --steps 200 --step-graph; }
variants() {
  run train_variants 200 python3 bench/train_throughput.py --task crawler --num-worlds 4096 --warmup 1 --epochs 2 \
    --step-graph --update-modes graphs --matmul highest high bf16 --rows padded packed
}
profiles() {
  run env_profile 90 python3 bench/env_profile.py --tasks crawler walker-hard --num-worlds 4096
  run update 150 python3 bench/update_profile.py --task crawler --num-worlds 4096
}
train() { run train_graph 150 python3 bench/train_throughput.py --task crawler --num-worlds 4096 --warmup 1 --epochs 2 --step-graph; }
case $mode in
  tests)
    tests
    sync_crawler ;;
  min)
    tests
    sync_crawler
    env_sweep env_graph 100 crawler 4096 --step-graph
    train ;;
  full)
    tests
    run sync_graph 360 python3 bench/sync_check.py --tasks crawler walker-hard stepper terraincrosser --num-worlds 4096 \
      --warmup 20 --steps 200 --step-graph
    run sync_terrain 90 python3 bench/sync_check.py --tasks terraincrosser --num-worlds 4096 --warmup 20 --steps 200
    run commit 90 python3 bench/design_commit.py --tasks crawler --num-worlds 4096 --repeats 50 --commit-repeats 10 --out "$OUT/commit"
    env_sweep env 200 "crawler walker-hard" "1024 4096 8192"
    env_sweep env_graph 200 "crawler walker-hard" "1024 4096 8192" --step-graph
    train ;;
  update)
    variants
    profiles ;;
  core)
    variants
    tests
    profiles ;;
  compile)
    run train_compile 300 python3 bench/train_throughput.py --task crawler --num-worlds 4096 --warmup 2 --epochs 2 \
      --step-graph --update-modes graphs --matmul high bf16 --rows packed --compile eager compiled ;;
  codesign)
    I=${I:-3000000} T=${T:-170} R=${R:-200} G=${G:-} RT=${RT:-}
    rm -rf "$OUT/runs"  # a rerun into the same OUT replaces its runs (a new run refuses a run directory in use)
    enc=${ENC:-}
    rae() { run "rae_$1" "$R" python3 -m gecode_warp.rae --task "$1" --out "$OUT/rae/$1" --device cuda; }
    if [ "$R" -gt 0 ]; then
      rae crawler
      [ -f "$OUT/rae/crawler/encoder.pt" ] && enc=$OUT/rae/crawler/encoder.pt
    fi
    [ -n "$enc" ] || { echo "no encoder: give ENC= or let the RAE run (R > 0)"; exit 1; }
    for algo in bodygen gecode; do
      flags=(--task crawler --num-worlds 4096 --interactions "$I" --algo "$algo" --run-dir "$OUT/runs/$algo")
      [ "$algo" = gecode ] && flags+=(--gecode.encoder "$enc")
      run "$algo" "$T" python3 -m gecode_warp.train "${flags[@]}" $G
    done
    run codesign_table 60 python3 bench/codesign_table.py "$OUT/runs/bodygen" "$OUT/runs/gecode"
    for task in $RT; do rae "$task"; done ;;
  split)
    [ -n "${ENC:-}" ] || { echo "split needs ENC= (GeCode's Crawler encoder)"; exit 1; }
    for algo in bodygen gecode; do
      run "split_$algo" 200 python3 bench/train_throughput.py --task crawler --num-worlds 4096 --warmup 1 --epochs 2 \
        --update-modes graphs --algo "$algo" --encoder "$ENC"
    done ;;
  stream)
    run train_stream 300 python3 bench/train_throughput.py --task crawler --num-worlds 4096 --warmup 1 --epochs 2 \
      --update-modes graphs eager --critic-stream same side ;;
  *) echo "unknown mode '$mode' (tests, min, full, update, core, compile, codesign, split, stream)"; exit 2 ;;
esac
for name in "${ran[@]}"; do echo "== $OUT/logs/$name.log"; tail -n 14 "$OUT/logs/$name.log"; done
cat "$OUT/logs/summary.txt"
