#!/usr/bin/env bash
# Every measurement benchmarks/README.md shows, made one after another on this machine, then its tables rewritten.
#
#     bash benchmarks/measure.sh                    # all of them (about 80 minutes on a 2-core AMD EPYC)
#     bash benchmarks/measure.sh throughput breakdown
#
# Run it on an idle machine, from a clean checkout of the commit to be measured: each measurement records the
# commit, the processor and the package versions (benchmarks/machine.py), and the page lists them under its tables.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python}
OUT=benchmarks/measurements
groups=("${@:-throughput breakdown update-against train-against env-backends carracing population}")
for group in ${groups[*]}; do
  case $group in
    throughput)
      mkdir -p "$OUT/throughput"
      "$PYTHON" benchmarks/throughput.py --task CartPole-v1 --compile --json "$OUT/throughput/CartPole-v1__78.json"
      "$PYTHON" benchmarks/throughput.py --task Pendulum-v1 --compile --json "$OUT/throughput/Pendulum-v1__2.json"
      "$PYTHON" benchmarks/throughput.py --task Pendulum-v1 --iterations 8 --repeats 1 --compile \
        --json "$OUT/throughput/Pendulum-v1__8.json"
      "$PYTHON" benchmarks/throughput.py --task HopperBulletEnv-v0 --compile \
        --json "$OUT/throughput/HopperBulletEnv-v0__2.json"
      "$PYTHON" benchmarks/throughput.py --task CarRacing-v3 --iterations 1 --repeats 2 \
        --json "$OUT/throughput/CarRacing-v3__1.json" ;;
    breakdown)
      mkdir -p "$OUT/breakdown"
      for task in CartPole-v1 Pendulum-v1 HopperBulletEnv-v0; do
        "$PYTHON" benchmarks/breakdown.py --task "$task" --compile --json "$OUT/breakdown/$task.json"
      done
      "$PYTHON" benchmarks/breakdown.py --task CarRacing-v3 --json "$OUT/breakdown/CarRacing-v3.json" ;;
    update-against)
      # CarRacing-v3's update against aa15264's, the commit before it scaled its frames once per update
      mkdir -p "$OUT/update_against"
      "$PYTHON" benchmarks/update_against.py --against aa15264 --task CarRacing-v3 --rounds 3 \
        --json "$OUT/update_against/CarRacing-v3.json" ;;
    train-against)
      # whole runs against aa15264's, before population.py trained through ppo_clip.training_loop (issue 50)
      mkdir -p "$OUT/train_against"
      "$PYTHON" benchmarks/train_against.py --against aa15264 --repeats 3 --json "$OUT/train_against/aa15264.json" ;;
    env-backends)
      "$PYTHON" benchmarks/env_backends.py --steps 2000 --repeats 3 --json "$OUT/env_backends.json" ;;
    carracing)
      "$PYTHON" benchmarks/carracing_frames.py --steps 300 --repeats 3 --json "$OUT/carracing_frames.json" ;;
    population)
      mkdir -p "$OUT/population"
      while read -r task settings iterations backends; do
        name=$task$([ "$settings" = study ] || echo "__$settings")
        for backend in $backends; do
          "$PYTHON" benchmarks/population.py --task "$task" --settings "$settings" --iterations "$iterations" \
            --sizes 1,5,25 --singles 2 --compile --env-backend "$backend" --json "$OUT/population/${name}__$backend.json"
        done
      done <<'TASKS'
CartPole-v1 study 40 gymnasium envpool
Pendulum-v1 study 2 gymnasium envpool
Acrobot-v1 study 4 gymnasium envpool
LunarLanderContinuous-v3 study 2 gymnasium
BipedalWalker-v3 study 1 gymnasium
HopperBulletEnv-v0 study 1 gymnasium
Hopper-v5 study 8 gymnasium envpool
Hopper-v5 cleanrl 4 gymnasium envpool
Walker2d-v5 study 8 gymnasium envpool
HalfCheetah-v5 study 8 gymnasium
TASKS
      ;;
    *) echo "measure.sh: unknown group '$group'; choose from throughput, breakdown, update-against, train-against," \
         "env-backends, carracing, population" >&2; exit 2 ;;
  esac
done
"$PYTHON" benchmarks/tables.py
