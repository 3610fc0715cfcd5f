#!/usr/bin/env bash
# Reproduce the study: every task × strategy × seed with the study's settings, then report.py's tables and figures.
#
#   bash run_all.sh                                   the full grid: 9 tasks × 5 strategies × seeds 1-5 (225 runs)
#   bash run_all.sh --envs Hopper-v5,Walker2d-v5,HalfCheetah-v5   the MuJoCo tasks that extend the study (75 runs)
#   bash run_all.sh --envs CartPole-v1,Acrobot-v1 --schedules constant,zshape --seeds 1,2
#   bash run_all.sh --timesteps-scale 0.01 --jobs 2   a quick look: every budget scaled by 0.01
#   bash run_all.sh --launcher slurm --partition cpu --time 12:00:00 --wait
#   bash run_all.sh --dry-run                         print the python ppo_clip.py commands, run nothing
#
# A finished run is skipped and an interrupted one resumed (--resume), so rerunning after a crash, a lost node or
# Ctrl-C completes the grid without redoing work. Runs go to OUT/ENV__SCHEDULE__SEED, their logs to OUT/logs/.
#
# grid.py does all of it (--help lists the options). This script only finds the Python to run it with, which is
# the one every run uses: --python PATH, else $PYTHON, else python3 from PATH.
set -euo pipefail

HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
python_bin="${PYTHON:-python3}"
args=("$@")
for ((i = 0; i + 1 < ${#args[@]}; i++)); do  # the last --python wins, as in grid.py, which checks every option
    if [[ "${args[i]}" == --python ]]; then
        python_bin="${args[i + 1]}"
    fi
done
if ! command -v "$python_bin" > /dev/null; then
    echo "run_all.sh: error: --python: '$python_bin' not found" >&2
    exit 2
fi
# Absolute, for Slurm's tasks and the logged commands; not resolved: a venv's python is a symlink that must stay one.
if [[ "$python_bin" != */* ]]; then
    python_bin="$(command -v "$python_bin")"
elif [[ "$python_bin" != /* ]]; then
    python_bin="$PWD/${python_bin#./}"
fi
exec "$python_bin" "$HERE/grid.py" run "$@"
